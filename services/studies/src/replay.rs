//! `althold replay RUN`: proves what a recorded flight did by running it again.
//!
//! - **Closed loop** (a simulated-plant recording): the flight's config and seed stepped in
//!   lockstep in one process (the implementations the processes run, [`lockstep::step`]), its
//!   control-plane changes applied at the samples the recording says they took effect, and
//!   compared with the recording channel by channel, sample by sample, bit for bit. Where the
//!   real plant applied another command than the twin would have (a command that came after its
//!   period in real time, one lost on the link), the twin takes the command the plant applied,
//!   so one cause is one difference and not the rest of the flight; every difference is given
//!   with its k, channel and cause, and one no cause accounts for is counted as unexplained.
//! - **Open loop**: the recorded ground-side measurements fed, in their order, to the controller
//!   (as recorded, or with `--controller`, `--ny`, `--lambda`): without changes it must give
//!   every recorded command bit for bit (lockstep and emulator recordings alike: the controller
//!   sees only what reached it); with changes, what it would have commanded, reported next to
//!   the flight's own indexes and labelled open-loop (its commands were never flown).

use althold_config::config::{GraphConfig, ScheduledAction};
use althold_controller_node::Host;
use althold_link::task::LinkTask;
use althold_plant_sim::PlantTask;
use althold_recorder::mcap_io::Recording;
use althold_runtime::lockstep::{self, DroneSide, Ground, Stepped};
use althold_wire::graph::Role;
use althold_wire::sample::{Command, Measurement, command_flags, event_kind, supervision_kind};
use anyhow::{Result, bail};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};

/// One sample where the replay and the recording differ.
#[derive(Debug, Clone, Serialize)]
pub struct Difference {
    pub k: u64,
    pub channel: String,
    /// What differs, recorded vs replayed.
    pub what: String,
    /// Why, in words; "unexplained" when no recorded cause accounts for it.
    pub cause: String,
    pub explained: bool,
}

/// Per channel: samples compared and how many were bit-identical.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ChannelMatch {
    pub compared: u64,
    pub identical: u64,
}

/// The closed-loop comparison.
#[derive(Debug, Clone, Serialize)]
pub struct ClosedLoop {
    /// The recording's mode (realtime | lockstep).
    pub mode: String,
    pub seed: u64,
    /// Plant ticks replayed.
    pub ticks: u64,
    /// Control-plane changes (switch, retune, reference) re-applied at their recorded sample.
    pub changes: usize,
    pub channels: BTreeMap<String, ChannelMatch>,
    pub differences: Vec<Difference>,
    pub unexplained: usize,
}

/// The open-loop replay of the controller.
#[derive(Debug, Clone, Serialize)]
pub struct OpenLoop {
    /// What was replayed: "as recorded", or the changes.
    pub controller: String,
    pub measurements_fed: u64,
    /// Recorded commands with a replayed one for the same sample, and how many are identical.
    pub commands_compared: u64,
    pub bit_identical: u64,
    /// The first commands that differ (recorded vs replayed), at most 10.
    pub first_differences: Vec<Difference>,
}

/// Everything `replay` found.
#[derive(Debug, Clone, Serialize)]
pub struct Replay {
    pub run: String,
    /// None when the recording has no simulated plant (a real drone or the emulator: the twin
    /// cannot fly it) or was asked to change the controller.
    pub closed_loop: Option<ClosedLoop>,
    pub open_loop: OpenLoop,
    /// Why there is no closed-loop comparison.
    pub closed_loop_skipped: Option<String>,
}

/// What `replay --controller/--ny/--lambda` changes.
#[derive(Debug, Clone, Default)]
pub struct Changes {
    pub controller: Option<String>,
    pub ny: Option<usize>,
    pub lambda: Option<f64>,
}

impl Changes {
    pub fn any(&self) -> bool {
        self.controller.is_some() || self.ny.is_some() || self.lambda.is_some()
    }

    fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(c) = &self.controller {
            parts.push(format!("controller {c}"));
        }
        if let Some(n) = self.ny {
            parts.push(format!("Ny = {n}"));
        }
        if let Some(l) = self.lambda {
            parts.push(format!("lambda = {l}"));
        }
        parts.join(", ")
    }
}

/// The recording's control-plane changes as scheduled actions at the samples they took effect
/// (a real-time `switch` or `tune` is applied at a sample boundary and recorded with it).
fn recorded_changes(rec: &Recording, cfg: &GraphConfig) -> Result<Vec<ScheduledAction>> {
    let mut out = Vec::new();
    for (_, e) in &rec.events {
        let action = match e.kind {
            event_kind::SWITCH => {
                let name = cfg.controller_name(e.controller);
                if name.starts_with("ext:") {
                    bail!(
                        "the flight switched to the external controller {name} at k = {}: a \
                         replay runs the built-in controllers only",
                        e.k
                    );
                }
                format!("switch={name}")
            }
            event_kind::RETUNE => format!("tune=ny={},lambda={}", e.ny, e.lambda),
            event_kind::REFERENCE => format!("ref={}", e.y_r_m),
            event_kind::FALLBACK => bail!(
                "the flight fell back from an external controller at k = {}: a replay runs the \
                 built-in controllers only",
                e.k
            ),
            // A restarted controller: the twin restarts its own there (`Keeping`).
            event_kind::RESTORED | event_kind::RESTARTED => continue,
            event_kind::ADAPT_ON => "adapt=on".to_string(),
            event_kind::ADAPT_OFF => "adapt=off".to_string(),
            // The twin's own estimator makes these from the same samples (lockstep: at the
            // same k; a real-time flight's swap lands where its design thread finished).
            event_kind::ADAPTED | event_kind::ADAPT_REFUSED => continue,
            other => bail!("unknown control event kind {other} at k = {}", e.k),
        };
        out.push(ScheduledAction { at: e.k, action });
    }
    Ok(out)
}

/// A real-time flight's adaptations as its twin applies them ([`Host::follow_adaptations`]):
/// (k, a22, b21) of each `adapted` event, from the first estimate recorded at or after it
/// (its `flown_*` are the model adopted). None for a lockstep flight, whose twin decides the
/// same swaps at the same k itself.
fn recorded_adaptations(rec: &Recording) -> Option<Vec<(u64, f64, f64)>> {
    if rec.meta.get("mode").map(String::as_str) == Some("lockstep") {
        return None;
    }
    let script: Vec<(u64, f64, f64)> = rec
        .events
        .iter()
        .filter(|(_, e)| e.kind == event_kind::ADAPTED)
        .filter_map(|(_, e)| {
            rec.estimates
                .iter()
                .find(|(_, x)| x.k >= e.k)
                .map(|(_, x)| (e.k, x.flown_a22, x.flown_b21))
        })
        .collect();
    (!script.is_empty()).then_some(script)
}

