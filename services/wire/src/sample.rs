//! Sample types exchanged over iceoryx2. All are plain `#[repr(C)]` data with an explicit
//! `type_name`, so other crates and languages (the Python bindings) can open the services.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// NaN: the value of a field a recording made before it existed (`#[serde(default = …)]`).
pub fn nan() -> f64 {
    f64::NAN
}

/// JSON has no NaN: serde_json writes it as `null`; this reads `null` back as NaN.
pub fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Sentinel for "no command applied yet" in [`Measurement::applied_cmd_seq`].
pub const NO_COMMAND: u64 = u64::MAX;

/// Per-hop header (iceoryx2 user header): when and by whom this copy was published.
/// The link rewrites only the header, never the payload, so a relayed payload stays bit-identical.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::Stamp")]
pub struct Stamp {
    /// Graph time (ns) at which this copy was published.
    pub sent_ns: u64,
    /// Number of samples this publisher sent on this service before this one (0, 1, 2, …): a
    /// receiver that knows the last one knows how many were published, and so how many it missed.
    pub pub_seq: u64,
    /// [`Role`](crate::graph::Role) of the publisher, as u32.
    pub role: u32,
    /// Zero.
    pub _reserved: u32,
}

/// One altitude sample y(k) taken by the drone side (plant-sim or gateway).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::Measurement")]
pub struct Measurement {
    /// Sample index k (plant-side, starts at 0, +1 per period).
    pub seq: u64,
    /// Graph time (ns) at which y(k) was sampled: the origin time of the sample.
    pub time_ns: u64,
    /// Measured altitude y(k) in metres (with measurement noise).
    #[serde(deserialize_with = "f64_or_nan")]
    pub y_m: f64,
    /// True altitude x1(k) in metres where known (simulation), NaN otherwise.
    #[serde(deserialize_with = "f64_or_nan")]
    pub y_true_m: f64,
    /// The drone's own estimate of its vertical velocity x2(k) in m/s, upwards (with its
    /// measurement noise), NaN where the drone does not report one. Absent in recordings made
    /// before it existed: read as NaN.
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub vz_m_s: f64,
    /// The thrust command that drove x(k), i.e. held during [t(k-1), t(k)), after saturation.
    #[serde(deserialize_with = "f64_or_nan")]
    pub applied_u: f64,
    /// `seq` of the command whose value is `applied_u`, [`NO_COMMAND`] before the first one.
    pub applied_cmd_seq: u64,
    /// Drone id.
    pub drone_id: u32,
    /// Flags.
    pub flags: u32,
}

/// The controllers, by wire id ([`Command::controller`]) and name: one table, in the pure
/// controller crate (which must not depend on this one).
pub use althold_controller_spec::Kind as ControllerKind;

/// One thrust command u(k), computed by the ground side from measurement y(k).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::Command")]
pub struct Command {
    /// Equals the `seq` of the measurement y(k) this command answers.
    pub seq: u64,
    /// Graph time (ns) of the measurement it answers (its origin time).
    pub meas_time_ns: u64,
    /// Thrust u(k) in [-1, 1], saturated.
    pub u: f64,
    /// Δu(k) = u(k) - u(k-1) after saturation (eq. 17).
    pub du: f64,
    /// Reference y_r(k) in metres used for this command.
    pub y_r_m: f64,
    /// The excitation added to the controller's thrust for identification (`up --excite`),
    /// before the saturation: `u` already holds it. 0 without excitation (and in recordings
    /// made before it existed).
    #[serde(default)]
    pub excitation: f64,
    /// The controller in force for it ([`ControllerKind`] as u32, or
    /// [`EXTERNAL_CONTROLLER_BASE`] + n for external controller n).
    pub controller: u32,
    /// Drone id.
    pub drone_id: u32,
    /// [`command_flags`].
    pub flags: u32,
    /// Reserved.
    pub _reserved: u32,
}

