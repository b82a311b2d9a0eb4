//! The control plane's requests and responses: iceoryx2 request-response payloads with answers.
//! The controller process serves `gnc/<id>/control` (`althold switch|tune|ref|status`), the link
//! serves `link/<id>/control` (`althold link set|show`), the plant `drone/<id>/plant/control`, the
//! launcher `graph/supervisor`. The ports that carry them are the runtime's
//! (`althold_runtime::control`).

use crate::text::{NODE_NAME_LEN, NodeName, SpecText};
use crate::text::{fixed_text, read_text, write_cut};
use iceoryx2::prelude::*;

wire_enum! {
    /// What a [`ControlRequest`] asks for (`ControlRequest::op`).
    pub enum ControlOp {
        /// Activate `controller`.
        Switch = 1 => "switch",
        /// Retune GMVSS to `ny`, `lambda`.
        Tune = 2 => "tune",
        /// Move the reference to `y_r_m`.
        Reference = 3 => "reference",
        /// Nothing but the state.
        Status = 4 => "status",
        /// The self-tuning GMVSS: `adapt` 1 on, 2 off, 0 its state only.
        Adapt = 5 => "adapt",
    }
}

/// A request to the controller (`gnc/<id>/control`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::ControlRequest")]
pub struct ControlRequest {
    /// 1 switch, 2 tune, 3 reference, 4 status, 5 adapt.
    pub op: u32,
    /// SWITCH: the controller id to activate (`sample::ControllerKind` as u32), or 0 for the
    /// external controller named `node`.
    pub controller: u32,
    /// TUNE: Ny.
    pub ny: u64,
    /// TUNE: λ.
    pub lambda: f64,
    /// REFERENCE: y_r in metres.
    pub y_r_m: f64,
    /// TUNE: 1 = apply even if the closed-loop check fails.
    pub force: u32,
    /// ADAPT: 1 on, 2 off, 0 the state only.
    pub adapt: u32,
    /// Who asks ([`crate::sample::origin`]): recorded in the change's event.
    pub origin: u32,
    /// SWITCH with `controller` = 0: the external controller's node name (`switch ext:NAME`).
    pub node: NodeName,
}

/// Room for a response's message: the longest reason althold gives (a refused tuning's
/// closed-loop check, with its figures) takes a few hundred bytes; a reason is never cut.
pub const MESSAGE_LEN: usize = 2048;

/// The answer: ok or an error with its reason, and the controller's state after the request.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("althold::ControlResponse")]
pub struct ControlResponse {
    /// 1 = done.
    pub ok: u32,
    /// Active controller id.
    pub active: u32,
    /// Switches so far.
    pub switches: u64,
    /// Retunes so far.
    pub retunes: u64,
    /// The first sample k the change applies to (a change takes effect at a sample boundary).
    pub effective_k: u64,
    /// GMVSS Ny.
    pub ny: u64,
    /// GMVSS lambda.
    pub lambda: f64,
    /// P gain.
    pub kp: f64,
    /// Reference (m).
    pub y_r_m: f64,
    /// Last measurement seq.
    pub last_seq: u64,
    /// Last measured altitude (m).
    pub last_y_m: f64,
    /// Last thrust.
    pub last_u: f64,
    /// Measurements handled.
    pub processed: u64,
    /// Measurements rejected.
    pub rejected: u64,
    /// Samples an active external controller did not answer in time (the fallback answered).
    pub ext_misses: u64,
    /// External proposals refused (not finite) or clamped (outside [-1, 1]).
    pub ext_refused: u64,
    /// Times the bank fell back from an external controller by itself.
    pub ext_fallbacks: u64,
    /// Accepted measurements more than [`crate::sample::BAND_M`] from the reference in force.
    pub out_of_band: u64,
    /// Controller pid.
    pub pid: u32,
    /// Bytes of message.
    pub message_len: u32,
    /// The external controller whose proposal the sample being answered waits for (empty:
    /// none): what a stalled lockstep run waits for.
    pub waiting_for: NodeName,
    /// The pid each external controller (the config's controller nodes, in order) proposes
    /// from, 0 before its first proposal: names a node started by hand in `status`.
    pub external_pids: [u32; MAX_NODES],
    /// UTF-8 message.
    pub message: [u8; MESSAGE_LEN],
}

