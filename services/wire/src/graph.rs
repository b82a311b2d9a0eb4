//! The graph as data: the one table of every service and every process role of an althold graph.
//!
//! Everything else reads it: service names ([`Topic::name`]), the QoS `althold_runtime::ports::open` and
//! [`crate::control`] create services with, the recorder's channels and MCAP schemas, the
//! launcher's start and stop order, the supervisor's per-role figures, and `althold graph --json`,
//! the wire spec a process in another language joins a graph with. Adding a service or a role is
//! a line here (and its implementation); nothing of it is written a second time.
//!
//! ```
//! use althold_wire::graph::{self, Role};
//! assert_eq!(graph::DRONE_MEASUREMENT.name(3), "drone/3/measurement");
//! assert!(graph::DRONE_MEASUREMENT.spec().publishers.contains(&Role::Plant));
//! ```

use crate::control::ROLE_SLOTS;
use crate::control::{
    ControlRequest, ControlResponse, DroneRequest, DroneResponse, LinkDirection, LinkRequest,
    LinkResponse, NodeListText, PlantRequest, PlantResponse, RunDirText, SupervisorRequest,
    SupervisorResponse,
};
use crate::sample::{
    Command, ControlEvent, Estimate, LinkEvent, Measurement, PlantEvent, Proposal, ProposalRequest,
    Reference, Stamp, Status, StepDone, SupervisionEvent,
};
use crate::text::{NodeName, SpecText};
use core::fmt::Debug;
use core::marker::PhantomData;
use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;

// ------------------------------------------------------------------------------------------------
// Payload layouts
// ------------------------------------------------------------------------------------------------

/// A primitive field type, as a foreign language spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Prim {
    /// Unsigned byte (text bytes).
    U8,
    /// Unsigned 32-bit integer.
    U32,
    /// Signed 32-bit integer.
    I32,
    /// Unsigned 64-bit integer.
    U64,
    /// IEEE 754 double.
    F64,
}

impl Prim {
    /// Size in bytes.
    pub const fn size(self) -> usize {
        match self {
            Prim::U8 => 1,
            Prim::U32 | Prim::I32 => 4,
            Prim::U64 | Prim::F64 => 8,
        }
    }
}

/// The type of one field of a payload.
#[derive(Debug, Clone, Copy)]
pub enum FieldType {
    /// A primitive.
    Prim(Prim),
    /// A fixed-size array of primitives.
    Array(Prim, usize),
    /// A nested `#[repr(C)]` struct.
    Struct(&'static Layout),
}

impl FieldType {
    /// Size in bytes.
    pub const fn size(&self) -> usize {
        match self {
            FieldType::Prim(p) => p.size(),
            FieldType::Array(p, n) => p.size() * *n,
            FieldType::Struct(l) => l.size,
        }
    }
}

/// One field of a payload: where it is and what it holds.
#[derive(Debug, Clone, Copy)]
pub struct Field {
    /// The field's name, as in the Rust struct and the recorded JSON.
    pub name: &'static str,
    /// Byte offset from the start of the payload.
    pub offset: usize,
    /// Its type.
    pub ty: FieldType,
    /// Unit ("" for counts, ids and flags).
    pub unit: &'static str,
    /// What it means (also the description in the recording's JSON Schema).
    pub doc: &'static str,
}

/// The memory layout of a `#[repr(C)]` payload, for processes that are not written in Rust.
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    /// The iceoryx2 type name (`#[type_name]`): a foreign process must declare exactly this.
    pub type_name: &'static str,
    /// `size_of`.
    pub size: usize,
    /// `align_of`.
    pub align: usize,
    /// Every field, in declaration (= offset) order.
    pub fields: &'static [Field],
}

/// A type carried by a graph service, with its layout.
pub trait Wire: Debug + ZeroCopySend + Copy + 'static {
    /// Its layout.
    const LAYOUT: Layout;
}

/// Something a [`Field`] can be: gives its [`FieldType`].
pub trait FieldKind {
    /// Its type.
    const TYPE: FieldType;
}

macro_rules! prim_kind {
    ($($t:ty => $p:ident),*) => {$(
        impl FieldKind for $t { const TYPE: FieldType = FieldType::Prim(Prim::$p); }
        impl<const N: usize> FieldKind for [$t; N] { const TYPE: FieldType = FieldType::Array(Prim::$p, N); }
    )*};
}
prim_kind!(u8 => U8, u32 => U32, i32 => I32, u64 => U64, f64 => F64);

/// The [`FieldType`] of the field a (never called) accessor returns.
#[doc(hidden)]
pub const fn field_type<S, T: FieldKind>(_: fn(S) -> T) -> FieldType {
    T::TYPE
}

/// Implements [`Wire`] for a `#[repr(C)]` struct from its field list: offsets, sizes and
/// alignment come from the compiler (`offset_of!`), never from a hand-written number.
macro_rules! wire {
    ($t:ident, $name:literal, [$(($f:ident, $unit:literal, $doc:literal)),* $(,)?]) => {
        impl Wire for $t {
            const LAYOUT: Layout = Layout {
                type_name: $name,
                size: core::mem::size_of::<$t>(),
                align: core::mem::align_of::<$t>(),
                fields: &[$(Field {
                    name: stringify!($f),
                    offset: core::mem::offset_of!($t, $f),
                    ty: field_type(|s: $t| s.$f),
                    unit: $unit,
                    doc: $doc,
                }),*],
            };
        }
        impl FieldKind for $t {
            const TYPE: FieldType = FieldType::Struct(&<$t as Wire>::LAYOUT);
        }
    };
}

