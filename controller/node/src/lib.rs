//! The controller process: receives y(k) on `gnc/<id>/measurement`, answers each one with exactly one
//! u(k) on `gnc/<id>/command`, and serves the control plane on `gnc/<id>/control` (switch, retune,
//! reference, status). The control math lives in the pure `althold-controller` crate; [`Host`] adds
//! the sample-boundary semantics of changes and is pure too; [`run`] is the thin process around it.
//!
//! **Never**: more or fewer than one command per measurement (the lockstep rhythm); a change in the
//! middle of a sample; a retune designed on the loop's thread in real time.

use althold_contract::clock::monotonic_ns;
use althold_contract::config::{Action, GraphConfig};
use althold_contract::control::{
    self, Answer, ControlOp, ControlResponse, ControlServer, PendingRequest,
};
use althold_contract::graph;
use althold_contract::ports::{Rx, Tx};
use althold_contract::runtime::{Beat, NodeArgs, Process, Task, Wake};
use althold_contract::sample::{
    Command, ControlEvent, Measurement, Reference, Role, event_kind, state,
};
use althold_controller::bank::Bank;
use althold_controller::gmvss::{self, Design, Tuning};
use althold_controller::openloop::OpenLoop;
use althold_controller::p::P;
use althold_controller::{ControlOutput, Controller, Kind, Model};
use anyhow::{Result, anyhow};
use std::collections::BTreeMap;
use std::thread::JoinHandle;

/// The model of the config as the controller library sees it.
pub fn model(cfg: &GraphConfig) -> Result<Model> {
    let m = &cfg.model;
    Model::from_rows(&m.a, &m.b, &m.c, &m.gamma, &m.sigma2_w, m.sigma2_v)
        .map_err(|e| anyhow!("model: {e}"))
}

pub fn tuning(cfg: &GraphConfig) -> Tuning {
    let g = &cfg.controller.gmvss;
    Tuning {
        ny: g.ny,
        lambda: g.lambda,
        riccati_tol: g.riccati_tol,
        riccati_max_iter: g.riccati_max_iter,
    }
}

/// The GMVSS design of the config.
pub fn gmvss_design(cfg: &GraphConfig) -> Result<Design> {
    gmvss::design(&model(cfg)?, tuning(cfg)).map_err(|e| anyhow!("GMVSS design failed: {e}"))
}

/// The controller bank of the config, with `controller.kind` active, starting from rest at `y0`.
pub fn build(cfg: &GraphConfig, y0: f64) -> Result<Bank> {
    let c = &cfg.controller;
    let kind = Kind::parse(&c.kind).ok_or_else(|| {
        anyhow!(
            "unknown controller {:?}: expected gmvss, p or openloop",
            c.kind
        )
    })?;
    let tau_samples = c.p.bumpless_tau_s / cfg.model.ts_s;
    let openloop = (kind == Kind::OpenLoop)
        .then(|| OpenLoop::new(c.openloop.u0, c.openloop.u1, c.openloop.step_at));
    Bank::new(
        kind,
        gmvss::Gmvss::new(gmvss_design(cfg)?, y0, 0.0),
        P::new(c.p.kp, 0.0).with_bumpless(tau_samples),
        openloop,
    )
    .map_err(|e| anyhow!(e))
}

/// The controller host is the ground side of the lockstep protocol: one command per measurement.
impl althold_contract::lockstep::Ground for Host {
    fn answer(&mut self, m: &Measurement) -> Command {
        Host::answer(self, m)
    }
}

enum Change {
    Switch(Kind),
    Retune(Box<Design>),
    Reference(f64),
}