/// Bits of [`Command::flags`].
pub mod command_flags {
    /// The answer to a stale or duplicate measurement: keeps the lockstep rhythm (one answer per
    /// delivered measurement) but carries no new command; the link does not forward it.
    pub const NOOP: u32 = 1;
    /// An external controller was active but its proposal did not come in time (or was not
    /// finite): the fallback controller answered this sample.
    pub const FALLBACK: u32 = 2;
    /// The active external controller's proposal was outside [-1, 1] and was clamped.
    pub const CLAMPED: u32 = 4;
}

/// Wire ids of external controllers ([`Command::controller`], [`ControlEvent::controller`]):
/// this plus the controller's index among the config's controller nodes (`[[node]]`, in order).
pub const EXTERNAL_CONTROLLER_BASE: u32 = 16;

/// What the controller asks every external controller for sample k: the measurement it
/// accepted, the reference in force and the thrust it applied last, so that an inactive
/// controller stays warm (`gnc/<id>/ext/request`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::ProposalRequest")]
pub struct ProposalRequest {
    /// Sample index k (the measurement's seq).
    pub seq: u64,
    /// Graph time (ns) y(k) was sampled.
    pub time_ns: u64,
    /// Measured altitude y(k) (m).
    #[serde(deserialize_with = "f64_or_nan")]
    pub y_m: f64,
    /// True altitude (m), NaN when unknown.
    #[serde(deserialize_with = "f64_or_nan")]
    pub y_true_m: f64,
    /// The drone's vertical velocity estimate (m/s), NaN when unknown.
    #[serde(default = "nan", deserialize_with = "f64_or_nan")]
    pub vz_m_s: f64,
    /// Thrust the drone side applied before y(k), as it reported.
    #[serde(deserialize_with = "f64_or_nan")]
    pub applied_u: f64,
    /// Seq of that command.
    pub applied_cmd_seq: u64,
    /// Reference y_r(k) in force for this sample (m).
    pub y_r_m: f64,
    /// The thrust the controller commanded last, u(k−1), whoever computed it.
    pub u_prev: f64,
    /// The active controller's wire id for this sample.
    pub active: u32,
    /// Drone id.
    pub drone_id: u32,
}

impl ProposalRequest {
    /// The measurement it carries.
    pub fn measurement(&self) -> Measurement {
        Measurement {
            seq: self.seq,
            time_ns: self.time_ns,
            y_m: self.y_m,
            y_true_m: self.y_true_m,
            vz_m_s: self.vz_m_s,
            applied_u: self.applied_u,
            applied_cmd_seq: self.applied_cmd_seq,
            drone_id: self.drone_id,
            flags: 0,
        }
    }
}

/// An external controller's proposed thrust for sample `seq` (`gnc/<id>/ext/proposal`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::Proposal")]
pub struct Proposal {
    /// The k of the request answered.
    pub seq: u64,
    /// Proposed thrust u(k), before the controller's saturation and transfer bias.
    #[serde(deserialize_with = "f64_or_nan")]
    pub u: f64,
    /// The proposing process's pid (0 in lockstep: a recording must not depend on it).
    pub pid: u32,
    /// Drone id.
    pub drone_id: u32,
    /// The node's name (its `[[node]]` entry).
    pub node: crate::text::NodeName,
}

/// An altitude reference y_r in metres, applied from the next measurement on.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::Reference")]
pub struct Reference {
    /// Reference update number.
    pub seq: u64,
    /// Reference (m).
    pub y_r_m: f64,
    /// Drone id.
    pub drone_id: u32,
    /// Reserved.
    pub _reserved: u32,
}