wire!(
    Stamp,
    "althold::Stamp",
    [
        (sent_ns, "ns", "graph time this copy was published"),
        (
            pub_seq,
            "",
            "samples its publisher sent on this service before this one"
        ),
        (role, "", "role of the publisher (see roles)"),
        (_reserved, "", "zero"),
    ]
);
wire!(
    Measurement,
    "althold::Measurement",
    [
        (seq, "", "sample index k"),
        (time_ns, "ns", "graph time y(k) was sampled [ns]"),
        (y_m, "m", "measured altitude y(k) [m]"),
        (y_true_m, "m", "true altitude [m] (null when unknown)"),
        (
            vz_m_s,
            "m/s",
            "the drone's vertical velocity estimate x2(k) [m/s] (null when unknown)"
        ),
        (applied_u, "", "thrust that drove x(k), after saturation"),
        (applied_cmd_seq, "", "seq of the command applied"),
        (drone_id, "", "drone id"),
        (flags, "", "flags"),
    ]
);
wire!(
    Command,
    "althold::Command",
    [
        (seq, "", "k of the measurement answered"),
        (meas_time_ns, "ns", "origin time of that measurement [ns]"),
        (u, "", "thrust u(k) in [-1, 1]"),
        (du, "", "increment du(k)"),
        (y_r_m, "m", "reference y_r(k) [m]"),
        (
            excitation,
            "",
            "identification excitation added before saturation (0: none)"
        ),
        (
            controller,
            "",
            "1 = p, 2 = gmvss, 3 = openloop, 16 + n = external controller n"
        ),
        (drone_id, "", "drone id"),
        (
            flags,
            "",
            "1 = noop (answer to a stale measurement), 2 = the fallback answered for an external controller, 4 = its proposal was clamped"
        ),
        (_reserved, "", "reserved"),
    ]
);
wire!(
    Reference,
    "althold::Reference",
    [
        (seq, "", "reference update number"),
        (y_r_m, "m", "reference [m]"),
        (drone_id, "", "drone id"),
        (_reserved, "", "reserved"),
    ]
);
wire!(
    Estimate,
    "althold::Estimate",
    [
        (k, "", "the sample it is the estimate after"),
        (updates, "", "estimator updates so far"),
        (a11, "", "theta1: a11"),
        (a12, "", "theta1: a12"),
        (b11, "", "theta1: b11"),
        (a21, "", "theta2: a21"),
        (a22, "", "theta2: a22"),
        (b21, "", "theta2: b21"),
        (se_a22, "", "standard error of a22"),
        (se_b21, "", "standard error of b21"),
        (error_y_m, "m", "last prediction error of the altitude [m]"),
        (
            error_vz_m_s,
            "m/s",
            "last prediction error of the velocity [m/s]"
        ),
        (
            flown_a22,
            "",
            "a22 of the model the flying design was made from"
        ),
        (
            flown_b21,
            "",
            "b21 of the model the flying design was made from"
        ),
        (drone_id, "", "drone id"),
        (flags, "", "1 adapting, 2 exciting on demand"),
    ]
);
wire!(
    ControlEvent,
    "althold::ControlEvent",
    [
        (k, "", "first sample the change applies to"),
        (
            kind,
            "",
            "1 switch, 2 retune, 3 reference, 4 fallback, 5 restored, 6 restarted, 7 adapt on, 8 adapt off, 9 adapted, 10 adapt refused"
        ),
        (controller, "", "active controller after the change"),
        (previous, "", "active controller before the change"),
        (drone_id, "", "drone id"),
        (ny, "", "GMVSS Ny after the change"),
        (lambda, "", "GMVSS lambda after the change"),
        (y_r_m, "m", "reference after the change [m]"),
        (
            reason,
            "",
            "adapt refused: 1 uncertain, 2 no design, 3 less stable, 4 closed-loop check, 5 not applied"
        ),
        (
            origin,
            "",
            "who asked: 0 the CLI or the graph itself, 1 the mission-control page"
        ),
    ]
);
wire!(
    ProposalRequest,
    "althold::ProposalRequest",
    [
        (seq, "", "sample index k"),
        (time_ns, "ns", "graph time y(k) was sampled [ns]"),
        (y_m, "m", "measured altitude y(k) [m]"),
        (y_true_m, "m", "true altitude [m] (null when unknown)"),
        (
            vz_m_s,
            "m/s",
            "the drone's vertical velocity estimate [m/s] (null when unknown)"
        ),
        (applied_u, "", "thrust the drone side applied before y(k)"),
        (applied_cmd_seq, "", "seq of that command"),
        (y_r_m, "m", "reference y_r(k) in force [m]"),
        (u_prev, "", "thrust commanded last, u(k-1)"),
        (
            active,
            "",
            "active controller id (16 + n: the n-th external controller)"
        ),
        (drone_id, "", "drone id"),
    ]
);
wire!(
    NodeName,
    "althold::NodeName",
    [
        (len, "", "bytes of text"),
        (bytes, "", "UTF-8 name, zero-padded"),
    ]
);
wire!(
    Proposal,
    "althold::Proposal",
    [
        (seq, "", "k of the request answered"),
        (
            u,
            "",
            "proposed thrust u(k), before saturation and transfer bias"
        ),
        (pid, "", "pid of the proposing process"),
        (drone_id, "", "drone id"),
        (node, "", "the node's name ([[node]] entry)"),
    ]
);
wire!(
    NodeListText,
    "althold::NodeListText",
    [
        (len, "", "bytes of text"),
        (bytes, "", "UTF-8 names, comma-separated, zero-padded"),
    ]
);
wire!(
    SpecText,
    "althold::SpecText",
    [
        (len, "", "bytes of text"),
        (bytes, "", "UTF-8 text, zero-padded"),
    ]
);
wire!(
    LinkEvent,
    "althold::LinkEvent",
    [
        (time_ns, "ns", "graph time from which the spec applies [ns]"),
        (direction, "", "uplink or downlink"),
        (drone_id, "", "drone id"),
        (spec, "", "impairment in netem words"),
        (
            released_early,
            "",
            "samples in flight the change released early"
        ),
        (
            cause,
            "",
            "0 start, 1 change (link set), 2 restored after a restart, 3 change from the mission-control page"
        ),
    ]
);
wire!(
    SupervisionEvent,
    "althold::SupervisionEvent",
    [
        (time_ns, "ns", "when it happened [ns]"),
        (k, "", "plant sample (failsafe) or 0"),
        (
            kind,
            "",
            "1-4 failsafe hold/hover/land/resume, 10 died, 11 restarted, 12 hung, 13 gave up"
        ),
        (
            role,
            "",
            "process concerned: 1 plant, 2 link, 3 controller, 4 recorder, 5 gateway, 8 observer, 9 external, 10 viewer, 11 tunnel"
        ),
        (pid, "", "its pid (0 in lockstep)"),
        (count, "", "restarts so far"),
        (
            code,
            "",
            "exit status, or -signal; a commanded action: who asked (0 the CLI, 1 the page)"
        ),
        (drone_id, "", "drone id"),
    ]
);
wire!(
    StepDone,
    "althold::StepDone",
    [
        (tick, "", "lockstep tick acknowledged"),
        (time_ns, "ns", "graph time of the tick [ns]"),
        (
            commands,
            "",
            "commands the link has sent the drone so far, this tick's included"
        ),
    ]
);
wire!(
    Status,
    "althold::Status",
    [
        (wall_ns, "ns", "monotonic clock [ns]"),
        (processed, "", "samples handled"),
        (rejected, "", "samples rejected"),
        (pid, "", "process id"),
        (
            role,
            "",
            "1 plant, 2 link, 3 controller, 4 recorder, 5 gateway, 8 observer, 9 external, 10 viewer"
        ),
        (
            state,
            "",
            "0 starting, 1 ready, 2 running, 3 finished, 4 stopping"
        ),
        (drone_id, "", "drone id"),
        (
            fault,
            "",
            "recorder: 0 none, 1 disk full, 2 file size limit, 3 write error (recording stopped)"
        ),
        (
            detail,
            "us",
            "plant (real time): loop round trip p99 so far [us]"
        ),
        (
            loop_p50_us,
            "us",
            "plant (real time): loop round trip p50 so far [us]"
        ),
        (
            failsafe,
            "",
            "drone side: 0 flying on commands, 1 holding, 2 hovering, 3 landing"
        ),
    ]
);
wire!(
    ControlRequest,
    "althold::ControlRequest",
    [
        (op, "", "1 switch, 2 tune, 3 reference, 4 status, 5 adapt"),
        (controller, "", "switch: controller id"),
        (ny, "", "tune: Ny"),
        (lambda, "", "tune: lambda"),
        (y_r_m, "m", "reference: y_r"),
        (
            force,
            "",
            "tune: 1 = apply even if the closed-loop check fails"
        ),
        (adapt, "", "ADAPT: 1 on, 2 off, 0 the state only"),
        (
            origin,
            "",
            "who asks: 0 the CLI, 1 the mission-control page"
        ),
        (node, "", "switch to controller 0: the external node's name"),
    ]
);
wire!(
    ControlResponse,
    "althold::ControlResponse",
    [
        (ok, "", "1 = done"),
        (active, "", "active controller id"),
        (switches, "", "switches so far"),
        (retunes, "", "retunes so far"),
        (effective_k, "", "first sample the change applies to"),
        (ny, "", "GMVSS Ny"),
        (lambda, "", "GMVSS lambda"),
        (kp, "", "P gain"),
        (y_r_m, "m", "reference"),
        (last_seq, "", "last measurement seq"),
        (last_y_m, "m", "last measured altitude"),
        (last_u, "", "last thrust"),
        (processed, "", "measurements handled"),
        (rejected, "", "measurements rejected"),
        (
            ext_misses,
            "",
            "samples an active external controller missed"
        ),
        (ext_refused, "", "external proposals refused or clamped"),
        (
            ext_fallbacks,
            "",
            "automatic fallbacks from an external controller"
        ),
        (
            out_of_band,
            "",
            "accepted measurements more than 0.2 m from the reference"
        ),
        (pid, "", "controller pid"),
        (message_len, "", "bytes of message"),
        (
            waiting_for,
            "",
            "the external controller the sample being answered waits for"
        ),
        (
            external_pids,
            "",
            "pid of each external controller's proposals (0: none yet)"
        ),
        (message, "", "UTF-8 message"),
    ]
);
wire!(
    LinkRequest,
    "althold::LinkRequest",
    [
        (op, "", "1 set, 2 show, 3 clear, 4 reset"),
        (set_uplink, "", "set: 1 = replace the uplink spec"),
        (set_downlink, "", "set: 1 = replace the downlink spec"),
        (
            origin,
            "",
            "who asks: 0 the CLI, 1 the mission-control page"
        ),
        (uplink, "", "uplink spec"),
        (downlink, "", "downlink spec"),
    ]
);
wire!(
    LinkDirection,
    "althold::LinkDirection",
    [
        (spec, "", "spec in force"),
        (sent, "", "samples that entered"),
        (delivered, "", "samples delivered"),
        (dropped_model, "", "lost by the loss model"),
        (dropped_limit, "", "lost to the queue limit"),
        (duplicated, "", "duplicated"),
        (reordered, "", "reordered"),
        (queued, "", "in flight"),
        (
            overdue,
            "",
            "in flight longer than the spec in force delays a sample"
        ),
        (released_early, "", "released early by changes of spec"),
        (delay_mean_ms, "ms", "mean delay"),
        (delay_p50_ms, "ms", "median delay"),
        (delay_p99_ms, "ms", "99th percentile delay"),
    ]
);
wire!(
    LinkResponse,
    "althold::LinkResponse",
    [
        (ok, "", "1 = done"),
        (message_len, "", "bytes of message"),
        (message, "", "UTF-8 message"),
        (uplink, "", "uplink state"),
        (downlink, "", "downlink state"),
    ]
);
wire!(
    DroneRequest,
    "althold::DroneRequest",
    [
        (op, "", "1 show, 2 takeoff, 3 land, 4 emergency"),
        (
            origin,
            "",
            "who asks: 0 the CLI, 1 the mission-control page"
        ),
    ]
);
wire!(
    DroneResponse,
    "althold::DroneResponse",
    [
        (ok, "", "1 = done"),
        (message_len, "", "bytes of message"),
        (message, "", "UTF-8 message"),
        (navdata_rate_hz, "Hz", "navdata accepted per second"),
        (last_navdata_seq, "", "last navdata sequence number"),
        (state, "", "the drone's state bits"),
        (navdata_port_local, "", "local navdata port"),
        (dropped_foreign, "", "datagrams from anyone but the drone"),
        (rejected_navdata, "", "navdata that did not parse"),
        (stale_navdata, "", "navdata not newer than the last"),
        (rejected_commands, "", "commands that were not finite"),
        (at_sent, "", "AT commands sent"),
        (navdata_restarts, "", "navdata stream restarts"),
        (at_resyncs, "", "AT sequence resets"),
    ]
);
wire!(
    PlantEvent,
    "althold::PlantEvent",
    [
        (time_ns, "ns", "graph time of the tick [ns]"),
        (k, "", "the first sample of the changed drone"),
        (gain, "", "the factor on the thrust's effect B"),
        (
            mass,
            "",
            "the mass relative to the configured one (B is divided by it)"
        ),
        (
            extra_delay,
            "",
            "samples of extra delay before a command acts"
        ),
        (drone_id, "", "drone id"),
        (
            origin,
            "",
            "who asked: 0 the CLI, 1 the mission-control page, 2 the schedule"
        ),
        (_reserved, "", "zero"),
    ]
);
wire!(
    PlantRequest,
    "althold::PlantRequest",
    [
        (gain, "", "the factor on B, NaN = keep"),
        (mass, "", "the relative mass, NaN = keep"),
        (extra_delay, "", "samples of extra delay, -1 = keep"),
        (op, "", "1 show, 2 set"),
        (
            origin,
            "",
            "who asks: 0 the CLI, 1 the mission-control page"
        ),
        (_reserved, "", "zero"),
    ]
);
wire!(
    PlantResponse,
    "althold::PlantResponse",
    [
        (ok, "", "1 = done"),
        (message_len, "", "bytes of message"),
        (message, "", "UTF-8 message"),
        (k, "", "the tick the change takes effect at"),
        (gain, "", "the factor on B in force"),
        (mass, "", "the relative mass in force"),
        (extra_delay, "", "samples of extra delay in force"),
        (_reserved, "", "zero"),
    ]
);
wire!(
    SupervisorRequest,
    "althold::SupervisorRequest",
    [(op, "", "0 = show"), (_reserved, "", "zero"),]
);
wire!(
    RunDirText,
    "althold::RunDirText",
    [
        (len, "", "bytes of text"),
        (bytes, "", "UTF-8 path, zero-padded"),
    ]
);
wire!(
    SupervisorResponse,
    "althold::SupervisorResponse",
    [
        (restarts, "", "restarts per role (index = role id)"),
        (pids, "", "pid per role, drone 0 (index = role id)"),
        (hung_kills, "", "hung kills per role (index = role id)"),
        (launcher_pid, "", "the launcher's pid"),
        (first_drone, "", "first drone id"),
        (drones, "", "number of drones"),
        (has_gateway, "", "1 = the drone side is a gateway"),
        (run_dir, "", "the run folder"),
        (nodes, "", "external nodes of drone 0"),
        (node_names, "", "their names, comma-separated"),
        (
            node_pids,
            "",
            "their pids (0: not running or started by hand)"
        ),
        (node_restarts, "", "their restarts"),
    ]
);