/// Hosts the bank and answers every measurement with exactly one command. Changes (requested
/// between samples, or scheduled for sample k) take effect at a sample boundary, in the order they
/// were made, and each one that took effect is reported as a [`ControlEvent`].
pub struct Host {
    bank: Bank,
    model: Model,
    tuning: Tuning,
    y_r: f64,
    reference_range: (f64, f64),
    last: ControlOutput,
    last_y: f64,
    last_seq: Option<u64>,
    drone_id: u32,
    schedule: BTreeMap<u64, Vec<Action>>,
    pending: Vec<Change>,
    events: Vec<ControlEvent>,
    loss_aware: bool,
    /// The newest command seq the plant has reported applying.
    newest_applied: Option<u64>,
    pub processed: u64,
    pub rejected: u64,
    /// Measurements that never arrived (predicted over) and stale or duplicate ones (ignored).
    pub missing: u64,
    pub stale: u64,
    /// After a restart: samples still to observe before acting.
    resync: u32,
    resync_len: u32,
    resync_started: bool,
}

/// Samples a restarted controller watches before it acts: enough for its filter to settle on the
/// measured altitude, and fewer than the drone side's failsafe holds the last command, so that the
/// controller takes over from that command (no thrust step) rather than from the hover thrust the
/// failsafe would switch to. Commands still in flight on the link add several samples of margin.
pub fn resync_samples(cfg: &GraphConfig) -> u32 {
    cfg.supervision
        .failsafe_hold_samples
        .saturating_sub(2)
        .clamp(3, 25)
}

/// Longest gap (samples) the loss-aware bookkeeping looks back over.
const LOOKBACK: u64 = 512;

impl Host {
    pub fn new(cfg: &GraphConfig) -> Result<Host> {
        let mut schedule: BTreeMap<u64, Vec<Action>> = BTreeMap::new();
        for a in &cfg.schedule {
            schedule
                .entry(a.at)
                .or_default()
                .push(Action::parse(&a.action)?);
        }
        Ok(Host {
            bank: build(cfg, cfg.plant.y0_m)?,
            model: model(cfg)?,
            tuning: tuning(cfg),
            y_r: cfg.controller.reference_m,
            reference_range: (
                cfg.controller.reference_min_m,
                cfg.controller.reference_max_m,
            ),
            last: ControlOutput { u: 0.0, du: 0.0 },
            last_y: f64::NAN,
            last_seq: None,
            drone_id: cfg.graph.drone_id,
            schedule,
            pending: Vec::new(),
            events: Vec::new(),
            loss_aware: cfg.controller.loss_aware,
            newest_applied: None,
            processed: 0,
            rejected: 0,
            missing: 0,
            stale: 0,
            resync: 0,
            resync_len: resync_samples(cfg),
            resync_started: false,
        })
    }

    /// This controller replaces one that died: before acting it resynchronises from the plant's
    /// reported applied thrust and a few measurements, so the restart causes no thrust step.
    pub fn resume(&mut self) {
        self.resync = self.resync_len;
    }

    fn noop(&self, m: &Measurement) -> Command {
        Command {
            seq: m.seq,
            meas_time_ns: m.time_ns,
            u: self.last.u,
            du: 0.0,
            y_r_m: self.y_r,
            controller: self.bank.active() as u32,
            drone_id: self.drone_id,
            flags: althold_contract::sample::command_flags::NOOP,
            _reserved: 0,
        }
    }

    pub fn active(&self) -> Kind {
        self.bank.active()
    }

    pub fn reference(&self) -> f64 {
        self.y_r
    }

    pub fn tuning(&self) -> Tuning {
        self.tuning
    }

    /// The sample a change requested now would first apply to.
    pub fn next_k(&self) -> u64 {
        self.last_seq.map_or(0, |k| k + 1)
    }

    /// Queues a switch for the next sample.
    pub fn request_switch(&mut self, to: Kind) -> Result<(), String> {
        if to == Kind::OpenLoop {
            return Err(
                "openloop is a scripted input: select it at startup (--controller openloop)".into(),
            );
        }
        if self.bank.active() == Kind::OpenLoop {
            return Err(
                "this graph runs the openloop script; it has no controller to switch".into(),
            );
        }
        self.pending.push(Change::Switch(to));
        Ok(())
    }

    /// Queues a reference change for the next sample, if inside the configured limits.
    pub fn request_reference(&mut self, y_r: f64) -> Result<(), String> {
        let (min, max) = self.reference_range;
        if !(y_r.is_finite() && (min..=max).contains(&y_r)) {
            return Err(format!(
                "reference {y_r:?} m is outside the limits [{min:?}, {max:?}] m"
            ));
        }
        self.pending.push(Change::Reference(y_r));
        Ok(())
    }