/// The self-tuning GMVSS's in-flight estimate (`[controller.adaptive]`), published by the
/// controller every [`ESTIMATE_EVERY`] samples the estimator updated: θ of the paper's eq. 20
/// (the a and b of both equations), the standard errors of the two it adapts, the last
/// prediction error, and what the flying design was made from.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::Estimate")]
pub struct Estimate {
    /// The sample it is the estimate after.
    pub k: u64,
    /// Estimator updates so far.
    pub updates: u64,
    /// θ1 = [a11 a12 b11]: the altitude equation.
    pub a11: f64,
    /// See `a11`.
    pub a12: f64,
    /// See `a11`.
    pub b11: f64,
    /// θ2 = [a21 a22 b21]: the velocity equation.
    pub a21: f64,
    /// See `a21`.
    pub a22: f64,
    /// See `a21`.
    pub b21: f64,
    /// Standard errors of a22 and b21 (the velocity loop's pole and gain, which adaptation
    /// changes).
    pub se_a22: f64,
    /// See `se_a22`.
    pub se_b21: f64,
    /// The last one-step prediction error of the altitude (m) and the velocity (m/s).
    pub error_y_m: f64,
    /// See `error_y_m`.
    pub error_vz_m_s: f64,
    /// a22 and b21 of the model the flying GMVSS design was made from.
    pub flown_a22: f64,
    /// See `flown_a22`.
    pub flown_b21: f64,
    /// Drone id.
    pub drone_id: u32,
    /// [`estimate_flags`].
    pub flags: u32,
}

/// Samples between two published [`Estimate`]s (about half a second at the paper's Ts).
pub const ESTIMATE_EVERY: u64 = 8;

/// Bits of [`Estimate::flags`].
pub mod estimate_flags {
    /// Adaptation is on (redesigns are made).
    pub const ADAPTING: u32 = 1;
    /// Excitation on demand is running.
    pub const EXCITING: u32 = 2;
}

/// What a [`ControlEvent`] records.
pub mod event_kind {
    /// The active controller changed.
    pub const SWITCH: u32 = 1;
    /// GMVSS got a new Ny or λ.
    pub const RETUNE: u32 = 2;
    /// The reference moved.
    pub const REFERENCE: u32 = 3;
    /// The bank fell back from an external controller by itself (missed deadlines, refused
    /// proposals, or its node died): `controller` is the fallback.
    pub const FALLBACK: u32 = 4;
    /// A restarted controller took over with what the operator had set (its state file): the
    /// controller, tuning and reference the event carries; `k` is the first sample it saw.
    pub const RESTORED: u32 = 5;
    /// A restarted controller took over without a state to restore (none was written, or it
    /// was unreadable): the config's controller, tuning and reference, which the event carries.
    pub const RESTARTED: u32 = 6;
    /// The self-tuning GMVSS was turned on (`adapt=on`).
    pub const ADAPT_ON: u32 = 7;
    /// ...or off (`adapt=off`): the design flying stays.
    pub const ADAPT_OFF: u32 = 8;
    /// A GMVSS design made from the in-flight estimate took effect (it passed the closed-loop
    /// check); `ny`, `lambda` are the tuning it was designed with.
    pub const ADAPTED: u32 = 9;
    /// An estimate or a design made from it was refused (the reason is in the controller's
    /// log and `status`): the design flying stays.
    pub const ADAPT_REFUSED: u32 = 10;

    /// Whether an event of this kind changes how u is computed (a segment of the indexes ends
    /// there): not turning adaptation on or off, nor a refused design.
    pub fn changes_the_law(kind: u32) -> bool {
        !matches!(kind, ADAPT_ON | ADAPT_OFF | ADAPT_REFUSED)
    }

    /// Its name, `unknown` for none.
    pub fn name(kind: u32) -> &'static str {
        match kind {
            SWITCH => "switch",
            RETUNE => "retune",
            REFERENCE => "reference",
            FALLBACK => "fallback",
            RESTORED => "restored",
            RESTARTED => "restarted",
            ADAPT_ON => "adapt-on",
            ADAPT_OFF => "adapt-off",
            ADAPTED => "adapted",
            ADAPT_REFUSED => "adapt-refused",
            _ => "unknown",
        }
    }
}