// ------------------------------------------------------------------------------------------------
// Roles
// ------------------------------------------------------------------------------------------------

/// The processes of a graph. The numbers are on the wire ([`Stamp::role`], [`Status::role`]).
#[repr(u32)]
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
#[allow(missing_docs)]
pub enum Role {
    Plant = 1,
    Link = 2,
    Controller = 3,
    Recorder = 4,
    Gateway = 5,
    Launcher = 6,
    /// A CLI client (`althold switch`, `status`, …).
    Tool = 7,
    /// Watches a drone's altitude against its reference (an example node: `up --with observer`).
    Observer = 8,
    /// A node of the config's `[[node]]` list (`up --node NAME=COMMAND`): a controller proposing
    /// thrust to the bank, or an observer; any language.
    External = 9,
    /// Serves the graph live over the Foxglove WebSocket protocol (`up --live`), off the loop's
    /// path: it only reads.
    Viewer = 10,
    /// Bridges the services that cross between the two parts of a split graph over Zenoh
    /// (`up --part`): one on each host.
    Tunnel = 11,
    /// Serves the mission-control page (`up --web`): watches the loop and, with `--web-control`,
    /// sends the control plane's requests as the CLI does. Off the loop's path.
    Web = 12,
}

/// Which graphs a role runs in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Modes {
    /// `up --lockstep`.
    pub lockstep: bool,
    /// `up` with the simulated plant, real time (also `--drones N`).
    pub real_time: bool,
    /// `up --drone HOST`: a real drone (or the emulator) behind the gateway.
    pub real_drone: bool,
}

impl RoleSpec {
    /// Does a graph of this kind have it?
    pub fn exists_in(&self, lockstep: bool, real_drone: bool) -> bool {
        if real_drone {
            self.modes.real_drone
        } else if lockstep {
            self.modes.lockstep
        } else {
            self.modes.real_time
        }
    }
}

/// Which host's share of a split graph this is (`up --part`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Part {
    /// The whole graph on one host (no tunnel).
    #[default]
    Whole,
    /// The drone side: the plant (or the gateway) and the tunnel.
    Drone,
    /// The ground side: link, controller bank, recorder, external nodes, and the tunnel.
    Ground,
}

impl Part {
    /// Its name in the config and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Part::Whole => "whole",
            Part::Drone => "drone",
            Part::Ground => "ground",
        }
    }
}

/// Which host of a split graph (`up --part`, [`Part`]) a role runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// The drone's host: what samples and actuates.
    Drone,
    /// The ground control unit's host.
    Ground,
    /// Both: each part has its own (the launcher, the tunnel).
    Both,
}

impl Side {
    /// Does a graph part `part` have a role of this side?
    pub fn on(self, part: Part) -> bool {
        matches!(
            (self, part),
            (_, Part::Whole)
                | (Side::Both, _)
                | (Side::Drone, Part::Drone)
                | (Side::Ground, Part::Ground)
        )
    }
}

/// When the launcher starts a role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Not started by the launcher (the launcher itself, CLI tools).
    NotStarted,
    /// Started first; the launcher waits for every one of them to be ready.
    Ground,
    /// Started once the ground side is ready, so its first sample finds every subscriber.
    DroneSide,
}

/// What the launcher runs for a role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Program {
    /// `althold node <name>`: the role is built into the `althold` binary.
    Node,
    /// An executable of this name next to the `althold` binary (a node built on its own),
    /// started with the same arguments as `althold node <name>` gets after the role.
    Executable(&'static str),
    /// The command of its `[[node]]` entry (one process per entry; none: started by hand).
    Configured,
    /// Not started by the launcher.
    None,
}

/// How many of a role a graph has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Scope {
    /// One per drone (`--drone-index` picks which).
    PerDrone,
    /// One for the whole graph (it serves every drone).
    Graph,
}