impl Default for ControlResponse {
    fn default() -> Self {
        Self {
            ok: 0,
            active: 0,
            switches: 0,
            retunes: 0,
            effective_k: 0,
            ny: 0,
            lambda: 0.0,
            kp: 0.0,
            y_r_m: 0.0,
            last_seq: 0,
            last_y_m: 0.0,
            last_u: 0.0,
            processed: 0,
            rejected: 0,
            ext_misses: 0,
            ext_refused: 0,
            ext_fallbacks: 0,
            out_of_band: 0,
            pid: 0,
            message_len: 0,
            waiting_for: NodeName::default(),
            external_pids: [0; MAX_NODES],
            message: [0; MESSAGE_LEN],
        }
    }
}

wire_enum! {
    /// What a [`LinkRequest`] asks for (`LinkRequest::op`).
    pub enum LinkOp {
        /// Replace the spec of the directions given (both validated before either changes).
        Set = 1 => "set",
        /// Nothing but the state.
        Show = 2 => "show",
        /// A perfect link both ways (no delay, no loss).
        Clear = 3 => "clear",
        /// Back to the specs the graph started with.
        Reset = 4 => "reset",
    }
}

/// A request to the link (`link/<id>/control`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::LinkRequest")]
pub struct LinkRequest {
    /// 1 set, 2 show, 3 clear, 4 reset.
    pub op: u32,
    /// Set: 1 = replace the uplink spec.
    pub set_uplink: u32,
    /// Set: 1 = replace the downlink spec.
    pub set_downlink: u32,
    /// Who asks ([`crate::sample::origin`]): a change from the page is announced as
    /// [`crate::sample::link_cause::CHANGE_FROM_WEB`].
    pub origin: u32,
    /// Uplink spec.
    pub uplink: SpecText,
    /// Downlink spec.
    pub downlink: SpecText,
}

/// One direction's spec and live counters.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::LinkDirection")]
pub struct LinkDirection {
    /// Spec in force.
    pub spec: SpecText,
    /// Samples that entered.
    pub sent: u64,
    /// Samples delivered.
    pub delivered: u64,
    /// Lost by the loss model.
    pub dropped_model: u64,
    /// Lost to the queue limit.
    pub dropped_limit: u64,
    /// Duplicated.
    pub duplicated: u64,
    /// Reordered.
    pub reordered: u64,
    /// In flight.
    pub queued: u64,
    /// In flight longer than the spec in force delays a sample (held by an earlier spec, or
    /// queued behind a rate).
    pub overdue: u64,
    /// Released earlier than they were due by changes of spec.
    pub released_early: u64,
    /// Mean delay (ms).
    pub delay_mean_ms: f64,
    /// Median delay (ms).
    pub delay_p50_ms: f64,
    /// 99th percentile delay (ms).
    pub delay_p99_ms: f64,
}

/// The link's answer: both directions' specs and counters.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("althold::LinkResponse")]
pub struct LinkResponse {
    /// 1 = done.
    pub ok: u32,
    /// Bytes of message.
    pub message_len: u32,
    /// UTF-8 message.
    pub message: [u8; MESSAGE_LEN],
    /// Uplink state.
    pub uplink: LinkDirection,
    /// Downlink state.
    pub downlink: LinkDirection,
}

impl Default for LinkResponse {
    fn default() -> Self {
        Self {
            ok: 0,
            message_len: 0,
            message: [0; MESSAGE_LEN],
            uplink: LinkDirection::default(),
            downlink: LinkDirection::default(),
        }
    }
}

wire_enum! {
    /// What a [`DroneRequest`] asks the gateway for (`DroneRequest::op`).
    pub enum DroneOp {
        /// Nothing but the state.
        Show = 1 => "show",
        /// Take off (answered once navdata shows it flying).
        Takeoff = 2 => "takeoff",
        /// Land (answered once navdata shows it landed).
        Land = 3 => "land",
        /// Cut the motors.
        Emergency = 4 => "emergency",
    }
}

/// A request to the gateway (`drone/<id>/control`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::DroneRequest")]
pub struct DroneRequest {
    /// 1 show, 2 takeoff, 3 land, 4 emergency.
    pub op: u32,
    /// Who asks ([`crate::sample::origin`]): recorded as the `code` of the commanded action's
    /// supervision event.
    pub origin: u32,
}