/// The flight's config with its changes as the schedule (the config's own schedule is among
/// them: every scheduled action that took effect was recorded as an event).
fn twin_config(rec: &Recording) -> Result<(GraphConfig, usize)> {
    let mut cfg = rec.config()?;
    if cfg.external_controllers().next().is_some() && !rec.proposals.is_empty() {
        // Proposals are recorded only from external nodes; if one was active its commands came
        // from a program the replay cannot run. Inactive ones never drive a command.
        let active_ext = rec
            .gnc_commands
            .iter()
            .any(|(_, c)| c.controller >= althold_wire::sample::EXTERNAL_CONTROLLER_BASE);
        if active_ext {
            bail!(
                "the flight was flown by an external controller: a replay runs the built-ins only"
            );
        }
    }
    cfg.node.clear();
    // The operator's changes as they took effect (recorded events), and the scheduled
    // excitation, which comes only from the config (every command carries it, no event records
    // it) and so is the flight's exactly. The drone's changes are the plant's events where the
    // recording has them (`plant set` too, at the tick they took effect), else the config's
    // (a recording older than the plant's event channel).
    use althold_config::config::Action;
    let plant_recorded = !rec.plant_events.is_empty();
    let from_config: Vec<_> = cfg
        .schedule
        .iter()
        .filter(|a| match Action::parse(&a.action) {
            Ok(Action::Excite(_)) => true,
            Ok(Action::Plant(_)) => !plant_recorded,
            _ => false,
        })
        .cloned()
        .collect();
    cfg.schedule = recorded_changes(rec, &cfg)?;
    let n = cfg.schedule.len();
    cfg.schedule.extend(from_config);
    cfg.schedule.extend(rec.plant_events.iter().map(|(_, e)| {
        let change = althold_wire::control::PlantChange {
            gain: Some(e.gain),
            mass: Some(e.mass),
            extra_delay: Some(e.extra_delay),
        };
        ScheduledAction {
            at: e.k,
            action: format!("plant={}", change.text()),
        }
    }));
    Ok((cfg, n))
}

/// Supervision facts near sample `k` (a death, restart or hang in the `before` samples before
/// it), as a cause.
fn restart_near(rec: &Recording, k: u64, before: u64) -> Option<String> {
    restart_around(rec, k, before, 0)
}

/// Supervision facts from `before` samples before `k` to `after` samples after it: a sample in
/// flight when a process died is lost with it.
fn restart_around(rec: &Recording, k: u64, before: u64, after: u64) -> Option<String> {
    let ts_ns = rec.config().map(|c| c.model.ts_ns()).unwrap_or(65_000_000);
    let t_of = |kk: u64| {
        rec.drone_measurements
            .iter()
            .find(|(_, m)| m.seq >= kk)
            .map(|(_, m)| m.time_ns)
    };
    let from = t_of(k.saturating_sub(before))?;
    let to = t_of(k + after).unwrap_or(u64::MAX);
    rec.supervision
        .iter()
        .find(|(_, e)| {
            matches!(
                e.kind,
                supervision_kind::DIED | supervision_kind::RESTARTED | supervision_kind::HUNG
            ) && e.time_ns + ts_ns >= from
                && e.time_ns <= to
        })
        .map(|(_, e)| {
            format!(
                "the {} process {} (supervision, pid {})",
                Role::from_u32(e.role).map_or("unknown", Role::name),
                supervision_kind::name(e.kind),
                e.pid
            )
        })
}

/// A sample `k` of a channel that `role` publishes, delivered in the replay but not recorded:
/// explained when that process died or was restarted at or before `k` and had not published
/// on the channel again by `k` (it was down, or resynchronising: how long that takes depends
/// on the machine, so no fixed window after the restart says it).
fn producer_down(rec: &Recording, role: Role, recorded: &[u64], k: u64) -> Option<String> {
    let ts_ns = rec.config().map(|c| c.model.ts_ns()).unwrap_or(65_000_000);
    rec.supervision
        .iter()
        .filter(|(_, e)| {
            e.role == role as u32
                && matches!(
                    e.kind,
                    supervision_kind::DIED | supervision_kind::RESTARTED | supervision_kind::HUNG
                )
        })
        .find_map(|(_, e)| {
            // The sample the plant stood at when it happened.
            let at = rec
                .drone_measurements
                .iter()
                .find(|(_, m)| m.time_ns + ts_ns >= e.time_ns)
                .map(|(_, m)| m.seq)?;
            let back = recorded.iter().copied().filter(|&s| s > at).min();
            (at <= k && back.is_none_or(|b| b > k)).then(|| {
                format!(
                    "the {} process {} at k = {at} (supervision, pid {}) and published again only at {}",
                    role.name(),
                    supervision_kind::name(e.kind),
                    e.pid,
                    back.map_or("the end".into(), |b| format!("k = {b}"))
                )
            })
        })
}

/// The recording's link changes (`link set` while it flew): (first tick they act on, direction,
/// spec), in order. The specs each direction started with are not changes.
fn link_changes(
    rec: &Recording,
    cfg: &GraphConfig,
) -> Result<Vec<(u64, u32, althold_wire::spec::Spec)>> {
    use althold_wire::sample::direction;
    use althold_wire::spec::Spec;
    let mut in_force = [cfg.link.uplink_spec()?, cfg.link.downlink_spec()?];
    let mut out = Vec::new();
    for (_, e) in &rec.link_events {
        let spec = Spec::parse(e.spec.as_str()).map_err(|err| {
            anyhow::anyhow!("a recorded link spec {:?}: {err:?}", e.spec.as_str())
        })?;
        let slot = match e.direction {
            direction::UPLINK => 0,
            direction::DOWNLINK => 1,
            _ => continue,
        };
        if !althold_wire::sample::link_cause::is_change(e.cause) {
            // A link's first announcement, or a restarted one's (`link_restarts`).
            in_force[slot] = spec;
            continue;
        }
        if spec == in_force[slot] {
            continue;
        }
        in_force[slot] = spec.clone();
        let k = rec
            .drone_measurements
            .iter()
            .filter(|(_, m)| m.time_ns >= e.time_ns)
            .map(|(_, m)| m.seq)
            .min()
            .unwrap_or(u64::MAX);
        out.push((k, e.direction, spec));
    }
    Ok(out)
}