/// One row of the role table.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RoleSpec {
    /// The role.
    pub role: Role,
    /// Its name: `althold node <name>`, log prefixes, config keys (`supervision.policy`).
    pub name: &'static str,
    /// One per drone or one per graph.
    pub scope: Scope,
    /// When the launcher starts it.
    pub phase: Phase,
    /// What the launcher runs.
    pub program: Program,
    /// Started only when asked for (`up --with <name>`).
    pub optional: bool,
    /// Stop order (lower first): the drone side stops first (no new samples), then the link
    /// (no new measurements), then the controller and the readers (every delivered measurement
    /// answered), the recorder (it drains what is still queued), the tunnel last.
    pub stop_order: u8,
    /// How long it may take to stop before it is killed (ms); 0: the graph's default (about a
    /// second, more with many drones).
    pub stop_grace_ms: u64,
    /// The graphs it exists in.
    pub modes: Modes,
    /// Exits 0 by itself at the end of a `--steps` run (the others are stopped).
    pub finishes: bool,
    /// Which host of a split graph runs it.
    pub side: Side,
}

const ALL_MODES: Modes = Modes {
    lockstep: true,
    real_time: true,
    real_drone: true,
};
const NO_MODES: Modes = Modes {
    lockstep: false,
    real_time: false,
    real_drone: false,
};

/// The role table.
pub const ROLES: [RoleSpec; 12] = [
    RoleSpec {
        role: Role::Plant,
        name: "plant",
        scope: Scope::PerDrone,
        phase: Phase::DroneSide,
        stop_order: 0,
        stop_grace_ms: 0,
        modes: Modes {
            real_drone: false,
            ..ALL_MODES
        },
        program: Program::Node,
        optional: false,
        side: Side::Drone,
        finishes: true,
    },
    RoleSpec {
        role: Role::Link,
        name: "link",
        scope: Scope::PerDrone,
        phase: Phase::Ground,
        // Before the controller: once the link is gone no measurement can arrive, and the
        // controller, still running, answers every one it was given (stopped together, the
        // last delivered one could go unanswered).
        stop_order: 1,
        stop_grace_ms: 0,
        modes: ALL_MODES,
        program: Program::Node,
        optional: false,
        side: Side::Ground,
        finishes: false,
    },
    RoleSpec {
        role: Role::Controller,
        name: "controller",
        scope: Scope::PerDrone,
        phase: Phase::Ground,
        stop_order: 2,
        stop_grace_ms: 0,
        modes: ALL_MODES,
        program: Program::Node,
        optional: false,
        side: Side::Ground,
        finishes: false,
    },
    RoleSpec {
        role: Role::Recorder,
        name: "recorder",
        scope: Scope::Graph,
        phase: Phase::Ground,
        stop_order: 3,
        // It drains what is still queued and closes the file.
        stop_grace_ms: 5_000,
        modes: ALL_MODES,
        program: Program::Node,
        optional: false,
        side: Side::Ground,
        finishes: true,
    },
    RoleSpec {
        role: Role::Gateway,
        name: "gateway",
        scope: Scope::PerDrone,
        phase: Phase::DroneSide,
        stop_order: 0,
        // It hovers a flying drone, lands it and waits for the navdata to say so.
        stop_grace_ms: 10_000,
        modes: Modes {
            real_drone: true,
            ..NO_MODES
        },
        program: Program::Node,
        optional: false,
        side: Side::Drone,
        finishes: true,
    },
    RoleSpec {
        role: Role::Observer,
        name: "observer",
        scope: Scope::PerDrone,
        phase: Phase::Ground,
        program: Program::Executable("althold-observer"),
        optional: true,
        stop_order: 2,
        stop_grace_ms: 0,
        modes: ALL_MODES,
        side: Side::Ground,
        finishes: false,
    },
    RoleSpec {
        role: Role::Viewer,
        name: "viewer",
        scope: Scope::Graph,
        phase: Phase::Ground,
        program: Program::Node,
        // Started by `up --live`. Not in lockstep: there every subscriber's full buffer blocks
        // its publisher, so a viewer would pace the loop; real time drops for it instead.
        optional: true,
        stop_order: 2,
        stop_grace_ms: 0,
        modes: Modes {
            lockstep: false,
            ..ALL_MODES
        },
        side: Side::Ground,
        finishes: false,
    },
    RoleSpec {
        role: Role::Web,
        name: "web",
        scope: Scope::Graph,
        phase: Phase::Ground,
        program: Program::Node,
        // Started by `up --web`; real time only, as the viewer.
        optional: true,
        stop_order: 2,
        stop_grace_ms: 0,
        modes: Modes {
            lockstep: false,
            ..ALL_MODES
        },
        side: Side::Ground,
        finishes: false,
    },
    RoleSpec {
        role: Role::External,
        name: "external",
        scope: Scope::PerDrone,
        phase: Phase::Ground,
        program: Program::Configured,
        optional: false,
        stop_order: 2,
        stop_grace_ms: 0,
        modes: ALL_MODES,
        side: Side::Ground,
        finishes: false,
    },
    RoleSpec {
        role: Role::Tunnel,
        name: "tunnel",
        scope: Scope::Graph,
        phase: Phase::Ground,
        program: Program::Node,
        // Started by `up --part`, on both hosts.
        optional: true,
        // Last: what the others publish while they stop still crosses.
        stop_order: 4,
        stop_grace_ms: 0,
        modes: ALL_MODES,
        side: Side::Both,
        finishes: false,
    },
    RoleSpec {
        role: Role::Launcher,
        name: "launcher",
        scope: Scope::Graph,
        phase: Phase::NotStarted,
        stop_order: u8::MAX,
        stop_grace_ms: 0,
        modes: NO_MODES,
        program: Program::None,
        optional: false,
        side: Side::Both,
        finishes: false,
    },
    RoleSpec {
        role: Role::Tool,
        name: "tool",
        scope: Scope::Graph,
        phase: Phase::NotStarted,
        stop_order: u8::MAX,
        stop_grace_ms: 0,
        modes: NO_MODES,
        program: Program::None,
        optional: false,
        side: Side::Ground,
        finishes: false,
    },
];

const _: () = assert!(ROLES.len() < ROLE_SLOTS);

impl Role {
    /// Every role, in table order.
    pub const ALL: [Role; ROLES.len()] = {
        let mut all = [Role::Plant; ROLES.len()];
        let mut i = 0;
        while i < ROLES.len() {
            all[i] = ROLES[i].role;
            i += 1;
        }
        all
    };

    /// Its row of [`ROLES`].
    pub fn spec(self) -> &'static RoleSpec {
        ROLES
            .iter()
            .find(|r| r.role == self)
            .expect("every role has a row in ROLES")
    }

    /// The role with wire number `v`.
    pub fn from_u32(v: u32) -> Option<Role> {
        Self::ALL.into_iter().find(|r| *r as u32 == v)
    }

    /// Its name (`plant`, `link`, …).
    pub fn name(self) -> &'static str {
        self.spec().name
    }

    /// The role called `s`.
    pub fn parse(s: &str) -> Option<Role> {
        ROLES.iter().find(|r| r.name == s).map(|r| r.role)
    }

    /// Its slot in a per-role array of [`ROLE_SLOTS`] entries (its wire number).
    pub fn index(self) -> usize {
        self as usize
    }

    /// Names of the roles the launcher starts, for messages ("plant, link, …").
    pub fn process_names() -> String {
        ROLES
            .iter()
            .filter(|r| r.phase != Phase::NotStarted)
            .map(|r| r.name)
            .collect::<Vec<_>>()
            .join(", ")
    }
}

// ------------------------------------------------------------------------------------------------
// Services
// ------------------------------------------------------------------------------------------------

/// The QoS class of a service: [`Qos`] gives its numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum QosClass {
    /// A drone's data (one or two publishers, a few subscribers, deep buffers).
    Data,
    /// The graph-wide heartbeats: every process publishes, buffers are short.
    Status,
    /// The graph-wide faults: every process may publish, few read.
    Supervision,
    /// A control plane (request-response).
    Control,
}