/// The gateway's view of the drone link.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("althold::DroneResponse")]
pub struct DroneResponse {
    /// 1 = done.
    pub ok: u32,
    /// Bytes of message.
    pub message_len: u32,
    /// UTF-8 message.
    pub message: [u8; MESSAGE_LEN],
    /// Navdata packets accepted per second (last second).
    pub navdata_rate_hz: f64,
    /// Last navdata sequence number.
    pub last_navdata_seq: u64,
    /// The drone's state bits of the last navdata.
    pub state: u32,
    /// Local navdata port.
    pub navdata_port_local: u32,
    /// Datagrams from anyone but the drone, dropped.
    pub dropped_foreign: u64,
    /// Navdata that did not parse or had a bad checksum.
    pub rejected_navdata: u64,
    /// Navdata not newer than the last one.
    pub stale_navdata: u64,
    /// Commands that were not finite.
    pub rejected_commands: u64,
    /// AT commands sent.
    pub at_sent: u64,
    /// Navdata stream restarts.
    pub navdata_restarts: u64,
    /// Times the drone stopped following the gateway's AT sequence and the gateway reset it.
    pub at_resyncs: u64,
}

impl Default for DroneResponse {
    fn default() -> Self {
        Self {
            ok: 0,
            message_len: 0,
            message: [0; MESSAGE_LEN],
            navdata_rate_hz: 0.0,
            last_navdata_seq: 0,
            state: 0,
            navdata_port_local: 0,
            dropped_foreign: 0,
            rejected_navdata: 0,
            stale_navdata: 0,
            rejected_commands: 0,
            at_sent: 0,
            navdata_restarts: 0,
            at_resyncs: 0,
        }
    }
}

wire_enum! {
    /// What a [`PlantRequest`] asks the simulated plant for (`PlantRequest::op`).
    pub enum PlantOp {
        /// Nothing but the dynamics in force.
        Show = 1 => "show",
        /// Change the keys given from the next tick on.
        Set = 2 => "set",
    }
}

/// A request to the simulated plant (`drone/<id>/plant/control`): change the drone in flight.
/// A key left as it is (NaN, or `extra_delay` −1) keeps its value.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("althold::PlantRequest")]
pub struct PlantRequest {
    /// The factor on B, or NaN to keep it.
    pub gain: f64,
    /// The mass relative to the configured one, or NaN to keep it.
    pub mass: f64,
    /// Samples of extra delay, or −1 to keep it.
    pub extra_delay: i32,
    /// 1 show, 2 set.
    pub op: u32,
    /// Who asks ([`crate::sample::origin`]): the plant event's `origin`.
    pub origin: u32,
    /// Reserved.
    pub _reserved: u32,
}

impl Default for PlantRequest {
    fn default() -> Self {
        Self {
            gain: f64::NAN,
            mass: f64::NAN,
            extra_delay: -1,
            op: PlantOp::Show as u32,
            origin: 0,
            _reserved: 0,
        }
    }
}

impl PlantRequest {
    /// A request to make `change`.
    pub fn set(change: &PlantChange, origin: u32) -> Self {
        Self {
            gain: change.gain.unwrap_or(f64::NAN),
            mass: change.mass.unwrap_or(f64::NAN),
            extra_delay: change.extra_delay.map_or(-1, |n| n as i32),
            op: PlantOp::Set as u32,
            origin,
            _reserved: 0,
        }
    }

    /// The change it asks for, checked as `plant=…` is.
    pub fn change(&self) -> anyhow::Result<PlantChange> {
        let factor = |key, g: f64| (!g.is_nan()).then(|| PlantChange::check_factor(key, g));
        let gain = factor("gain", self.gain).transpose()?;
        let mass = factor("mass", self.mass).transpose()?;
        let extra_delay = match self.extra_delay {
            -1 => None,
            n if n >= 0 => Some(PlantChange::check_extra_delay(n as u32)?),
            n => anyhow::bail!("extra_delay {n} is not a number of samples"),
        };
        let change = PlantChange {
            gain,
            mass,
            extra_delay,
        };
        if change == PlantChange::default() {
            anyhow::bail!("nothing to change: give gain=G, mass=M and/or extra_delay=N");
        }
        Ok(change)
    }
}

/// The plant's answer: the dynamics in force (after the change, for a set: it takes effect at
/// tick `k`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("althold::PlantResponse")]
pub struct PlantResponse {
    /// 1 = done.
    pub ok: u32,
    /// Bytes of message.
    pub message_len: u32,
    /// UTF-8 message.
    pub message: [u8; MESSAGE_LEN],
    /// The tick the change takes effect at (show: the next tick).
    pub k: u64,
    /// The factor on B.
    pub gain: f64,
    /// The mass relative to the configured one.
    pub mass: f64,
    /// Samples of extra delay.
    pub extra_delay: u32,
    /// Reserved.
    pub _reserved: u32,
}

impl Default for PlantResponse {
    fn default() -> Self {
        Self {
            ok: 0,
            message_len: 0,
            message: [0; MESSAGE_LEN],
            k: 0,
            gain: 1.0,
            mass: 1.0,
            extra_delay: 0,
            _reserved: 0,
        }
    }
}

