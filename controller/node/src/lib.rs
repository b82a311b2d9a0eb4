//! The controller process: receives y(k) on `gnc/<id>/measurement`, answers each one with exactly one
//! u(k) on `gnc/<id>/command`, and serves the control plane on `gnc/<id>/control` (switch, retune,
//! reference, status). The control math lives in the pure `althold-controller` crate; [`Host`] adds
//! the sample-boundary semantics of changes and is pure too; [`run`] is the thin process around it.
//!
//! **Never**: more or fewer than one command per measurement (the lockstep rhythm); a change in the
//! middle of a sample; a retune designed on the loop's thread in real time.

use althold_config::config::SwitchTarget;
use althold_config::config::{Action, AdaptiveConfig, GraphConfig};
use althold_controller::bank::Bank;
use althold_controller::excite::{Excitation, Exciter};
use althold_controller::gmvss::{self, Design, Tuning};
use althold_controller::openloop::OpenLoop;
use althold_controller::p::P;
use althold_controller::rls::{DelayBank, MAX_DELAY_SEARCH, Rls, RlsConfig};
use althold_controller::transfer::Transfer;
use althold_controller::{ControlOutput, Controller, Kind, Model};
use althold_runtime::clock::monotonic_ns;
use althold_runtime::control::{
    self, Answer, ControlOp, ControlResponse, ControlServer, PendingRequest,
};
use althold_runtime::ports::{Rx, Tx};
use althold_runtime::runtime::{Beat, NodeArgs, Process, Task};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample;
use althold_wire::sample::{
    BAND_M, Command, ControlEvent, ESTIMATE_EVERY, EXTERNAL_CONTROLLER_BASE, Estimate, Measurement,
    Proposal, ProposalRequest, Reference, command_flags, estimate_flags, event_kind, refusal,
    state,
};
use anyhow::{Context, Result, anyhow};
use std::collections::BTreeMap;
use std::thread::JoinHandle;

/// The model of the config as the controller library sees it.
pub fn model(cfg: &GraphConfig) -> Result<Model> {
    let m = &cfg.model;
    Model::from_rows(&m.a, &m.b, &m.c, &m.gamma, &m.sigma2_w, m.sigma2_v).context("model")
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
    gmvss::design(&model(cfg)?, tuning(cfg)).context("GMVSS design failed")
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
    .map_err(anyhow::Error::from)
}

/// The controller host is the ground side of the lockstep protocol: one command per measurement.
impl althold_runtime::lockstep::Ground for Host {
    fn answer(&mut self, m: &Measurement) -> Command {
        Host::answer(self, m)
    }
}

enum Change {
    Switch(Kind),
    SwitchExternal(usize),
    Retune(Box<Design>),
    Reference(f64),
    /// Start (from the sample it applies at) or stop the excitation.
    Excite(Option<Excitation>),
    /// Turn the self-tuning on or off.
    Adapt(bool),
    /// A design from the estimate that passed every check: fly it, and its model.
    Adapted(Box<Design>, Box<Model>, Theta),
}

/// θ as the estimator has it: [[a11, a12, b11], [a21, a22, b21]].
pub type Theta = [[f64; 3]; 2];

/// What the checks made of a candidate: the design to fly with its model and θ, or why not
/// ([`refusal`] code and words).
pub type AdaptVerdict = Result<(Design, Model, Theta), (u32, String)>;

/// The self-tuning GMVSS's estimator and its policy ([`AdaptiveConfig`]): what the host keeps
/// between samples. The design and its checks are the process's (off the loop in real time).
#[derive(Debug, Clone)]
pub struct Adaptive {
    /// The in-flight estimators, one per delay tried ([`AdaptiveConfig::delay_search`]).
    rls: DelayBank,
    cfg: AdaptiveConfig,
    /// The graph's config, the closed-loop check's base.
    graph: Box<GraphConfig>,
    /// Design and check each candidate at once, on the sample (lockstep, in-process twins):
    /// the swap then lands at the same k every run.
    sync_check: Option<TuningCheck>,
    /// Adaptation on: candidates are made (the estimator runs either way).
    pub on: bool,
    period_samples: u64,
    /// When the last candidate was judged (accepted or refused).
    last_judged_k: Option<u64>,
    /// θ of the model the flying GMVSS design was made from.
    flown: Theta,
    /// A candidate for the process to design and check: (k, θ).
    candidate: Option<(u64, Theta)>,
    /// A candidate is being designed (real time: on its thread).
    designing: bool,
    pub redesigns: u64,
    pub refusals: u64,
    /// Why the last candidate was refused or not made.
    pub last_reason: String,
    /// Excitation on demand (`controller.adaptive.excite`), and whether it is the one running.
    excite: Option<Excitation>,
    pub exciting: bool,
    /// The estimate to publish with this sample's command (every [`ESTIMATE_EVERY`] updates).
    publish: Option<Estimate>,
    /// A replay's twin of a real-time flight: no candidates of its own; the flight's
    /// adaptations (k, a22, b21), in order, applied at the k they took effect.
    script: Option<std::collections::VecDeque<(u64, f64, f64)>>,
}

impl Adaptive {
    fn new(cfg: &GraphConfig, model: &Model) -> Result<Adaptive> {
        let a = &cfg.controller.adaptive;
        if model.order() != 2 || model.b.len() != 2 {
            anyhow::bail!(
                "controller.adaptive needs the paper's model structure (2 states: altitude and \
                 vertical velocity); [model] has {}",
                model.order()
            );
        }
        if !(a.forgetting > 0.0 && a.forgetting <= 1.0) {
            anyhow::bail!(
                "controller.adaptive.forgetting = {}: must be in (0, 1]",
                a.forgetting
            );
        }
        let d = if a.delay_samples > 0 {
            a.delay_samples
        } else {
            cfg.link.loop_delay_samples(cfg.model.ts_ns())
        } as usize;
        if a.delay_search > MAX_DELAY_SEARCH as u64 {
            anyhow::bail!(
                "controller.adaptive.delay_search = {}: at most {MAX_DELAY_SEARCH}",
                a.delay_search
            );
        }
        let flown = theta_of(model);
        Ok(Adaptive {
            rls: DelayBank::new(
                RlsConfig {
                    d,
                    forgetting: a.forgetting,
                    p0: 10.0,
                    trace_max: 30.0,
                },
                a.delay_search as usize,
                flown,
            ),
            cfg: a.clone(),
            graph: Box::new(cfg.clone()),
            sync_check: None,
            on: a.enabled,
            period_samples: ((a.period_s / cfg.model.ts_s).round() as u64).max(1),
            last_judged_k: None,
            flown,
            candidate: None,
            designing: false,
            redesigns: 0,
            refusals: 0,
            last_reason: String::new(),
            excite: if a.excite.trim().is_empty() {
                None
            } else {
                Some(
                    Excitation::parse(&a.excite, cfg.model.ts_s)
                        .context("controller.adaptive.excite")?,
                )
            },
            exciting: false,
            publish: None,
            script: None,
        })
    }

    /// The estimate as published.
    pub fn estimate(&self, k: u64, drone_id: u32) -> Estimate {
        let (t, se) = (self.rls.chosen().theta(), self.rls.chosen().se());
        let [ey, evz] = self.rls.chosen().last_error;
        Estimate {
            k,
            updates: self.rls.chosen().updates,
            a11: t[0][0],
            a12: t[0][1],
            b11: t[0][2],
            a21: t[1][0],
            a22: t[1][1],
            b21: t[1][2],
            se_a22: se[1][1],
            se_b21: se[1][2],
            error_y_m: ey,
            error_vz_m_s: evz,
            flown_a22: self.flown[1][1],
            flown_b21: self.flown[1][2],
            drone_id,
            flags: if self.on { estimate_flags::ADAPTING } else { 0 }
                | if self.exciting {
                    estimate_flags::EXCITING
                } else {
                    0
                },
        }
    }

    /// The model adaptation would fly: the flown model with the velocity loop's pole a22 and
    /// gain b21 from the estimate, and b11 scaled as b21 (a payload or a battery changes the
    /// thrust's effect, B, as a whole). The rest stays: the altitude equation is the kinematics
    /// of integrating the velocity, which no payload changes, and in flight its a12 and b11
    /// are known to 20–70 % (a design from them flew the drone out of band in a test), and a21
    /// is indistinguishable from 0.
    pub fn adapted_theta(&self) -> Theta {
        let t = self.rls.chosen().theta();
        let mut out = self.flown;
        out[1][1] = t[1][1];
        out[1][2] = t[1][2];
        if self.flown[1][2] != 0.0 {
            out[0][2] = self.flown[0][2] * t[1][2] / self.flown[1][2];
        }
        out
    }

    /// b21's relative standard error now.
    pub fn uncertainty(&self) -> f64 {
        let (t, se) = (self.rls.chosen().theta(), self.rls.chosen().se());
        se[1][2] / t[1][2].abs()
    }

    /// Whether excitation on demand should run from sample k: while adaptation is on and b21
    /// is known worse than `max_rel_se`, until it is known to half that (before `min_samples`
    /// updates the estimate is not judged: excite if there is a signal to).
    fn wants_excitation(&self) -> bool {
        if !self.on || self.excite.is_none() {
            return false;
        }
        let rel = self.uncertainty();
        if self.rls.chosen().updates < self.cfg.min_samples {
            return true;
        }
        if self.exciting {
            rel.is_nan() || rel > 0.5 * self.cfg.max_rel_se
        } else {
            rel.is_nan() || rel > self.cfg.max_rel_se
        }
    }

    /// The estimator (θ, standard errors, prediction error).
    pub fn estimator(&self) -> &Rls {
        self.rls.chosen()
    }