/// Samples a subscriber can hold before the publisher applies backpressure. At Ts = 65 ms this is
/// over a minute of backlog per subscriber (the real-time recorder reads every 20 ms); in lockstep,
/// a full buffer blocks the publisher instead of losing the sample. It also sizes each publisher's
/// shared-memory pool (max subscribers × buffer samples), which every reader maps.
pub const SUBSCRIBER_BUFFER: usize = 1024;
/// Per service: the drone side, the link, the controller, tools (CLI, tests), and spares.
pub const MAX_PUBLISHERS: usize = 8;
/// Per service: the link or controller, the recorder, tools, and spares.
pub const MAX_SUBSCRIBERS: usize = 8;
/// Per service, including the launcher and CLI tools that look at it.
pub const MAX_NODES: usize = 16;
/// Most drones one graph carries (`althold up --drones N`): sizes the graph-wide services.
pub const MAX_DRONES: usize = 128;
/// The graph-wide services (status, supervision): every process of every drone publishes there
/// (plant, link, controller per drone, the recorder, the launcher, tools).
pub const STATUS_MAX_PUBLISHERS: usize = 3 * MAX_DRONES + 16;
/// Status subscribers: the launcher, the recorder, tools (`status`, the recorder bench's load
/// generator), and any drone-side process started by hand with `--wait-for`.
pub const STATUS_MAX_SUBSCRIBERS: usize = MAX_DRONES + 8;
/// Heartbeats are small and periodic (5 Hz per process); readers drain them every few ms, so a
/// short buffer suffices, and it keeps the many publisher-subscriber connections cheap.
pub const STATUS_BUFFER: usize = 64;
/// Samples each publisher of a drone's data keeps for a subscriber that connects late: what a
/// restarted recorder must still receive. The recorder loses, when killed, what it had not
/// flushed (a chunk closes every second) and then misses what is published until its successor
/// subscribes (the supervisor's backoff, at most `max_backoff_ms` = 2 s by default, and the
/// start): about 3.5 s, 54 samples at Ts = 65 ms. 128 holds 8.3 s and leaves 7/8 of the
/// subscriber's buffer free for the samples that keep coming. Only the recorder asks for it
/// (`althold_runtime::ports::Channel::subscriber_with_history`): everyone else starts from now.
pub const DATA_HISTORY: usize = 128;
/// The same for heartbeats: 32 beats of each process = 6.4 s (half of [`STATUS_BUFFER`]).
pub const STATUS_HISTORY: usize = 32;
/// How long the history lasts at sample period `ts_ns` (heartbeats: 5 Hz): a recorder that
/// is down longer than this (its unflushed second, the supervisor's backoff and its start)
/// loses samples. `up` checks the supervision policy against it.
pub fn history_window(ts_ns: u64) -> core::time::Duration {
    let data = core::time::Duration::from_nanos(ts_ns.saturating_mul(DATA_HISTORY as u64));
    let beats = HEARTBEAT_PERIOD * STATUS_HISTORY as u32;
    data.min(beats)
}
/// Highest event id on our event services: we notify with the default id (0) only. iceoryx2's
/// listener resets one counter per possible id on every read, so its default of 255 cost 256
/// atomic swaps per drain: measured at over a fifth of all CPU in a lockstep run.
pub const EVENT_ID_MAX: usize = 1;
/// The one event id notified on every paired event service.
pub const EVENT_ID: usize = 0;

/// The QoS numbers of a class, as every process must open the service with them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Qos {
    /// Publishers (request-response: clients).
    pub max_publishers: usize,
    /// Subscribers (request-response: servers).
    pub max_subscribers: usize,
    /// Nodes that may open the service.
    pub max_nodes: usize,
    /// Samples a subscriber buffers.
    pub subscriber_max_buffer_size: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_max_borrowed_samples: usize,
    /// Samples each publisher keeps for a late subscriber that asks for them (the recorder).
    pub history_size: usize,
    /// A full buffer never overwrites its oldest sample: the publisher's backpressure decides.
    pub enable_safe_overflow: bool,
    /// Samples a publisher may loan at once.
    pub publisher_max_loaned_samples: usize,
    /// Request-response: requests a client may have in flight.
    pub max_active_requests_per_client: usize,
    /// Paired event service: highest event id.
    pub event_id_max_value: usize,
    /// Paired event service: notifiers (= publishers or clients).
    pub max_notifiers: usize,
    /// Paired event service: listeners (= subscribers or servers).
    pub max_listeners: usize,
}

impl QosClass {
    /// Its numbers.
    pub const fn qos(self) -> Qos {
        let (max_publishers, max_subscribers, buffer, history_size) = match self {
            QosClass::Data => (
                MAX_PUBLISHERS,
                MAX_SUBSCRIBERS,
                SUBSCRIBER_BUFFER,
                DATA_HISTORY,
            ),
            QosClass::Status => (
                STATUS_MAX_PUBLISHERS,
                STATUS_MAX_SUBSCRIBERS,
                STATUS_BUFFER,
                STATUS_HISTORY,
            ),
            QosClass::Supervision => (
                STATUS_MAX_PUBLISHERS,
                MAX_SUBSCRIBERS,
                SUBSCRIBER_BUFFER,
                DATA_HISTORY,
            ),
            // Clients and servers; the event service has a notifier per client, a listener per server.
            QosClass::Control => (16, 2, 0, 0),
        };
        let max_nodes = match self {
            QosClass::Control => 32,
            _ => MAX_NODES + max_publishers + max_subscribers,
        };
        Qos {
            max_publishers,
            max_subscribers,
            max_nodes,
            subscriber_max_buffer_size: buffer,
            subscriber_max_borrowed_samples: 2,
            history_size,
            enable_safe_overflow: false,
            publisher_max_loaned_samples: 2,
            max_active_requests_per_client: 4,
            event_id_max_value: EVENT_ID_MAX,
            max_notifiers: max_publishers,
            max_listeners: max_subscribers,
        }
    }
}

/// What kind of iceoryx2 service it is.
#[derive(Debug, Clone, Copy)]
pub enum Pattern {
    /// Publish-subscribe with user header [`Stamp`].
    PublishSubscribe {
        /// Payload layout.
        payload: &'static Layout,
    },
    /// Request-response (no headers).
    RequestResponse {
        /// Request layout.
        request: &'static Layout,
        /// Response layout.
        response: &'static Layout,
    },
}

/// What the recorder does with a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Recorded {
    /// Not recorded.
    No,
    /// Every sample, every mode.
    Yes,
    /// A channel in every recording, samples only in real time: they carry wall-clock data, so
    /// a lockstep file would depend on it.
    RealTimeOnly,
    /// Every sample, in a graph that has external controllers (`[[node]]`); a graph without
    /// them records the channels it always had.
    WithExternalControllers,
    /// Every sample, in a graph whose controller adapts (`[controller.adaptive]`); a graph
    /// without it records the channels it always had.
    WithAdaptive,
    /// Every sample, in a graph that flies the simulated plant (whose dynamics `plant set` and
    /// `--at K:plant=…` change); a graph flying a drone records the channels it always had.
    WithSimulatedPlant,
}

/// Which optional channels a recording has ([`recorded_services`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Optional {
    /// The graph has external controllers (`[[node]]`): their requests and proposals.
    pub external_controllers: bool,
    /// The controller adapts: its in-flight estimate.
    pub adaptive: bool,
    /// The graph flies the simulated plant: its changes in flight.
    pub simulated_plant: bool,
}

impl Optional {
    /// Every optional channel.
    pub const ALL: Optional = Optional {
        external_controllers: true,
        adaptive: true,
        simulated_plant: true,
    };
}

/// One row of the service table.
#[derive(Debug, Clone, Copy)]
pub struct ServiceSpec {
    /// The name, with `{id}` for the drone id (graph-wide services have none).
    pub template: &'static str,
    /// Publish-subscribe or request-response, with the types.
    pub pattern: Pattern,
    /// Who publishes (request-response: who asks).
    pub publishers: &'static [Role],
    /// Who subscribes (request-response: who serves).
    pub subscribers: &'static [Role],
    /// Its QoS class.
    pub qos: QosClass,
    /// Whether the recorder keeps it.
    pub recorded: Recorded,
    /// What it carries.
    pub doc: &'static str,
}

impl ServiceSpec {
    /// Its full name for drone `id`.
    pub fn name(&self, id: u32) -> String {
        self.template.replace("{id}", &id.to_string())
    }

    /// One per drone (its name holds the id), or one for the graph.
    pub fn per_drone(&self) -> bool {
        self.template.contains("{id}")
    }