/// A change made through the control plane or a scheduled action, as it took effect: from sample
/// `k` on (the command answering y(k) is the first one made under the change).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::ControlEvent")]
pub struct ControlEvent {
    /// First sample the change applies to.
    pub k: u64,
    /// What happened ([`event_kind`]).
    pub kind: u32,
    /// Active controller after the change ([`ControllerKind`] as u32).
    pub controller: u32,
    /// Active controller before the change.
    pub previous: u32,
    /// Drone id.
    pub drone_id: u32,
    /// GMVSS tuning in force after the change.
    pub ny: u64,
    /// GMVSS lambda after the change.
    pub lambda: f64,
    /// Reference in force after the change.
    pub y_r_m: f64,
    /// Why, for an `adapt-refused` event ([`refusal`]); 0 otherwise. Absent in recordings made
    /// before it existed (read as 0).
    #[serde(default)]
    pub reason: u32,
    /// Who asked for it ([`origin`]): 0 for the CLI and for what the graph does itself
    /// (scheduled actions, adaptation), 1 for the mission-control page. Zero in recordings made
    /// before it existed (the same bytes, then `_reserved`).
    #[serde(default, alias = "_reserved")]
    pub origin: u32,
}

/// Who asked for a change ([`ControlEvent::origin`], [`crate::control::ControlRequest::origin`]).
pub mod origin {
    /// `althold switch|tune|ref|adapt`, or the graph itself (a schedule, the self-tuning).
    pub const CLI: u32 = 0;
    /// The mission-control page (`up --web --web-control`).
    pub const WEB: u32 = 1;
    /// The config's schedule (`--at K:…`), where a record tells it apart from the CLI
    /// ([`super::PlantEvent::origin`]).
    pub const SCHEDULE: u32 = 2;

    /// Its name.
    pub fn name(origin: u32) -> &'static str {
        match origin {
            WEB => "web",
            SCHEDULE => "schedule",
            _ => "cli",
        }
    }
}

/// The simulated drone's dynamics as they took effect in flight (`althold plant set`,
/// `--at K:plant=…`): published by the plant on `drone/<id>/plant/event` at the tick whose
/// state is the first to follow them. Every value is the one in force after the change (not
/// only the keys that changed), relative to the drone as configured.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::PlantEvent")]
pub struct PlantEvent {
    /// Graph time of the tick.
    pub time_ns: u64,
    /// The first sample x(k) of the changed drone.
    pub k: u64,
    /// The factor on the thrust's effect B.
    pub gain: f64,
    /// The mass relative to the configured one (B is divided by it).
    pub mass: f64,
    /// Samples of extra delay before a command acts.
    pub extra_delay: u32,
    /// Drone id.
    pub drone_id: u32,
    /// Who asked ([`origin`]: cli, web, schedule).
    pub origin: u32,
    /// Reserved.
    pub _reserved: u32,
}

/// Why the self-tuning GMVSS refused an estimate or its design ([`ControlEvent::reason`]).
pub mod refusal {
    /// The data do not support the estimate yet (b21's relative standard error too large).
    pub const UNCERTAIN: u32 = 1;
    /// The estimated model gives no GMVSS design.
    pub const NO_DESIGN: u32 = 2;
    /// The design's law is less stable than the one flying (pole radius).
    pub const LESS_STABLE: u32 = 3;
    /// The design fails the closed-loop check `tune` runs.
    pub const CHECK_FAILED: u32 = 4;
    /// The design does not fit the running filter, or its thread failed.
    pub const NOT_APPLIED: u32 = 5;

    /// Its name (`report`, CSV), `none` for 0.
    pub fn name(reason: u32) -> &'static str {
        match reason {
            UNCERTAIN => "uncertain",
            NO_DESIGN => "no-design",
            LESS_STABLE => "less-stable",
            CHECK_FAILED => "closed-loop-check",
            NOT_APPLIED => "not-applied",
            _ => "none",
        }
    }
}

