//! The plant process. Publishes y(k) on `drone/<id>/measurement` and holds the latest command
//! received on `drone/<id>/command`.
//!
//! Time semantics (the plant's one-step hold): a command received at graph time t in [t(k), t(k+1))
//! drives x(k+1). Real time: tick k is at t0 + k·Ts on absolute deadlines (timerfd, no drift).
//! Lockstep: tick k is at k·Ts; after publishing y(k) the plant waits for the link's StepDone(k),
//! which says every consequence of y(k) due at t(k) has been delivered, then takes the next step.

use crate::{CommandHold, Failsafe, FailsafeMode, Plant};
use althold_contract::clock::{DeadlineTimer, monotonic_ns};
use althold_contract::graph;
use althold_contract::ports::{self, Delivery, Rx};
use althold_contract::runtime::{
    HEARTBEAT_PERIOD, Heartbeat, NodeArgs, event_loop, wait_for_roles, ws_err,
};
use althold_contract::sample::{
    Command, Role, SupervisionEvent, command_flags, state, supervision_kind,
};
use althold_contract::stats::{LatencyHistogram, LoopStats};
use anyhow::{Result, bail};
use core::time::Duration;
use iceoryx2::prelude::*;

/// Real time: how long each command took from its measurement's publication to the plant.
/// Samples of the first [`WARMUP_SAMPLES`] periods are not counted: the figure describes the
/// running loop, not process start-up (caches cold, other processes of the graph still starting).
struct LoopMeter {
    overhead: LatencyHistogram,
    /// Graph time of this run's first sample: earlier commands answer a previous plant's samples.
    since_ns: u64,
    period_ns: u64,
    commands: u64,
    late: u64,
}

impl LoopMeter {
    fn take(&mut self, cmd: &Command, now: u64) {
        if cmd.flags & command_flags::NOOP != 0 || cmd.meas_time_ns < self.since_ns {
            return;
        }
        let took = now.saturating_sub(cmd.meas_time_ns);
        self.overhead.record_ns(took);
        self.commands += 1;
        if took > self.period_ns {
            self.late += 1;
        }
    }
}

/// Periods at the start of a real-time run that the loop statistics leave out (about 1 s).
const WARMUP_SAMPLES: u64 = 16;

