//! The link process: `drone/<id>/measurement` → downlink impairment → `gnc/<id>/measurement` and
//! `gnc/<id>/command` → uplink impairment → `drone/<id>/command`. Payloads are forwarded bit for
//! bit; only the per-hop stamp (user header) is new. `link/<id>/control` changes either direction's
//! spec while the graph runs; each change is published on `link/<id>/event` and recorded.
//!
//! Real time: a sample leaves when its release time comes, on a timerfd deadline (µs precision).
//! Lockstep: graph time is the stamp of the plant's latest measurement, t(k). The link releases
//! what is due at t(k), waits for the controller's answer to every measurement it released, releases
//! the commands due at t(k), then publishes StepDone(k) so the plant may take the next step.

use crate::task::LinkTask;
use althold_runtime::clock::{DeadlineTimer, monotonic_ns};
use althold_runtime::control::{
    self, Answer, LinkDirection, LinkOp, LinkRequest, LinkResponse, LinkServer,
};
use althold_runtime::lockstep::{Barrier, Relay};
use althold_runtime::ports::Rx;
use althold_runtime::ports::Tx;
use althold_runtime::runtime::{Beat, NodeArgs, Process, Task};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{
    Command, LinkEvent, Measurement, StepDone, direction, link_cause, state,
};
use althold_wire::spec::Spec;
use althold_wire::text::SpecText;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

struct Link {
    task: LinkTask,
    gnc_meas_tx: Tx<Measurement>,
    drone_cmd_tx: Tx<Command>,
    event_tx: Tx<LinkEvent>,
    initial: (Spec, Spec),
    drone_id: u32,
    /// Real time: where the specs in force are kept for a restarted link.
    state: Option<PathBuf>,
    /// Why the first announcement is made: the start, or a restart that restored the specs.
    first_cause: u32,
}

/// What the operator set with `link set` and a restarted link must keep:
/// `<run>/link-<id>.state`, rewritten at every change.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LinkState {
    /// The drone it is for.
    pub drone_id: u32,
    /// Each direction's spec in force, in netem words.
    pub uplink: String,
    pub downlink: String,
}

impl LinkState {
    /// Reads a state file: None if there is none.
    pub fn read(path: &Path) -> Result<Option<LinkState>> {
        althold_config::files::read_state(path, "link")
    }

    /// The specs it holds, parsed and checked.
    pub fn specs(&self) -> Result<(Spec, Spec)> {
        let parse =
            |name: &str, t: &str| Spec::parse(t).with_context(|| format!("its {name} {t:?}"));
        Ok((
            parse("uplink", &self.uplink)?,
            parse("downlink", &self.downlink)?,
        ))
    }
}

fn describe(
    imp_spec: &Spec,
    c: &crate::impair::Counters,
    queued: usize,
    overdue: usize,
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
        overdue: overdue as u64,
        released_early: c.released_early,
        delay_mean_ms: d.mean_ms,
        delay_p50_ms: d.p50_ms,
        delay_p99_ms: d.p99_ms,
    }
}

impl Link {
    /// Publishes the measurements due at `now`; returns how many.
    fn release_down(&mut self, now: u64) -> Result<u64> {
        let Link {
            task, gnc_meas_tx, ..
        } = self;
        let mut n = 0;
        while let Some(m) = task.due_measurement(now) {
            gnc_meas_tx.send(&m, now)?;
            n += 1;
        }
        Ok(n)
    }

    /// Publishes the commands due at `now`; returns how many.
    fn release_up(&mut self, now: u64) -> Result<u64> {
        let Link {
            task, drone_cmd_tx, ..
        } = self;
        let mut n = 0;
        while let Some(c) = task.due_command(now) {
            drone_cmd_tx.send(&c, now)?;
            n += 1;
        }
        Ok(n)
    }

    fn announce(
        &self,
        dir: u32,
        spec: &Spec,
        now: u64,
        cause: u32,
        released_early: u64,
    ) -> Result<()> {
        Ok(self.event_tx.send(
            &LinkEvent {
                time_ns: now,
                direction: dir,
                drone_id: self.drone_id,
                spec: SpecText::new(&spec.to_string()).unwrap_or_default(),
                released_early,
                cause,
            },
            now,
        )?)
    }