/// The paper's altitude hold requirement, ±0.2 m around the reference (sec. 4.1).
pub const BAND_M: f64 = 0.2;

/// What a [`SupervisionEvent`] records.
pub mod supervision_kind {
    /// The drone side's failsafe: commands stopped, holding the last one.
    pub const FAILSAFE_HOLD: u32 = 1;
    /// Still no command: hovering (gaz 0).
    pub const FAILSAFE_HOVER: u32 = 2;
    /// No command for `failsafe_land_after_s`: landing.
    pub const FAILSAFE_LAND: u32 = 3;
    /// Commands are back.
    pub const FAILSAFE_RESUME: u32 = 4;
    /// A process died (`code` = its exit status, or −signal).
    pub const DIED: u32 = 10;
    /// A process was restarted (`count` = its restarts so far).
    pub const RESTARTED: u32 = 11;
    /// A process stopped beating and was killed.
    pub const HUNG: u32 = 12;
    /// A process died too often: the graph was stopped.
    pub const GAVE_UP: u32 = 13;
    /// A restarted plant continued the flight from its saved state (`k`: its first tick,
    /// `count`: the ticks the drone flew, unseen, while no plant ran).
    pub const RESUMED: u32 = 14;
    /// The gateway was told to take off (`althold drone takeoff`): not a fault.
    pub const COMMANDED_TAKEOFF: u32 = 20;
    /// The gateway was told to land (`althold drone land`, or a clean stop with the drone
    /// flying): not a fault; the samples until the next takeoff are on the ground, not lost.
    pub const COMMANDED_LAND: u32 = 21;
    /// `althold drone emergency`: motors cut on request.
    pub const COMMANDED_EMERGENCY: u32 = 22;
    /// The drone stopped taking the gateway's AT commands (a foreign sequence number took over):
    /// the gateway reset the sequence to 1, the AR.Drone's way (`count` = resyncs so far).
    pub const AT_RESYNC: u32 = 23;
    /// Navdata stopped while the drone flew (lost, or another client took the stream): the
    /// gateway asked for it again (`count` = navdata restarts so far).
    pub const NAVDATA_LOST: u32 = 24;

    /// Commanded by the user, not a fault.
    pub fn is_command(kind: u32) -> bool {
        matches!(
            kind,
            COMMANDED_TAKEOFF | COMMANDED_LAND | COMMANDED_EMERGENCY
        )
    }

    /// Its name, `unknown` for none.
    pub fn name(kind: u32) -> &'static str {
        match kind {
            COMMANDED_TAKEOFF => "takeoff (commanded)",
            COMMANDED_LAND => "land (commanded)",
            COMMANDED_EMERGENCY => "emergency (commanded)",
            AT_RESYNC => "AT sequence resynchronised",
            NAVDATA_LOST => "navdata lost in flight, asked for again",
            FAILSAFE_HOLD => "failsafe hold",
            FAILSAFE_HOVER => "failsafe hover",
            FAILSAFE_LAND => "failsafe land",
            FAILSAFE_RESUME => "failsafe resume",
            DIED => "died",
            RESTARTED => "restarted",
            HUNG => "hung, killed",
            GAVE_UP => "gave up",
            RESUMED => "resumed the flight from its saved state",
            _ => "unknown",
        }
    }
}

/// Faults and what was done about them: the drone side's failsafe, the supervisor's restarts.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::SupervisionEvent")]
pub struct SupervisionEvent {
    /// Monotonic time (real time) when it happened.
    pub time_ns: u64,
    /// The plant sample it happened at (failsafe), or 0.
    pub k: u64,
    /// 1-4 failsafe hold/hover/land/resume, 10 died, 11 restarted, 12 hung, 13 gave up.
    pub kind: u32,
    /// [`Role`](crate::graph::Role) of the process concerned.
    pub role: u32,
    /// Its pid (0 in lockstep).
    pub pid: u32,
    /// Restarts so far.
    pub count: u32,
    /// Exit status, or -signal; for a commanded action (`supervision_kind::is_command`), who
    /// asked for it ([`origin`]).
    pub code: i32,
    /// Drone id.
    pub drone_id: u32,
}