/// Whether every delay the flight's link had is a whole number of periods with no jitter, rate
/// or reordering: only then do real time and lockstep release every sample at the same tick
/// (lockstep acts in whole periods: a sample is released at the first tick at or after its
/// time, and real time applies a command from the period it arrives in).
fn whole_periods(rec: &Recording, cfg: &GraphConfig) -> bool {
    let ts = cfg.model.ts_ns();
    let whole = |s: &althold_wire::spec::Spec| {
        s.jitter_ns == 0 && s.delay_ns.is_multiple_of(ts) && s.rate_pps == 0.0 && s.reorder == 0.0
    };
    let base = [cfg.link.uplink_spec(), cfg.link.downlink_spec()];
    base.iter().all(|s| s.as_ref().is_ok_and(whole))
        && link_changes(rec, cfg).is_ok_and(|c| c.iter().all(|(_, _, s)| whole(s)))
}

/// The recorded plant's failsafe transitions: (k, mode code: 0 normal, 1 hold, 2 hover, 3 land).
fn recorded_failsafe(rec: &Recording) -> Vec<(u64, u32)> {
    let mut out: Vec<(u64, u32)> = rec
        .supervision
        .iter()
        .filter(|(_, e)| e.role == Role::Plant as u32)
        .filter_map(|(_, e)| {
            let mode = match e.kind {
                supervision_kind::FAILSAFE_RESUME => 0,
                supervision_kind::FAILSAFE_HOLD => 1,
                supervision_kind::FAILSAFE_HOVER => 2,
                supervision_kind::FAILSAFE_LAND => 3,
                _ => return None,
            };
            Some((e.k, mode))
        })
        .collect();
    out.sort_by_key(|(k, _)| *k);
    out
}

/// How long after its stamp a command may become visible to the plant and still be read as a late
/// publish, not as a command the plant ignored: a few of a loaded machine's scheduler slices.
const LATE_PUBLISH_NS: u64 = 10_000_000;

/// The twin's drone side: the plant, following the command the recorded plant applied.
struct Following<'r> {
    plant: PlantTask,
    rec: &'r Recording,
    /// Recorded y(k) by k.
    recorded: &'r HashMap<u64, Measurement>,
    /// Recorded commands delivered to the plant by seq: (release time, command).
    delivered: &'r HashMap<u64, (u64, Command)>,
    loop_delay: u64,
    /// The link acts in whole periods (see [`whole_periods`]).
    whole_periods: bool,
    /// Ticks at which a recorded link change took effect.
    link_changed_at: Vec<u64>,
    /// The recorded plant's failsafe transitions (k, mode code), in order: the twin flies the
    /// flight's failsafe (its own commands come at other times in a restart or a cut).
    failsafe: Vec<(u64, u32)>,
    differences: Vec<Difference>,
    /// Commands the twin delivered to the plant (drone/command), in order.
    to_plant: Vec<Command>,
    /// When tick 0 was due on the flight's clock, and the period: tick k is due at
    /// t0 + k·Ts. The recording has when each tick ran; none runs before it is due, so t0 is
    /// the earliest of time(k) − k·Ts.
    t0_ns: u64,
    ts_ns: u64,
}

impl Following<'_> {
    /// When tick `k` was due on the flight's clock.
    fn due_ns(&self, k: u64) -> u64 {
        self.t0_ns + k * self.ts_ns
    }

    /// Why the recorded plant applied command `applied` at tick `k` where the twin holds `twin`.
    fn cause(&self, k: u64, applied: u64, twin: u64, tick_ns: u64) -> (String, bool) {
        let no = althold_wire::sample::NO_COMMAND;
        if let Some(why) = restart_near(self.rec, k, self.loop_delay + 4) {
            return (format!("{why} shortly before"), true);
        }
        if let Some(at) = self
            .link_changed_at
            .iter()
            .find(|&&at| at <= k && k <= at + self.loop_delay + 1)
        {
            return (
                format!("the link changed at tick {at} (`link set`) between two samples"),
                true,
            );
        }
        if !self.whole_periods {
            return (
                "link timing (jitter, a rate, reordering or a delay off the period grid): real \
                 time applies a command in the period it arrives, lockstep at the next tick"
                    .to_string(),
                true,
            );
        }
        if twin != no && (applied == no || applied < twin) {
            return match self.delivered.get(&twin) {
                Some((at, _)) if *at >= tick_ns => (
                    format!(
                        "late command: u({twin}) reached the plant {:.1} ms after tick {k} was \
                         due (lockstep applies it at tick {k})",
                        (*at - tick_ns) as f64 / 1e6
                    ),
                    true,
                ),
                // The link stamps a command with its release time, then publishes it: a link
                // preempted in between (a loaded machine) publishes after its stamp, and a
                // plant that ran its tick meanwhile applies the command at the next one.
                Some((at, _))
                    if tick_ns - at <= LATE_PUBLISH_NS
                        && self
                            .recorded
                            .get(&(k + 1))
                            .is_some_and(|m| m.applied_cmd_seq == twin) =>
                {
                    (
                        format!(
                            "late publish: u({twin}) was stamped {:.1} ms before tick {k} but \
                             published after the plant ran it (applied at tick {})",
                            (tick_ns - at) as f64 / 1e6,
                            k + 1
                        ),
                        true,
                    )
                }
                Some((at, _)) => (
                    format!(
                        "u({twin}) reached the plant {:.1} ms before tick {k} and was not applied",
                        (tick_ns - at) as f64 / 1e6
                    ),
                    false,
                ),
                None => (
                    format!("u({twin}) never reached the plant (lost on the uplink)"),
                    self.rec.drone_commands.iter().all(|(_, c)| c.seq != twin),
                ),
            };
        }
        // The plant's tick ran late (a starved process, the start of a loaded flight): by then
        // a newer command had arrived, after the tick was due, and real time applies what has
        // arrived when the tick runs. A plant more than a period late takes its missed ticks
        // back to back, each with the newest command that had arrived: the recording shows it,
        // as the tick before this one taken after the command arrived.
        let due = self.due_ns(k);
        if let Some((at, _)) = self.delivered.get(&applied)
            && applied != no
            && *at >= due
            && (*at >= tick_ns
                || k.checked_sub(1)
                    .and_then(|before| self.recorded.get(&before))
                    .is_some_and(|m| m.time_ns >= *at))
        {
            return (
                format!(
                    "late tick: the plant ran tick {k} {:.1} ms after it was due, after u({applied}) \
                     arrived ({:.1} ms after the tick was due; the twin applies u({twin}), due then)",
                    tick_ns.saturating_sub(due) as f64 / 1e6,
                    (*at - due) as f64 / 1e6
                ),
                true,
            );
        }
        (
            format!("the plant applied u({applied}), newer than the twin's u({twin})"),
            false,
        )
    }
}