    /// Both directions' specs in force, with the first measurement.
    fn announce_specs(&self, now: u64) -> Result<()> {
        let cause = self.first_cause;
        self.announce(direction::UPLINK, self.task.up.spec(), now, cause, 0)?;
        self.announce(direction::DOWNLINK, self.task.down.spec(), now, cause, 0)
    }

    /// Keeps the specs in force for a restarted link (a failure only warns: the flight goes on).
    fn keep_state(&self) {
        let Some(path) = &self.state else {
            return;
        };
        let s = LinkState {
            drone_id: self.drone_id,
            uplink: self.task.up.spec().to_string(),
            downlink: self.task.down.spec().to_string(),
        };
        let written = althold_config::files::write_state(path, &s);
        if let Err(e) = written {
            tracing::warn!(
                "cannot keep the link's specs for a restart: {e:#} (a restarted link would \
                 use the config's)"
            );
        }
    }

    fn state(&self, now: u64) -> LinkResponse {
        let (up, down) = (&self.task.up, &self.task.down);
        LinkResponse {
            uplink: describe(
                up.spec(),
                &up.counters,
                up.queued(),
                up.overdue(now),
                up.delay_stats(),
            ),
            downlink: describe(
                down.spec(),
                &down.counters,
                down.queued(),
                down.overdue(now),
                down.delay_stats(),
            ),
            ..LinkResponse::default()
        }
    }

    /// Carries out a control request; a refused one changes nothing.
    fn serve(&mut self, req: &LinkRequest, now: u64) -> Result<LinkResponse> {
        let (up, down): (Option<Spec>, Option<Spec>) = match LinkOp::from_u32(req.op) {
            Some(LinkOp::Show) => return Ok(self.state(now).with_message(true, "link state")),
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
                        return Ok(self.state(now).with_message(
                            false,
                            "nothing to set: give --uplink and/or --downlink",
                        ));
                    }
                    (Err(e), _) | (_, Err(e)) => {
                        return Ok(self
                            .state(now)
                            .with_message(false, &format!("{e}; the previous spec stays")));
                    }
                }
            }
            None => {
                return Ok(self
                    .state(now)
                    .with_message(false, &format!("unknown link request op {}", req.op)));
            }
        };
        let mut changed = Vec::new();
        let cause = if req.origin == althold_wire::sample::origin::WEB {
            link_cause::CHANGE_FROM_WEB
        } else {
            link_cause::CHANGE
        };
        let early_words = |n: u64| match n {
            0 => String::new(),
            n => {
                format!(" ({n} in flight released early: the new spec would not hold them so long)")
            }
        };
        if let Some(s) = up {
            let n = self.task.up.set_spec(s.clone(), now);
            self.announce(direction::UPLINK, &s, now, cause, n)?;
            changed.push(format!("uplink \"{s}\"{}", early_words(n)));
        }
        if let Some(s) = down {
            let n = self.task.down.set_spec(s.clone(), now);
            self.announce(direction::DOWNLINK, &s, now, cause, n)?;
            changed.push(format!("downlink \"{s}\"{}", early_words(n)));
        }
        self.keep_state();
        Ok(self
            .state(now)
            .with_message(true, &format!("set {}", changed.join(", "))))
    }
}

/// The link process's task: the link, the lockstep barrier and the ports it borrows.
struct LinkProcess<'a> {
    link: Link,
    tick: Barrier,
    /// The specs in force are announced with the first measurement: only then is it certain
    /// that the recorder is subscribed (the plant starts after every process reported ready).
    announced: bool,
    lockstep: bool,
    /// Real time, a split graph: a measurement enters the link when it arrives, by this host's
    /// clock (its stamp is the drone host's clock, which this one does not share).
    on_receipt: bool,
    drone_meas_rx: &'a Rx<Measurement>,
    gnc_cmd_rx: &'a Rx<Command>,
    server: &'a LinkServer,
    step_tx: &'a Tx<StepDone>,
    timer: &'a DeadlineTimer,
}