/// Which link direction a [`LinkEvent`] is about.
pub mod direction {
    /// Commands, ground → drone.
    pub const UPLINK: u32 = 1;
    /// Measurements, drone → ground.
    pub const DOWNLINK: u32 = 2;

    /// Its name, `unknown` for none.
    pub fn name(d: u32) -> &'static str {
        match d {
            UPLINK => "uplink",
            DOWNLINK => "downlink",
            _ => "unknown",
        }
    }
}

/// A link direction's impairment spec, as it took effect (at start and on every change).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::LinkEvent")]
pub struct LinkEvent {
    /// Graph time from which samples entering the link get this spec.
    pub time_ns: u64,
    /// Uplink or downlink.
    pub direction: u32,
    /// Drone id.
    pub drone_id: u32,
    /// Impairment in netem words.
    pub spec: crate::text::SpecText,
    /// Samples in flight the change released earlier than they were due (no later than the new
    /// spec would have let them leave).
    pub released_early: u64,
    /// Why the spec is announced ([`link_cause`]).
    pub cause: u32,
}

/// Why a [`LinkEvent`] was published.
pub mod link_cause {
    /// The specs in force when the link's first measurement came.
    pub const START: u32 = 0;
    /// `link set` (or `--clear`, `--reset`) changed it.
    pub const CHANGE: u32 = 1;
    /// A restarted link took over the spec its predecessor had (its state file).
    pub const RESTORED: u32 = 2;
    /// A change as [`CHANGE`], asked for by the mission-control page (`up --web`).
    pub const CHANGE_FROM_WEB: u32 = 3;

    /// A change of spec, whoever asked.
    pub fn is_change(cause: u32) -> bool {
        matches!(cause, CHANGE | CHANGE_FROM_WEB)
    }

    /// Its name.
    pub fn name(cause: u32) -> &'static str {
        match cause {
            START => "start",
            RESTORED => "restored",
            CHANGE_FROM_WEB => "change-web",
            _ => "change",
        }
    }

    /// The cause called `name` (a recording without the field: a change).
    pub fn parse(name: &str) -> u32 {
        match name {
            "start" => START,
            "restored" => RESTORED,
            "change-web" => CHANGE_FROM_WEB,
            _ => CHANGE,
        }
    }
}

#[derive(Serialize, Deserialize)]
struct LinkEventJson {
    time_ns: u64,
    direction: String,
    drone_id: u32,
    spec: String,
    // Recordings before these fields read as changes that dropped nothing.
    #[serde(default)]
    released_early: u64,
    #[serde(default)]
    cause: String,
}

impl Serialize for LinkEvent {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        LinkEventJson {
            time_ns: self.time_ns,
            direction: direction::name(self.direction).to_string(),
            drone_id: self.drone_id,
            spec: self.spec.as_str().to_string(),
            released_early: self.released_early,
            cause: link_cause::name(self.cause).to_string(),
        }
        .serialize(s)
    }
}

impl<'de> Deserialize<'de> for LinkEvent {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let j = LinkEventJson::deserialize(d)?;
        Ok(LinkEvent {
            time_ns: j.time_ns,
            direction: if j.direction == "uplink" {
                direction::UPLINK
            } else {
                direction::DOWNLINK
            },
            drone_id: j.drone_id,
            spec: crate::text::SpecText::new(&j.spec)
                .ok_or_else(|| serde::de::Error::custom("spec text too long"))?,
            released_early: j.released_early,
            cause: link_cause::parse(&j.cause),
        })
    }
}