    /// Does it cross between the parts of a split graph (a publisher on one host, a
    /// subscriber on the other)? Only publish-subscribe services can: the Zenoh tunnel does not
    /// forward request-response (iceoryx2 #818), so every control plane stays with its server.
    pub fn crosses(&self) -> bool {
        if self.payload().is_none() {
            return false;
        }
        let on = |roles: &[Role], part| roles.iter().any(|r| r.spec().side.on(part));
        (on(self.publishers, Part::Drone) && on(self.subscribers, Part::Ground))
            || (on(self.publishers, Part::Ground) && on(self.subscribers, Part::Drone))
    }

    /// Does the recorder give it a channel?
    pub fn recorded(&self) -> bool {
        self.recorded != Recorded::No
    }

    /// The payload layout of a publish-subscribe service.
    pub fn payload(&self) -> Option<&'static Layout> {
        match self.pattern {
            Pattern::PublishSubscribe { payload } => Some(payload),
            Pattern::RequestResponse { .. } => None,
        }
    }
}

/// A publish-subscribe service of payload `T`: `althold_runtime::ports::open` opens it, typed.
#[derive(Debug)]
pub struct Topic<T: Wire> {
    spec: &'static ServiceSpec,
    _payload: PhantomData<fn() -> T>,
}

impl<T: Wire> Clone for Topic<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T: Wire> Copy for Topic<T> {}

impl<T: Wire> Topic<T> {
    const fn new(spec: &'static ServiceSpec) -> Self {
        Topic {
            spec,
            _payload: PhantomData,
        }
    }
    /// Its row of the table.
    pub fn spec(&self) -> &'static ServiceSpec {
        self.spec
    }
    /// Its full name for drone `id`.
    pub fn name(&self, id: u32) -> String {
        self.spec.name(id)
    }
}

/// A request-response service: [`crate::control`] opens it, typed.
#[derive(Debug)]
pub struct ControlPlane<Req: Wire, Resp: Wire> {
    spec: &'static ServiceSpec,
    _types: PhantomData<fn() -> (Req, Resp)>,
}

impl<Req: Wire, Resp: Wire> Clone for ControlPlane<Req, Resp> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<Req: Wire, Resp: Wire> Copy for ControlPlane<Req, Resp> {}

impl<Req: Wire, Resp: Wire> ControlPlane<Req, Resp> {
    const fn new(spec: &'static ServiceSpec) -> Self {
        ControlPlane {
            spec,
            _types: PhantomData,
        }
    }
    /// Its row of the table.
    pub fn spec(&self) -> &'static ServiceSpec {
        self.spec
    }
    /// Its full name for drone `id`.
    pub fn name(&self, id: u32) -> String {
        self.spec.name(id)
    }
}

const fn data<T: Wire>(
    template: &'static str,
    publishers: &'static [Role],
    subscribers: &'static [Role],
    qos: QosClass,
    recorded: Recorded,
    doc: &'static str,
) -> ServiceSpec {
    ServiceSpec {
        template,
        pattern: Pattern::PublishSubscribe {
            payload: &T::LAYOUT,
        },
        publishers,
        subscribers,
        qos,
        recorded,
        doc,
    }
}

const fn control<Req: Wire, Resp: Wire>(
    template: &'static str,
    clients: &'static [Role],
    servers: &'static [Role],
    doc: &'static str,
) -> ServiceSpec {
    ServiceSpec {
        template,
        pattern: Pattern::RequestResponse {
            request: &Req::LAYOUT,
            response: &Resp::LAYOUT,
        },
        publishers: clients,
        subscribers: servers,
        qos: QosClass::Control,
        recorded: Recorded::No,
        doc,
    }
}

use QosClass::{Data, Status as StatusQos, Supervision};
use Role::{
    Controller, External, Gateway, Launcher, Link, Observer, Plant, Recorder, Tool, Tunnel, Viewer,
    Web,
};

/// The service table, in the order the recorder writes its channels (the first drone's, then
/// the graph-wide ones between them, as recordings have always had them).
pub const SERVICES: [&ServiceSpec; 19] = [
    DRONE_MEASUREMENT.spec,
    GNC_MEASUREMENT.spec,
    GNC_COMMAND.spec,
    DRONE_COMMAND.spec,
    GNC_REFERENCE.spec,
    GNC_EVENT.spec,
    LINK_EVENT.spec,
    SUPERVISION.spec,
    SIM_STEP.spec,
    STATUS.spec,
    GNC_CONTROL.spec,
    LINK_CONTROL.spec,
    DRONE_CONTROL.spec,
    SUPERVISOR.spec,
    GNC_EXT_REQUEST.spec,
    GNC_EXT_PROPOSAL.spec,
    GNC_ESTIMATE.spec,
    PLANT_EVENT.spec,
    PLANT_CONTROL.spec,
];

/// Measurements as sampled on the drone: plant/gateway → link.
pub const DRONE_MEASUREMENT: Topic<Measurement> = Topic::new(&data::<Measurement>(
    "drone/{id}/measurement",
    &[Plant, Gateway],
    &[Link, Recorder, Observer, Viewer],
    Data,
    Recorded::Yes,
    "altitude samples y(k) as taken on the drone",
));
/// Measurements as delivered to the ground: link → controller.
pub const GNC_MEASUREMENT: Topic<Measurement> = Topic::new(&data::<Measurement>(
    "gnc/{id}/measurement",
    &[Link],
    &[Controller, Recorder, Viewer, Web],
    Data,
    Recorded::Yes,
    "altitude samples as delivered to the ground (after the downlink)",
));
/// Commands as sent by the ground: controller → link.
pub const GNC_COMMAND: Topic<Command> = Topic::new(&data::<Command>(
    "gnc/{id}/command",
    &[Controller],
    &[Link, Recorder, Viewer, Web],
    Data,
    Recorded::Yes,
    "thrust commands u(k) as sent by the ground",
));
/// Commands as delivered to the drone: link → plant/gateway.
pub const DRONE_COMMAND: Topic<Command> = Topic::new(&data::<Command>(
    "drone/{id}/command",
    &[Link],
    &[Plant, Gateway, Recorder, Viewer],
    Data,
    Recorded::Yes,
    "thrust commands as delivered to the drone (after the uplink)",
));
/// The reference in force, announced by the controller at start and on every change.
pub const GNC_REFERENCE: Topic<Reference> = Topic::new(&data::<Reference>(
    "gnc/{id}/reference",
    &[Controller],
    &[Recorder, Observer, Viewer],
    Data,
    Recorded::Yes,
    "the reference in force, at start and on every change",
));
/// Changes as they took effect (switch, retune, reference): controller → recorder.
pub const GNC_EVENT: Topic<ControlEvent> = Topic::new(&data::<ControlEvent>(
    "gnc/{id}/event",
    &[Controller],
    &[Recorder, Viewer, Web],
    Data,
    Recorded::Yes,
    "switches, retunes and reference changes as they took effect",
));
/// The self-tuning GMVSS's in-flight estimate: controller → recorder, viewer, `top`.
pub const GNC_ESTIMATE: Topic<Estimate> = Topic::new(&data::<Estimate>(
    "gnc/{id}/estimate",
    &[Controller],
    &[Recorder, Viewer, Tool],
    Data,
    Recorded::WithAdaptive,
    "the self-tuning GMVSS's in-flight estimate, its uncertainty and prediction error",
));
/// The simulated drone's dynamics as changed in flight: plant → recorder.
pub const PLANT_EVENT: Topic<PlantEvent> = Topic::new(&data::<PlantEvent>(
    "drone/{id}/plant/event",
    &[Plant],
    &[Recorder, Viewer],
    Data,
    Recorded::WithSimulatedPlant,
    "the simulated drone's gain, mass and extra delay as they took effect in flight",
));
/// Impairment changes as they took effect: link → recorder.
pub const LINK_EVENT: Topic<LinkEvent> = Topic::new(&data::<LinkEvent>(
    "link/{id}/event",
    &[Link],
    &[Recorder, Viewer, Web],
    Data,
    Recorded::Yes,
    "impairment specs as they took effect",
));
/// Faults and recoveries (failsafe transitions, restarts): plant/gateway and launcher → recorder.
pub const SUPERVISION: Topic<SupervisionEvent> = Topic::new(&data::<SupervisionEvent>(
    "graph/supervision",
    &[Plant, Gateway, Launcher],
    &[Recorder, Tool, Viewer, Web],
    Supervision,
    Recorded::Yes,
    "faults and recoveries: failsafe transitions, deaths, restarts",
));
/// Lockstep barrier: link → plant.
pub const SIM_STEP: Topic<StepDone> = Topic::new(&data::<StepDone>(
    "sim/{id}/step",
    &[Link],
    &[Plant, Recorder, Viewer],
    Data,
    Recorded::Yes,
    "lockstep: every consequence of a tick has been delivered",
));
/// Heartbeats and lifecycle of every process of the graph.
pub const STATUS: Topic<Status> = Topic::new(&data::<Status>(
    "graph/status",
    &[
        Plant, Link, Controller, Recorder, Gateway, Launcher, Observer, External, Viewer, Tunnel,
        Web,
    ],
    &[Launcher, Recorder, Tool, Plant, Gateway, Viewer],
    StatusQos,
    Recorded::RealTimeOnly,
    "heartbeats and lifecycle of every process (5 Hz, wall clock)",
));
/// What the controller asks the external controllers for every sample: controller → nodes.
pub const GNC_EXT_REQUEST: Topic<ProposalRequest> = Topic::new(&data::<ProposalRequest>(
    "gnc/{id}/ext/request",
    &[Controller],
    &[External, Recorder, Viewer],
    Data,
    Recorded::WithExternalControllers,
    "every accepted measurement with the reference in force and u(k-1), for the external controllers",
));
/// The external controllers' proposals: nodes → controller (the single writer of the command).
pub const GNC_EXT_PROPOSAL: Topic<Proposal> = Topic::new(&data::<Proposal>(
    "gnc/{id}/ext/proposal",
    &[External],
    &[Controller, Recorder, Viewer],
    Data,
    Recorded::WithExternalControllers,
    "each external controller's proposed u(k), one per request",
));
/// Control plane of the controller: CLI → controller.
pub const GNC_CONTROL: ControlPlane<ControlRequest, ControlResponse> =
    ControlPlane::new(&control::<ControlRequest, ControlResponse>(
        "gnc/{id}/control",
        &[Tool, Launcher],
        &[Controller],
        "switch, tune, reference, status (althold switch|tune|ref|status)",
    ));