/// What wakes the link.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    /// The drone side's measurements (downlink).
    Measurement,
    /// The controller's commands (uplink).
    Command,
    /// `althold link set|show`.
    Control,
    /// Real time: something in flight is due.
    Timer,
    /// Time to beat.
    Beat,
}

impl LinkProcess<'_> {
    /// Answers `althold link set|show`.
    fn serve(&mut self) -> Result<()> {
        let now = if self.lockstep {
            self.tick.now()
        } else {
            monotonic_ns()
        };
        self.server.try_drain(|request| {
            let response = self.link.serve(request.payload(), now)?;
            control::answer(request, response);
            anyhow::Ok(())
        })
    }

    /// Lockstep: the tick's measurement opens it and goes down at once (due now).
    fn lockstep_measurements(&mut self) -> Result<()> {
        self.drone_meas_rx.try_drain(|stamp, m| {
            if !self.announced {
                self.announced = true;
                self.link.announce_specs(stamp.sent_ns)?;
            }
            self.tick.open(m.seq, stamp.sent_ns);
            self.link.task.on_measurement(stamp.sent_ns, m);
            let n = self.link.release_down(self.tick.now())?;
            self.tick.released(n);
            anyhow::Ok(())
        })?;
        Ok(())
    }

    /// Lockstep: the controller's answers to the tick's measurements.
    fn lockstep_commands(&mut self) -> Result<()> {
        let mut answered = 0;
        self.gnc_cmd_rx.drain(|stamp, c| {
            answered += 1;
            self.link.task.on_command(stamp.sent_ns, c);
        })?;
        self.tick.answered(answered);
        Ok(())
    }

    /// Lockstep: once every measurement released was answered, the commands go up and the
    /// plant is told the tick is done.
    fn close_tick(&mut self) -> Result<()> {
        if let Some((k, t)) = self.tick.close() {
            self.link.release_up(t)?;
            self.step_tx.send(
                &StepDone {
                    tick: k,
                    time_ns: t,
                    commands: self.link.drone_cmd_tx.sent(),
                },
                t,
            )?;
        }
        Ok(())
    }

    /// Real time: measurements enter the link when stamped (or, split, when they arrive).
    fn measurements(&mut self) -> Result<()> {
        let on_receipt = self.on_receipt;
        self.drone_meas_rx.try_drain(|stamp, m| {
            if !self.announced {
                self.announced = true;
                self.link.announce_specs(monotonic_ns())?;
            }
            let entered = if on_receipt {
                monotonic_ns()
            } else {
                stamp.sent_ns
            };
            self.link.task.on_measurement(entered, m);
            anyhow::Ok(())
        })?;
        Ok(())
    }

    /// Real time: releases what is due both ways and arms the timer for the next.
    fn release_due(&mut self) -> Result<()> {
        let now = monotonic_ns();
        self.link.release_down(now)?;
        self.link.release_up(now)?;
        match self.link.task.next_due() {
            Some(due) => self.timer.arm_at(due)?,
            None => self.timer.disarm()?,
        }
        Ok(())
    }
}

impl Task for LinkProcess<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        match (woke, self.lockstep) {
            (Woke::Control, _) => self.serve()?,
            (Woke::Measurement, true) => self.lockstep_measurements()?,
            (Woke::Command, true) => self.lockstep_commands()?,
            (Woke::Measurement, false) => self.measurements()?,
            (Woke::Command, false) => {
                self.gnc_cmd_rx
                    .drain(|stamp, c| self.link.task.on_command(stamp.sent_ns, c))?;
            }
            (Woke::Timer, false) => {
                self.timer.clear();
            }
            (Woke::Timer | Woke::Beat, _) => {}
        }
        if self.lockstep {
            self.close_tick()?;
        } else {
            self.release_due()?;
        }
        Ok(true)
    }

    fn beat(&self) -> Beat {
        let (u, d) = (&self.link.task.up.counters, &self.link.task.down.counters);
        Beat {
            state: state::RUNNING,
            processed: u.delivered + d.delivered,
            rejected: u.dropped_model + u.dropped_limit + d.dropped_model + d.dropped_limit,
            fault: 0,
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        let (u, d) = (self.link.task.up.counters, self.link.task.down.counters);
        tracing::info!(
            uplink_delivered = u.delivered,
            uplink_lost = u.dropped_model + u.dropped_limit,
            downlink_delivered = d.delivered,
            downlink_lost = d.dropped_model + d.dropped_limit,
            "link stopped"
        );
        Ok(Beat {
            state: state::STOPPING,
            processed: u.delivered + d.delivered,
            rejected: 0,
            fault: 0,
        })
    }
}