impl DroneSide for Following<'_> {
    fn on_command(&mut self, sent_ns: u64, c: &Command, next_tick_ns: u64) {
        self.to_plant.push(*c);
        self.plant.on_command(sent_ns, c, next_tick_ns);
    }

    fn tick(&mut self, k: u64, t_ns: u64, failsafe: &mut dyn FnMut(u32)) -> Measurement {
        if !self.failsafe.is_empty() {
            let i = self.failsafe.partition_point(|(at, _)| *at <= k);
            self.plant
                .force_failsafe(i.checked_sub(1).map_or(0, |i| self.failsafe[i].1));
        }
        let Some(r) = self.recorded.get(&k).copied() else {
            return self.plant.tick(k, t_ns, failsafe);
        };
        // The tick's command: the recorded echo says which one drove x(k).
        let before = self.plant.clone();
        let m = self.plant.tick(k, t_ns, failsafe);
        if m.applied_cmd_seq == r.applied_cmd_seq && m.applied_u.to_bits() == r.applied_u.to_bits()
        {
            return m;
        }
        let (cause, explained) = self.cause(k, r.applied_cmd_seq, m.applied_cmd_seq, r.time_ns);
        self.differences.push(Difference {
            k,
            channel: "drone/measurement".into(),
            what: format!(
                "command applied: recorded {} = {}, replayed {} = {}",
                command_name(r.applied_cmd_seq),
                r.applied_u,
                command_name(m.applied_cmd_seq),
                m.applied_u
            ),
            cause,
            explained,
        });
        // Take the tick again with the command the recorded plant applied; a newer one the twin
        // already holds applies from the next period, as it did in the flight.
        self.plant = before;
        let held = self.plant.force_hold(r.applied_cmd_seq, r.applied_u);
        if !self.failsafe.is_empty() {
            let i = self.failsafe.partition_point(|(at, _)| *at <= k);
            self.plant
                .force_failsafe(i.checked_sub(1).map_or(0, |i| self.failsafe[i].1));
        }
        let m = self.plant.tick(k, t_ns, failsafe);
        let no = althold_wire::sample::NO_COMMAND;
        if held.1 != no && (r.applied_cmd_seq == no || held.1 > r.applied_cmd_seq) {
            self.plant.force_hold(held.1, held.0);
        }
        m
    }
}

/// The twin's ground side: the controller, keeping what reached it, and restarted where the
/// flight's was (a fresh controller that takes over the state the recorded event names, as the
/// flight's took it over from its state file, and resynchronises on the same measurements).
struct Keeping<'c> {
    host: Host,
    received: Vec<Measurement>,
    cfg: &'c GraphConfig,
    /// The flight's controller restarts, in order: (first sample the new one saw, its event).
    restarts: std::collections::VecDeque<althold_wire::sample::ControlEvent>,
    /// A real-time flight's adaptations, for a restarted twin controller too.
    adaptations: Option<Vec<(u64, f64, f64)>>,
}

impl Keeping<'_> {
    fn restart(&mut self, e: &althold_wire::sample::ControlEvent) -> Result<()> {
        let mut host = Host::new(self.cfg)?;
        host.set_sync_check(crate::sim::tuning_check);
        if let Some(script) = &self.adaptations {
            host.follow_adaptations(script.iter().copied().filter(|a| a.0 >= e.k).collect());
        }
        if e.kind == event_kind::RESTORED {
            host.restore(&althold_controller_node::OperatorState {
                drone_id: e.drone_id,
                active: self.cfg.controller_name(e.controller),
                ny: e.ny as usize,
                lambda: e.lambda,
                y_r_m: e.y_r_m,
                switches: 0,
                retunes: 0,
                fallbacks: 0,
                schedule_through_k: None,
                // The dead controller's excitation, as its state file held it: the twin's
                // controller followed the same schedule up to here.
                excite: self.host.operator_state().excite,
                // And its adaptation: on or off, the model its design was made from.
                adaptive: self.host.operator_state().adaptive,
            })?;
        }
        host.skip_schedule_before(e.k);
        host.resume();
        self.host = host;
        Ok(())
    }
}

impl Ground for Keeping<'_> {
    fn answer(&mut self, m: &Measurement) -> Command {
        while let Some(e) = self.restarts.front().copied().filter(|e| e.k <= m.seq) {
            self.restarts.pop_front();
            if let Err(err) = self.restart(&e) {
                // Checked before the replay starts (`check_restarts`): not reached.
                tracing::warn!(
                    "the twin's controller cannot restart at k = {}: {err:#}",
                    e.k
                );
            }
        }
        self.received.push(*m);
        self.host.answer(m)
    }
}

/// The recording's controller restarts, each checked (the state it restored must be one the
/// twin can restore too).
fn controller_restarts(
    rec: &Recording,
    cfg: &GraphConfig,
) -> Result<std::collections::VecDeque<althold_wire::sample::ControlEvent>> {
    let mut out: Vec<_> = rec
        .events
        .iter()
        .map(|(_, e)| *e)
        .filter(|e| matches!(e.kind, event_kind::RESTORED | event_kind::RESTARTED))
        .collect();
    out.sort_by_key(|e| e.k);
    for e in &out {
        let name = cfg.controller_name(e.controller);
        if name.starts_with("ext:") {
            bail!(
                "the flight's controller restarted into the external controller {name} at k = {}: \
                 a replay runs the built-in controllers only",
                e.k
            );
        }
    }
    Ok(out.into())
}