/// Lockstep barrier: the link tells the plant that every consequence of tick `tick` has been delivered.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::StepDone")]
pub struct StepDone {
    /// Lockstep tick acknowledged.
    pub tick: u64,
    /// Graph time of the tick (ns).
    pub time_ns: u64,
    /// Commands the link has sent the drone so far, this tick's included: the drone side takes
    /// the next tick only once it has received that many. On one host they are queued before
    /// this arrives; through a tunnel the two services cross independently, in any order.
    pub commands: u64,
}

/// Lifecycle states reported in [`Status::state`].
pub mod state {
    /// Opening its ports.
    pub const STARTING: u32 = 0;
    /// All ports are open: the process will not miss a sample from now on.
    pub const READY: u32 = 1;
    /// Doing its work.
    pub const RUNNING: u32 = 2;
    /// The process finished its work (lockstep: the plant ran all its steps; the recorder closed its file).
    pub const FINISHED: u32 = 3;
    /// Told to stop, finishing up.
    pub const STOPPING: u32 = 4;
}

/// Heartbeat and lifecycle of one process. Published on a timer (wall clock), so it is liveness
/// information, not graph data: see docs/internals.md, "Recording order and determinism", on what the recorder keeps in lockstep.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("althold::Status")]
pub struct Status {
    /// Monotonic clock (ns) at publication.
    pub wall_ns: u64,
    /// Samples this process handled so far.
    pub processed: u64,
    /// Samples this process rejected (non-finite, out of range) so far.
    pub rejected: u64,
    /// Process id.
    pub pid: u32,
    /// 1 plant, 2 link, 3 controller, 4 recorder.
    pub role: u32,
    /// 0 starting, 1 ready, 2 running, 3 finished, 4 stopping.
    pub state: u32,
    /// Drone id.
    pub drone_id: u32,
    /// Something that keeps the process from doing all of its work although it runs
    /// (`recorder_fault` for the recorder); 0 = none.
    pub fault: u32,
    /// Role-specific figure: the real-time plant's loop round trip p99 so far (µs) (0 = none).
    pub detail: u32,
    /// The real-time plant's loop round trip p50 so far (µs) (0 = none).
    pub loop_p50_us: u32,
    /// The drone side's failsafe (plant, gateway): 0 flying on commands, else the
    /// [`supervision_kind`] of its state (1 holding, 2 hovering, 3 landing); 0 for other roles.
    pub failsafe: u32,
}

wire_enum! {
    /// [`Status::fault`] of the recorder: why it stopped recording while the graph flies on.
    pub enum RecorderFault {
        /// Recording.
        None = 0 => "none",
        /// ENOSPC or EDQUOT.
        DiskFull = 1 => "recording stopped: disk full",
        /// EFBIG (RLIMIT_FSIZE or the file system's limit).
        FileTooLarge = 2 => "recording stopped: file size limit reached",
        /// Any other write error.
        WriteError = 3 => "recording stopped: write error (see the recorder's log)",
    }
}

impl RecorderFault {
    /// The text of a fault number as a heartbeat carries it (an unknown one is a write error).
    pub fn describe(fault: u32) -> &'static str {
        Self::from_u32(fault)
            .unwrap_or(RecorderFault::WriteError)
            .name()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every cause survives a JSON recording: the page's changes stay the page's.
    #[test]
    fn every_link_cause_reads_back_from_its_name() {
        for cause in [
            link_cause::START,
            link_cause::CHANGE,
            link_cause::RESTORED,
            link_cause::CHANGE_FROM_WEB,
        ] {
            assert_eq!(link_cause::parse(link_cause::name(cause)), cause);
        }
        assert!(link_cause::is_change(link_cause::CHANGE_FROM_WEB));
        assert!(!link_cause::is_change(link_cause::RESTORED));
        assert_eq!(origin::name(origin::WEB), "web");
        assert_eq!(origin::name(origin::CLI), "cli");
    }
}