    /// The tuning a retune request asks for, with the numerical settings of the running design.
    pub fn tuning_for(&self, ny: Option<usize>, lambda: Option<f64>) -> Tuning {
        Tuning {
            ny: ny.unwrap_or(self.tuning.ny),
            lambda: lambda.unwrap_or(self.tuning.lambda),
            ..self.tuning
        }
    }

    /// What a design needs, to compute it elsewhere (off the loop's thread).
    pub fn design_inputs(&self) -> Model {
        self.model.clone()
    }

    /// Queues a finished, valid design for the next sample.
    pub fn request_retune(&mut self, design: Design) {
        self.pending.push(Change::Retune(Box::new(design)));
    }

    /// Changes that took effect since the last call.
    pub fn take_events(&mut self) -> Vec<ControlEvent> {
        std::mem::take(&mut self.events)
    }

    fn apply(&mut self, k: u64, change: Change) {
        let previous = self.bank.active() as u32;
        let kind = match change {
            Change::Switch(to) => {
                if to == self.bank.active() {
                    return;
                }
                if let Err(e) = self.bank.switch(to) {
                    tracing::warn!("switch to {} refused: {e}", to.name());
                    return;
                }
                event_kind::SWITCH
            }
            Change::Retune(design) => {
                let tuning = design.tuning;
                if let Err(e) = self.bank.retune(*design) {
                    tracing::warn!("retune refused: {e}");
                    return;
                }
                self.tuning = tuning;
                event_kind::RETUNE
            }
            Change::Reference(y_r) => {
                self.y_r = y_r;
                event_kind::REFERENCE
            }
        };
        self.events.push(ControlEvent {
            k,
            kind,
            controller: self.bank.active() as u32,
            previous,
            drone_id: self.drone_id,
            ny: self.tuning.ny as u64,
            lambda: self.tuning.lambda,
            y_r_m: self.y_r,
        });
    }

    fn apply_scheduled(&mut self, k: u64) {
        let Some(actions) = self.schedule.remove(&k) else {
            return;
        };
        for action in actions {
            let change = match action {
                Action::Switch(kind) => Change::Switch(kind),
                Action::Reference(y_r) => {
                    let (min, max) = self.reference_range;
                    if !(min..=max).contains(&y_r) {
                        tracing::warn!(
                            "scheduled reference {y_r:?} m at k = {k} outside limits: ignored"
                        );
                        continue;
                    }
                    Change::Reference(y_r)
                }
                Action::Tune { ny, lambda } => {
                    // Scheduled retunes are designed here, on the sample, so lockstep stays exact.
                    match gmvss::design(&self.model, self.tuning_for(ny, lambda)) {
                        Ok(d) => Change::Retune(Box::new(d)),
                        Err(e) => {
                            tracing::warn!("scheduled retune at k = {k} refused: {e}");
                            continue;
                        }
                    }
                }
            };
            self.apply(k, change);
        }
    }