/// Highest `plant=gain=G` (and `mass=M`) accepted: beyond it the drone is another machine.
pub const MAX_PLANT_GAIN: f64 = 5.0;
/// Lowest `plant=gain=G` and `mass=M` accepted.
pub const MIN_PLANT_GAIN: f64 = 0.05;
/// Most samples of extra delay `plant=extra_delay=N` accepts (1.3 s at the paper's Ts).
pub const MAX_EXTRA_DELAY: u32 = 20;

/// A change of the simulated drone in flight (`plant=…`, `althold plant set`): the keys given
/// change, the others keep their value. All relative to the drone as configured.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantChange {
    /// The factor on the thrust's effect B (a sagging battery).
    pub gain: Option<f64>,
    /// The drone's mass relative to its configured one (a payload): B is divided by it. The
    /// AR.Drone's own vertical-speed loop takes up the weight, so what changes is thrust per
    /// command, not the hover.
    pub mass: Option<f64>,
    /// Samples before a command acts, beyond the model's d (`plant.extra_delay_samples`' value
    /// in flight, not added to it).
    pub extra_delay: Option<u32>,
}

impl PlantChange {
    /// Parses `gain=G,mass=M,extra_delay=N` (any of them, at least one).
    pub fn parse(text: &str) -> anyhow::Result<PlantChange> {
        let mut c = PlantChange::default();
        let factor = |key: &str, v: &str| -> anyhow::Result<f64> {
            let g = v
                .trim()
                .parse::<f64>()
                .map_err(|_| anyhow::anyhow!("{key} = {v:?} is not a number"))?;
            Self::check_factor(key, g)
        };
        for part in text.split(',') {
            let (key, v) = part.split_once('=').ok_or_else(|| {
                anyhow::anyhow!("{part:?} is not key=value (gain=G, mass=M, extra_delay=N)")
            })?;
            let key = key.trim();
            let twice = match key {
                "gain" => c.gain.replace(factor(key, v)?).is_some(),
                "mass" => c.mass.replace(factor(key, v)?).is_some(),
                "extra_delay" => {
                    let n = v.trim().parse::<u32>().map_err(|_| {
                        anyhow::anyhow!("extra_delay = {v:?} is not a whole number of samples")
                    })?;
                    c.extra_delay.replace(Self::check_extra_delay(n)?).is_some()
                }
                other => anyhow::bail!("unknown plant key {other:?} (gain, mass, extra_delay)"),
            };
            if twice {
                anyhow::bail!("{key} is given twice");
            }
        }
        Ok(c)
    }

    /// `gain` or `mass` = `g`, if it is within the plant's range.
    pub fn check_factor(key: &str, g: f64) -> anyhow::Result<f64> {
        if !(g.is_finite() && (MIN_PLANT_GAIN..=MAX_PLANT_GAIN).contains(&g)) {
            anyhow::bail!("{key} must be in [{MIN_PLANT_GAIN}, {MAX_PLANT_GAIN}], not {g}");
        }
        Ok(g)
    }

    /// `extra_delay` = `n`, if it is within the plant's range.
    pub fn check_extra_delay(n: u32) -> anyhow::Result<u32> {
        if n > MAX_EXTRA_DELAY {
            anyhow::bail!("extra_delay must be at most {MAX_EXTRA_DELAY} samples, not {n}");
        }
        Ok(n)
    }

    /// `gain=0.7,extra_delay=1`: the keys given, in the order `parse` takes them.
    pub fn text(&self) -> String {
        let mut parts = Vec::new();
        if let Some(g) = self.gain {
            parts.push(format!("gain={g}"));
        }
        if let Some(m) = self.mass {
            parts.push(format!("mass={m}"));
        }
        if let Some(n) = self.extra_delay {
            parts.push(format!("extra_delay={n}"));
        }
        parts.join(",")
    }
}

/// Room for every role's figure in fixed-size per-role arrays
/// ([`SupervisorResponse`]), indexed by [`Role::index`](crate::graph::Role::index).
pub const ROLE_SLOTS: usize = 16;

/// The supervisor's view: restarts and pids per role (indexed by `Role as usize`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::SupervisorRequest")]
pub struct SupervisorRequest {
    /// 0 = show.
    pub op: u32,
    /// Zero.
    pub _reserved: u32,
}