    /// Takes in sample k and, when adaptation is on and a period has passed, judges the
    /// estimate: a candidate if it moved enough and the data support it, else the reason not.
    fn observe(&mut self, k: u64, y: f64, vz: f64, u: f64, drone_id: u32) -> Option<String> {
        let d = self.rls.d();
        if self.rls.update(k, y, vz, u) && self.rls.chosen().updates.is_multiple_of(ESTIMATE_EVERY)
        {
            self.publish = Some(self.estimate(k, drone_id));
        }
        if self.rls.d() != d {
            tracing::info!(
                k,
                "the estimator's delay is now d = {} (was {}): its velocity equation predicts \
                 best, residual variance {:.3e}",
                self.rls.d(),
                d,
                self.rls.chosen().residual_variance()[1]
            );
        }
        if !self.on
            || self.script.is_some()
            || self.designing
            || self.candidate.is_some()
            || self.rls.chosen().updates < self.cfg.min_samples
            || self
                .last_judged_k
                .is_some_and(|j| k < j + self.period_samples)
        {
            return None;
        }
        self.last_judged_k = Some(k);
        let (t, se) = (self.adapted_theta(), self.rls.chosen().se());
        let rel = se[1][2] / t[1][2].abs();
        if rel.is_nan() || rel > self.cfg.max_rel_se {
            return Some(format!(
                "the data do not support the estimate yet: b21 = {:.4} ± {:.4} ({:.1} % > {:.1} %)",
                t[1][2],
                se[1][2],
                100.0 * rel,
                100.0 * self.cfg.max_rel_se
            ));
        }
        // Moved: the adapted parameters (the velocity loop's a22 and b21), in their own
        // standard errors.
        let moved = [(1, 1), (1, 2)]
            .iter()
            .map(|&(i, j)| (t[i][j] - self.flown[i][j]).abs() / se[i][j].max(1e-12))
            .fold(0.0, f64::max);
        if moved < self.cfg.move_se {
            // Not a refusal: nothing to redesign.
            self.last_reason =
                format!("the estimate is within {moved:.1} standard errors of the model flown");
            return None;
        }
        self.candidate = Some((k, t));
        None
    }
}

/// θ of a 2-state model: [[a11, a12, b11], [a21, a22, b21]].
pub fn theta_of(m: &Model) -> Theta {
    [
        [m.a[(0, 0)], m.a[(0, 1)], m.b[0]],
        [m.a[(1, 0)], m.a[(1, 1)], m.b[1]],
    ]
}

/// `base` with A and B from θ (Γ, C and the noises kept: the estimator does not tell them).
pub fn model_with(base: &Model, t: &Theta) -> Model {
    let mut m = base.clone();
    for (i, row) in t.iter().enumerate() {
        m.a[(i, 0)] = row[0];
        m.a[(i, 1)] = row[1];
        m.b[i] = row[2];
    }
    m
}

/// Which controller decides u(k).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Active {
    /// One of the bank's own.
    Builtin(Kind),
    /// External controller n (`[[node]]` order among the controllers).
    External(usize),
}

/// An external controller as the host sees it: its proposal for the sample being answered, its
/// transfer bias and what it missed.
#[derive(Debug, Clone)]
pub struct External {
    /// Its `[[node]]` name.
    pub name: String,
    transfer: Transfer,
    /// Its proposal for the pending sample.
    proposal: Option<f64>,
    /// The pid its proposals came from (0: none yet).
    pub pid: u32,
    consecutive_misses: u32,
    /// Proposals taken in (for any sample).
    pub proposals: u64,
    /// The newest sample it proposed for.
    last_seq: Option<u64>,
    /// Samples it was active for but did not answer in time (the fallback answered).
    pub misses: u64,
    /// Proposals refused (not finite) or clamped (outside [-1, 1]).
    pub refused: u64,
}

/// What [`Host::begin`] made of a measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Begun {
    /// Answered at once (no external controller, or nothing to ask them).
    Answered(Command),
    /// The external controllers are asked: collect their proposals with [`Host::offer`], then
    /// [`Host::finish`] (when [`Host::waiting`] says no more is needed, or at the deadline).
    Asking(ProposalRequest),
}

/// Hosts the bank and answers every measurement with exactly one command. Changes (requested
/// between samples, or scheduled for sample k) take effect at a sample boundary, in the order they
/// were made, and each one that took effect is reported as a [`ControlEvent`].
pub struct Host {
    bank: Bank,
    /// The identification excitation in force, if any (`[excite]`, `--at K:excite=…`).
    exciter: Option<Exciter>,
    /// The run's seed (the excitation's) and the sample period.
    seed: u64,
    ts_s: f64,
    model: Model,
    tuning: Tuning,
    y_r: f64,
    reference_range: (f64, f64),
    last: ControlOutput,
    last_y: f64,
    last_seq: Option<u64>,
    drone_id: u32,
    schedule: BTreeMap<u64, Vec<Action>>,
    /// Changes for the next sample, each with who asked for it ([`sample::origin`]).
    pending: Vec<(Change, u32)>,
    /// Who asks for the requests being served now; and who asked for the change being applied.
    request_origin: u32,
    change_origin: u32,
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
    /// Switches that took effect.
    pub switches: u64,
    /// The external controllers (`[[node]]` of kind controller, in order).
    pub externals: Vec<External>,
    /// The active external controller, if one is.
    active_external: Option<usize>,
    /// The built-in controller that answers a missed sample and takes over after `max_misses`.
    fallback: Kind,
    max_misses: u32,
    /// The measurement whose proposals are being collected.
    asking: Option<Measurement>,
    /// Automatic fallbacks from an external controller, and why the last one happened.
    pub fallbacks: u64,
    /// Accepted measurements more than [`BAND_M`] from the reference in force.
    pub out_of_band: u64,
    pub fallback_reason: Option<String>,
    /// After a restart: the event that says so, published with the first measurement seen.
    restart_event: Option<u32>,
    /// The last sample whose scheduled actions were applied (a restarted controller skips them).
    schedule_through_k: Option<u64>,
    /// The self-tuning GMVSS, when configured (`[controller.adaptive]` or a scheduled
    /// `adapt=`).
    pub adaptive: Option<Adaptive>,
}

/// What the operator set and a restarted controller must keep (active controller, tuning,
/// reference, counters), written to `<run>/controller-<id>.state` whenever it changes: a
/// controller that dies and comes back must not fly the drone to the config's reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OperatorState {
    /// The drone it is for (a state of another drone is refused).
    pub drone_id: u32,
    /// The active controller: `gmvss`, `p` or `ext:NAME`.
    pub active: String,
    /// GMVSS's tuning in force.
    pub ny: usize,
    pub lambda: f64,
    /// The reference in force (m).
    pub y_r_m: f64,
    pub switches: u64,
    pub retunes: u64,
    pub fallbacks: u64,
    /// Scheduled actions up to this sample were applied.
    pub schedule_through_k: Option<u64>,
    /// The excitation in force (its spec) and the sample it started at.
    #[serde(default)]
    pub excite: Option<(String, u64)>,
    /// The self-tuning GMVSS: adaptation on, and θ of the model the flying design was made
    /// from (a restarted controller designs from it again rather than from the config's).
    #[serde(default)]
    pub adaptive: Option<(bool, Theta)>,
}

impl OperatorState {
    /// Reads a state file: None if there is none.
    pub fn read(path: &std::path::Path) -> Result<Option<OperatorState>> {
        althold_config::files::read_state(path, "controller")
    }

