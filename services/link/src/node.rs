//! The link process: `drone/<id>/measurement` → downlink impairment → `gnc/<id>/measurement` and
//! `gnc/<id>/command` → uplink impairment → `drone/<id>/command`. Payloads are forwarded bit for
//! bit; only the per-hop stamp (user header) is new. `link/<id>/control` changes either direction's
//! spec while the graph runs; each change is published on `link/<id>/event` and recorded.
//!
//! Real time: a sample leaves when its release time comes, on a timerfd deadline (µs precision).
//! Lockstep: graph time is the stamp of the plant's latest measurement, t(k). The link releases
//! what is due at t(k), waits for the controller's answer to every measurement it released, releases
//! the commands due at t(k), then publishes StepDone(k) so the plant may take the next step.

use crate::impair::{Impairment, derive_seed};
use althold_contract::clock::{DeadlineTimer, monotonic_ns};
use althold_contract::control::{
    self, Answer, LinkDirection, LinkOp, LinkRequest, LinkResponse, LinkServer, SpecText,
};
use althold_contract::graph;
use althold_contract::ports::{self, Delivery, Tx};
use althold_contract::runtime::{HEARTBEAT_PERIOD, Heartbeat, NodeArgs, event_loop, ws_err};
use althold_contract::sample::{
    Command, LinkEvent, Measurement, Role, StepDone, command_flags, direction, state,
};
use althold_contract::spec::Spec;
use anyhow::Result;
use iceoryx2::prelude::*;

struct Link {
    down: Impairment<Measurement>,
    up: Impairment<Command>,
    gnc_meas_tx: Tx<Measurement>,
    drone_cmd_tx: Tx<Command>,
    event_tx: Tx<LinkEvent>,
    initial: (Spec, Spec),
    drone_id: u32,
}

fn describe(
    imp_spec: &Spec,
    c: &crate::impair::Counters,
    queued: usize,
    d: crate::impair::DelayStats,
) -> LinkDirection {
    LinkDirection {
        spec: SpecText::new(&imp_spec.to_string()).unwrap_or_default(),
        sent: c.sent,
        delivered: c.delivered,
        dropped_model: c.dropped_model,
        dropped_limit: c.dropped_limit,
        duplicated: c.duplicated,
        reordered: c.reordered,
        queued: queued as u64,
        delay_mean_ms: d.mean_ms,
        delay_p50_ms: d.p50_ms,
        delay_p99_ms: d.p99_ms,
    }
}

impl Link {
    fn release_down(&mut self, now: u64) -> Result<u64> {
        let mut n = 0;
        while let Some((_, m)) = self.down.pop_due(now) {
            self.gnc_meas_tx.send(&m, now)?;
            n += 1;
        }
        Ok(n)
    }

    fn release_up(&mut self, now: u64) -> Result<u64> {
        let mut n = 0;
        while let Some((_, c)) = self.up.pop_due(now) {
            self.drone_cmd_tx.send(&c, now)?;
            n += 1;
        }
        Ok(n)
    }