    /// The command for measurement `m`. Scheduled actions for k and changes requested since the last
    /// sample apply first. A non-finite altitude is not fed to the controllers: the answer holds
    /// the last thrust (Δu = 0), so the loop keeps its one-command-per-sample rhythm. A stale or
    /// duplicate measurement (seq not after the last one) is answered with a NOOP command.
    ///
    /// Loss-aware (default): samples skipped since the last measurement are prediction steps, and
    /// the thrust the plant reports it applied corrects the filter where it differs from what the
    /// filter assumed (a lost command). Naive: every measurement is taken as the next sample and
    /// the commanded increments as applied.
    pub fn answer(&mut self, m: &Measurement) -> Command {
        let k = m.seq;
        if self.last_seq.is_some_and(|last| k <= last) {
            self.stale += 1;
            return self.noop(m);
        }
        if self.resync > 0 {
            if m.applied_cmd_seq == althold_contract::sample::NO_COMMAND || !m.y_m.is_finite() {
                return self.noop(m);
            }
            if self.resync_started {
                self.bank.observe(m.y_m, m.applied_u);
            } else {
                self.bank.resync_start(m.y_m, m.applied_u);
                self.resync_started = true;
            }
            self.resync -= 1;
            self.last = ControlOutput {
                u: m.applied_u,
                du: 0.0,
            };
            self.last_seq = Some(k);
            self.newest_applied = Some(m.applied_cmd_seq);
            if self.resync == 0 {
                self.bank.resume_control();
                tracing::info!(
                    k,
                    u = m.applied_u,
                    "resynchronised after a restart: taking over"
                );
            }
            return self.noop(m);
        }
        if self.loss_aware {
            self.catch_up(m);
        }
        self.apply_scheduled(k);
        for change in std::mem::take(&mut self.pending) {
            self.apply(k, change);
        }
        let out = if m.y_m.is_finite() {
            self.processed += 1;
            self.last_y = m.y_m;
            self.bank.step(k, m.y_m, self.y_r)
        } else {
            self.rejected += 1;
            ControlOutput {
                u: self.last.u,
                du: 0.0,
            }
        };
        self.last = out;
        self.last_seq = Some(k);
        Command {
            seq: k,
            meas_time_ns: m.time_ns,
            u: out.u,
            du: out.du,
            y_r_m: self.y_r,
            controller: self.bank.active() as u32,
            drone_id: self.drone_id,
            flags: 0,
            _reserved: 0,
        }
    }

    /// Loss-aware bookkeeping before answering y(k): prediction steps for the samples whose
    /// measurement never arrived, then what the echo says about lost commands.
    ///
    /// The plant ignores commands older than one it already applied, so when its echo first shows
    /// command a applied after command p, every command between them was lost (or overtaken) and
    /// will never apply: the plant went from u(p) straight to u(a). The filter took in their
    /// increments at their own samples; they are moved to sample a, where they really took effect
    /// (commands are absolute thrusts, so u(a) is right either way). No loop delay is assumed.
    fn catch_up(&mut self, m: &Measurement) {
        let k = m.seq;
        if let Some(last) = self.last_seq {
            let gap = (k - last - 1).min(LOOKBACK);
            for _ in 0..gap {
                self.bank.predict_missing();
                self.missing += 1;
            }
        }
        let a = m.applied_cmd_seq;
        if a == althold_contract::sample::NO_COMMAND || self.newest_applied.is_some_and(|p| a <= p)
        {
            return;
        }
        let first_lost = self
            .newest_applied
            .map_or(0, |p| p + 1)
            .max(k.saturating_sub(LOOKBACK));
        self.newest_applied = Some(a);
        // The filter has taken in samples up to k − 1: sample j's increment is `k − j` steps back.
        if a >= k {
            return;
        }
        let mut moved = 0.0;
        for j in first_lost..a {
            let lag = (k - j) as usize;
            let du = self.bank.gmvss().increment(lag);
            if du != 0.0 {
                self.bank.correct(lag, -du);
                moved += du;
            }
        }
        if moved != 0.0 {
            self.bank.correct((k - a) as usize, moved);
        }
    }

    /// The state for a control-plane answer.
    pub fn response(&self) -> ControlResponse {
        ControlResponse {
            active: self.bank.active() as u32,
            switches: self.bank.switches,
            retunes: self.bank.retunes,
            effective_k: self.next_k(),
            ny: self.tuning.ny as u64,
            lambda: self.tuning.lambda,
            kp: self.bank.p().kp,
            y_r_m: self.y_r,
            last_seq: self.last_seq.unwrap_or(u64::MAX),
            last_y_m: self.last_y,
            last_u: self.last.u,
            processed: self.processed,
            rejected: self.rejected,
            pid: std::process::id(),
            ..ControlResponse::default()
        }
    }
}

/// The closed-loop check a retune must pass before it flies (the one `althold design` prints):
/// given the graph config with the new Ny and λ, `Err(reason)` if the loop does not settle.
/// Injected by the binary, which owns the in-process simulation of the whole graph.
pub type TuningCheck = fn(&GraphConfig) -> Result<(), String>;