/// The supervisor's answer: per-role figures (indexed by `Role::index`) and the run.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("althold::SupervisorResponse")]
pub struct SupervisorResponse {
    /// Restarts per role (index = role id).
    pub restarts: [u32; ROLE_SLOTS],
    /// Pid per role, drone 0 (index = role id).
    pub pids: [u32; ROLE_SLOTS],
    /// Hung kills per role (index = role id).
    pub hung_kills: [u32; ROLE_SLOTS],
    /// The launcher's own pid: which `althold up` a client reached.
    pub launcher_pid: u32,
    /// The graph's drones: ids `first_drone .. first_drone + drones`.
    pub first_drone: u32,
    /// Number of drones.
    pub drones: u32,
    /// 1 when the drone side is the gateway to a real drone (`up --drone`).
    pub has_gateway: u32,
    /// The run folder (recording and config), as the launcher was given it.
    pub run_dir: RunDirText,
    /// External nodes (`[[node]]`) of drone 0, in config order: how many there are.
    pub nodes: u32,
    /// Their names, comma-separated, in config order.
    pub node_names: NodeListText,
    /// Their pids (0: not running, or started by hand).
    pub node_pids: [u32; MAX_NODES],
    /// Their restarts.
    pub node_restarts: [u32; MAX_NODES],
}

/// Most external nodes (`[[node]]`) a graph has per drone.
pub const MAX_NODES: usize = 6;

fixed_text!(
    /// Node names, comma-separated.
    NodeListText,
    "althold::NodeListText",
    MAX_NODES * (NODE_NAME_LEN + 1)
);

/// Longest run folder path a [`SupervisorResponse`] carries (longer ones are cut).
pub const RUN_DIR_LEN: usize = 512;

fixed_text!(
    /// A path inside a sample, cut at a character boundary if too long.
    RunDirText,
    "althold::RunDirText",
    RUN_DIR_LEN
);

impl RunDirText {
    /// `text`, cut at a character boundary if it does not fit.
    pub fn new(text: &str) -> Self {
        Self::cut(text)
    }
}

/// Responses that carry an ok flag and a message.
pub trait Answer: Copy {
    /// The response with `ok` and `text` (cut to fit).
    fn with_message(self, ok: bool, text: &str) -> Self;
    /// Its message.
    fn message(&self) -> &str;
    /// Whether the request was carried out.
    fn is_ok(&self) -> bool;
}

/// Copies a response's message into `buf` (of [`MESSAGE_LEN`]); returns the length written. A
/// message longer than the room (no reason althold gives is: `messages_are_whole_and_a_cut_says_so`
/// checks the longest) is cut at a character boundary and says so at its end, never silently.
fn write_message(buf: &mut [u8], text: &str) -> u32 {
    const MARK: &str = " [message cut]";
    if text.len() <= buf.len() {
        return write_cut(buf, text);
    }
    let mut end = buf.len() - MARK.len();
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    write_cut(buf, &text[..end]);
    buf[end..end + MARK.len()].copy_from_slice(MARK.as_bytes());
    (end + MARK.len()) as u32
}

/// Implements [`Answer`] for responses with `ok`, `message` and `message_len` fields.
macro_rules! answer {
    ($($t:ty),*) => {$(
        impl Answer for $t {
            fn with_message(mut self, ok: bool, text: &str) -> Self {
                self.ok = u32::from(ok);
                self.message_len = write_message(&mut self.message, text);
                self
            }
            fn message(&self) -> &str {
                read_text(&self.message, self.message_len)
            }
            fn is_ok(&self) -> bool {
                self.ok == 1
            }
        }
    )*};
}

answer!(DroneResponse, ControlResponse, LinkResponse, PlantResponse);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_whole_and_a_cut_says_so() {
        // The refused tuning whose reason was cut at 200 bytes before.
        let reason = "tuning refused, the old one stays: Ny = 2, lambda = 0: the closed-loop step \
                      0 -> 1 m does not settle (peak 4.183 m at k = 12, final 1.149 m; see \
                      `althold design --config` with this tuning) (--force applies it anyway)";
        let r = ControlResponse::default().with_message(false, reason);
        assert_eq!(r.message(), reason);
        let long = "é".repeat(MESSAGE_LEN);
        let r = ControlResponse::default().with_message(false, &long);
        assert!(r.message().ends_with(" [message cut]"), "{}", r.message());
        assert!(
            r.message()
                .trim_end_matches(" [message cut]")
                .chars()
                .all(|c| c == 'é')
        );
        assert!(r.message().len() <= MESSAGE_LEN);
        assert!(!r.is_ok());
        assert_eq!(
            ControlResponse::default()
                .with_message(true, "ok")
                .message(),
            "ok"
        );
    }
}
