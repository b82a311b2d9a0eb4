//! The link process: `drone/<id>/measurement` → (downlink delay) → `gnc/<id>/measurement` and
//! `gnc/<id>/command` → (uplink delay) → `drone/<id>/command`. Payloads are forwarded bit for bit;
//! only the per-hop stamp (user header) is new.
//!
//! Real time: a sample stamped t leaves at t + delay, on a timerfd deadline (µs precision).
//! Lockstep: graph time is the stamp of the plant's latest measurement, t(k). The link releases
//! what is due at t(k), waits for the controller's answer to every measurement it released, releases
//! the commands due at t(k), then publishes StepDone(k) so the plant may take the next step.

use crate::DelayLine;
use althold_services::clock::{DeadlineTimer, monotonic_ns};
use althold_services::names;
use althold_services::ports::{self, Delivery, Tx};
use althold_services::runtime::{HEARTBEAT_PERIOD, Heartbeat, NodeArgs, WaitSetRunResult, ws_err};
use althold_services::sample::{Command, Measurement, Role, StepDone, state};
use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;

struct Link {
    down: DelayLine<Measurement>,
    up: DelayLine<Command>,
    gnc_meas_tx: Tx<Measurement>,
    drone_cmd_tx: Tx<Command>,
    relayed: u64,
}

impl Link {
    fn release_down(&mut self, now: u64) -> Result<u64> {
        let mut n = 0;
        while let Some((_, m)) = self.down.pop_due(now) {
            self.gnc_meas_tx.send(&m, now)?;
            n += 1;
        }
        self.relayed += n;
        Ok(n)
    }

    fn release_up(&mut self, now: u64) -> Result<u64> {
        let mut n = 0;
        while let Some((_, c)) = self.up.pop_due(now) {
            self.drone_cmd_tx.send(&c, now)?;
            n += 1;
        }
        self.relayed += n;
        Ok(n)
    }

    fn next_due(&self) -> Option<u64> {
        match (self.down.next_due(), self.up.next_due()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }
}

/// Lockstep progress of the current tick.
struct Tick {
    k: u64,
    now: u64,
    /// Measurements released this tick that the controller has not answered yet.
    awaiting: u64,
    open: bool,
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let node = althold_services::node::create(&cfg.graph.name, Role::Link, id)?;
    let delivery = Delivery::for_mode(args.lockstep);
    let drone_meas_rx =
        ports::open::<Measurement>(&node, &names::drone_measurement(id))?.subscriber()?;
    let gnc_cmd_rx = ports::open::<Command>(&node, &names::gnc_command(id))?.subscriber()?;
    let mut link = Link {
        down: DelayLine::new(cfg.link.downlink_ns()),
        up: DelayLine::new(cfg.link.uplink_ns()),
        gnc_meas_tx: ports::open::<Measurement>(&node, &names::gnc_measurement(id))?
            .publisher(Role::Link, delivery)?,
        drone_cmd_tx: ports::open::<Command>(&node, &names::drone_command(id))?
            .publisher(Role::Link, delivery)?,
        relayed: 0,
    };
    let step_tx =
        ports::open::<StepDone>(&node, &names::sim_step(id))?.publisher(Role::Link, delivery)?;
    let heartbeat = Heartbeat::new(&node, Role::Link, id)?;

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ws_err)?;
    let g_meas = waitset
        .attach_notification(drone_meas_rx.listener())
        .map_err(ws_err)?;
    let g_cmd = waitset
        .attach_notification(gnc_cmd_rx.listener())
        .map_err(ws_err)?;
    let timer = DeadlineTimer::new()?;
    let g_timer = waitset.attach_notification(&timer).map_err(ws_err)?;
    let g_beat = waitset.attach_interval(HEARTBEAT_PERIOD).map_err(ws_err)?;
    heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(
        downlink_ms = cfg.link.downlink_delay_ms,
        uplink_ms = cfg.link.uplink_delay_ms,
        "link ready"
    );

    let lockstep = args.lockstep;
    let mut tick = Tick {
        k: 0,
        now: 0,
        awaiting: 0,
        open: false,
    };
    let mut failure: Option<anyhow::Error> = None;
    loop {
        let result = waitset.wait_and_process_once(|attachment| {
            let mut step = || -> Result<()> {
                if lockstep {
                    if attachment.has_event_from(&g_meas) {
                        let mut relay_err = None;
                        drone_meas_rx.drain(|stamp, m| {
                            tick = Tick {
                                k: m.seq,
                                now: stamp.sent_ns,
                                awaiting: 0,
                                open: true,
                            };
                            link.down.push(stamp.sent_ns, m);
                            match link.release_down(tick.now) {
                                Ok(n) => tick.awaiting += n,
                                Err(e) => relay_err = Some(e),
                            }
                        })?;
                        if let Some(e) = relay_err {
                            return Err(e);
                        }
                    }
                    if attachment.has_event_from(&g_cmd) {
                        let mut answered = 0;
                        gnc_cmd_rx.drain(|stamp, c| {
                            link.up.push(stamp.sent_ns, c);
                            answered += 1;
                        })?;
                        tick.awaiting = tick.awaiting.saturating_sub(answered);
                    }
                    if tick.open && tick.awaiting == 0 {
                        link.release_up(tick.now)?;
                        tick.open = false;
                        step_tx.send(
                            &StepDone {
                                tick: tick.k,
                                time_ns: tick.now,
                            },
                            tick.now,
                        )?;
                    }
                } else {
                    if attachment.has_event_from(&g_meas) {
                        drone_meas_rx.drain(|stamp, m| link.down.push(stamp.sent_ns, m))?;
                    }
                    if attachment.has_event_from(&g_cmd) {
                        gnc_cmd_rx.drain(|stamp, c| link.up.push(stamp.sent_ns, c))?;
                    }
                    if attachment.has_event_from(&g_timer) {
                        timer.clear();
                    }
                    let now = monotonic_ns();
                    link.release_down(now)?;
                    link.release_up(now)?;
                    match link.next_due() {
                        Some(due) => timer.arm_at(due)?,
                        None => timer.disarm()?,
                    }
                }
                if attachment.has_event_from(&g_beat) {
                    heartbeat.publish(state::RUNNING, link.relayed, 0)?;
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
            return Err(e).context("link");
        }
        match result {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => bail!("link waitset failed: {e:?}"),
        }
    }
    let _ = heartbeat.publish(state::STOPPING, link.relayed, 0);
    tracing::info!(
        relayed = link.relayed,
        in_flight = link.down.len() + link.up.len(),
        "link stopped"
    );
    Ok(())
}