/// Control plane of drone `<id>`'s link: CLI → link.
pub const LINK_CONTROL: ControlPlane<LinkRequest, LinkResponse> =
    ControlPlane::new(&control::<LinkRequest, LinkResponse>(
        "link/{id}/control",
        &[Tool, Launcher],
        &[Link],
        "impairment set, show, clear, reset (althold link)",
    ));
/// Control plane of drone `<id>`'s gateway: CLI → gateway.
pub const DRONE_CONTROL: ControlPlane<DroneRequest, DroneResponse> =
    ControlPlane::new(&control::<DroneRequest, DroneResponse>(
        "drone/{id}/control",
        &[Tool],
        &[Gateway],
        "takeoff, land, emergency, show (althold drone)",
    ));
/// Control plane of drone `<id>`'s simulated plant: CLI → plant.
pub const PLANT_CONTROL: ControlPlane<PlantRequest, PlantResponse> =
    ControlPlane::new(&control::<PlantRequest, PlantResponse>(
        "drone/{id}/plant/control",
        &[Tool],
        &[Plant],
        "the simulated drone's gain, mass, extra delay in flight (althold plant)",
    ));
/// The launcher's supervisor: restarts per process, for `althold status`.
pub const SUPERVISOR: ControlPlane<SupervisorRequest, SupervisorResponse> =
    ControlPlane::new(&control::<SupervisorRequest, SupervisorResponse>(
        "graph/supervisor",
        &[Tool],
        &[Launcher],
        "restarts, pids and the run folder (althold status)",
    ));

/// The services the recorder writes for a graph of drones `first .. first + drones`, in channel
/// order: the first drone's with the graph-wide ones among them ([`SERVICES`] order), then each
/// further drone's own, with the `optional` channels the graph has.
pub fn recorded_services(
    first: u32,
    drones: u32,
    optional: Optional,
) -> Vec<(String, &'static ServiceSpec)> {
    let kept = |s: &&&ServiceSpec| match s.recorded {
        Recorded::No => false,
        Recorded::WithExternalControllers => optional.external_controllers,
        Recorded::WithAdaptive => optional.adaptive,
        Recorded::WithSimulatedPlant => optional.simulated_plant,
        Recorded::Yes | Recorded::RealTimeOnly => true,
    };
    let mut out: Vec<(String, &'static ServiceSpec)> = SERVICES
        .iter()
        .filter(kept)
        .map(|s| (s.name(first), *s))
        .collect();
    for id in first + 1..first + drones {
        out.extend(
            SERVICES
                .iter()
                .filter(|s| s.per_drone())
                .filter(kept)
                .map(|s| (s.name(id), *s)),
        );
    }
    out
}

/// How often every process publishes its heartbeat.
pub const HEARTBEAT_PERIOD: core::time::Duration = core::time::Duration::from_millis(200);

/// The version of the node protocol (docs/node-protocol.md) this build speaks.
pub const NODE_PROTOCOL_VERSION: u32 = 1;

/// How long a node has to exit after SIGTERM before the launcher kills it (rule X1): the
/// launcher's stop grace for one drone, rounded down.
pub const NODE_STOP_GRACE: core::time::Duration = core::time::Duration::from_secs(1);

/// Which picture of the graph [`picture`] draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Picture {
    /// Mermaid (`flowchart`), which GitHub renders in Markdown.
    Mermaid,
    /// Graphviz DOT.
    Dot,
}

/// The roles on the loop's path: what [`picture`] draws with `loop_only`.
const LOOP_ROLES: [Role; 5] = [
    Role::Plant,
    Role::Gateway,
    Role::Link,
    Role::Controller,
    Role::External,
];

/// The graph table drawn: every role a node, every publish-subscribe service a node between
/// who publishes and who subscribes (solid), every request-response service an edge from who
/// asks to who serves (dashed). `loop_only`: only the loop's path (plant or gateway, link,
/// controller, external controllers) and one node for what the recorder and the viewer read.
/// Generated from [`SERVICES`] alone, so the README's picture is this output (a test compares
/// them) and cannot drift from the table.
pub fn picture(kind: Picture, loop_only: bool) -> String {
    use std::fmt::Write;
    let drawn = |r: &Role| !loop_only || LOOP_ROLES.contains(r);
    let on_loop = |s: &ServiceSpec| {
        !loop_only
            || (s.payload().is_some()
                && s.per_drone()
                && s.publishers.iter().any(drawn)
                && s.subscribers.iter().any(drawn))
    };
    let mut roles: Vec<Role> = Vec::new();
    for s in SERVICES.iter().filter(|s| on_loop(s)) {
        for r in s
            .publishers
            .iter()
            .chain(s.subscribers)
            .filter(|r| drawn(r))
        {
            if !roles.contains(r) {
                roles.push(*r);
            }
        }
    }
    if loop_only {
        roles.extend([Role::Recorder, Role::Viewer]);
    }
    let role_id = |r: &Role| format!("r_{}", r.name());
    let mut out = String::new();
    // Writing to a String cannot fail.
    let mut line = |text: String| {
        let _ = writeln!(out, "{text}");
    };
    match kind {
        Picture::Mermaid => {
            line("flowchart LR".into());
            for r in &roles {
                line(format!("    {}([{}])", role_id(r), r.name()));
            }
        }
        Picture::Dot => {
            line("digraph althold {".into());
            line("    rankdir=LR;".into());
            line("    node [fontname=\"Helvetica\"];".into());
            for r in &roles {
                line(format!(
                    "    {} [label=\"{}\", shape=box, style=rounded];",
                    role_id(r),
                    r.name()
                ));
            }
        }
    }
    for (i, s) in SERVICES.iter().enumerate() {
        if !on_loop(s) {
            continue;
        }
        let service = format!("s_{i}");
        match (s.pattern, kind) {
            (Pattern::PublishSubscribe { .. }, Picture::Mermaid) => {
                line(format!("    {service}[/\"{}\"/]", s.template));
                for r in s.publishers.iter().filter(|r| drawn(r)) {
                    line(format!("    {} --> {service}", role_id(r)));
                }
                for r in s.subscribers.iter().filter(|r| drawn(r)) {
                    line(format!("    {service} --> {}", role_id(r)));
                }
            }
            (Pattern::PublishSubscribe { .. }, Picture::Dot) => {
                line(format!(
                    "    {service} [label=\"{}\", shape=parallelogram];",
                    s.template
                ));
                for r in s.publishers.iter().filter(|r| drawn(r)) {
                    line(format!("    {} -> {service};", role_id(r)));
                }
                for r in s.subscribers.iter().filter(|r| drawn(r)) {
                    line(format!("    {service} -> {};", role_id(r)));
                }
            }
            (Pattern::RequestResponse { .. }, Picture::Mermaid) => {
                for a in s.publishers {
                    for b in s.subscribers {
                        line(format!(
                            "    {} -.->|\"{}\"| {}",
                            role_id(a),
                            s.template,
                            role_id(b)
                        ));
                    }
                }
            }
            (Pattern::RequestResponse { .. }, Picture::Dot) => {
                for a in s.publishers {
                    for b in s.subscribers {
                        line(format!(
                            "    {} -> {} [label=\"{}\", style=dashed];",
                            role_id(a),
                            role_id(b),
                            s.template
                        ));
                    }
                }
            }
        }
    }
    if loop_only {
        let readers = format!("{} {}", role_id(&Role::Recorder), role_id(&Role::Viewer));
        match kind {
            Picture::Mermaid => {
                line("    recorded[/\"every recorded service\"/]".into());
                line(format!("    recorded --> {}", readers.replace(' ', " & ")));
            }
            Picture::Dot => {
                line(
                    "    recorded [label=\"every recorded service\", shape=parallelogram];".into(),
                );
                line(format!("    recorded -> {{{readers}}};"));
            }
        }
    }
    if kind == Picture::Dot {
        line("}".into());
    }
    out
}

