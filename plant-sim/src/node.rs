//! The plant process. Publishes y(k) on `drone/<id>/measurement` and holds the latest command
//! received on `drone/<id>/command`.
//!
//! Time semantics (the plant's one-step hold): a command received at graph time t in [t(k), t(k+1))
//! drives x(k+1). Real time: tick k is at t0 + k·Ts on absolute deadlines (timerfd, no drift).
//! Lockstep: tick k is at k·Ts; after publishing y(k) the plant waits for the link's StepDone(k),
//! which says every consequence of y(k) due at t(k) has been delivered, then takes the next step.

use crate::Plant;
use althold_services::clock::{DeadlineTimer, monotonic_ns};
use althold_services::names;
use althold_services::ports::{self, Delivery, Rx};
use althold_services::runtime::{
    HEARTBEAT_PERIOD, Heartbeat, NodeArgs, WaitSetRunResult, wait_for_roles, ws_err,
};
use althold_services::sample::{Command, Measurement, Role, StepDone, state};
use anyhow::{Context, Result, bail};
use core::time::Duration;
use iceoryx2::prelude::*;

struct Counters {
    applied: u64,
    rejected: u64,
    late_ticks: u64,
}

fn apply_commands(plant: &mut Plant, rx: &Rx<Command>, c: &mut Counters) -> Result<()> {
    rx.drain(|_, cmd| match plant.apply(cmd.seq, cmd.u) {
        Ok(_) => c.applied += 1,
        Err(u) => {
            c.rejected += 1;
            tracing::warn!(
                seq = cmd.seq,
                u,
                "non-finite command refused; holding the last one"
            );
        }
    })?;
    Ok(())
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let mut plant = Plant::new(&cfg.model, &cfg.plant, cfg.graph.seed)?;
    let node = althold_services::node::create(&cfg.graph.name, Role::Plant, id)?;
    let delivery = Delivery::for_mode(args.lockstep);
    let meas_tx = ports::open::<Measurement>(&node, &names::drone_measurement(id))?
        .publisher(Role::Plant, delivery)?;
    let cmd_rx = ports::open::<Command>(&node, &names::drone_command(id))?.subscriber()?;
    let step_rx = ports::open::<StepDone>(&node, &names::sim_step(id))?.subscriber()?;
    let heartbeat = Heartbeat::new(&node, Role::Plant, id)?;
    heartbeat.publish(state::STARTING, 0, 0)?;

    let timeout = Duration::from_secs_f64(cfg.graph.connect_timeout_s);
    if !wait_for_roles(&node, &args.wait_for, id, timeout, &heartbeat)? {
        return Ok(()); // stopped before the graph connected
    }
    heartbeat.publish(state::RUNNING, 0, 0)?;
    let ts_ns = cfg.model.ts_ns();
    let steps = args.steps;
    let mut c = Counters {
        applied: 0,
        rejected: 0,
        late_ticks: 0,
    };

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ws_err)?;
    let g_cmd = waitset
        .attach_notification(cmd_rx.listener())
        .map_err(ws_err)?;
    let g_beat = waitset.attach_interval(HEARTBEAT_PERIOD).map_err(ws_err)?;
    let timer = DeadlineTimer::new()?;
    let g_timer = waitset.attach_notification(&timer).map_err(ws_err)?;
    let g_step = waitset
        .attach_notification(step_rx.listener())
        .map_err(ws_err)?;

    let mut k: u64 = 0;
    let mut failure: Option<anyhow::Error> = None;
    let mut finished = false;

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
        while !finished {
            let result = waitset.wait_and_process_once(|attachment| {
                let mut step = || -> Result<()> {
                    if attachment.has_event_from(&g_cmd) {
                        apply_commands(&mut plant, &cmd_rx, &mut c)?;
                    }
                    if attachment.has_event_from(&g_step) {
                        let mut done_k = None;
                        step_rx.drain(|_, s| done_k = Some(s.tick))?;
                        if done_k == Some(k) {
                            // Everything the link released at t(k) is in the command queue now.
                            apply_commands(&mut plant, &cmd_rx, &mut c)?;
                            k += 1;
                            if k >= total {
                                finished = true;
                            } else {
                                plant.advance();
                                let t = k * ts_ns;
                                meas_tx.send(&plant.measurement(k, t, id), t)?;
                            }
                        }
                    }
                    if attachment.has_event_from(&g_beat) {
                        heartbeat.publish(state::RUNNING, k, c.rejected)?;
                    }
                    Ok(())
                };
                match step() {
                    Ok(()) => CallbackProgression::Continue,
                    Err(e) => {
                        failure = Some(e);
                        CallbackProgression::Stop
                    }
                }
            });
            if let Some(e) = failure.take() {
                return Err(e).context("plant");
            }
            match result {
                Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
                Ok(_) => {}
                Err(e) => bail!("plant waitset failed: {e:?}"),
            }
        }
    } else {
        tracing::info!(ts_ms = cfg.model.ts_s * 1e3, "plant running in real time");
        // First tick one period from now, so every subscriber sees the whole run.
        let t0 = monotonic_ns() + ts_ns;
        timer.arm_at(t0)?;
        loop {
            let result = waitset.wait_and_process_once(|attachment| {
                let mut step = || -> Result<()> {
                    if attachment.has_event_from(&g_cmd) {
                        apply_commands(&mut plant, &cmd_rx, &mut c)?;
                    }
                    if attachment.has_event_from(&g_timer) && timer.clear() {
                        // Commands that arrived up to now drive this period.
                        apply_commands(&mut plant, &cmd_rx, &mut c)?;
                        let now = monotonic_ns();
                        let deadline = t0 + k * ts_ns;
                        if now > deadline + ts_ns / 2 {
                            c.late_ticks += 1;
                        }
                        if k > 0 {
                            plant.advance();
                        }
                        meas_tx.send(&plant.measurement(k, now, id), now)?;
                        k += 1;
                        if steps.is_some_and(|n| k >= n) {
                            finished = true;
                        } else {
                            timer.arm_at(t0 + k * ts_ns)?;
                        }
                    }
                    if attachment.has_event_from(&g_beat) {
                        heartbeat.publish(state::RUNNING, k, c.rejected)?;
                    }
                    Ok(())
                };
                match step() {
                    Ok(()) => CallbackProgression::Continue,
                    Err(e) => {
                        failure = Some(e);
                        CallbackProgression::Stop
                    }
                }
            });
            if let Some(e) = failure.take() {
                return Err(e).context("plant");
            }
            if finished {
                break;
            }
            match result {
                Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
                Ok(_) => {}
                Err(e) => bail!("plant waitset failed: {e:?}"),
            }
        }
    }
    let final_state = if finished {
        state::FINISHED
    } else {
        state::STOPPING
    };
    heartbeat.publish(final_state, k, c.rejected)?;
    tracing::info!(
        samples = k,
        commands = c.applied,
        rejected = c.rejected,
        late_ticks = c.late_ticks,
        "plant {}",
        if finished { "finished" } else { "stopped" }
    );
    Ok(())
}