/// The ticks at which the flight's link restarted, with the specs the new one flew: a link
/// announces its specs with the first measurement it takes in, so a second announcement that
/// is not a change is a restart, at the newest measurement published by then.
fn link_restarts(rec: &Recording) -> Result<Vec<(u64, u32, althold_wire::spec::Spec)>> {
    use althold_wire::sample::link_cause;
    let mut seen = std::collections::HashSet::new();
    let mut out = Vec::new();
    for (_, e) in &rec.link_events {
        if link_cause::is_change(e.cause) {
            continue;
        }
        if seen.insert(e.direction) {
            continue;
        }
        let spec = althold_wire::spec::Spec::parse(e.spec.as_str()).map_err(|err| {
            anyhow::anyhow!("a recorded link spec {:?}: {err:?}", e.spec.as_str())
        })?;
        // The new link announced with its first measurement, before it forwarded it: the first
        // one it forwarded (published at or after the announcement) is that one, unless its
        // loss model dropped it; then the newest published by the announcement is the guess.
        let first_forwarded = rec
            .gnc_measurements
            .iter()
            .filter(|(t, _)| *t >= e.time_ns)
            .map(|(_, m)| m.seq)
            .min();
        let published_by_then = rec
            .drone_measurements
            .iter()
            .filter(|(_, m)| m.time_ns <= e.time_ns)
            .map(|(_, m)| m.seq)
            .max()
            .unwrap_or(0);
        let k = first_forwarded.map_or(published_by_then, |f| f.min(published_by_then));
        out.push((k, e.direction, spec));
    }
    Ok(out)
}

/// `u(k)`, or "no command" before the first.
fn command_name(seq: u64) -> String {
    if seq == althold_wire::sample::NO_COMMAND {
        "no command".into()
    } else {
        format!("u({seq})")
    }
}

fn same_measurement(a: &Measurement, b: &Measurement) -> bool {
    a.seq == b.seq
        && a.y_m.to_bits() == b.y_m.to_bits()
        && a.y_true_m.to_bits() == b.y_true_m.to_bits()
        // A recording made before the velocity was published has none (NaN).
        && (a.vz_m_s.to_bits() == b.vz_m_s.to_bits() || a.vz_m_s.is_nan() || b.vz_m_s.is_nan())
        && a.applied_u.to_bits() == b.applied_u.to_bits()
        && a.applied_cmd_seq == b.applied_cmd_seq
        && a.flags == b.flags
}

fn same_command(a: &Command, b: &Command) -> bool {
    a.seq == b.seq
        && a.u.to_bits() == b.u.to_bits()
        && a.du.to_bits() == b.du.to_bits()
        && a.y_r_m.to_bits() == b.y_r_m.to_bits()
        && a.excitation.to_bits() == b.excitation.to_bits()
        && a.flags == b.flags
        && a.controller == b.controller
}

/// drone/measurement: y(k) of every recorded tick against the twin's.
fn compare_measurements(
    rec: &Recording,
    recorded: &HashMap<u64, Measurement>,
    measurements: &[Measurement],
    last: u64,
    ch: &mut ChannelMatch,
    differences: &mut Vec<Difference>,
) {
    for m in measurements.iter().filter(|m| m.seq <= last) {
        match recorded.get(&m.seq) {
            Some(r) => {
                ch.compared += 1;
                if same_measurement(r, m) {
                    ch.identical += 1;
                } else if r.applied_cmd_seq == m.applied_cmd_seq {
                    let why = restart_near(rec, m.seq, 4);
                    differences.push(Difference {
                        k: m.seq,
                        channel: "drone/measurement".into(),
                        what: format!("y: recorded {}, replayed {}", r.y_m, m.y_m),
                        explained: why.is_some(),
                        cause: why.unwrap_or_else(|| "unexplained".into()),
                    });
                }
            }
            None => {
                let why = restart_near(rec, m.seq, 2);
                differences.push(Difference {
                    k: m.seq,
                    channel: "drone/measurement".into(),
                    what: "not in the recording".into(),
                    explained: why.is_some(),
                    cause: why.map_or_else(
                        || "unexplained: the plant published no sample k".into(),
                        |w| format!("no plant ran: {w}"),
                    ),
                });
            }
        }
    }
}

/// gnc/measurement or drone/command: what a side received, in order, against the twin's
/// (`last`: the last plant tick; `loop_delay`: in flight when the flight stopped).
fn compare_sequence(
    rec: &Recording,
    name: &str,
    recorded_seqs: &[u64],
    replayed_seqs: &[u64],
    (last, loop_delay): (u64, u64),
    ch: &mut ChannelMatch,
    differences: &mut Vec<Difference>,
) {
    let replayed_set: std::collections::HashSet<u64> = replayed_seqs.iter().copied().collect();
    let recorded_set: std::collections::HashSet<u64> = recorded_seqs.iter().copied().collect();
    for s in recorded_seqs {
        ch.compared += 1;
        if replayed_set.contains(s) {
            ch.identical += 1;
        } else if *s <= last {
            let why = restart_around(rec, *s, 8, loop_delay + 2);
            differences.push(Difference {
                k: *s,
                channel: name.into(),
                what: "in the recording, not delivered in the replay".into(),
                explained: why.is_some(),
                cause: why.unwrap_or_else(|| "unexplained".into()),
            });
        }
    }
    // The flight's last samples still in flight when it stopped are not a difference.
    let in_flight = last.saturating_sub(loop_delay);
    for s in replayed_seqs
        .iter()
        .filter(|s| !recorded_set.contains(s) && **s < in_flight)
    {
        // In flight in a process that died: its own death explains it; so does the link (it
        // publishes both) not yet resynchronised after a restart.
        let why = restart_around(rec, *s, 8, loop_delay + 2)
            .or_else(|| producer_down(rec, Role::Link, recorded_seqs, *s));
        differences.push(Difference {
            k: *s,
            channel: name.into(),
            what: "delivered in the replay, not in the recording".into(),
            explained: why.is_some(),
            cause: why.unwrap_or_else(|| "unexplained".into()),
        });
    }
}

/// gnc/command: each command the controller sent, by sample, against the twin's.
fn compare_commands(
    rec: &Recording,
    commands: &[Command],
    ch: &mut ChannelMatch,
    differences: &mut Vec<Difference>,
) {
    let twin_cmds: HashMap<u64, Command> = commands.iter().map(|c| (c.seq, *c)).collect();
    for (_, c) in &rec.gnc_commands {
        if c.flags & command_flags::NOOP != 0 {
            continue;
        }
        ch.compared += 1;
        match twin_cmds.get(&c.seq) {
            Some(t) if same_command(c, t) => ch.identical += 1,
            other => {
                let why = restart_near(rec, c.seq, 40);
                differences.push(Difference {
                    k: c.seq,
                    channel: "gnc/command".into(),
                    what: match other {
                        Some(t) => format!("u: recorded {}, replayed {}", c.u, t.u),
                        None => format!("u = {}: the replay sent no command for k", c.u),
                    },
                    explained: why.is_some(),
                    cause: why.map_or_else(
                        || "unexplained".into(),
                        |w| format!("{w}: its state was rebuilt"),
                    ),
                });
            }
        }
    }
}