    /// Replaces the state file at `path` with this state.
    pub fn write(&self, path: &std::path::Path) -> Result<()> {
        althold_config::files::write_state(path, self)
    }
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
        let ext = &cfg.controller.external;
        let fallback = Kind::parse(&ext.fallback)
            .ok_or_else(|| anyhow!("controller.external.fallback {:?}", ext.fallback))?;
        let tau_samples = ext.bumpless_tau_s / cfg.model.ts_s;
        let externals = cfg
            .external_controllers()
            .map(|n| External {
                name: n.name.clone(),
                transfer: Transfer::new(tau_samples),
                proposal: None,
                pid: 0,
                consecutive_misses: 0,
                proposals: 0,
                last_seq: None,
                misses: 0,
                refused: 0,
            })
            .collect();
        let signal = cfg.excite.signal.trim();
        let exciter = if signal.is_empty() {
            None
        } else {
            let spec = Excitation::parse(signal, cfg.model.ts_s).context("excite.signal")?;
            Some(Exciter::new(spec, cfg.graph.seed, 0))
        };
        let model = model(cfg)?;
        let adaptive = if cfg.adapts() {
            Some(Adaptive::new(cfg, &model)?)
        } else {
            None
        };
        Ok(Host {
            adaptive,
            exciter,
            seed: cfg.graph.seed,
            ts_s: cfg.model.ts_s,
            bank: build(cfg, cfg.plant.y0_m)?,
            model,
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
            request_origin: 0,
            change_origin: 0,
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
            switches: 0,
            externals,
            active_external: None,
            fallback,
            max_misses: ext.max_misses,
            asking: None,
            fallbacks: 0,
            out_of_band: 0,
            fallback_reason: None,
            restart_event: None,
            schedule_through_k: None,
        })
    }

    /// What the operator set, to survive a restart.
    pub fn operator_state(&self) -> OperatorState {
        OperatorState {
            drone_id: self.drone_id,
            active: match self.active_external {
                Some(i) => format!("ext:{}", self.externals[i].name),
                None => self.bank.active().name().to_string(),
            },
            ny: self.tuning.ny,
            lambda: self.tuning.lambda,
            y_r_m: self.y_r,
            switches: self.switches,
            retunes: self.bank.retunes,
            fallbacks: self.fallbacks,
            schedule_through_k: self.schedule_through_k,
            excite: self
                .exciter
                .as_ref()
                .map(|x| (x.spec().to_string(), x.start_k())),
            adaptive: self.adaptive.as_ref().map(|a| (a.on, a.flown)),
        }
    }

    /// Takes over what the operator set for the controller that died (`s`, from its state
    /// file): the active controller, the tuning (designed again), the reference and the
    /// counters; the scheduled actions it already applied are not applied again. Call
    /// [`Self::resume`] after it.
    pub fn restore(&mut self, s: &OperatorState) -> Result<()> {
        if s.drone_id != self.drone_id {
            anyhow::bail!(
                "the state is drone {}'s, this controller flies drone {}",
                s.drone_id,
                self.drone_id
            );
        }
        let (min, max) = self.reference_range;
        if !(s.y_r_m.is_finite() && (min..=max).contains(&s.y_r_m)) {
            anyhow::bail!(
                "its reference {} m is outside the limits [{min}, {max}] m",
                s.y_r_m
            );
        }
        // The model adaptation had adopted, before the tuning is designed on it.
        let mut adopted = false;
        if let (Some((on, theta)), Some(a)) = (s.adaptive, self.adaptive.as_mut()) {
            a.on = on;
            if theta != a.flown {
                self.model = model_with(&self.model, &theta);
                a.flown = theta;
                adopted = true;
            }
        }
        if adopted || s.ny != self.tuning.ny || s.lambda.to_bits() != self.tuning.lambda.to_bits() {
            let design = gmvss::design(&self.model, self.tuning_for(Some(s.ny), Some(s.lambda)))
                .with_context(|| format!("its tuning Ny = {}, lambda = {}", s.ny, s.lambda))?;
            self.bank.retune(design).context("its tuning")?;
            self.tuning = self.tuning_for(Some(s.ny), Some(s.lambda));
        }
        match s.active.strip_prefix("ext:") {
            Some(name) => {
                let i = self.external_index(name)?;
                if self.bank.active() != self.fallback {
                    self.bank.switch(self.fallback)?;
                }
                self.externals[i].transfer.arm();
                self.active_external = Some(i);
            }
            None => {
                let kind = Kind::parse(&s.active)
                    .ok_or_else(|| anyhow!("unknown controller {:?}", s.active))?;
                if kind != self.bank.active() {
                    self.bank.switch(kind)?;
                }
            }
        }
        self.y_r = s.y_r_m;
        self.switches = s.switches;
        self.bank.switches = s.switches;
        self.bank.retunes = s.retunes;
        self.fallbacks = s.fallbacks;
        self.schedule_through_k = s.schedule_through_k;
        self.exciter = match &s.excite {
            Some((spec, from_k)) => Some(Exciter::new(
                Excitation::parse(spec, self.ts_s).context("its excitation")?,
                self.seed,
                *from_k,
            )),
            None => None,
        };
        if let Some(done) = s.schedule_through_k {
            self.schedule.retain(|&at, _| at > done);
        }
        self.restart_event = Some(event_kind::RESTORED);
        Ok(())
    }

    /// Drops the scheduled actions before sample `k`: a replay's twin restarts its controller
    /// where the flight's restarted, and the restored state holds what they did.
    pub fn skip_schedule_before(&mut self, k: u64) {
        self.schedule.retain(|&at, _| at >= k);
    }

    /// The active controller.
    pub fn active_controller(&self) -> Active {
        match self.active_external {
            Some(i) => Active::External(i),
            None => Active::Builtin(self.bank.active()),
        }
    }

    /// The active controller's wire id.
    pub fn active_id(&self) -> u32 {
        match self.active_external {
            Some(i) => EXTERNAL_CONTROLLER_BASE + i as u32,
            None => self.bank.active() as u32,
        }
    }

    /// The index of external controller `name`, or why not (with the names known).
    pub fn external_index(&self, name: &str) -> Result<usize, Refused> {
        self.externals
            .iter()
            .position(|e| e.name == name)
            .ok_or_else(|| {
                let mut known = vec!["gmvss".to_string(), "p".to_string()];
                known.extend(self.externals.iter().map(|e| format!("ext:{}", e.name)));
                Refused(format!(
                    "unknown controller \"ext:{name}\": known are {}",
                    known.join(", ")
                ))
            })
    }

    /// Whether external controller `index` runs: it has proposed, lately, from a live process
    /// (a node answers every request it gets; a switch to one that does not would answer
    /// "ok" and fall back a few samples later).
    pub fn external_running(&self, index: usize) -> Result<(), Refused> {
        let Some(e) = self.externals.get(index) else {
            return Err(Refused::from(format!(
                "no external controller number {index}"
            )));
        };
        let Some(last) = e.last_seq else {
            return Err(Refused::from(format!(
                "ext:{} is not running: it has sent no proposal (start it, or give its [[node]] a \
                 run command so that `up` starts and supervises it)",
                e.name
            )));
        };
        if e.pid != 0 && !std::path::Path::new(&format!("/proc/{}", e.pid)).exists() {
            return Err(Refused::from(format!(
                "ext:{} is not running: its process (pid {}) has exited",
                e.name, e.pid
            )));
        }
        // A second of samples without a proposal: stopped, or not subscribed any more.
        if self.next_k().saturating_sub(last) > 16 {
            return Err(Refused::from(format!(
                "ext:{} has sent no proposal since k = {last} (now k = {}): it does not answer",
                e.name,
                self.next_k()
            )));
        }
        Ok(())
    }

    /// Queues a switch to external controller `index` for the next sample.
    pub fn request_switch_external(&mut self, index: usize) -> Result<(), Refused> {
        if index >= self.externals.len() {
            return Err(Refused::from(format!(
                "no external controller number {index}"
            )));
        }
        if self.bank.active() == Kind::OpenLoop {
            return Err(Refused::from(
                "this graph runs the openloop script; it has no controller to switch",
            ));
        }
        self.pending
            .push((Change::SwitchExternal(index), self.request_origin));
        Ok(())
    }

    /// The node with pid `pid` died: if it is the active external controller, the fallback
    /// takes over from the next sample (its proposals will not come).
    pub fn node_died(&mut self, pid: u32) {
        let Some(i) = self.active_external else {
            return;
        };
        if pid != 0 && self.externals[i].pid == pid {
            let why = format!("ext:{} died", self.externals[i].name);
            self.fall_back(self.next_k(), why);
        }
    }

    fn fall_back(&mut self, k: u64, why: String) {
        let previous = self.active_id();
        self.active_external = None;
        self.bank.resume_control();
        self.fallbacks += 1;
        tracing::warn!(k, "{why}: {} takes over", self.bank.active().name());
        self.fallback_reason = Some(format!(
            "{why}; {} took over at k = {k}",
            self.bank.active().name()
        ));
        self.events.push(ControlEvent {
            k,
            kind: event_kind::FALLBACK,
            controller: self.bank.active() as u32,
            previous,
            drone_id: self.drone_id,
            ny: self.tuning.ny as u64,
            lambda: self.tuning.lambda,
            y_r_m: self.y_r,
            ..Default::default()
        });
    }

    /// This controller replaces one that died: before acting it resynchronises from the plant's
    /// reported applied thrust and a few measurements, so the restart causes no thrust step.
    pub fn resume(&mut self) {
        self.resync = self.resync_len;
        self.restart_event.get_or_insert(event_kind::RESTARTED);
    }

    fn noop(&self, m: &Measurement) -> Command {
        Command {
            seq: m.seq,
            meas_time_ns: m.time_ns,
            u: self.last.u,
            du: 0.0,
            y_r_m: self.y_r,
            excitation: self.bank.last_excitation(),
            controller: self.active_id(),
            drone_id: self.drone_id,
            flags: command_flags::NOOP,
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
    pub fn request_switch(&mut self, to: Kind) -> Result<(), Refused> {
        if to == Kind::OpenLoop {
            return Err(Refused::from(
                "openloop is a scripted input: select it at startup (--controller openloop)",
            ));
        }
        if self.bank.active() == Kind::OpenLoop {
            return Err(Refused::from(
                "this graph runs the openloop script; it has no controller to switch",
            ));
        }
        self.pending.push((Change::Switch(to), self.request_origin));
        Ok(())
    }

    /// Queues a reference change for the next sample, if inside the configured limits.
    pub fn request_reference(&mut self, y_r: f64) -> Result<(), Refused> {
        let (min, max) = self.reference_range;
        if !(y_r.is_finite() && (min..=max).contains(&y_r)) {
            return Err(Refused::from(format!(
                "reference {y_r:?} m is outside the limits [{min:?}, {max:?}] m"
            )));
        }
        self.pending
            .push((Change::Reference(y_r), self.request_origin));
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
        self.pending
            .push((Change::Retune(Box::new(design)), self.request_origin));
    }

    /// Changes that took effect since the last call.
    /// A replay of a real-time flight: the design swaps landed where the flight's design
    /// thread finished, which no twin can time; so the twin makes no candidates and applies
    /// the flight's adaptations instead, each (k, a22, b21) as the flight adopted it (b11
    /// scaled as b21, as the flight did).
    pub fn follow_adaptations(&mut self, script: Vec<(u64, f64, f64)>) {
        if let Some(a) = self.adaptive.as_mut() {
            a.script = Some(script.into());
        }
    }

    /// Applies the scripted adaptations due at k ([`Self::follow_adaptations`]).
    fn apply_script(&mut self, k: u64) {
        loop {
            let Some(a) = self.adaptive.as_mut() else {
                return;
            };
            let Some(script) = a.script.as_mut() else {
                return;
            };
            let Some(&(at, a22, b21)) = script.front().filter(|s| s.0 <= k) else {
                return;
            };
            script.pop_front();
            let mut theta = a.flown;
            theta[1][1] = a22;
            theta[1][2] = b21;
            if a.flown[1][2] != 0.0 {
                theta[0][2] = a.flown[0][2] * b21 / a.flown[1][2];
            }
            let model = model_with(&self.model, &theta);
            match gmvss::design(&model, self.tuning) {
                Ok(d) => self.apply(k, Change::Adapted(Box::new(d), Box::new(model), theta)),
                Err(e) => tracing::warn!(
                    "the flight's adaptation at k = {at} cannot be designed again: {e}"
                ),
            }
        }
    }

    /// Turns adaptation on or off from the next sample (`althold adapt on|off`).
    pub fn request_adapt(&mut self, on: bool) {
        self.pending.push((Change::Adapt(on), self.request_origin));
    }

    /// What `althold adapt status` says: on or off, the estimate and its uncertainty, the
    /// redesigns and refusals.
    pub fn adapt_status(&self) -> String {
        let Some(a) = &self.adaptive else {
            return "no estimator runs".into();
        };
        let (t, se) = (a.rls.chosen().theta(), a.rls.chosen().se());
        format!(
            "adaptation {}{}; estimate (d = {}) after {} updates: a22 {:.4} ± {:.4}, b21 {:.4} ± {:.4} \
             ({:.1} %), flying a design from a22 {:.4}, b21 {:.4}; {} redesign(s), {} refused{}",
            if a.on { "on" } else { "off" },
            if a.exciting {
                " (exciting: the gain is uncertain)"
            } else {
                ""
            },
            a.rls.d(),
            a.rls.chosen().updates,
            t[1][1],
            se[1][1],
            t[1][2],
            se[1][2],
            100.0 * a.uncertainty(),
            a.flown[1][1],
            a.flown[1][2],
            a.redesigns,
            a.refusals,
            if a.last_reason.is_empty() {
                String::new()
            } else {
                format!(" (last: {})", a.last_reason)
            }
        )
    }

    /// The estimate to publish with the command just made, if one is due.
    pub fn take_estimate(&mut self) -> Option<Estimate> {
        self.adaptive.as_mut()?.publish.take()
    }

    /// Designs and checks adaptive candidates on the sample they are made at, with `check`
    /// (lockstep and in-process twins); without it the process takes them
    /// ([`Self::take_adapt_candidate`]) and designs them off the loop.
    pub fn set_sync_check(&mut self, check: TuningCheck) {
        if let Some(a) = self.adaptive.as_mut() {
            a.sync_check = Some(check);
        }
    }

    /// The graph's config the adaptive candidates are checked on (None: no adaptation).
    pub fn adapt_graph(&self) -> Option<&GraphConfig> {
        self.adaptive.as_ref().map(|a| &*a.graph)
    }

    /// Starts or stops the adaptive controller's excitation on demand at sample k (never a
    /// user's own excitation).
    fn excite_on_demand(&mut self, k: u64) {
        let Some(a) = self.adaptive.as_mut() else {
            return;
        };
        let want = a.wants_excitation();
        if want == a.exciting {
            return;
        }
        if want {
            if self.exciter.is_some() {
                return;
            }
            if let Some(spec) = a.excite {
                tracing::info!(
                    k,
                    uncertainty = a.uncertainty(),
                    "adaptive: exciting while b21 is uncertain"
                );
                self.exciter = Some(Exciter::new(spec, self.seed, k));
                a.exciting = true;
            }
        } else {
            tracing::info!(
                k,
                uncertainty = a.uncertainty(),
                "adaptive: excitation stopped, b21 is known"
            );
            self.exciter = None;
            a.exciting = false;
        }
    }

    /// A candidate model from the estimator, for the process to design and check (at most
    /// one at a time): (k it was judged at, θ, the model, the tuning to design it with, the
    /// flying law's pole radius).
    pub fn take_adapt_candidate(&mut self) -> Option<(u64, Theta, Model, Tuning, f64)> {
        let a = self.adaptive.as_mut()?;
        let (k, theta) = a.candidate.take()?;
        a.designing = true;
        Some((
            k,
            theta,
            model_with(&self.model, &theta),
            self.tuning,
            self.bank.gmvss().design().controller_pole_radius(),
        ))
    }

    /// What the process made of the candidate: a design to fly from the next sample, or why
    /// not.
    pub fn adapt_result(&mut self, result: AdaptVerdict) {
        match result {
            Ok((design, model, theta)) => self.pending.push((
                Change::Adapted(Box::new(design), Box::new(model), theta),
                sample::origin::CLI,
            )),
            Err((reason, why)) => {
                let k = self.next_k();
                self.adapt_refused(k, reason, why);
            }
        }
    }

    fn adapt_refused(&mut self, k: u64, reason: u32, why: String) {
        tracing::warn!(k, "adaptation refused: {why}");
        if let Some(a) = self.adaptive.as_mut() {
            a.designing = false;
            a.refusals += 1;
            a.last_reason = why;
        }
        let previous = self.active_id();
        self.events.push(ControlEvent {
            reason,
            ..self.event(k, event_kind::ADAPT_REFUSED, previous)
        });
    }

    /// An event of `kind` at k with the state in force now (active controller, tuning,
    /// reference); `previous` is the controller before it.
    fn event(&self, k: u64, kind: u32, previous: u32) -> ControlEvent {
        ControlEvent {
            k,
            kind,
            controller: self.active_id(),
            previous,
            drone_id: self.drone_id,
            ny: self.tuning.ny as u64,
            lambda: self.tuning.lambda,
            y_r_m: self.y_r,
            origin: self.change_origin,
            ..Default::default()
        }
    }

    /// Who asks for the requests served from now on ([`sample::origin`]; the control plane's
    /// `ControlRequest::origin`): recorded in the events of the changes they make.
    pub fn set_request_origin(&mut self, origin: u32) {
        self.request_origin = origin;
    }

    pub fn take_events(&mut self) -> Vec<ControlEvent> {
        std::mem::take(&mut self.events)
    }

    fn apply(&mut self, k: u64, change: Change) {
        let previous = self.active_id();
        let kind = match change {
            Change::Excite(spec) => {
                // Recorded in every command's `excitation`, so no event of its own.
                tracing::info!(
                    k,
                    excitation = spec.map(|x| x.to_string()).as_deref().unwrap_or("off"),
                    "excitation"
                );
                self.exciter = spec.map(|x| Exciter::new(x, self.seed, k));
                // The user's from now on: excitation on demand leaves it alone.
                if let Some(a) = self.adaptive.as_mut() {
                    a.exciting = false;
                }
                return;
            }
            Change::Switch(to) => {
                if self.active_external.is_none() && to == self.bank.active() {
                    return;
                }
                if let Err(e) = self.bank.switch(to) {
                    tracing::warn!("switch to {} refused: {e}", to.name());
                    return;
                }
                // Leaving an external controller for the bank's active one: P needs its bias
                // (GMVSS is incremental and continues from the last applied thrust anyway).
                self.active_external = None;
                self.bank.resume_control();
                self.switches += 1;
                event_kind::SWITCH
            }
            Change::SwitchExternal(i) => {
                if self.active_external == Some(i) {
                    return;
                }
                // The fallback answers the samples it misses: it must be the bank's active one
                // (armed, if P, so that it too starts at the gap).
                if self.bank.active() != self.fallback {
                    if let Err(e) = self.bank.switch(self.fallback) {
                        tracing::warn!("switch to ext:{} refused: {e}", self.externals[i].name);
                        return;
                    }
                } else {
                    self.bank.resume_control();
                }
                let e = &mut self.externals[i];
                e.transfer.arm();
                e.consecutive_misses = 0;
                self.active_external = Some(i);
                self.switches += 1;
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
            Change::Adapt(on) => {
                let Some(a) = self.adaptive.as_mut() else {
                    tracing::warn!(
                        "adapt={} at k = {k}: no estimator runs",
                        if on { "on" } else { "off" }
                    );
                    return;
                };
                if a.on == on {
                    return;
                }
                a.on = on;
                if on {
                    event_kind::ADAPT_ON
                } else {
                    event_kind::ADAPT_OFF
                }
            }
            Change::Adapted(design, model, theta) => {
                let tuning = design.tuning;
                if let Err(e) = self.bank.retune(*design) {
                    self.adapt_refused(
                        k,
                        refusal::NOT_APPLIED,
                        format!("the design does not fit the running filter: {e}"),
                    );
                    return;
                }
                self.tuning = tuning;
                self.model = *model;
                if let Some(a) = self.adaptive.as_mut() {
                    a.flown = theta;
                    a.designing = false;
                    a.redesigns += 1;
                    a.last_reason.clear();
                }
                tracing::info!(
                    k,
                    a11 = theta[0][0],
                    a12 = theta[0][1],
                    b11 = theta[0][2],
                    a21 = theta[1][0],
                    a22 = theta[1][1],
                    b21 = theta[1][2],
                    "adapted: GMVSS redesigned from the in-flight estimate"
                );
                event_kind::ADAPTED
            }
        };
        self.events.push(self.event(k, kind, previous));
    }

    /// Applies the actions scheduled for k, and those for earlier samples whose measurement
    /// never came (lost on the way): a change is late then, never dropped.
    fn apply_scheduled(&mut self, k: u64) {
        while let Some(entry) = self.schedule.first_entry() {
            if *entry.key() > k {
                break;
            }
            let (at, actions) = entry.remove_entry();
            self.schedule_through_k = Some(at);
            if at < k {
                tracing::warn!(
                    "the action(s) scheduled for k = {at} take effect at k = {k}: the samples between were lost"
                );
            }
            self.apply_actions(k, actions);
        }
    }

    fn apply_actions(&mut self, k: u64, actions: Vec<Action>) {
        for action in actions {
            let change = match action {
                Action::Switch(SwitchTarget::Builtin(kind)) => Change::Switch(kind),
                Action::Switch(SwitchTarget::External(name)) => match self.external_index(&name) {
                    Ok(i) => Change::SwitchExternal(i),
                    Err(e) => {
                        tracing::warn!("scheduled switch at k = {k} refused: {e}");
                        continue;
                    }
                },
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
                Action::Adapt(on) => Change::Adapt(on),
                // The drone's own (the plant or emulator applies it at its tick k).
                Action::Plant { .. } => continue,
                Action::Excite(None) => Change::Excite(None),
                Action::Excite(Some(spec)) => match Excitation::parse(&spec, self.ts_s) {
                    Ok(x) => Change::Excite(Some(x)),
                    Err(e) => {
                        tracing::warn!("scheduled excitation at k = {k} refused: {e}");
                        continue;
                    }
                },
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
        match self.begin(m) {
            Begun::Answered(cmd) => cmd,
            Begun::Asking(_) => self.finish().unwrap_or_else(|| self.noop(m)),
        }
    }

    /// [`Self::answer`] in two halves, for a graph with external controllers: the bookkeeping
    /// and the changes due at y(k), then either the answer or the request to put to the
    /// external controllers (every one is asked, active or not, so that each stays warm).
    pub fn begin(&mut self, m: &Measurement) -> Begun {
        let k = m.seq;
        // The caller finishes a sample before it begins the next (the process queues the
        // measurements that arrive meanwhile): each gets its one command, in order.
        debug_assert!(self.asking.is_none(), "begin() while a sample waits");
        if self.last_seq.is_some_and(|last| k <= last) {
            self.stale += 1;
            return Begun::Answered(self.noop(m));
        }
        if self.resync > 0 {
            if m.applied_cmd_seq == althold_wire::sample::NO_COMMAND || !m.y_m.is_finite() {
                return Begun::Answered(self.noop(m));
            }
            // The thrust the drone reports applying carries the excitation of its command: the
            // law's level under it is what control resumes from (no step of the excitation's
            // size at the takeover).
            let e = self
                .exciter
                .as_mut()
                .map_or(0.0, |x| x.value(m.applied_cmd_seq));
            self.bank.excite(e);
            if self.resync_started {
                self.bank.observe(m.y_m, m.applied_u);
            } else {
                self.bank.resync_start(m.y_m, m.applied_u);
                self.resync_started = true;
                if let Some(kind) = self.restart_event.take() {
                    // Recorded, so that `report` starts a segment here and `replay` restarts
                    // its twin's controller at the same sample.
                    self.events.push(self.event(k, kind, self.active_id()));
                }
            }
            self.resync -= 1;
            self.last_y = m.y_m;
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
            return Begun::Answered(self.noop(m));
        }
        if self.loss_aware {
            self.catch_up(m);
        }
        self.apply_scheduled(k);
        for (change, origin) in std::mem::take(&mut self.pending) {
            self.change_origin = origin;
            self.apply(k, change);
            self.change_origin = sample::origin::CLI;
        }
        self.apply_script(k);
        if !m.y_m.is_finite() {
            self.rejected += 1;
            self.last = ControlOutput {
                u: self.last.u,
                du: 0.0,
            };
            self.last_seq = Some(k);
            return Begun::Answered(self.command(m, self.last, 0));
        }
        if self.externals.is_empty() {
            return Begun::Answered(self.decide(m, None));
        }
        self.asking = Some(*m);
        for e in &mut self.externals {
            e.proposal = None;
        }
        Begun::Asking(ProposalRequest {
            seq: k,
            time_ns: m.time_ns,
            y_m: m.y_m,
            y_true_m: m.y_true_m,
            vz_m_s: m.vz_m_s,
            applied_u: m.applied_u,
            applied_cmd_seq: m.applied_cmd_seq,
            y_r_m: self.y_r,
            u_prev: self.last.u,
            active: self.active_id(),
            drone_id: self.drone_id,
        })
    }

    /// Takes in an external controller's proposal; true if it is for the sample being
    /// answered (the first one of each node counts).
    pub fn offer(&mut self, p: &Proposal) -> bool {
        let Some(e) = self
            .externals
            .iter_mut()
            .find(|e| e.name == p.node.as_str())
        else {
            return false;
        };
        // Who proposes, and for what, whether or not a sample waits (in real time an inactive
        // node's proposal comes after its sample was answered): `status` names the node by it
        // and a switch checks it runs.
        e.pid = p.pid;
        e.last_seq = e.last_seq.max(Some(p.seq));
        let Some(m) = self.asking else {
            return false;
        };
        if p.seq != m.seq || e.proposal.is_some() {
            return false;
        }
        e.proposals += 1;
        e.proposal = Some(p.u);
        true
    }

    /// Whether the sample being answered still waits for a proposal: in lockstep for every
    /// external controller's (each is in the loop, so the run is deterministic), in real time
    /// for the active one's (until the deadline).
    pub fn waiting(&self, lockstep: bool) -> bool {
        if self.asking.is_none() {
            return false;
        }
        if lockstep {
            self.externals.iter().any(|e| e.proposal.is_none())
        } else {
            self.active_external
                .is_some_and(|i| self.externals[i].proposal.is_none())
        }
    }

    /// The external controller the sample being answered still waits for (lockstep: every
    /// one; real time: the active one), if any.
    pub fn waiting_for(&self, lockstep: bool) -> Option<&str> {
        self.asking?;
        let pending = |e: &&External| e.proposal.is_none();
        if lockstep {
            self.externals.iter().find(pending).map(|e| e.name.as_str())
        } else {
            self.active_external
                .map(|i| &self.externals[i])
                .filter(|e| e.proposal.is_none())
                .map(|e| e.name.as_str())
        }
    }

    /// Answers the sample being asked about: the active external controller's proposal through
    /// saturation and its transfer bias, or — if it did not come or is not finite — the
    /// fallback's command (a miss; after `max_misses` in a row the fallback takes over).
    pub fn finish(&mut self) -> Option<Command> {
        let m = self.asking.take()?;
        let proposal = self.active_external.map(|i| self.externals[i].proposal);
        Some(self.decide(&m, proposal))
    }

    /// The command for accepted measurement `m`: the bank's, or with an external controller
    /// active (`proposal` = Some(what it proposed, if anything)) its proposal through saturation
    /// and its transfer bias, or the fallback's for a miss.
    fn decide(&mut self, m: &Measurement, proposal: Option<Option<f64>>) -> Command {
        let k = m.seq;
        self.processed += 1;
        self.last_y = m.y_m;
        if (m.y_m - self.y_r).abs() > BAND_M {
            self.out_of_band += 1;
        }
        let mut flags = 0;
        let mut controller = self.active_id();
        self.excite_on_demand(k);
        let excitation = self.exciter.as_mut().map_or(0.0, |x| x.value(k));
        self.bank.excite(excitation);
        let out = match (self.active_external, proposal) {
            (Some(i), Some(Some(u))) if u.is_finite() => {
                // The external controller's own level is under the excitation, as the bank's.
                let u_prev = self.bank.last_u() - self.bank.last_excitation();
                let u_last = self.bank.last_u();
                let e = &mut self.externals[i];
                if !(-1.0..=1.0).contains(&u) {
                    e.refused += 1;
                    flags |= command_flags::CLAMPED;
                }
                e.consecutive_misses = 0;
                let u = althold_controller::saturate(
                    e.transfer.apply(althold_controller::saturate(u), u_prev) + excitation,
                );
                let u_prev = u_last;
                self.bank.observe(m.y_m, u);
                ControlOutput { u, du: u - u_prev }
            }
            (Some(i), _) => {
                let e = &mut self.externals[i];
                if proposal.flatten().is_some() {
                    e.refused += 1;
                }
                e.misses += 1;
                e.consecutive_misses += 1;
                flags |= command_flags::FALLBACK;
                let out = self.bank.step(k, m.y_m, self.y_r);
                let e = &self.externals[i];
                if e.consecutive_misses >= self.max_misses {
                    let why = format!(
                        "ext:{} missed {} samples in a row",
                        e.name, e.consecutive_misses
                    );
                    // This command is still the external controller's (answered by the
                    // fallback); the switch applies from the next sample.
                    controller = self.active_id();
                    self.fall_back(k + 1, why);
                }
                out
            }
            (None, _) => self.bank.step(k, m.y_m, self.y_r),
        };
        if let Some(a) = self.adaptive.as_mut()
            && let Some(why) = a.observe(k, m.y_m, m.vz_m_s, out.u, self.drone_id)
        {
            self.adapt_refused(k + 1, refusal::UNCERTAIN, why);
        }
        if let Some(check) = self.adaptive.as_ref().and_then(|a| a.sync_check)
            && let Some((kc, theta, model, tuning, radius)) = self.take_adapt_candidate()
        {
            // The graph's config is borrowed, not copied, on the sample.
            if let Some(a) = self.adaptive.as_ref() {
                let r = adapt_design(&a.graph, check, kc, theta, model, tuning, radius);
                self.adapt_result(r);
            }
        }
        self.last = out;
        self.last_seq = Some(k);
        Command {
            controller,
            ..self.command(m, out, flags)
        }
    }

    fn command(&self, m: &Measurement, out: ControlOutput, flags: u32) -> Command {
        Command {
            seq: m.seq,
            meas_time_ns: m.time_ns,
            u: out.u,
            du: out.du,
            y_r_m: self.y_r,
            excitation: self.bank.last_excitation(),
            controller: self.active_id(),
            drone_id: self.drone_id,
            flags,
            _reserved: 0,
        }
    }

    /// Whether a sample waits to be finished ([`Self::finish`]).
    pub fn asking(&self) -> bool {
        self.asking.is_some()
    }

    /// The pid the active external controller's proposals came from, if any came.
    pub fn active_external_pid(&self) -> Option<u32> {
        self.active_external
            .map(|i| self.externals[i].pid)
            .filter(|&pid| pid != 0)
    }

    /// Samples the active external controllers missed, proposals refused or clamped, over all.
    pub fn external_figures(&self) -> (u64, u64) {
        self.externals
            .iter()
            .fold((0, 0), |(m, r), e| (m + e.misses, r + e.refused))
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
        if a == althold_wire::sample::NO_COMMAND || self.newest_applied.is_some_and(|p| a <= p) {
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
        let (ext_misses, ext_refused) = self.external_figures();
        ControlResponse {
            active: self.active_id(),
            switches: self.switches,
            ext_misses,
            ext_refused,
            ext_fallbacks: self.fallbacks,
            out_of_band: self.out_of_band,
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
            waiting_for: self
                .waiting_for(true)
                .map(althold_wire::text::NodeName::cut)
                .unwrap_or_default(),
            external_pids: {
                let mut pids = [0; althold_runtime::control::MAX_NODES];
                for (slot, e) in pids.iter_mut().zip(&self.externals) {
                    *slot = e.pid;
                }
                pids
            },
            ..ControlResponse::default()
        }
    }
}

/// The checks a design from the in-flight estimate θ (judged at sample k) passes before it
/// flies: the design itself, its law no less stable than the one flying (pole radius at most
/// the flying law's, or 1), and the closed-loop check `tune` runs, on the estimated model.
fn adapt_design(
    cfg: &GraphConfig,
    check: TuningCheck,
    k: u64,
    theta: Theta,
    model: Model,
    tuning: Tuning,
    flying_radius: f64,
) -> AdaptVerdict {
    let design = gmvss::design(&model, tuning).map_err(|e| {
        (
            refusal::NO_DESIGN,
            format!("the estimate of k = {k} gives no design: {e}"),
        )
    })?;
    let radius = design.controller_pole_radius();
    if radius > flying_radius.max(1.0) + 1e-9 {
        return Err((
            refusal::LESS_STABLE,
            format!(
                "the estimate of k = {k} gives a law less stable than the one flying (pole \
                 radius {radius:.4} > {flying_radius:.4})"
            ),
        ));
    }
    let mut trial = cfg.clone();
    trial.model.a = (0..2).map(|i| vec![theta[i][0], theta[i][1]]).collect();
    trial.model.b = (0..2).map(|i| theta[i][2]).collect();
    trial.controller.gmvss.ny = tuning.ny;
    trial.controller.gmvss.lambda = tuning.lambda;
    check(&trial).map_err(|why| {
        (
            refusal::CHECK_FAILED,
            format!("the estimate of k = {k}: {why}"),
        )
    })?;
    Ok((design, model, theta))
}

/// Why the controller refuses a request (a switch, a reference, a tuning): the words the control
/// plane answers with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refused(pub String);

impl From<String> for Refused {
    fn from(why: String) -> Self {
        Refused(why)
    }
}

impl From<&str> for Refused {
    fn from(why: &str) -> Self {
        Refused(why.to_string())
    }
}

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Refused {}

/// The closed-loop check a retune must pass before it flies (the one `althold design` prints):
/// given the graph config with the new Ny and λ, `Err(reason)` if the loop does not settle.
/// Injected by the binary, which owns the in-process simulation of the whole graph.
pub type TuningCheck = fn(&GraphConfig) -> Result<(), Refused>;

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
    host.set_request_origin(req.origin);
    serve_request(host, req, request, tunes, cfg, check);
    host.set_request_origin(sample::origin::CLI);
}

/// `althold adapt`: 0 the self-tuning GMVSS's state, 1 on, 2 off.
fn adapt_request(host: &mut Host, adapt: u32) -> Result<String, Refused> {
    match (adapt, host.adaptive.is_some()) {
        (_, false) => Err(Refused::from(
            "this graph runs no estimator: start it with \
                     [controller.adaptive] estimator = true (or enabled = true, or a scheduled \
                     --at K:adapt=on): the estimator must see the flight from its first sample"
                .to_string(),
        )),
        (0, true) => Ok(host.adapt_status()),
        (1 | 2, true) => {
            let on = adapt == 1;
            host.request_adapt(on);
            Ok(format!(
                "adaptation {} from sample k = {}; {}",
                if on { "on" } else { "off" },
                host.next_k(),
                host.adapt_status()
            ))
        }
        (other, true) => Err(Refused::from(format!(
            "adapt = {other}: expected 0, 1 or 2"
        ))),
    }
}

fn serve_request(
    host: &mut Host,
    req: althold_runtime::control::ControlRequest,
    request: PendingRequest,
    tunes: &mut Vec<PendingTune>,
    cfg: &GraphConfig,
    check: TuningCheck,
) {
    let reply = |host: &Host, result: Result<String, Refused>| match result {
        Ok(msg) => host.response().with_message(true, &msg),
        Err(msg) => host.response().with_message(false, &msg.0),
    };
    let response = match ControlOp::from_u32(req.op) {
        Some(ControlOp::Switch) if req.controller == 0 => {
            let name = req.node.as_str().to_string();
            let r = host
                .external_index(&name)
                .and_then(|i| host.external_running(i).map(|()| i))
                .and_then(|i| host.request_switch_external(i))
                .map(|()| format!("switching to ext:{name} from sample k = {}", host.next_k()));
            reply(host, r)
        }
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
                Err(Refused::from(format!(
                    "unknown controller id {}",
                    req.controller
                ))),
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
                    Err(Refused::from(
                        "Ny must be >= 1 (Ny = 0 has no prediction horizon)",
                    )),
                )
            } else if !(lambda.is_finite() && lambda >= 0.0) {
                reply(
                    host,
                    Err(Refused::from(format!(
                        "lambda = {} must be >= 0",
                        althold_wire::number(lambda)
                    ))),
                )
            } else if req.ny as usize > althold_controller::model::MAX_NY {
                reply(
                    host,
                    Err(Refused::from(format!(
                        "Ny = {} exceeds the maximum {}",
                        req.ny,
                        althold_controller::model::MAX_NY
                    ))),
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
        Some(ControlOp::Adapt) => {
            let r = adapt_request(host, req.adapt);
            reply(host, r)
        }
        Some(ControlOp::Status) => {
            let why = host.fallback_reason.clone();
            reply(host, Ok(why.unwrap_or_else(|| "status".into())))
        }
        None => reply(
            host,
            Err(Refused::from(format!("unknown request op {}", req.op))),
        ),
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
                    althold_wire::number(design.tuning.lambda),
                    host.next_k()
                );
                host.set_request_origin(t.request.payload().origin);
                host.request_retune(design);
                host.set_request_origin(sample::origin::CLI);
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

/// The ports of the external controllers (only in a graph that has some).
struct ExternalPorts<'a> {
    request_tx: &'a Tx<ProposalRequest>,
    proposal_rx: &'a Rx<Proposal>,
    /// Real time: fires at the deadline of the sample being asked about.
    deadline: &'a althold_runtime::clock::DeadlineTimer,
    deadline_ns: u64,
}

/// The controller process's task: the host, its pending retunes and the ports it borrows.
struct ControllerTask<'a> {
    args: &'a NodeArgs,
    check: TuningCheck,
    host: Host,
    tunes: Vec<PendingTune>,
    /// Real time: the adaptive candidate being designed and checked off the loop.
    adapt_job: Option<JoinHandle<AdaptVerdict>>,
    meas_rx: &'a Rx<Measurement>,
    cmd_tx: &'a Tx<Command>,
    ref_tx: &'a Tx<Reference>,
    /// The self-tuning GMVSS's estimates (only in a graph that adapts).
    estimate_tx: Option<&'a Tx<Estimate>>,
    event_tx: &'a Tx<ControlEvent>,
    server: &'a ControlServer,
    ext: Option<ExternalPorts<'a>>,
    /// Measurements that arrived while an earlier one waits for proposals, in order.
    queue: std::collections::VecDeque<(althold_wire::sample::Stamp, Measurement)>,
    /// The graph time the sample being asked about arrived at (its answer leaves then too).
    asked_at: u64,
    /// Real time: its deadline (monotonic ns); an expiry seen before it is a stale one.
    deadline_at: u64,
    /// The reference in force is announced with the first measurement: only then is it certain
    /// that the recorder is subscribed (the plant starts after every process reported ready).
    announced: bool,
    reference_seq: u64,
}

impl ControllerTask<'_> {
    /// The graph time now: in lockstep, the time the measurement arrived (its stamp).
    fn now(&self, stamp: althold_wire::sample::Stamp) -> u64 {
        if self.args.lockstep {
            stamp.sent_ns
        } else {
            monotonic_ns()
        }
    }

    /// Handles the queued measurements in order until one waits for external proposals.
    fn pump(&mut self) -> Result<()> {
        while !self.host.waiting(self.args.lockstep) {
            let Some((stamp, m)) = self.queue.pop_front() else {
                break;
            };
            let now = self.now(stamp);
            self.announce(now)?;
            match self.host.begin(&m) {
                Begun::Answered(cmd) => self.send(now, &cmd)?,
                Begun::Asking(request) => {
                    let Some(ext) = &self.ext else {
                        // No ports without externals: the host never asks then.
                        if let Some(cmd) = self.host.finish() {
                            self.send(now, &cmd)?;
                        }
                        continue;
                    };
                    ext.request_tx.send(&request, now)?;
                    self.asked_at = now;
                    if self.host.waiting(self.args.lockstep) {
                        if !self.args.lockstep {
                            self.deadline_at = monotonic_ns() + ext.deadline_ns;
                            ext.deadline.arm_at(self.deadline_at)?;
                        }
                    } else if let Some(cmd) = self.host.finish() {
                        self.send(now, &cmd)?;
                    }
                }
            }
        }
        Ok(())
    }

    /// The reference in force, once, with the first measurement.
    fn announce(&mut self, now: u64) -> Result<()> {
        if !self.announced {
            self.announced = true;
            let first = Reference {
                seq: 0,
                y_r_m: self.host.reference(),
                drone_id: self.args.config.graph.drone_id,
                _reserved: 0,
            };
            self.ref_tx.send(&first, now)?;
        }
        Ok(())
    }

    /// Sends `cmd` with the events of changes that took effect with it, and the reference when
    /// it moved.
    fn send(&mut self, now: u64, cmd: &Command) -> Result<()> {
        let id = self.args.config.graph.drone_id;
        let events = self.host.take_events();
        if !events.is_empty()
            && let Some(path) = &self.args.state
            && let Err(e) = self.host.operator_state().write(path)
        {
            tracing::warn!(
                "cannot keep the operator's settings for a restart: {e:#} (a restarted \
                 controller would fly the config's)"
            );
        }
        for event in events {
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
        self.cmd_tx.send(cmd, now)?;
        if let Some(tx) = self.estimate_tx
            && let Some(e) = self.host.take_estimate()
        {
            tx.send(&e, now)?;
        }
        self.adapt_next();
        Ok(())
    }

    /// Real time: designs and checks the estimator's candidate, if it has one, off the loop
    /// (lockstep does it on the sample: [`Host::set_sync_check`]).
    fn adapt_next(&mut self) {
        if self.adapt_job.is_some() {
            return;
        }
        let Some((k, theta, model, tuning, radius)) = self.host.take_adapt_candidate() else {
            return;
        };
        let (cfg, check) = (self.args.config.clone(), self.check);
        let job = move || adapt_design(&cfg, check, k, theta, model, tuning, radius);
        self.adapt_job = Some(std::thread::spawn(job));
    }

    /// Real time: hands a finished candidate's verdict to the host.
    fn finish_adapt(&mut self) {
        if self.adapt_job.as_ref().is_some_and(|j| j.is_finished())
            && let Some(job) = self.adapt_job.take()
        {
            let result = job
                .join()
                .unwrap_or_else(|_| Err((refusal::NOT_APPLIED, "the design thread failed".into())));
            self.host.adapt_result(result);
        }
    }

    /// The sample being asked about has all it needs, or its deadline passed: answer it.
    fn finish_asked(&mut self) -> Result<()> {
        if let Some(ext) = &self.ext
            && !self.args.lockstep
        {
            ext.deadline.disarm()?;
        }
        let Some(cmd) = self.host.finish() else {
            return Ok(());
        };
        // Real time: the command leaves now (after the proposal came); lockstep: at the graph
        // time its measurement arrived.
        let now = if self.args.lockstep {
            self.asked_at
        } else {
            monotonic_ns()
        };
        self.send(now, &cmd)
    }

    fn on_proposals(&mut self) -> Result<()> {
        let Some(ext) = &self.ext else {
            return Ok(());
        };
        let host = &mut self.host;
        ext.proposal_rx.drain(|_, p| {
            host.offer(&p);
        })?;
        if self.host.asking() && !self.host.waiting(self.args.lockstep) {
            self.finish_asked()?;
        }
        Ok(())
    }

    fn on_deadline(&mut self) -> Result<()> {
        let Some(ext) = &self.ext else {
            return Ok(());
        };
        // An expiry of an earlier sample's timer (its proposal came just as it fired) must not
        // cut the wait for this one short.
        if !ext.deadline.clear()
            || !self.host.asking()
            || self.args.lockstep
            || monotonic_ns() < self.deadline_at
        {
            return Ok(());
        }
        // Proposals that came with the deadline still count.
        let host = &mut self.host;
        ext.proposal_rx.drain(|_, p| {
            host.offer(&p);
        })?;
        if self.host.waiting(false) {
            // A dead node's proposals will not come: the fallback takes over at once.
            if let Some(pid) = self.host.active_external_pid()
                && !std::path::Path::new(&format!("/proc/{pid}")).exists()
            {
                self.host.node_died(pid);
            }
        }
        self.finish_asked()
    }
}

/// What wakes the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    /// The link's measurements.
    Measurement,
    /// `althold switch|tune|ref|status|adapt`.
    Control,
    /// External controllers' proposals.
    Proposal,
    /// Real time: the external controllers' deadline for the sample asked about.
    Deadline,
    /// Time to beat.
    Beat,
}

impl Task for ControllerTask<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        if let Woke::Control = woke {
            let (host, tunes, cfg, check) = (
                &mut self.host,
                &mut self.tunes,
                &self.args.config,
                self.check,
            );
            self.server
                .drain(|request| serve(host, request, tunes, cfg, check))?;
        }
        // Retunes and designs finished in the background are taken at any wake-up.
        finish_tunes(&mut self.host, &mut self.tunes);
        self.finish_adapt();
        match woke {
            Woke::Proposal => self.on_proposals()?,
            Woke::Deadline => self.on_deadline()?,
            Woke::Measurement => {
                let queue = &mut self.queue;
                self.meas_rx.drain(|stamp, m| queue.push_back((stamp, m)))?;
            }
            Woke::Control | Woke::Beat => {}
        }
        self.pump()?;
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
        let (misses, refused) = self.host.external_figures();
        tracing::info!(
            processed = self.host.processed,
            rejected = self.host.rejected,
            switches = self.host.switches,
            external_misses = misses,
            external_refused = refused,
            "controller stopped"
        );
        Ok(Beat {
            state: state::STOPPING,
            ..self.beat()
        })
    }
}