struct PendingTune {
    job: JoinHandle<Result<Design, String>>,
    request: PendingRequest,
}

/// Serves one control request; retunes are designed on another thread and answered when done.
fn serve(
    host: &mut Host,
    request: PendingRequest,
    tunes: &mut Vec<PendingTune>,
    cfg: &GraphConfig,
    check: TuningCheck,
) {
    let req = *request.payload();
    let reply = |host: &Host, result: Result<String, String>| match result {
        Ok(msg) => host.response().with_message(true, &msg),
        Err(msg) => host.response().with_message(false, &msg),
    };
    let response = match ControlOp::from_u32(req.op) {
        Some(ControlOp::Switch) => match Kind::from_u32(req.controller) {
            Some(kind) => {
                let r = host.request_switch(kind).map(|()| {
                    format!(
                        "switching to {} from sample k = {}",
                        kind.name(),
                        host.next_k()
                    )
                });
                reply(host, r)
            }
            None => reply(
                host,
                Err(format!("unknown controller id {}", req.controller)),
            ),
        },
        Some(ControlOp::Reference) => {
            let r = host.request_reference(req.y_r_m).map(|()| {
                format!(
                    "reference {:?} m from sample k = {}",
                    req.y_r_m,
                    host.next_k()
                )
            });
            reply(host, r)
        }
        Some(ControlOp::Tune) => {
            let lambda = req.lambda;
            if req.ny == 0 {
                reply(
                    host,
                    Err("Ny must be >= 1 (Ny = 0 has no prediction horizon)".into()),
                )
            } else if !(lambda.is_finite() && lambda >= 0.0) {
                reply(host, Err(format!("lambda = {lambda} must be >= 0")))
            } else if req.ny as usize > gmvss::MAX_NY {
                reply(
                    host,
                    Err(format!(
                        "Ny = {} exceeds the maximum {}",
                        req.ny,
                        gmvss::MAX_NY
                    )),
                )
            } else {
                let tuning = host.tuning_for(Some(req.ny as usize), Some(lambda));
                let model = host.design_inputs();
                let mut trial = cfg.clone();
                trial.controller.gmvss.ny = tuning.ny;
                trial.controller.gmvss.lambda = tuning.lambda;
                let force = req.force != 0;
                let job = std::thread::spawn(move || {
                    let design = gmvss::design(&model, tuning).map_err(|e| e.to_string())?;
                    if !force {
                        check(&trial)
                            .map_err(|why| format!("{why} (--force applies it anyway)"))?;
                    }
                    Ok(design)
                });
                tunes.push(PendingTune { job, request });
                return;
            }
        }
        Some(ControlOp::Status) => reply(host, Ok("status".into())),
        None => reply(host, Err(format!("unknown request op {}", req.op))),
    };
    control::answer(request, response);
}

/// Answers retunes whose design finished: valid ones are swapped in at the next sample.
fn finish_tunes(host: &mut Host, tunes: &mut Vec<PendingTune>) {
    let mut i = 0;
    while i < tunes.len() {
        if !tunes[i].job.is_finished() {
            i += 1;
            continue;
        }
        let t = tunes.swap_remove(i);
        let response = match t.job.join() {
            Ok(Ok(design)) => {
                let msg = format!(
                    "retuned to Ny = {}, lambda = {} from sample k = {}",
                    design.tuning.ny,
                    design.tuning.lambda,
                    host.next_k()
                );
                host.request_retune(design);
                host.response().with_message(true, &msg)
            }
            Ok(Err(e)) => host
                .response()
                .with_message(false, &format!("tuning refused, the old one stays: {e}")),
            Err(_) => host
                .response()
                .with_message(false, "the design thread failed"),
        };
        control::answer(t.request, response);
    }
}