impl<'a> Keeping<'a> {
    /// The controller of the flight's config, following its recorded adaptations and restarts.
    fn new(rec: &Recording, cfg: &'a GraphConfig) -> Result<Self> {
        let mut host = Host::new(cfg)?;
        host.set_sync_check(crate::sim::tuning_check);
        let adaptations = recorded_adaptations(rec);
        if let Some(script) = &adaptations {
            host.follow_adaptations(script.clone());
        }
        Ok(Keeping {
            host,
            adaptations,
            received: Vec::new(),
            cfg,
            restarts: controller_restarts(rec, cfg)?,
        })
    }
}

impl<'r> Following<'r> {
    /// The drone side of the twin: the flight's plant, applying what the recording says the
    /// real plant applied (`recorded` y(k), `delivered` commands), with the link's changes.
    fn new(
        rec: &'r Recording,
        cfg: &GraphConfig,
        recorded: &'r HashMap<u64, Measurement>,
        delivered: &'r HashMap<u64, (u64, Command)>,
        link_changed_at: Vec<u64>,
    ) -> Result<Self> {
        let ts_ns = cfg.model.ts_ns();
        let t0_ns = recorded
            .iter()
            .map(|(k, m)| i128::from(m.time_ns) - i128::from(k * ts_ns))
            .min()
            .map_or(0, |t0| t0.clamp(0, i128::from(u64::MAX)) as u64);
        Ok(Following {
            plant: PlantTask::new(cfg)?,
            rec,
            recorded,
            delivered,
            loop_delay: cfg.link.loop_delay_samples(cfg.model.ts_ns()),
            whole_periods: whole_periods(rec, cfg),
            link_changed_at,
            failsafe: recorded_failsafe(rec),
            differences: Vec::new(),
            to_plant: Vec::new(),
            t0_ns,
            ts_ns,
        })
    }
}

/// The closed-loop twin of a simulated-plant recording, compared with it.
pub fn closed_loop(rec: &Recording) -> Result<ClosedLoop> {
    let (cfg, changes) = twin_config(rec)?;
    let ts = cfg.model.ts_ns();
    // y(k) as recorded, and each command as the plant received it (when, what).
    let recorded: HashMap<u64, Measurement> = rec
        .drone_measurements
        .iter()
        .map(|(_, m)| (m.seq, *m))
        .collect();
    let delivered: HashMap<u64, (u64, Command)> = rec
        .drone_commands
        .iter()
        .map(|(t, c)| (c.seq, (*t, *c)))
        .collect();
    let Some(last) = recorded.keys().max().copied() else {
        bail!("the recording holds no plant sample");
    };
    let changes_of_link = link_changes(rec, &cfg)?;
    let link_changed_at = changes_of_link.iter().map(|c| c.0).collect();
    let mut drone = Following::new(rec, &cfg, &recorded, &delivered, link_changed_at)?;
    let mut link = LinkTask::new(&cfg)?;
    let restarts_of_link = link_restarts(rec)?;
    let mut ground = Keeping::new(rec, &cfg)?;
    let (mut measurements, mut commands) = (Vec::new(), Vec::new());
    let mut answers = Vec::with_capacity(4);
    // On past the last plant tick for one loop delay: in real time the link and the controller
    // stop after the plant, so what was in flight at its last tick still arrived.
    for k in 0..=last + drone.loop_delay {
        // A restarted link: what was in flight died with the old one, and the new one's random
        // streams start again from the seed.
        let restarted: Vec<_> = restarts_of_link.iter().filter(|c| c.0 == k).collect();
        if !restarted.is_empty() {
            let (up, down) = (link.up.spec().clone(), link.down.spec().clone());
            link = LinkTask::new(&cfg)?;
            link.up.set_spec(up, k * ts);
            link.down.set_spec(down, k * ts);
            for (_, dir, spec) in restarted {
                if *dir == althold_wire::sample::direction::UPLINK {
                    link.up.set_spec(spec.clone(), k * ts);
                } else {
                    link.down.set_spec(spec.clone(), k * ts);
                }
            }
        }
        for (_, dir, spec) in changes_of_link.iter().filter(|c| c.0 == k) {
            if *dir == althold_wire::sample::direction::UPLINK {
                link.up.set_spec(spec.clone(), k * ts);
            } else {
                link.down.set_spec(spec.clone(), k * ts);
            }
        }
        lockstep::step(
            k,
            ts,
            &mut drone,
            &mut link,
            &mut ground,
            &mut answers,
            &mut |s| match s {
                Stepped::Measurement(m) => measurements.push(m),
                Stepped::Command(c) => commands.push(c),
            },
        );
    }
    let mut differences = std::mem::take(&mut drone.differences);
    let mut channels: BTreeMap<String, ChannelMatch> = BTreeMap::new();

    compare_measurements(
        rec,
        &recorded,
        &measurements,
        last,
        channels.entry("drone/measurement".into()).or_default(),
        &mut differences,
    );
    // gnc/measurement and drone/command: what each side received, in order.
    let sequences: [(&str, Vec<u64>, Vec<u64>); 2] = [
        (
            "gnc/measurement",
            rec.gnc_measurements.iter().map(|(_, m)| m.seq).collect(),
            ground.received.iter().map(|m| m.seq).collect(),
        ),
        (
            "drone/command",
            rec.drone_commands.iter().map(|(_, c)| c.seq).collect(),
            drone.to_plant.iter().map(|c| c.seq).collect(),
        ),
    ];
    for (name, recorded_seqs, replayed_seqs) in sequences {
        compare_sequence(
            rec,
            name,
            &recorded_seqs,
            &replayed_seqs,
            (last, drone.loop_delay),
            channels.entry(name.into()).or_default(),
            &mut differences,
        );
    }
    compare_commands(
        rec,
        &commands,
        channels.entry("gnc/command".into()).or_default(),
        &mut differences,
    );
    differences.sort_by_key(|d| (d.k, d.channel.clone()));
    let unexplained = differences.iter().filter(|d| !d.explained).count();
    let meta = |key: &str| rec.meta.get(key).cloned().unwrap_or_default();
    Ok(ClosedLoop {
        mode: meta("mode"),
        seed: cfg.graph.seed,
        ticks: last + 1,
        changes,
        channels,
        differences,
        unexplained,
    })
}

