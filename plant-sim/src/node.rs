//! The plant process. Publishes y(k) on `drone/<id>/measurement` and holds the latest command
//! received on `drone/<id>/command`.
//!
//! Time semantics (the plant's one-step hold): a command received at graph time t in [t(k), t(k+1))
//! drives x(k+1). Real time: tick k is at t0 + k·Ts on absolute deadlines (timerfd, no drift).
//! Lockstep: tick k is at k·Ts; after publishing y(k) the plant waits for the link's StepDone(k),
//! which says every consequence of y(k) due at t(k) has been delivered, then takes the next step.

use crate::PlantTask;
use althold_contract::clock::{DeadlineTimer, monotonic_ns};
use althold_contract::graph;
use althold_contract::lockstep::DroneSide;
use althold_contract::ports::{Rx, Tx};
use althold_contract::runtime::{NodeArgs, Process, wait_for_roles};
use althold_contract::sample::{
    Command, Measurement, Role, SupervisionEvent, command_flags, state, supervision_kind,
};
use althold_contract::stats::{LatencyHistogram, LoopStats};
use anyhow::{Result, bail};
use core::time::Duration;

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

/// Drains the command queue into the plant; `next_tick_ns` is the nominal time of the next tick.
fn receive(
    task: &mut PlantTask,
    rx: &Rx<Command>,
    next_tick_ns: u64,
    mut meter: Option<&mut LoopMeter>,
) -> Result<()> {
    let now = monotonic_ns();
    rx.drain(|stamp, cmd| {
        if let Some(meter) = meter.as_deref_mut() {
            meter.take(&cmd, now);
        }
        task.on_command(stamp.sent_ns, &cmd, next_tick_ns)
    })?;
    Ok(())
}

/// Takes tick `k` at `t`; a failsafe transition is logged and published on `graph/supervision`.
fn take_tick(
    task: &mut PlantTask,
    k: u64,
    t: u64,
    events_tx: &Tx<SupervisionEvent>,
    lockstep: bool,
) -> Result<Measurement> {
    let mut transition = None;
    let m = task.tick(k, t, &mut |kind| transition = Some(kind));
    if let Some(kind) = transition {
        if kind != supervision_kind::FAILSAFE_HOLD {
            tracing::warn!(k, "failsafe: {}", supervision_kind::name(kind));
        }
        events_tx.send(
            &SupervisionEvent {
                time_ns: t,
                k,
                kind,
                role: Role::Plant as u32,
                // Lockstep recordings must not depend on the pid.
                pid: if lockstep { 0 } else { std::process::id() },
                drone_id: m.drone_id,
                ..Default::default()
            },
            t,
        )?;
    }
    Ok(m)
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let mut task = PlantTask::new(cfg)?;
    let p = Process::new(args, Role::Plant)?;
    let node = &p.node;
    let meas_tx = p.publisher(graph::DRONE_MEASUREMENT)?;
    let cmd_rx = p.subscriber(graph::DRONE_COMMAND)?;
    let step_rx = p.subscriber(graph::SIM_STEP)?;
    let heartbeat = &p.heartbeat;
    heartbeat.publish(state::STARTING, 0, 0)?;

    let timeout = Duration::from_secs_f64(cfg.graph.connect_timeout_s);
    if !wait_for_roles(node, &args.wait_for, id, timeout, heartbeat)? {
        return Ok(()); // stopped before the graph connected
    }
    heartbeat.publish(state::RUNNING, 0, 0)?;
    let ts_ns = cfg.model.ts_ns();
    let steps = args.steps;
    let mut late_ticks: u64 = 0;
    let events_tx = p.publisher(graph::SUPERVISION)?;
    let lockstep = args.lockstep;

    let g_cmd = p.attach(cmd_rx.listener()?)?;
    let _wake_to_beat = p.wake_to_beat()?;
    let timer = DeadlineTimer::new()?;
    let g_timer = p.attach(&timer)?;
    let g_step = p.attach(step_rx.listener()?)?;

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
            meas_tx.send(&take_tick(&mut task, 0, 0, &events_tx, lockstep)?, 0)?;
        } else {
            finished = true;
        }
        if !finished {
            p.run(|attachment| {
                if attachment.has_event_from(&g_cmd) {
                    receive(&mut task, &cmd_rx, (k + 1) * ts_ns, None)?;
                }
                if attachment.has_event_from(&g_step) {
                    let mut done_k = None;
                    step_rx.drain(|_, s| done_k = Some(s.tick))?;
                    if done_k == Some(k) {
                        // Everything the link released at t(k) is in the command queue now.
                        receive(&mut task, &cmd_rx, (k + 1) * ts_ns, None)?;
                        k += 1;
                        if k >= total {
                            finished = true;
                        } else {
                            let t = k * ts_ns;
                            meas_tx.send(&take_tick(&mut task, k, t, &events_tx, lockstep)?, t)?;
                        }
                    }
                }
                // Every wake-up may beat (the interval alone starves under load).
                heartbeat.tick(state::RUNNING, k, task.hold().rejected)?;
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
        p.run(|attachment| {
            if attachment.has_event_from(&g_cmd) {
                receive(&mut task, &cmd_rx, t0 + k * ts_ns, Some(meter))?;
            }
            if attachment.has_event_from(&g_timer) && timer.clear() {
                // Told to stop (the launcher signals every plant at once): no more ticks. With
                // a hundred processes exiting together a tick here would be late for nothing.
                if node.wait(Duration::ZERO).is_err() {
                    return Ok(false);
                }
                let deadline = t0 + k * ts_ns;
                // Commands released before t(k) drive this period; later ones wait.
                receive(&mut task, &cmd_rx, deadline, Some(meter))?;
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
                meas_tx.send(&take_tick(&mut task, k, now, &events_tx, lockstep)?, now)?;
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
            heartbeat.tick_with(state::RUNNING, k, task.hold().rejected, 0, || {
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
    heartbeat.publish(final_state, k, task.hold().rejected)?;
    tracing::info!(
        samples = k,
        commands = task.hold().applied,
        rejected = task.hold().rejected,
        late_ticks,
        "plant {}",
        if finished { "finished" } else { "stopped" }
    );
    Ok(())
}