/// A restarted link's specs: those its predecessor had (its state file), if it kept any.
fn restored(args: &NodeArgs) -> Option<(Spec, Spec)> {
    let path = args.state.as_ref().filter(|_| args.restarted)?;
    let found = LinkState::read(path).and_then(|s| match s {
        Some(s) if s.drone_id != args.config.graph.drone_id => anyhow::bail!(
            "the state is drone {}'s, this link serves drone {}",
            s.drone_id,
            args.config.graph.drone_id
        ),
        Some(s) => s.specs().map(Some),
        None => Ok(None),
    });
    match found {
        Ok(Some((up, down))) => {
            tracing::info!(uplink = %up, downlink = %down, "restarted: restored the specs in force from {}", path.display());
            Some((up, down))
        }
        Ok(None) => {
            tracing::info!(
                "restarted: no `link set` was made before, the config's specs are in force"
            );
            None
        }
        Err(e) => {
            tracing::warn!("restarted: {e:#}: the config's specs are in force");
            None
        }
    }
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let up_spec = cfg.link.uplink_spec()?;
    let down_spec = cfg.link.downlink_spec()?;
    let mut task = LinkTask::new(cfg)?;
    let first_cause = match restored(args) {
        Some((up, down)) => {
            task.up.set_spec(up, 0);
            task.down.set_spec(down, 0);
            link_cause::RESTORED
        }
        None => link_cause::START,
    };
    let p = Process::new(args, Role::Link)?;
    let drone_meas_rx = p.subscriber(graph::DRONE_MEASUREMENT)?;
    let gnc_cmd_rx = p.subscriber(graph::GNC_COMMAND)?;
    let link = Link {
        task,
        gnc_meas_tx: p.publisher(graph::GNC_MEASUREMENT)?,
        drone_cmd_tx: p.publisher(graph::DRONE_COMMAND)?,
        event_tx: p.publisher(graph::LINK_EVENT)?,
        initial: (up_spec.clone(), down_spec.clone()),
        drone_id: id,
        state: args.state.clone(),
        first_cause,
    };
    let step_tx = p.publisher(graph::SIM_STEP)?;
    let server = LinkServer::new(&p.node, graph::LINK_CONTROL, id)?;
    let timer = DeadlineTimer::new()?;
    let mut inputs = p.inputs();
    inputs.on(drone_meas_rx.listener()?, Woke::Measurement)?;
    inputs.on(gnc_cmd_rx.listener()?, Woke::Command)?;
    inputs.on(server.listener(), Woke::Control)?;
    inputs.on(&timer, Woke::Timer)?;
    inputs.every_beat(Woke::Beat)?;
    inputs.poll(&drone_meas_rx, Woke::Measurement)?;
    inputs.poll(&gnc_cmd_rx, Woke::Command)?;

    let lockstep = args.lockstep;
    p.heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(uplink = %link.task.up.spec(), downlink = %link.task.down.spec(), "link ready");

    let task = LinkProcess {
        link,
        tick: Barrier::default(),
        announced: false,
        lockstep,
        on_receipt: args.config.tunnel.times_on_arrival(lockstep),
        drone_meas_rx: &drone_meas_rx,
        gnc_cmd_rx: &gnc_cmd_rx,
        server: &server,
        step_tx: &step_tx,
        timer: &timer,
    };
    p.drive(task, inputs)
}