    fn next_due(&self) -> Option<u64> {
        match (self.down.next_due(), self.up.next_due()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    fn announce(&self, dir: u32, spec: &Spec, now: u64) -> Result<()> {
        self.event_tx.send(
            &LinkEvent {
                time_ns: now,
                direction: dir,
                drone_id: self.drone_id,
                spec: SpecText::new(&spec.to_string()).unwrap_or_default(),
            },
            now,
        )
    }

    /// Both directions' specs in force.
    fn announce_specs(&self, now: u64) -> Result<()> {
        self.announce(direction::UPLINK, self.up.spec(), now)?;
        self.announce(direction::DOWNLINK, self.down.spec(), now)
    }

    fn state(&self) -> LinkResponse {
        LinkResponse {
            uplink: describe(
                self.up.spec(),
                &self.up.counters,
                self.up.queued(),
                self.up.delay_stats(),
            ),
            downlink: describe(
                self.down.spec(),
                &self.down.counters,
                self.down.queued(),
                self.down.delay_stats(),
            ),
            ..LinkResponse::default()
        }
    }

    /// Carries out a control request; a refused one changes nothing.
    fn serve(&mut self, req: &LinkRequest, now: u64) -> Result<LinkResponse> {
        let (up, down): (Option<Spec>, Option<Spec>) = match LinkOp::from_u32(req.op) {
            Some(LinkOp::Show) => return Ok(self.state().with_message(true, "link state")),
            Some(LinkOp::Clear) => (Some(Spec::default()), Some(Spec::default())),
            Some(LinkOp::Reset) => (Some(self.initial.0.clone()), Some(self.initial.1.clone())),
            Some(LinkOp::Set) => {
                let parse =
                    |set: u32, text: &SpecText, name: &str| -> Result<Option<Spec>, String> {
                        if set == 0 {
                            return Ok(None);
                        }
                        Spec::parse(text.as_str())
                            .map(Some)
                            .map_err(|e| format!("{name} {:?}: {e}", text.as_str()))
                    };
                let up = parse(req.set_uplink, &req.uplink, "uplink");
                let down = parse(req.set_downlink, &req.downlink, "downlink");
                match (up, down) {
                    (Ok(u), Ok(d)) if u.is_some() || d.is_some() => (u, d),
                    (Ok(_), Ok(_)) => {
                        return Ok(self.state().with_message(
                            false,
                            "nothing to set: give --uplink and/or --downlink",
                        ));
                    }
                    (Err(e), _) | (_, Err(e)) => {
                        return Ok(self
                            .state()
                            .with_message(false, &format!("{e}; the previous spec stays")));
                    }
                }
            }
            None => {
                return Ok(self
                    .state()
                    .with_message(false, &format!("unknown link request op {}", req.op)));
            }
        };
        let mut changed = Vec::new();
        if let Some(s) = up {
            self.up.set_spec(s.clone());
            self.announce(direction::UPLINK, &s, now)?;
            changed.push(format!("uplink \"{s}\""));
        }
        if let Some(s) = down {
            self.down.set_spec(s.clone());
            self.announce(direction::DOWNLINK, &s, now)?;
            changed.push(format!("downlink \"{s}\""));
        }
        Ok(self
            .state()
            .with_message(true, &format!("set {}", changed.join(", "))))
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
    let up_spec = cfg.link.uplink_spec()?;
    let down_spec = cfg.link.downlink_spec()?;
    let node = althold_contract::node::create(&cfg.graph.name, Role::Link, id)?;
    let delivery = Delivery::for_mode(args.lockstep);
    let drone_meas_rx = ports::open(&node, graph::DRONE_MEASUREMENT, id)?.subscriber()?;
    let gnc_cmd_rx = ports::open(&node, graph::GNC_COMMAND, id)?.subscriber()?;
    let mut link = Link {
        down: Impairment::new(down_spec.clone(), derive_seed(cfg.graph.seed, 2)),
        up: Impairment::new(up_spec.clone(), derive_seed(cfg.graph.seed, 1)),
        gnc_meas_tx: ports::open(&node, graph::GNC_MEASUREMENT, id)?
            .publisher(Role::Link, delivery)?,
        drone_cmd_tx: ports::open(&node, graph::DRONE_COMMAND, id)?
            .publisher(Role::Link, delivery)?,
        event_tx: ports::open(&node, graph::LINK_EVENT, id)?.publisher(Role::Link, delivery)?,
        initial: (up_spec.clone(), down_spec.clone()),
        drone_id: id,
    };
    let step_tx = ports::open(&node, graph::SIM_STEP, id)?.publisher(Role::Link, delivery)?;
    let server = LinkServer::new(&node, graph::LINK_CONTROL, id)?;
    let heartbeat = Heartbeat::new(&node, Role::Link, id)?;

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ws_err)?;
    let g_meas = waitset
        .attach_notification(drone_meas_rx.listener()?)
        .map_err(ws_err)?;
    let g_cmd = waitset
        .attach_notification(gnc_cmd_rx.listener()?)
        .map_err(ws_err)?;
    let g_ctl = waitset
        .attach_notification(server.listener())
        .map_err(ws_err)?;
    let timer = DeadlineTimer::new()?;
    let g_timer = waitset.attach_notification(&timer).map_err(ws_err)?;
    // Wakes an idle process so that it still beats; a busy one beats from `Heartbeat::tick`.
    let _wake_to_beat = waitset.attach_interval(HEARTBEAT_PERIOD).map_err(ws_err)?;

    let lockstep = args.lockstep;
    // The specs in force are announced with the first measurement: only then is it certain that the
    // recorder is subscribed (the plant starts after every process reported ready).
    let mut announced = false;
    heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(uplink = %up_spec, downlink = %down_spec, "link ready");

    let mut tick = Tick {
        k: 0,
        now: 0,
        awaiting: 0,
        open: false,
    };
    event_loop(&waitset, "link", |attachment| {
        if attachment.has_event_from(&g_ctl) {
            let now = if lockstep { tick.now } else { monotonic_ns() };
            let mut err = None;
            server.drain(|request| match link.serve(request.payload(), now) {
                Ok(response) => control::answer(request, response),
                Err(e) => err = Some(e),
            })?;
            if let Some(e) = err {
                return Err(e);
            }
        }
        if lockstep {
            if attachment.has_event_from(&g_meas) {
                let mut relay_err = None;
                drone_meas_rx.drain(|stamp, m| {
                    if !announced {
                        announced = true;
                        if let Err(e) = link.announce_specs(stamp.sent_ns) {
                            relay_err = Some(e);
                        }
                    }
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
                    answered += 1;
                    if c.flags & command_flags::NOOP == 0 {
                        link.up.push(stamp.sent_ns, c);
                    }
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
                let mut relay_err = None;
                drone_meas_rx.drain(|stamp, m| {
                    if !announced {
                        announced = true;
                        if let Err(e) = link.announce_specs(monotonic_ns()) {
                            relay_err = Some(e);
                        }
                    }
                    link.down.push(stamp.sent_ns, m);
                })?;
                if let Some(e) = relay_err {
                    return Err(e);
                }
            }
            if attachment.has_event_from(&g_cmd) {
                gnc_cmd_rx.drain(|stamp, c| {
                    if c.flags & command_flags::NOOP == 0 {
                        link.up.push(stamp.sent_ns, c);
                    }
                })?;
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
        // Every wake-up may beat (the interval alone starves under load).
        {
            let relayed = link.up.counters.delivered + link.down.counters.delivered;
            let dropped = link.up.counters.dropped_model
                + link.up.counters.dropped_limit
                + link.down.counters.dropped_model
                + link.down.counters.dropped_limit;
            heartbeat.tick(state::RUNNING, relayed, dropped)?;
        }
        Ok(true)
    })?;
    let (u, d) = (link.up.counters, link.down.counters);
    let _ = heartbeat.publish(state::STOPPING, u.delivered + d.delivered, 0);
    tracing::info!(
        uplink_delivered = u.delivered,
        uplink_lost = u.dropped_model + u.dropped_limit,
        downlink_delivered = d.delivered,
        downlink_lost = d.dropped_model + d.dropped_limit,
        "link stopped"
    );
    Ok(())
}