#[cfg(test)]
mod tests {
    /// The full picture names every service of the table and every role on it; the loop's
    /// only the loop's data path; DOT's braces close.
    #[test]
    fn the_pictures_are_the_table() {
        for kind in [Picture::Mermaid, Picture::Dot] {
            let full = picture(kind, false);
            for s in SERVICES {
                assert!(
                    full.contains(s.template),
                    "{kind:?}: {} missing",
                    s.template
                );
                for r in s.publishers.iter().chain(s.subscribers) {
                    assert!(full.contains(&format!("r_{}", r.name())), "{kind:?}: {r:?}");
                }
            }
            let small = picture(kind, true);
            for t in [
                "drone/{id}/measurement",
                "gnc/{id}/command",
                "gnc/{id}/ext/proposal",
            ] {
                assert!(small.contains(t), "{kind:?}: {t}");
            }
            for t in [
                "graph/status",
                "gnc/{id}/control",
                "gnc/{id}/event",
                "r_tool",
            ] {
                assert!(
                    !small.contains(t),
                    "{kind:?}: {t} is not on the loop's path"
                );
            }
            assert!(small.contains("every recorded service"));
        }
        let dot = picture(Picture::Dot, false);
        assert_eq!(dot.matches('{').count(), dot.matches('}').count());
        assert!(dot.trim_end().ends_with('}'));
    }

    use super::*;

    /// Every layout is whole: fields in offset order, none overlapping, each aligned, padding
    /// only where `repr(C)` puts it, and the size a C compiler would give.
    fn check(l: &Layout) {
        let mut end: usize = 0;
        let mut align = 1;
        for f in l.fields {
            let a = match f.ty {
                FieldType::Prim(p) | FieldType::Array(p, _) => p.size(),
                FieldType::Struct(s) => s.align,
            };
            align = align.max(a);
            let expected = end.next_multiple_of(a);
            assert_eq!(f.offset, expected, "{}.{}", l.type_name, f.name);
            end = f.offset + f.ty.size();
            if let FieldType::Struct(s) = f.ty {
                check(s);
            }
        }
        assert_eq!(l.align, align, "{} alignment", l.type_name);
        assert_eq!(l.size, end.next_multiple_of(align), "{} size", l.type_name);
    }

    #[test]
    fn layouts_are_complete_and_match_the_rust_types() {
        for s in SERVICES {
            match s.pattern {
                Pattern::PublishSubscribe { payload } => check(payload),
                Pattern::RequestResponse { request, response } => {
                    check(request);
                    check(response);
                }
            }
        }
        check(&Stamp::LAYOUT);
        // The names a foreign process must declare are iceoryx2's own.
        fn name_of<T: Wire>() {
            // SAFETY: type_name only returns the `#[type_name]` string.
            assert_eq!(T::LAYOUT.type_name, unsafe {
                <T as ZeroCopySend>::type_name()
            });
        }
        name_of::<Stamp>();
        name_of::<Measurement>();
        name_of::<Command>();
        name_of::<Reference>();
        name_of::<ControlEvent>();
        name_of::<Estimate>();
        name_of::<LinkEvent>();
        name_of::<SupervisionEvent>();
        name_of::<StepDone>();
        name_of::<Status>();
        name_of::<ControlRequest>();
        name_of::<ControlResponse>();
        name_of::<LinkRequest>();
        name_of::<LinkResponse>();
        name_of::<DroneRequest>();
        name_of::<DroneResponse>();
        name_of::<SupervisorRequest>();
        name_of::<SupervisorResponse>();
        name_of::<PlantEvent>();
        name_of::<PlantRequest>();
        name_of::<PlantResponse>();
    }

    #[test]
    fn recorded_json_has_exactly_the_layout_fields() {
        // The recorder writes serde's JSON of each payload: its keys are the layout's fields.
        fn keys<T: Wire + Default + serde::Serialize>() {
            let v = serde_json::to_value(T::default()).unwrap();
            let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
            let mut fields: Vec<&str> = T::LAYOUT.fields.iter().map(|f| f.name).collect();
            fields.sort_unstable();
            let mut keys = keys;
            keys.sort_unstable();
            assert_eq!(keys, fields, "{}", T::LAYOUT.type_name);
        }
        keys::<Measurement>();
        keys::<Command>();
        keys::<Reference>();
        keys::<ControlEvent>();
        keys::<Estimate>();
        keys::<PlantEvent>();
        keys::<SupervisionEvent>();
        keys::<StepDone>();
        keys::<Status>();
        keys::<Stamp>();
    }

    #[test]
    fn names_and_roles() {
        assert_eq!(GNC_COMMAND.name(7), "gnc/7/command");
        assert_eq!(STATUS.name(7), "graph/status");
        assert!(!STATUS.spec().per_drone());
        for r in Role::ALL {
            assert_eq!(Role::parse(r.name()), Some(r));
            assert_eq!(Role::from_u32(r as u32), Some(r));
            assert!(r.index() < ROLE_SLOTS);
        }
        let names: Vec<&str> = SERVICES.iter().map(|s| s.template).collect();
        let mut unique = names.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), names.len(), "a service is in the table twice");
    }

    #[test]
    fn recorder_layout_is_the_historic_one() {
        let historic = [
            "drone/0/measurement",
            "gnc/0/measurement",
            "gnc/0/command",
            "drone/0/command",
            "gnc/0/reference",
            "gnc/0/event",
            "link/0/event",
            "graph/supervision",
            "sim/0/step",
            "graph/status",
        ];
        let one: Vec<String> = recorded_services(0, 1, Optional::default())
            .into_iter()
            .map(|c| c.0)
            .collect();
        assert_eq!(one, historic);
        let two = recorded_services(4, 2, Optional::default());
        assert_eq!(two.len(), 18);
        assert_eq!(two[10].0, "drone/5/measurement");
        assert_eq!(two[17].0, "sim/5/step");
        // With external controllers: their two channels after the historic ones, per drone.
        let ext: Vec<String> = recorded_services(
            0,
            1,
            Optional {
                external_controllers: true,
                adaptive: false,
                simulated_plant: false,
            },
        )
        .into_iter()
        .map(|c| c.0)
        .collect();
        assert_eq!(ext[..10], historic);
        assert_eq!(ext[10..], ["gnc/0/ext/request", "gnc/0/ext/proposal"]);
        let two = recorded_services(
            4,
            2,
            Optional {
                external_controllers: true,
                adaptive: false,
                simulated_plant: false,
            },
        );
        assert_eq!(two.len(), 22);
        assert_eq!(two[21].0, "gnc/5/ext/proposal");
    }
}