/// Drains the command queue into the hold; `next_tick_ns` is the nominal time of the next tick.
fn receive(
    plant: &mut Plant,
    rx: &Rx<Command>,
    hold: &mut CommandHold,
    next_tick_ns: u64,
    mut meter: Option<&mut LoopMeter>,
) -> Result<()> {
    let now = monotonic_ns();
    rx.drain(|stamp, cmd| {
        if let Some(meter) = meter.as_deref_mut() {
            meter.take(&cmd, now);
        }
        hold.receive(plant, stamp.sent_ns, cmd.seq, cmd.u, next_tick_ns)
    })?;
    Ok(())
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let mut plant = Plant::new(&cfg.model, &cfg.plant, cfg.graph.seed)?;
    let node = althold_contract::node::create(&cfg.graph.name, Role::Plant, id)?;
    let delivery = Delivery::for_mode(args.lockstep);
    let meas_tx =
        ports::open(&node, graph::DRONE_MEASUREMENT, id)?.publisher(Role::Plant, delivery)?;
    let cmd_rx = ports::open(&node, graph::DRONE_COMMAND, id)?.subscriber()?;
    let step_rx = ports::open(&node, graph::SIM_STEP, id)?.subscriber()?;
    let heartbeat = Heartbeat::new(&node, Role::Plant, id)?;
    heartbeat.publish(state::STARTING, 0, 0)?;

    let timeout = Duration::from_secs_f64(cfg.graph.connect_timeout_s);
    if !wait_for_roles(&node, &args.wait_for, id, timeout, &heartbeat)? {
        return Ok(()); // stopped before the graph connected
    }
    heartbeat.publish(state::RUNNING, 0, 0)?;
    let ts_ns = cfg.model.ts_ns();
    let steps = args.steps;
    let mut hold = CommandHold::default();
    let mut late_ticks: u64 = 0;
    let sv = &cfg.supervision;
    let mut failsafe = Failsafe::new(
        sv.failsafe_hold_samples,
        sv.failsafe_land_after_s,
        cfg.model.ts_s,
    );
    let events_tx = ports::open(&node, graph::SUPERVISION, 0)?.publisher(Role::Plant, delivery)?;
    let mut applied_before = 0;
    // Before each step: has a command arrived since the last one? The failsafe acts on the answer.
    let mut check_failsafe =
        |plant: &mut Plant, hold: &CommandHold, k: u64, now: u64| -> Result<()> {
            let got = hold.applied > applied_before;
            applied_before = hold.applied;
            if let Some(mode) = failsafe.tick(got) {
                let kind = match mode {
                    FailsafeMode::Normal => supervision_kind::FAILSAFE_RESUME,
                    FailsafeMode::Hold => supervision_kind::FAILSAFE_HOLD,
                    FailsafeMode::Hover => supervision_kind::FAILSAFE_HOVER,
                    FailsafeMode::Land => supervision_kind::FAILSAFE_LAND,
                };
                if mode != FailsafeMode::Hold {
                    tracing::warn!(k, "failsafe: {}", supervision_kind::name(kind));
                }
                events_tx.send(
                    &SupervisionEvent {
                        time_ns: now,
                        k,
                        kind,
                        role: Role::Plant as u32,
                        // Lockstep recordings must not depend on the pid.
                        pid: if args.lockstep { 0 } else { std::process::id() },
                        drone_id: id,
                        ..Default::default()
                    },
                    now,
                )?;
            }
            plant.failsafe(failsafe.mode());
            Ok(())
        };

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ws_err)?;
    let g_cmd = waitset
        .attach_notification(cmd_rx.listener()?)
        .map_err(ws_err)?;
    // Wakes an idle process so that it still beats; a busy one beats from `Heartbeat::tick`.
    let _wake_to_beat = waitset.attach_interval(HEARTBEAT_PERIOD).map_err(ws_err)?;
    let timer = DeadlineTimer::new()?;
    let g_timer = waitset.attach_notification(&timer).map_err(ws_err)?;
    let g_step = waitset
        .attach_notification(step_rx.listener()?)
        .map_err(ws_err)?;

    let mut k: u64 = 0;
    let mut finished = false;
    let mut meter: Option<LoopMeter> = None;

    if args.lockstep {
        tracing::info!(steps = ?steps, "plant running in lockstep");
        let Some(total) = steps else {
            bail!("lockstep needs --steps N");
        };
        // Tick 0 is published before the loop; each StepDone(k) triggers tick k+1.
        if total > 0 {
            meas_tx.send(&plant.measurement(0, 0, id), 0)?;
        } else {
            finished = true;
        }
        if !finished {
            event_loop(&waitset, "plant", |attachment| {
                if attachment.has_event_from(&g_cmd) {
                    receive(&mut plant, &cmd_rx, &mut hold, (k + 1) * ts_ns, None)?;
                }
                if attachment.has_event_from(&g_step) {
                    let mut done_k = None;
                    step_rx.drain(|_, s| done_k = Some(s.tick))?;
                    if done_k == Some(k) {
                        // Everything the link released at t(k) is in the command queue now.
                        receive(&mut plant, &cmd_rx, &mut hold, (k + 1) * ts_ns, None)?;
                        k += 1;
                        if k >= total {
                            finished = true;
                        } else {
                            let t = k * ts_ns;
                            check_failsafe(&mut plant, &hold, k, t)?;
                            plant.advance();
                            meas_tx.send(&plant.measurement(k, t, id), t)?;
                        }
                    }
                }
                // Every wake-up may beat (the interval alone starves under load).
                heartbeat.tick(state::RUNNING, k, hold.rejected)?;
                Ok(!finished)
            })?;
        }
    } else {
        tracing::info!(ts_ms = cfg.model.ts_s * 1e3, "plant running in real time");
        // First tick one period from now, so every subscriber sees the whole run. A restarted plant
        // continues the sample numbering it is given (the controller ignores seqs it has seen).
        k = args.start_seq.unwrap_or(0);
        let now = monotonic_ns();
        let first_tick = match args.start_at {
            // A common start (`up --drones N`): the first period boundary of the graph's
            // schedule from now on, so the plants of a many-drone graph tick in fixed phases.
            Some(at) if at > 0 => at + (now.saturating_sub(at)).div_ceil(ts_ns) * ts_ns,
            _ => now + ts_ns,
        };
        let t0 = first_tick.saturating_sub(k * ts_ns);
        timer.arm_at(t0 + k * ts_ns)?;
        let meter = meter.insert(LoopMeter {
            overhead: LatencyHistogram::new(),
            since_ns: t0 + (k + WARMUP_SAMPLES) * ts_ns,
            period_ns: ts_ns,
            commands: 0,
            late: 0,
        });
        let first_k = k;
        event_loop(&waitset, "plant", |attachment| {
            if attachment.has_event_from(&g_cmd) {
                receive(&mut plant, &cmd_rx, &mut hold, t0 + k * ts_ns, Some(meter))?;
            }
            if attachment.has_event_from(&g_timer) && timer.clear() {
                // Told to stop (the launcher signals every plant at once): no more ticks. With
                // a hundred processes exiting together a tick here would be late for nothing.
                if node.wait(Duration::ZERO).is_err() {
                    return Ok(false);
                }
                let deadline = t0 + k * ts_ns;
                // Commands released before t(k) drive this period; later ones wait.
                receive(&mut plant, &cmd_rx, &mut hold, deadline, Some(meter))?;
                let now = monotonic_ns();
                if now > deadline + ts_ns / 2 && k >= first_k + WARMUP_SAMPLES {
                    late_ticks += 1;
                    // Said for the first few only: a machine that cannot keep up would flood the log.
                    if late_ticks <= 3 {
                        tracing::warn!(
                            k,
                            late_ms = (now - deadline) as f64 / 1e6,
                            "tick taken more than half a period late"
                        );
                    }
                }
                if k > first_k {
                    check_failsafe(&mut plant, &hold, k, now)?;
                    plant.advance();
                }
                meas_tx.send(&plant.measurement(k, now, id), now)?;
                hold.tick_taken(&mut plant);
                k += 1;
                if steps.is_some_and(|n| k >= n) {
                    finished = true;
                } else {
                    timer.arm_at(t0 + k * ts_ns)?;
                }
            }
            // Every wake-up may beat (the interval alone starves under load). The beat carries
            // the loop's round trip p99 so far (`up`'s live line); the histogram is scanned
            // only when a beat is due.
            let overhead = &meter.overhead;
            heartbeat.tick_with(state::RUNNING, k, hold.rejected, 0, || {
                if overhead.count() == 0 {
                    0
                } else {
                    overhead.quantile_us(0.99).min(f64::from(u32::MAX)) as u32
                }
            })?;
            Ok(!finished)
        })?;
    }
    let final_state = if finished {
        state::FINISHED
    } else {
        state::STOPPING
    };
    if let (Some(meter), Some(path)) = (&meter, &args.output) {
        let stats = LoopStats {
            drone_id: id,
            samples: k,
            warmup_samples: WARMUP_SAMPLES,
            late_ticks,
            commands: meter.commands,
            late_commands: meter.late,
            round_trip: meter.overhead.summary(),
        };
        let text = serde_json::to_string_pretty(&stats)?;
        // The flight is over and went well; statistics that do not fit (a full disk) are a
        // warning, not a failed run.
        if let Err(e) = std::fs::write(path, text + "\n") {
            let _ = std::fs::remove_file(path);
            tracing::warn!("cannot write the loop statistics {}: {e}", path.display());
        }
    }
    heartbeat.publish(final_state, k, hold.rejected)?;
    tracing::info!(
        samples = k,
        commands = hold.applied,
        rejected = hold.rejected,
        late_ticks,
        "plant {}",
        if finished { "finished" } else { "stopped" }
    );
    Ok(())
}