/// The recorded ground-side measurements fed to the controller of `cfg`, open loop: the
/// commands it answers them with (NOOPs included), in order.
///
/// `restarts`: restart the controller where the flight's restarted (as recorded); not with
/// changes, whose controller flies throughout.
fn refeed(rec: &Recording, cfg: &GraphConfig, restarts: bool) -> Result<Vec<Command>> {
    let mut host = Host::new(cfg)?;
    host.set_sync_check(crate::sim::tuning_check);
    let adaptations = recorded_adaptations(rec);
    if let Some(script) = &adaptations {
        host.follow_adaptations(script.clone());
    }
    let mut ground = Keeping {
        host,
        adaptations,
        received: Vec::new(),
        cfg,
        restarts: if restarts {
            controller_restarts(rec, cfg)?
        } else {
            Default::default()
        },
    };
    Ok(rec
        .gnc_measurements
        .iter()
        .map(|(_, m)| ground.answer(m))
        .collect())
}

/// The open-loop replay: as recorded (every command must come back bit for bit) or with
/// `changes`. Returns the replay and, with changes, the recording as the replayed controller
/// would have commanded it (for its indexes; y stays the recorded flight's).
pub fn open_loop(rec: &Recording, changes: &Changes) -> Result<(OpenLoop, Option<Recording>)> {
    let (mut cfg, _) = twin_config(rec)?;
    if let Some(c) = &changes.controller {
        cfg.controller.kind = c.clone();
    }
    if let Some(n) = changes.ny {
        cfg.controller.gmvss.ny = n;
    }
    if let Some(l) = changes.lambda {
        cfg.controller.gmvss.lambda = l;
    }
    if changes.any() {
        // The flight's switches and retunes would undo the change: only reference moves stay.
        cfg.schedule.retain(|a| a.action.starts_with("ref="));
        cfg.validate()?;
    }
    let replayed = refeed(rec, &cfg, !changes.any())?;
    let sent: Vec<Command> = replayed
        .iter()
        .copied()
        .filter(|c| c.flags & command_flags::NOOP == 0)
        .collect();
    let by_seq: HashMap<u64, Command> = sent.iter().map(|c| (c.seq, *c)).collect();
    let (mut compared, mut identical, mut first) = (0, 0, Vec::new());
    for (_, c) in rec
        .gnc_commands
        .iter()
        .filter(|(_, c)| c.flags & command_flags::NOOP == 0)
    {
        let Some(r) = by_seq.get(&c.seq) else {
            continue;
        };
        compared += 1;
        if same_command(c, r) {
            identical += 1;
        } else if first.len() < 10 {
            first.push(Difference {
                k: c.seq,
                channel: "gnc/command".into(),
                what: format!("u: recorded {}, replayed {}", c.u, r.u),
                explained: changes.any(),
                cause: if changes.any() {
                    format!("open loop with {}", changes.describe())
                } else {
                    restart_near(rec, c.seq, 40).unwrap_or_else(|| "unexplained".into())
                },
            });
        }
    }
    let what = OpenLoop {
        controller: if changes.any() {
            format!(
                "{}{}, the flight's switches and retunes left out",
                if changes.controller.is_none() {
                    format!("{}, ", cfg.controller.kind)
                } else {
                    String::new()
                },
                changes.describe()
            )
        } else {
            "as recorded".into()
        },
        measurements_fed: rec.gnc_measurements.len() as u64,
        commands_compared: compared,
        bit_identical: identical,
        first_differences: first,
    };
    if !changes.any() {
        return Ok((what, None));
    }
    // The flight as the replayed controller would have commanded it: its commands on the
    // ground channel, and each drone-side echo carrying the replayed thrust of the command it
    // names (Δu is taken from the echoes). The config names the replayed tuning.
    let mut as_replayed = rec.clone();
    as_replayed.gnc_commands = sent.iter().map(|c| (c.meas_time_ns, *c)).collect();
    for (_, m) in &mut as_replayed.drone_measurements {
        if let Some(c) = by_seq.get(&m.applied_cmd_seq) {
            m.applied_u =
                c.u.clamp(althold_plant_sim::U_MIN, althold_plant_sim::U_MAX);
        }
    }
    // Only the reference moves stay, with the replayed controller and tuning in force.
    as_replayed
        .events
        .retain(|(_, e)| e.kind == event_kind::REFERENCE);
    let kind =
        althold_wire::sample::ControllerKind::parse(&cfg.controller.kind).map_or(0, |k| k as u32);
    for (_, e) in &mut as_replayed.events {
        (e.controller, e.previous) = (kind, kind);
        (e.ny, e.lambda) = (cfg.controller.gmvss.ny as u64, cfg.controller.gmvss.lambda);
    }
    as_replayed.meta.insert("config".into(), cfg.to_toml());
    Ok((what, Some(as_replayed)))
}

/// `althold replay RUN [changes]`.
pub fn replay(run: &std::path::Path, changes: &Changes) -> Result<(Replay, Option<Recording>)> {
    let rec = althold_recorder::mcap_io::read(run)?;
    // The twin's processes log what the flight's logged (a restarted controller's resync, a
    // refused scheduled action): said once, in the flight's own log.
    tracing::subscriber::with_default(tracing::subscriber::NoSubscriber::default(), || {
        replay_recording(run, &rec, changes)
    })
}

fn replay_recording(
    run: &std::path::Path,
    rec: &Recording,
    changes: &Changes,
) -> Result<(Replay, Option<Recording>)> {
    let cfg = rec.config()?;
    let (open_loop, as_replayed) = open_loop(rec, changes)?;
    let skipped = if changes.any() {
        Some("the controller was changed: an open-loop replay only".to_string())
    } else if !cfg.drone.host.is_empty() {
        Some(format!(
            "the drone side was a real drone or the emulator ({}): the twin cannot fly it",
            cfg.drone.host
        ))
    } else {
        None
    };
    let closed_loop = match skipped {
        None => Some(closed_loop(rec)?),
        Some(_) => None,
    };
    Ok((
        Replay {
            run: run.display().to_string(),
            closed_loop,
            open_loop,
            closed_loop_skipped: skipped,
        },
        as_replayed,
    ))
}