/// The controller process's task: the host, its pending retunes and the ports it borrows.
struct ControllerTask<'a> {
    args: &'a NodeArgs,
    check: TuningCheck,
    host: Host,
    tunes: Vec<PendingTune>,
    meas_rx: &'a Rx<Measurement>,
    cmd_tx: &'a Tx<Command>,
    ref_tx: &'a Tx<Reference>,
    event_tx: &'a Tx<ControlEvent>,
    server: &'a ControlServer,
    on_meas: Wake,
    on_ctl: Wake,
    /// The reference in force is announced with the first measurement: only then is it certain
    /// that the recorder is subscribed (the plant starts after every process reported ready).
    announced: bool,
    reference_seq: u64,
}

impl ControllerTask<'_> {
    /// Answers `m` (published at `stamp`): the command, the events of changes that took effect
    /// with it, and the reference when it moved.
    fn answer(&mut self, stamp: althold_contract::sample::Stamp, m: &Measurement) -> Result<()> {
        let id = self.args.config.graph.drone_id;
        // Lockstep: the command leaves at the graph time the measurement arrived.
        let now = if self.args.lockstep {
            stamp.sent_ns
        } else {
            monotonic_ns()
        };
        if !self.announced {
            self.announced = true;
            let first = Reference {
                seq: 0,
                y_r_m: self.host.reference(),
                drone_id: id,
                _reserved: 0,
            };
            self.ref_tx.send(&first, now)?;
        }
        let cmd = self.host.answer(m);
        for event in self.host.take_events() {
            self.event_tx.send(&event, now)?;
            if event.kind == event_kind::REFERENCE {
                self.reference_seq += 1;
                let moved = Reference {
                    seq: self.reference_seq,
                    y_r_m: event.y_r_m,
                    drone_id: id,
                    _reserved: 0,
                };
                self.ref_tx.send(&moved, now)?;
            }
        }
        self.cmd_tx.send(&cmd, now)?;
        Ok(())
    }
}

impl Task for ControllerTask<'_> {
    fn on_wake(&mut self, woke: Wake) -> Result<bool> {
        if woke == self.on_ctl {
            let (host, tunes, cfg, check) = (
                &mut self.host,
                &mut self.tunes,
                &self.args.config,
                self.check,
            );
            self.server
                .drain(|request| serve(host, request, tunes, cfg, check))?;
        }
        finish_tunes(&mut self.host, &mut self.tunes);
        if woke == self.on_meas {
            let mut failed = None;
            let rx = self.meas_rx;
            rx.drain(|stamp, m| {
                if failed.is_none() {
                    failed = self.answer(stamp, &m).err();
                }
            })?;
            if let Some(e) = failed {
                return Err(e);
            }
        }
        Ok(true)
    }

    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.host.processed,
            rejected: self.host.rejected,
            fault: 0,
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        tracing::info!(
            processed = self.host.processed,
            rejected = self.host.rejected,
            switches = self.host.bank.switches,
            "controller stopped"
        );
        Ok(Beat {
            state: state::STOPPING,
            ..self.beat()
        })
    }
}

pub fn run(args: &NodeArgs, check: TuningCheck) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let mut host = Host::new(cfg)?;
    if args.restarted {
        host.resume();
    }
    let p = Process::new(args, Role::Controller)?;
    let meas_rx = p.subscriber(graph::GNC_MEASUREMENT)?;
    let cmd_tx = p.publisher(graph::GNC_COMMAND)?;
    let ref_tx = p.publisher(graph::GNC_REFERENCE)?;
    let event_tx = p.publisher(graph::GNC_EVENT)?;
    let server = ControlServer::new(&p.node, graph::GNC_CONTROL, id)?;
    let (_g_meas, on_meas) = p.attach(meas_rx.listener()?)?;
    let (_g_ctl, on_ctl) = p.attach(server.listener())?;
    let _wake_to_beat = p.wake_to_beat()?;
    p.heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(controller = %cfg.controller.kind, "controller ready");
    let task = ControllerTask {
        args,
        check,
        host,
        tunes: Vec::new(),
        meas_rx: &meas_rx,
        cmd_tx: &cmd_tx,
        ref_tx: &ref_tx,
        event_tx: &event_tx,
        server: &server,
        on_meas,
        on_ctl,
        announced: false,
        reference_seq: 0,
    };
    p.drive(task)
}