/// A restarted controller takes over what the operator set from the state file its
/// predecessor kept; without one (or with one it cannot use) it flies the config's, and says so.
fn restore(host: &mut Host, args: &NodeArgs) {
    let Some(path) = &args.state else {
        return;
    };
    match OperatorState::read(path) {
        Ok(Some(s)) => match host.restore(&s) {
            Ok(()) => tracing::info!(
                active = %s.active, ny = s.ny, lambda = s.lambda, y_r_m = s.y_r_m,
                "restarted: restored the operator's settings from {}", path.display()
            ),
            Err(e) => tracing::warn!(
                "restarted: the state in {} cannot be restored ({e:#}): flying the config's \
                 controller, tuning and reference",
                path.display()
            ),
        },
        Ok(None) => tracing::info!(
            "restarted: no change was made before, the config's settings are in force"
        ),
        Err(e) => {
            tracing::warn!("restarted: {e:#}: flying the config's controller, tuning and reference")
        }
    }
}

pub fn run(args: &NodeArgs, check: TuningCheck) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let mut host = Host::new(cfg)?;
    if args.restarted {
        restore(&mut host, args);
        host.resume();
    }
    let p = Process::new(args, Role::Controller)?;
    let meas_rx = p.subscriber(graph::GNC_MEASUREMENT)?;
    let cmd_tx = p.publisher(graph::GNC_COMMAND)?;
    let ref_tx = p.publisher(graph::GNC_REFERENCE)?;
    let event_tx = p.publisher(graph::GNC_EVENT)?;
    let estimate_tx = if cfg.adapts() {
        Some(p.publisher(graph::GNC_ESTIMATE)?)
    } else {
        None
    };
    let server = ControlServer::new(&p.node, graph::GNC_CONTROL, id)?;
    // The external controllers' services exist only in a graph that has some.
    let has_externals = !host.externals.is_empty();
    let request_tx = has_externals
        .then(|| p.publisher(graph::GNC_EXT_REQUEST))
        .transpose()?;
    let proposal_rx = has_externals
        .then(|| p.subscriber(graph::GNC_EXT_PROPOSAL))
        .transpose()?;
    let deadline = althold_runtime::clock::DeadlineTimer::new()?;
    let mut inputs = p.inputs();
    inputs.on(meas_rx.listener()?, Woke::Measurement)?;
    inputs.on(server.listener(), Woke::Control)?;
    inputs.every_beat(Woke::Beat)?;
    let ext = match (&request_tx, &proposal_rx) {
        (Some(request_tx), Some(proposal_rx)) => {
            inputs.on(proposal_rx.listener()?, Woke::Proposal)?;
            inputs.on(&deadline, Woke::Deadline)?;
            Some(ExternalPorts {
                request_tx,
                proposal_rx,
                deadline: &deadline,
                deadline_ns: (cfg.controller.external.deadline_ms * 1e6) as u64,
            })
        }
        _ => None,
    };
    if args.lockstep {
        host.set_sync_check(check);
    }
    p.heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(controller = %cfg.controller.kind, externals = host.externals.len(), "controller ready");
    inputs.poll(&meas_rx, Woke::Measurement)?;
    if let Some(rx) = &proposal_rx {
        inputs.poll(rx, Woke::Proposal)?;
    }
    let task = ControllerTask {
        args,
        check,
        host,
        tunes: Vec::new(),
        adapt_job: None,
        meas_rx: &meas_rx,
        cmd_tx: &cmd_tx,
        ref_tx: &ref_tx,
        estimate_tx: estimate_tx.as_ref(),
        event_tx: &event_tx,
        server: &server,
        ext,
        queue: std::collections::VecDeque::with_capacity(64),
        asked_at: 0,
        deadline_at: 0,
        announced: false,
        reference_seq: 0,
    };
    p.drive(task, inputs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use althold_wire::text::NodeName;

    fn host() -> Host {
        let cfg = GraphConfig::from_toml(
            "[controller.external]\nmax_misses = 2\n[[node]]\nname = \"pd\"\n",
        )
        .unwrap();
        Host::new(&cfg).unwrap()
    }

    fn meas(k: u64, y: f64, u: f64) -> Measurement {
        Measurement {
            seq: k,
            y_m: y,
            applied_u: u,
            applied_cmd_seq: k.saturating_sub(1),
            ..Default::default()
        }
    }

    fn proposal(k: u64, u: f64) -> Proposal {
        Proposal {
            seq: k,
            u,
            pid: 42,
            drone_id: 0,
            node: NodeName::cut("pd"),
        }
    }

    /// One sample with the external controller's proposal `u` (None: it misses).
    fn step(h: &mut Host, k: u64, u: Option<f64>) -> Command {
        let m = meas(k, 0.9, h.last.u);
        match h.begin(&m) {
            Begun::Answered(c) => c,
            Begun::Asking(r) => {
                assert_eq!((r.seq, r.y_r_m), (k, 1.0));
                if let Some(u) = u {
                    assert!(h.offer(&proposal(k, u)));
                }
                assert!(!h.waiting(false) || u.is_none());
                h.finish().expect("a sample is being asked about")
            }
        }
    }

    #[test]
    fn an_external_controller_switches_in_without_a_step_and_falls_back_on_misses() {
        let mut h = host();
        for k in 0..50 {
            step(&mut h, k, Some(0.9));
        }
        let before = h.last.u;
        h.request_switch_external(h.external_index("pd").unwrap())
            .unwrap();
        let first = step(&mut h, 50, Some(0.9));
        assert_eq!(first.controller, EXTERNAL_CONTROLLER_BASE);
        assert!(
            (first.u - before).abs() < 1e-12,
            "switch-in continues from the last thrust"
        );
        let second = step(&mut h, 51, Some(0.9));
        assert!(second.u != before && second.u < 0.9, "the bias decays");
        // Out of range: clamped, flagged, counted; never applied raw.
        let c = step(&mut h, 52, Some(7.0));
        assert!(c.u <= 1.0 && c.flags & command_flags::CLAMPED != 0);
        // Not finite: refused, the fallback answers.
        let c = step(&mut h, 53, Some(f64::NAN));
        assert!(c.u.is_finite() && c.flags & command_flags::FALLBACK != 0);
        assert_eq!(h.active_controller(), Active::External(0));
        // Second miss in a row (max_misses = 2): the fallback takes over from the next sample.
        let c = step(&mut h, 54, None);
        assert_eq!(c.flags & command_flags::FALLBACK, command_flags::FALLBACK);
        assert_eq!(h.active_controller(), Active::Builtin(Kind::Gmvss));
        let events = h.take_events();
        assert!(
            events
                .iter()
                .any(|e| e.kind == event_kind::FALLBACK && e.k == 55)
        );
        assert_eq!(h.externals[0].misses, 2);
        assert_eq!(h.externals[0].refused, 2);
        let c = step(&mut h, 55, Some(0.5));
        assert_eq!(c.controller, Kind::Gmvss as u32);
        assert!(h.fallback_reason.as_deref().unwrap().contains("in a row"));
    }

    /// A reference change scheduled for a sample whose measurement is lost takes effect at the
    /// next one that arrives, not never.
    #[test]
    fn a_scheduled_change_on_a_lost_sample_is_late_not_dropped() {
        let cfg = GraphConfig::from_toml("[[schedule]]\nat = 5\naction = \"ref=1.4\"\n").unwrap();
        let mut h = Host::new(&cfg).unwrap();
        for k in [0, 1, 2, 3, 4, 6, 7] {
            let c = h.answer(&meas(k, 0.9, h.last.u));
            assert_eq!(c.y_r_m, if k < 5 { 1.0 } else { 1.4 }, "k {k}");
        }
        let events = h.take_events();
        assert!(
            events
                .iter()
                .any(|e| e.kind == event_kind::REFERENCE && e.k == 6 && e.y_r_m == 1.4),
            "{events:?}"
        );
    }

    #[test]
    fn unknown_external_names_list_the_known_ones() {
        let h = host();
        let e = h.external_index("nosuch").unwrap_err();
        assert!(e.0.contains("known are gmvss, p, ext:pd"), "{e}");
    }

    #[test]
    fn lockstep_waits_for_every_external_controller() {
        let mut h = host();
        let Begun::Asking(_) = h.begin(&meas(0, 0.0, 0.0)) else {
            panic!("a graph with an external controller asks it");
        };
        assert!(h.waiting(true), "lockstep waits for an inactive one too");
        assert!(!h.waiting(false), "real time waits only for the active one");
        assert!(!h.offer(&proposal(1, 0.0)), "a proposal for another sample");
        assert!(h.offer(&proposal(0, 0.0)));
        assert!(!h.waiting(true));
    }

    /// A controller restarted from the state of one whose adaptation had adopted a model
    /// flies a design from that model, with adaptation as it was (not the config's model).
    #[test]
    fn an_adopted_model_and_adaptation_survive_a_restart() {
        let cfg = GraphConfig::from_toml("[controller.adaptive]\nestimator = true\n").unwrap();
        let mut a = Host::new(&cfg).unwrap();
        let mut theta = theta_of(&a.model);
        theta[1][2] *= 0.7;
        theta[0][2] *= 0.7;
        let model = model_with(&a.model, &theta);
        let design = gmvss::design(&model, a.tuning).unwrap();
        a.request_adapt(true);
        a.adapt_result(Ok((design, model, theta)));
        for k in 0..5 {
            a.answer(&meas(k, 1.0, 0.0));
        }
        let state = a.operator_state();
        assert_eq!(state.adaptive, Some((true, theta)));
        let mut b = Host::new(&cfg).unwrap();
        assert_ne!(theta_of(&b.model), theta);
        b.restore(&state).unwrap();
        assert_eq!(theta_of(&b.model), theta);
        assert!(b.adaptive.as_ref().unwrap().on);
        // The same law: the design's coefficients of the adopted model, not the config's.
        let (da, db) = (a.bank.gmvss().design(), b.bank.gmvss().design());
        assert_eq!(da.r, db.r);
        assert_eq!(da.f, db.f);
        let fresh = Host::new(&cfg).unwrap();
        assert_ne!(fresh.bank.gmvss().design().r, db.r);
    }

    /// The excitation starts where it is scheduled, is recorded in every command, stops on
    /// `excite=off`, and a controller that restores the state of one that died mid-excitation
    /// continues the same signal (the state file keeps its spec and start).
    #[test]
    fn the_excitation_is_scheduled_recorded_and_survives_a_restart() {
        let cfg = GraphConfig::from_toml(
            "[controller]\nkind = \"p\"\n[graph]\nseed = 9\n[[schedule]]\nat = 10\n\
             action = \"excite=prbs:0.2:p=0.3\"\n[[schedule]]\nat = 300\naction = \"excite=off\"\n",
        )
        .unwrap();
        let mut a = Host::new(&cfg).unwrap();
        let mut e = Vec::new();
        for k in 0..400 {
            let c = a.answer(&meas(k, 1.0, 0.0));
            e.push(c.excitation);
            if k == 200 {
                // A controller restarted here from the state file.
                let mut b = Host::new(&cfg).unwrap();
                b.restore(&a.operator_state()).unwrap();
                assert_eq!(
                    b.operator_state().excite,
                    Some(("prbs:0.2:p=0.3".into(), 10))
                );
                let mut x = b.exciter.clone().unwrap();
                let mut y = a.exciter.clone().unwrap();
                for k in 201..300 {
                    assert_eq!(x.value(k), y.value(k));
                }
            }
        }
        assert!(e[..10].iter().all(|&x| x == 0.0));
        assert!(
            e[10..300].iter().all(|&x| x.abs() == 0.2),
            "{:?}",
            &e[10..20]
        );
        assert!(e[10..300].windows(2).any(|w| w[0] != w[1]), "it switches");
        assert!(e[300..].iter().all(|&x| x == 0.0));
        assert_eq!(a.operator_state().excite, None);
    }

    /// A controller that takes over a flight under excitation resumes from the law's level
    /// under it: its commands are the dead one's (no step of the excitation's size).
    #[test]
    fn a_restart_under_excitation_takes_over_without_a_step() {
        let cfg = GraphConfig::from_toml(
            "[controller]\nkind = \"p\"\n[excite]\nsignal = \"prbs:0.2:p=0.3\"\n",
        )
        .unwrap();
        let mut a = Host::new(&cfg).unwrap();
        // The drone echoes the command of 5 samples before (the loop delay), at 1 m.
        let echo = |k: u64, u: &[f64]| Measurement {
            seq: k,
            y_m: 1.0,
            applied_u: u[k as usize - 5],
            applied_cmd_seq: k - 5,
            ..Default::default()
        };
        let mut u = Vec::new();
        for k in 0..5 {
            u.push(a.answer(&meas(k, 1.0, 0.0)).u);
        }
        for k in 5..400 {
            u.push(a.answer(&echo(k, &u)).u);
        }
        let mut b = Host::new(&cfg).unwrap();
        b.restore(&a.operator_state()).unwrap();
        b.resume();
        let mut took_over = None;
        for k in 200..400u64 {
            let c = b.answer(&echo(k, &u));
            if c.flags & command_flags::NOOP == 0 {
                took_over.get_or_insert(k);
                assert!(
                    (c.u - u[k as usize]).abs() < 1e-9,
                    "k {k}: {} after the restart, {} before",
                    c.u,
                    u[k as usize]
                );
            }
        }
        assert!(
            took_over.is_some(),
            "the restarted controller never took over"
        );
    }
}