/// The replay in words.
pub fn render(r: &Replay) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    if let Some(c) = &r.closed_loop {
        let _ = writeln!(
            s,
            "closed loop: the {} flight's lockstep twin (seed {}, {} ticks, {} control-plane change(s) at their recorded samples), sample by sample:",
            c.mode, c.seed, c.ticks, c.changes
        );
        for (name, m) in &c.channels {
            let _ = writeln!(
                s,
                "  {name:<20} {:>7} compared, {:>7} bit-identical",
                m.compared, m.identical
            );
        }
        if c.differences.is_empty() {
            let _ = writeln!(s, "  0 differing samples: the flight is its lockstep twin");
        } else {
            let _ = writeln!(
                s,
                "  {} differing sample(s), {} unexplained:",
                c.differences.len(),
                c.unexplained
            );
            for d in &c.differences {
                let _ = writeln!(
                    s,
                    "  k {:>6} {:<18} {}  <- {}{}",
                    d.k,
                    d.channel,
                    d.what,
                    d.cause,
                    if d.explained { "" } else { "  [UNEXPLAINED]" }
                );
            }
        }
    }
    if let Some(why) = &r.closed_loop_skipped {
        let _ = writeln!(s, "closed loop: not replayed ({why})");
    }
    let o = &r.open_loop;
    let _ = writeln!(
        s,
        "open loop ({}): {} recorded ground-side measurements fed to the controller; {} of {} commands bit-identical to the recording",
        o.controller, o.measurements_fed, o.bit_identical, o.commands_compared
    );
    for d in &o.first_differences {
        let _ = writeln!(s, "  k {:>6} {}  <- {}", d.k, d.what, d.cause);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tick 160 applied u(153) where the twin holds u(154), stamped `early_ns` before the tick
    /// was due; `next_applied` is what tick 161 applied.
    fn cause_of(early_ns: u64, next_applied: u64) -> (String, bool) {
        let cfg = GraphConfig::default();
        let rec = Recording::default();
        let tick_ns = 160 * cfg.model.ts_ns();
        let measurement = |seq, applied_cmd_seq| Measurement {
            seq,
            applied_cmd_seq,
            ..Default::default()
        };
        let recorded: HashMap<u64, Measurement> = [
            (160, measurement(160, 153)),
            (161, measurement(161, next_applied)),
        ]
        .into_iter()
        .collect();
        let command = Command {
            seq: 154,
            ..Default::default()
        };
        let delivered: HashMap<u64, (u64, Command)> =
            [(154, (tick_ns - early_ns, command))].into_iter().collect();
        let drone = Following::new(&rec, &cfg, &recorded, &delivered, Vec::new()).unwrap();
        assert!(
            drone.whole_periods,
            "the default link acts in whole periods"
        );
        drone.cause(160, 153, 154, tick_ns)
    }

    /// Why tick `k` applied u(`applied`) where the twin applies u(`twin`), on a flight's clock
    /// (tick 0 due at 5 s, ticks on time unless `taken` says when), with u(seq) stamped at
    /// `stamped[seq]`.
    fn cause_on_a_clock(
        taken: &[(u64, u64, u64)],
        stamped: &[(u64, u64)],
        (k, applied, twin): (u64, u64, u64),
    ) -> (String, bool) {
        let cfg = GraphConfig::default();
        let rec = Recording::default();
        let ts = cfg.model.ts_ns();
        let mut recorded: HashMap<u64, Measurement> = (100..=130)
            .map(|k| {
                let m = Measurement {
                    seq: k,
                    applied_cmd_seq: k - 6,
                    time_ns: T0 + k * ts,
                    ..Default::default()
                };
                (k, m)
            })
            .collect();
        for &(k, applied_cmd_seq, time_ns) in taken {
            let m = recorded.get_mut(&k).unwrap();
            (m.applied_cmd_seq, m.time_ns) = (applied_cmd_seq, time_ns);
        }
        let delivered: HashMap<u64, (u64, Command)> = stamped
            .iter()
            .map(|&(seq, at)| {
                let command = Command {
                    seq,
                    ..Default::default()
                };
                (seq, (at, command))
            })
            .collect();
        let drone = Following::new(&rec, &cfg, &recorded, &delivered, Vec::new()).unwrap();
        assert_eq!(drone.due_ns(117), T0 + 117 * ts);
        drone.cause(k, applied, twin, recorded[&k].time_ns)
    }

    /// When tick 0 was due on the flight's clock of [`cause_on_a_clock`].
    const T0: u64 = 5_000_000_000;

    #[test]
    fn a_plant_late_by_periods_takes_its_ticks_with_the_newest_command() {
        // As in a flight whose plant stopped for 0.4 s after tick 116: ticks 117-123 taken back
        // to back 392 ms after tick 117 was due, u(112)-u(116) stamped 1 ms after ticks 117-121
        // were due. Tick 118 applied u(116) where the twin applies u(112).
        let ts = GraphConfig::default().model.ts_ns();
        let resumed = T0 + 117 * ts + 392_000_000;
        let taken: Vec<_> = (117..=123)
            .map(|k| (k, if k == 117 { 111 } else { 116 }, resumed))
            .collect();
        let stamped: Vec<_> = (111..=116)
            .map(|seq| (seq, T0 + (seq + 5) * ts + 1_000_000))
            .collect();
        let (why, explained) = cause_on_a_clock(&taken, &stamped, (118, 116, 112));
        assert!(explained && why.starts_with("late tick"), "{why}");
        assert!(
            why.contains("ran tick 118 327.0 ms after it was due"),
            "{why}"
        );
    }

    #[test]
    fn a_command_applied_before_its_period_by_a_plant_on_time_is_not_explained() {
        // Tick 117 on time, tick 118 30 ms late: u(113), stamped 10 ms after tick 118 was due,
        // reached the plant before it took tick 118, and drives x(119); nothing made the plant
        // take it for x(118).
        let ts = GraphConfig::default().model.ts_ns();
        let due_118 = T0 + 118 * ts;
        let (why, explained) = cause_on_a_clock(
            &[(118, 113, due_118 + 30_000_000)],
            &[(112, due_118 - ts + 1_000_000), (113, due_118 + 10_000_000)],
            (118, 113, 112),
        );
        assert!(!explained, "{why}");
    }

    #[test]
    fn a_command_published_after_its_stamp_is_a_late_publish() {
        let (why, explained) = cause_of(1_000_000, 154);
        assert!(explained && why.starts_with("late publish"), "{why}");
        assert!(why.contains("applied at tick 161"), "{why}");
    }

    #[test]
    fn a_command_the_plant_had_in_time_and_did_not_apply_is_not_explained() {
        // Applied neither at its tick nor at the next: the plant passed it over.
        let (why, explained) = cause_of(1_000_000, 153);
        assert!(!explained, "{why}");
        // Stamped long before the tick: no preemption between stamp and publish is that long.
        let (why, explained) = cause_of(LATE_PUBLISH_NS + 1, 154);
        assert!(!explained, "{why}");
        assert!(why.contains("was not applied"), "{why}");
    }
}
