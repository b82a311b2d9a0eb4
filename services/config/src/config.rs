//! The graph config: one TOML file, every field defaulted, unknown keys rejected.
//! `althold config` prints [`DEFAULT_TOML`], which parses to `GraphConfig::default()` (tested).

use althold_wire::control::PlantChange;
use althold_wire::graph::Part;
use althold_wire::spec::Spec;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The whole graph config (`althold config` prints it with comments); every key is optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct GraphConfig {
    /// `[graph]`: name, drone id, seed, timeouts.
    pub graph: GraphSection,
    /// `[model]`: the identified plant model of the paper (sec. 3.1).
    pub model: ModelConfig,
    /// `[plant]`: the simulated plant (noise, initial altitude).
    pub plant: PlantConfig,
    /// `[link]`: both directions' impairments.
    pub link: LinkConfig,
    /// `[controller]`: kind, reference, tunings.
    pub controller: ControllerConfig,
    /// The real AR.Drone 2.0 (or emulator) the gateway flies; used only with `up --drone`.
    pub drone: DroneConfig,
    /// Restarts, hang detection and the drone side's failsafe.
    pub supervision: SupervisionConfig,
    /// Actions at given samples, e.g. `{ at = 1500, action = "switch=p" }` (also `up --at`).
    pub schedule: Vec<ScheduledAction>,
    /// External nodes (`[[node]]`, also `up --node NAME=COMMAND`): the launcher starts,
    /// supervises and stops them; controllers among them join the bank as `ext:NAME`.
    pub node: Vec<NodeConfig>,
    /// The live view (`up --live`): the viewer's Foxglove WebSocket server.
    pub live: LiveConfig,
    /// The mission-control page (`up --web`): the web process's HTTP server.
    pub web: WebConfig,
    /// Real-time scheduling of the loop's processes (`up --realtime`).
    pub realtime: RealtimeConfig,
    /// A graph split over two hosts (`up --part drone|ground`): the tunnel between them.
    pub tunnel: TunnelConfig,
    /// `[excite]`: an identification excitation on the thrust from the start (`up --excite`).
    pub excite: ExciteConfig,
    /// `[recorder]`: how the recording is encoded and compressed.
    pub recorder: RecorderConfig,
}

/// `[recorder]`: the recording's message encoding and chunk compression. Every reader of
/// althold (`report`, `plot`, `export`, `replay`, `identify`) reads every combination; so do
/// Foxglove and Python's `mcap` (with `mcap-ros2-support` for CDR).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderConfig {
    /// `json` (JSON Schema) or `cdr` (ROS 2 CDR with a `ros2msg` schema).
    pub encoding: RecordEncoding,
    /// Chunk compression: `auto` (zstd in real time, none in lockstep), `none`, `zstd` or `lz4`.
    pub compression: RecordCompression,
}

impl RecorderConfig {
    /// The compression a run of this mode uses (`auto` resolved).
    pub fn compression_for(&self, lockstep: bool) -> RecordCompression {
        match self.compression {
            RecordCompression::Auto if lockstep => RecordCompression::None,
            RecordCompression::Auto => RecordCompression::Zstd,
            other => other,
        }
    }
}

/// `recorder.encoding`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RecordEncoding {
    /// JSON messages with a JSON Schema.
    Json,
    /// CDR messages with a `ros2msg` schema: half JSON's bytes and the cheapest to write
    /// (BENCHMARKS.md, "Recording formats").
    #[default]
    Cdr,
}

impl RecordEncoding {
    /// Its name in the config.
    pub fn name(self) -> &'static str {
        match self {
            RecordEncoding::Json => "json",
            RecordEncoding::Cdr => "cdr",
        }
    }
}

/// `recorder.compression`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RecordCompression {
    /// zstd in real time (a long flight's file 2.7× smaller for a recorder CPU cost the loop's
    /// rate does not notice), none in lockstep (compressing takes the CPU the loop's pollers
    /// need: 0.1–0.2× of the ring's throughput).
    #[default]
    Auto,
    /// Chunks as they are.
    None,
    /// zstd (level 1 … the mcap crate's default).
    Zstd,
    /// LZ4 frames.
    Lz4,
}

impl RecordCompression {
    /// Its name in the config.
    pub fn name(self) -> &'static str {
        match self {
            RecordCompression::Auto => "auto",
            RecordCompression::None => "none",
            RecordCompression::Zstd => "zstd",
            RecordCompression::Lz4 => "lz4",
        }
    }
}

/// `[excite]`: a known signal added to the active controller's thrust, inside the saturation,
/// so that the flight identifies the drone (`althold identify`); recorded in every command's
/// `excitation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ExciteConfig {
    /// `prbs:AMP[:p=P]` or `steps:AMP@PERIOD` (`althold_controller_spec::excite`); empty: none.
    pub signal: String,
}

/// `[tunnel]`: how the two parts of a split graph reach each other over Zenoh (`althold node
/// tunnel`, started by `up --part`). Only the services whose publishers and subscribers sit on
/// different parts cross ([`althold_wire::graph::ServiceSpec::crosses`]); the control plane stays local.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct TunnelConfig {
    /// This host's part; `whole` (the default): no tunnel.
    pub part: Part,
    /// Zenoh endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Zenoh endpoints of the other part to connect to, e.g. `tcp/10.0.0.2:7447`.
    pub connect: Vec<String>,
    /// A file of `user:password` lines (`althold secret`): the first line is what this host
    /// presents, every line is a peer it accepts (Zenoh's user/password authentication). Empty:
    /// no authentication, allowed only on loopback or with `insecure`.
    pub secret_file: String,
    /// Allow an unauthenticated tunnel beyond loopback (anyone who reaches it can read the
    /// samples and inject commands).
    pub insecure: bool,
    /// The name the two parts share on the Zenoh network: every key the tunnel uses lives
    /// under `althold/<namespace>`, so parts of two graphs that reach the same Zenoh network
    /// never see each other's samples. Empty (the default): the graph's name (`graph.name`,
    /// `up --name`), the same on both hosts.
    pub namespace: String,
}

impl TunnelConfig {
    /// Whether what crosses is timed on arrival by this host's clock: a split real-time graph
    /// (its two hosts' clocks are not shared; lockstep times are simulated, from the stamps).
    pub fn times_on_arrival(&self, lockstep: bool) -> bool {
        !lockstep && self.part != Part::Whole
    }

    /// The Zenoh namespace of the tunnel of graph `graph`: `althold/<namespace or graph>`.
    pub fn zenoh_namespace(&self, graph: &str) -> String {
        let name = if self.namespace.is_empty() {
            graph
        } else {
            &self.namespace
        };
        format!("althold/{name}")
    }

    /// Checks the part's endpoints and that a tunnel beyond loopback is authenticated.
    pub fn validate(&self) -> Result<()> {
        if self.part == Part::Whole {
            return Ok(());
        }
        if !self.namespace.is_empty()
            && !self
                .namespace
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        {
            bail!(
                "tunnel.namespace {:?}: use letters, digits, '-', '_' and '.' only",
                self.namespace
            );
        }
        if self.listen.is_empty() && self.connect.is_empty() {
            bail!(
                "tunnel: a {} part needs an endpoint to listen on or connect to \
                 (tunnel.listen / tunnel.connect, up --listen / --connect)",
                self.part.name()
            );
        }
        for e in self.listen.iter().chain(&self.connect) {
            let loopback =
                endpoint_is_loopback(e).with_context(|| format!("tunnel endpoint {e:?}"))?;
            if !loopback && self.secret_file.is_empty() && !self.insecure {
                bail!(
                    "tunnel endpoint {e:?} is beyond loopback and the tunnel is not \
                     authenticated: give tunnel.secret_file (up --secret FILE, made by \
                     `althold secret`), or --insecure to allow anyone who reaches it"
                );
            }
        }
        Ok(())
    }
}

/// Whether a Zenoh endpoint (`tcp/HOST:PORT`, `tls/…`, `udp/…`, optionally with `#…` options)
/// is on loopback; an error for one that is not `PROTO/IP:PORT`.
pub fn endpoint_is_loopback(endpoint: &str) -> Result<bool> {
    let address = endpoint.split(['#', '?']).next().unwrap_or_default();
    let Some((proto, addr)) = address.split_once('/') else {
        bail!("not PROTOCOL/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447");
    };
    if !matches!(proto, "tcp" | "tls" | "udp" | "quic") {
        bail!("protocol {proto:?}: use tcp, tls, udp or quic");
    }
    let addr: std::net::SocketAddr = addr
        .parse()
        .with_context(|| format!("{addr:?} is not IP:PORT (names are not resolved)"))?;
    Ok(addr.ip().is_loopback())
}

/// `[realtime]`: how the loop's processes (plant or gateway, link, controller) are scheduled in
/// a real-time graph ((`althold_runtime::rt`)). Off by default: it needs privileges (CAP_SYS_NICE, or
/// `ulimit -r` ≥ the priority; CAP_IPC_LOCK or `ulimit -l` for memory locking), and `up` refuses
/// to start without them rather than fly with less than was asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RealtimeConfig {
    /// SCHED_FIFO priority 1..=99 of the loop's processes (their event-loop thread); 0: the
    /// normal scheduler.
    pub priority: u32,
    /// CPUs to pin the loop's processes to (empty: any).
    pub cpus: Vec<usize>,
    /// Lock their memory (mlockall: present and future pages), so no page fault waits on the disk.
    pub lock_memory: bool,
}

impl RealtimeConfig {
    /// Whether anything is asked for.
    pub fn enabled(&self) -> bool {
        self.priority > 0 || !self.cpus.is_empty() || self.lock_memory
    }

    /// Checks the values (not the privileges: `althold_runtime::rt::check`).
    pub fn validate(&self) -> Result<()> {
        if self.priority > 99 {
            bail!(
                "realtime.priority = {}: SCHED_FIFO priorities are 1..=99 (0: off)",
                self.priority
            );
        }
        if let Some(c) = self
            .cpus
            .iter()
            .find(|&&c| c >= rustix::thread::CpuSet::MAX_CPU)
        {
            bail!("realtime.cpus: CPU {c} is out of range");
        }
        Ok(())
    }
}

/// `[live]`: where the viewer (`up --live`) serves the graph over the Foxglove WebSocket protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LiveConfig {
    /// `HOST:PORT` to listen on. The server only sends (no client may publish or call), but
    /// anyone who reaches the address sees the flight: keep it on loopback unless that is meant.
    pub addr: String,
    /// Messages queued per WebSocket client; a client that reads slower loses the oldest.
    pub backlog: usize,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            addr: "127.0.0.1:8765".into(),
            backlog: 1024,
        }
    }
}

impl LiveConfig {
    /// The address as host and port, or a message that says what is wrong with it.
    pub fn host_port(&self) -> Result<(String, u16)> {
        let addr: std::net::SocketAddr = self.addr.parse().with_context(|| {
            format!(
                "live.addr {:?}: not an IP address and port (e.g. 127.0.0.1:8765)",
                self.addr
            )
        })?;
        if self.backlog == 0 {
            bail!("live.backlog must be at least 1");
        }
        Ok((addr.ip().to_string(), addr.port()))
    }
}

/// `[web]`: where the web process (`up --web`) serves the mission-control page.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WebConfig {
    /// `HOST:PORT` to listen on; port 0 takes a free one (printed at start).
    pub addr: String,
    /// Whether the page may command the graph (switch, tune, reference, link, excitation,
    /// adaptation, takeoff/land), with the token printed at start; off: it only watches.
    pub control: bool,
}

impl Default for WebConfig {
    fn default() -> Self {
        Self {
            addr: "127.0.0.1:0".into(),
            control: false,
        }
    }
}

impl WebConfig {
    /// The address, or a message that says what is wrong with it.
    pub fn socket_addr(&self) -> Result<std::net::SocketAddr> {
        self.addr.parse().with_context(|| {
            format!(
                "web.addr {:?}: not an IP address and port (e.g. 127.0.0.1:8080, or port 0 for a \
                 free one)",
                self.addr
            )
        })
    }
}

/// What an external node is to the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum NodeKind {
    /// Proposes u(k) for every request on `gnc/<id>/ext/proposal`; `switch ext:NAME` makes it
    /// active.
    #[default]
    Controller,
    /// Only watches (and may publish its own heartbeat).
    Observer,
}

/// One `[[node]]`: an external process in the graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeConfig {
    /// Its name: `ext:NAME` in `switch`, log prefixes, `status`, `supervision.policy` keys.
    pub name: String,
    /// `controller` (default) or `observer`.
    #[serde(default)]
    pub kind: NodeKind,
    /// The command the launcher runs (program and arguments, no shell); empty: the node is
    /// started by hand (the launcher neither starts nor supervises it).
    #[serde(default)]
    pub run: Vec<String>,
}

impl NodeConfig {
    /// Parses `up --node NAME=COMMAND` (COMMAND split at white space; a controller), or
    /// `--node NAME`: a controller started by hand.
    pub fn parse_cli(text: &str) -> Result<NodeConfig> {
        let (name, command) = text.split_once('=').unwrap_or((text, ""));
        let run: Vec<String> = command.split_whitespace().map(str::to_string).collect();
        if text.contains('=') && run.is_empty() {
            bail!(
                "--node {text:?}: the command after '=' is empty (leave out '=' for a node started by hand)"
            );
        }
        let name = name.trim().to_string();
        validate_node_name(&name).with_context(|| format!("--node {text:?}"))?;
        Ok(NodeConfig {
            name,
            kind: NodeKind::Controller,
            run,
        })
    }
}

/// Checks an external node's name: 1 to [`althold_wire::text::NODE_NAME_LEN`] of `a-z 0-9 _ -`.
pub fn validate_node_name(name: &str) -> Result<()> {
    let max = althold_wire::text::NODE_NAME_LEN;
    if name.is_empty() || name.len() > max {
        bail!("node name {name:?} must have 1 to {max} characters");
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-')
    {
        bail!("node name {name:?} may only contain a-z, 0-9, '_' and '-'");
    }
    Ok(())
}

/// Which controller a switch makes active.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SwitchTarget {
    /// A built-in controller (`p`, `gmvss`).
    Builtin(ControllerKind),
    /// An external controller node (`ext:NAME`).
    External(String),
}

impl SwitchTarget {
    /// Parses `p`, `gmvss` or `ext:NAME`.
    pub fn parse(text: &str) -> Result<SwitchTarget> {
        let text = text.trim();
        if let Some(name) = text.strip_prefix("ext:") {
            validate_node_name(name)?;
            return Ok(SwitchTarget::External(name.to_string()));
        }
        match ControllerKind::parse(text) {
            Some(k @ (ControllerKind::P | ControllerKind::Gmvss)) => Ok(SwitchTarget::Builtin(k)),
            _ => bail!("unknown controller {text:?} (p, gmvss or ext:NAME)"),
        }
    }
}

impl core::fmt::Display for SwitchTarget {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SwitchTarget::Builtin(k) => f.write_str(k.name()),
            SwitchTarget::External(n) => write!(f, "ext:{n}"),
        }
    }
}

/// When `up` restarts a process that died (real time only: a lockstep run with a restarted process
/// would not be reproducible, so lockstep stops and reports instead).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Restart on any exit.
    Always,
    /// Restart on a non-zero exit or a signal.
    OnFailure,
    /// Stop the graph instead.
    Never,
}

/// `[supervision]`: restarts, hang detection, failsafe timing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisionConfig {
    /// The restart policy of every process not in `policy`.
    pub restart: RestartPolicy,
    /// Per process, overriding `restart`: e.g. `{ recorder = "always", plant = "never" }`.
    pub policy: std::collections::BTreeMap<String, RestartPolicy>,
    /// Delay before the first restart of a process; doubles with each restart up to the max.
    pub backoff_ms: u64,
    /// Longest wait before a restart.
    pub max_backoff_ms: u64,
    /// Restarts per process per run before `up` gives up and stops the graph.
    pub max_restarts: u32,
    /// Heartbeat periods (200 ms) without a heartbeat after which a process counts as hung and is
    /// killed and restarted; 0 disables.
    pub hung_after_beats: u32,
    /// Lockstep: seconds without a new plant sample, every process still beating, after which
    /// the run is stopped (exit 1) naming what it waits for; 0 disables. (A process silent for
    /// `hung_after_beats` stops the run at once: lockstep restarts nothing.)
    pub lockstep_stall_s: f64,
    /// Drone side: samples without a new command during which the last command is held...
    pub failsafe_hold_samples: u32,
    /// ... then it hovers (gaz 0), and lands after this long without commands (as the AR.Drone).
    pub failsafe_land_after_s: f64,
}

impl SupervisionConfig {
    /// The policy of the process named `role`.
    pub fn policy_of(&self, role: &str) -> RestartPolicy {
        self.policy.get(role).copied().unwrap_or(self.restart)
    }
}

impl Default for SupervisionConfig {
    fn default() -> Self {
        Self {
            restart: RestartPolicy::OnFailure,
            policy: std::collections::BTreeMap::new(),
            backoff_ms: 50,
            max_backoff_ms: 2000,
            max_restarts: 10,
            hung_after_beats: 10,
            lockstep_stall_s: 10.0,
            failsafe_hold_samples: 10,
            failsafe_land_after_s: 2.0,
        }
    }
}

/// `[drone]`: the real AR.Drone 2.0 behind the gateway (`up --drone`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DroneConfig {
    /// Address of the drone (its own Wi-Fi: 192.168.1.1); empty = the simulated plant.
    pub host: String,
    /// UDP port of AT commands (5556).
    pub at_port: u16,
    /// UDP port of navdata (5554).
    pub navdata_port: u16,
    /// UDP port of video (5555; the emulator only).
    pub video_port: u16,
    /// What the gateway does with a flying drone when the graph stops cleanly (Ctrl-C, end of
    /// `--duration`): `land` (hover, then land) or `hover` (leave it hovering on its own).
    pub on_stop: String,
}

impl Default for DroneConfig {
    fn default() -> Self {
        Self {
            host: String::new(),
            at_port: 5556,
            navdata_port: 5554,
            video_port: 5555,
            on_stop: "land".into(),
        }
    }
}

impl DroneConfig {
    /// Checks the drone's address and ports before anything starts: a bad one would only show
    /// as a gateway that fails and is restarted over and over.
    pub fn validate(&self) -> Result<()> {
        if !["land", "hover"].contains(&self.on_stop.as_str()) {
            bail!("drone.on_stop = {:?}: must be land or hover", self.on_stop);
        }
        if self.host.is_empty() {
            return Ok(());
        }
        for (name, port) in [
            ("at_port", self.at_port),
            ("navdata_port", self.navdata_port),
        ] {
            if port == 0 {
                bail!("drone.{name} = 0: the drone's port must be 1 to 65535");
            }
        }
        if self.at_port == self.navdata_port {
            bail!("drone.at_port and drone.navdata_port must differ");
        }
        self.ipv4().map(|_| ())
    }

    /// The drone's IPv4 address: a dotted quad, or a name resolved once.
    pub fn ipv4(&self) -> Result<std::net::Ipv4Addr> {
        use std::net::{Ipv4Addr, SocketAddr, ToSocketAddrs};
        let host = self.host.trim();
        if let Ok(ip) = host.parse::<Ipv4Addr>() {
            return Ok(ip);
        }
        // Digits and dots that are not an address (300.1.1.1) are a typo, not a host name.
        if host.chars().all(|c| c.is_ascii_digit() || c == '.') {
            bail!(
                "drone host {host:?} is not an IPv4 address (four numbers 0-255, e.g. 192.168.1.1)"
            );
        }
        let valid_name = !host.is_empty()
            && host.len() <= 253
            && host.split('.').all(|l| {
                !l.is_empty()
                    && l.len() <= 63
                    && l.chars().all(|c| c.is_ascii_alphanumeric() || c == '-')
                    && !l.starts_with('-')
                    && !l.ends_with('-')
            });
        if !valid_name {
            bail!("drone host {host:?} is neither an IPv4 address nor a host name");
        }
        (host, self.at_port)
            .to_socket_addrs()
            .with_context(|| format!("cannot resolve the drone host {host:?}"))?
            .find_map(|a| match a {
                SocketAddr::V4(v4) => Some(*v4.ip()),
                SocketAddr::V6(_) => None,
            })
            .ok_or_else(|| anyhow::anyhow!("the drone host {host:?} has no IPv4 address"))
    }
}

/// One action of the schedule: applied before the command answering y(`at`) is computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduledAction {
    /// The sample k it applies at.
    pub at: u64,
    /// `switch=NAME`, `tune=ny=N,lambda=L` or `ref=METRES`.
    pub action: String,
}

/// A control-plane action, as scheduled or sent by `althold switch|tune|ref`.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Activate a controller: `switch=p`, `switch=gmvss`, `switch=ext:pd`.
    Switch(SwitchTarget),
    /// Retune GMVSS: `tune=ny=30,lambda=4` (either key may be left out: it keeps its value).
    Tune {
        /// New Ny, or keep.
        ny: Option<usize>,
        /// New λ, or keep.
        lambda: Option<f64>,
    },
    /// Move the altitude reference (m): `ref=1.5`.
    Reference(f64),
    /// Start (or replace) the identification excitation, or stop it: `excite=prbs:0.1`,
    /// `excite=off`. The spec is checked here; its period in time is turned into samples with
    /// the graph's Ts where it applies.
    Excite(Option<String>),
    /// Turn the self-tuning GMVSS on or off: `adapt=on`, `adapt=off` (`[controller.adaptive]`).
    Adapt(bool),
    /// Change the simulated drone in flight (the plant applies it, a real drone refuses it):
    /// `plant=gain=0.7`, `plant=mass=1.3`, `plant=extra_delay=1`, or several at once
    /// (`plant=gain=0.8,extra_delay=2`), relative to the drone as configured.
    Plant(PlantChange),
}

impl Action {
    /// Parses `switch=…`, `tune=…` or `ref=…`.
    pub fn parse(text: &str) -> Result<Action> {
        let (verb, arg) = text.split_once('=').ok_or_else(|| {
            anyhow::anyhow!(
                "action {text:?}: expected switch=NAME, tune=ny=N,lambda=L, ref=METRES, excite=SPEC|off, adapt=on|off or plant=gain=G,mass=M,extra_delay=N"
            )
        })?;
        match verb.trim() {
            "switch" => Ok(Action::Switch(
                SwitchTarget::parse(arg).with_context(|| format!("action {text:?}"))?,
            )),
            "ref" => {
                let v: f64 = arg.trim().parse().map_err(|_| {
                    anyhow::anyhow!("action {text:?}: {arg:?} is not a number of metres")
                })?;
                if !v.is_finite() {
                    bail!("action {text:?}: the reference must be finite");
                }
                Ok(Action::Reference(v))
            }
            "tune" => {
                let (mut ny, mut lambda) = (None, None);
                for part in arg.split(',') {
                    let (k, v) = part.split_once('=').ok_or_else(|| {
                        anyhow::anyhow!("action {text:?}: {part:?} is not key=value")
                    })?;
                    match k.trim() {
                        "ny" if ny.is_some() => bail!("action {text:?}: ny is given twice"),
                        "lambda" if lambda.is_some() => {
                            bail!("action {text:?}: lambda is given twice")
                        }
                        "ny" => {
                            let n = v.trim().parse::<usize>().map_err(|_| {
                                anyhow::anyhow!(
                                    "action {text:?}: ny = {v:?} is not a whole number >= 1"
                                )
                            })?;
                            if n == 0 {
                                bail!("action {text:?}: the horizon Ny must be >= 1");
                            }
                            ny = Some(n)
                        }
                        "lambda" => {
                            let l = v.trim().parse::<f64>().map_err(|_| {
                                anyhow::anyhow!("action {text:?}: lambda = {v:?} is not a number")
                            })?;
                            if !(l.is_finite() && l >= 0.0) {
                                bail!("action {text:?}: lambda must be >= 0");
                            }
                            lambda = Some(l)
                        }
                        other => {
                            bail!("action {text:?}: unknown tuning key {other:?} (ny, lambda)")
                        }
                    }
                }
                if ny.is_none() && lambda.is_none() {
                    bail!("action {text:?}: give ny=N and/or lambda=L");
                }
                Ok(Action::Tune { ny, lambda })
            }
            "excite" => match arg.trim() {
                "off" => Ok(Action::Excite(None)),
                spec => {
                    // Syntax and amplitude only: with a Ts of 1 µs any period in time is at least
                    // a sample here; `GraphConfig::validate` checks it against the graph's Ts.
                    althold_controller_spec::excite::Excitation::parse(spec, 1e-6)
                        .with_context(|| format!("action {text:?}"))?;
                    Ok(Action::Excite(Some(spec.to_string())))
                }
            },
            "adapt" => match arg.trim() {
                "on" => Ok(Action::Adapt(true)),
                "off" => Ok(Action::Adapt(false)),
                other => bail!("action {text:?}: adapt={other:?}: expected on or off"),
            },
            "plant" => Ok(Action::Plant(
                PlantChange::parse(arg).with_context(|| format!("action {text:?}"))?,
            )),
            other => bail!(
                "action {text:?}: unknown action {other:?} (switch, tune, ref, excite, adapt, plant)"
            ),
        }
    }
}

impl ScheduledAction {
    /// Parses `K:ACTION`, e.g. `1500:switch=p`.
    pub fn parse_at(text: &str) -> Result<ScheduledAction> {
        let (k, action) = text.split_once(':').ok_or_else(|| {
            anyhow::anyhow!("--at {text:?}: expected K:ACTION, e.g. 1500:switch=p")
        })?;
        let at: u64 = k.trim().parse().map_err(|_| {
            anyhow::anyhow!("--at {text:?}: {k:?} is not a sample number (a whole number >= 0)")
        })?;
        Action::parse(action)?;
        Ok(ScheduledAction {
            at,
            action: action.trim().to_string(),
        })
    }
}

/// Highest starting altitude `plant.y0_m` may give (m).
pub const MAX_Y0_M: f64 = 100.0;

/// Default of `graph.lockstep_spin_us`.
pub const LOCKSTEP_SPIN_US: u64 = 800;

/// `[graph]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GraphSection {
    /// Graph name: the iceoryx2 prefix. Graphs with different names never see each other.
    pub name: String,
    /// Id of the (first) drone: its services are `drone/<id>/…`, `gnc/<id>/…`.
    pub drone_id: u32,
    /// Seed of every random source of the graph (plant noise).
    pub seed: u64,
    /// How long `up` waits for all processes to be connected before it gives up.
    pub connect_timeout_s: f64,
    /// Real time: after each wake-up a process polls for this long (µs) before it sleeps in the
    /// kernel (spin-then-block); 0 = sleep at once. Trades CPU for the wake-up latency.
    pub spin_us: u64,
    /// Lockstep: the plant, link and controller take their samples by polling shared memory
    /// (yielding between polls) and block only after the graph was idle this long (µs); 0 = the
    /// event-driven wait (every sample notifies, every receiver blocks: 3–8× slower, kept to
    /// compare). Stalls of 0.2–1 ms are common on 2 busy cores; at 200 µs a run of 300 000 steps
    /// blocked ~1 000 times per process, at 1 000 µs ~20.
    pub lockstep_spin_us: u64,
    /// Lockstep: pin the loop's processes (plant, link, controller) to these CPUs and the
    /// recorder to the others; empty (the default): any CPU. The loop's pollers then hand the
    /// CPU to each other and the recorder's encoding does not take it from them: on a 2-core
    /// machine `[0]` gave more steps/s than unpinned (BENCHMARKS.md), but two lockstep graphs
    /// pinned alike share the CPUs, so it is not the default.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub lockstep_cpus: Vec<usize>,
}

impl Default for GraphSection {
    fn default() -> Self {
        Self {
            name: "althold".into(),
            drone_id: 0,
            seed: 1,
            connect_timeout_s: 20.0,
            spin_us: 0,
            lockstep_spin_us: LOCKSTEP_SPIN_US,
            lockstep_cpus: Vec::new(),
        }
    }
}

/// The identified thrust → altitude model of the paper, sec. 3.1 (eq. 18–19):
/// x(k) = A x(k−1) + B u(k−d) + Γ w(k−1), y(k) = C x(k) + v(k).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Sampling time Ts in seconds (AR.Drone navdata demo rate).
    pub ts_s: f64,
    /// State matrix A (n × n).
    pub a: Vec<Vec<f64>>,
    /// Input vector B (n).
    pub b: Vec<f64>,
    /// Process noise input Γ (n × m).
    pub gamma: Vec<Vec<f64>>,
    /// Output vector C (n).
    pub c: Vec<f64>,
    /// Variances of w (one per column of Γ).
    pub sigma2_w: Vec<f64>,
    /// Variance of the measurement noise v.
    pub sigma2_v: f64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            ts_s: 0.065,
            a: vec![vec![0.9995, 0.0119], vec![-0.0080, 0.1823]],
            b: vec![0.0370, 0.5699],
            gamma: vec![vec![0.0014, 0.0012], vec![0.0214, 0.0182]],
            c: vec![1.0, 0.0],
            sigma2_w: vec![0.0016, 0.0210],
            sigma2_v: 0.0016,
        }
    }
}

impl ModelConfig {
    /// The sample period Ts in ns.
    pub fn ts_ns(&self) -> u64 {
        (self.ts_s * 1e9).round() as u64
    }

    /// Number of states n.
    pub fn order(&self) -> usize {
        self.a.len()
    }

    /// Checks the model: sizes agree, Ts > 0, variances ≥ 0.
    pub fn validate(&self) -> Result<()> {
        if !(self.ts_s.is_finite() && self.ts_s >= 0.001 && self.ts_s <= 10.0) {
            bail!("model.ts_s = {}: must be between 0.001 and 10 s", self.ts_s);
        }
        let n = self.a.len();
        if n == 0 {
            bail!("model.a is empty: the model needs at least one state");
        }
        for (i, row) in self.a.iter().enumerate() {
            if row.len() != n {
                bail!("model.a must be {n}x{n}: row {i} has {} entries", row.len());
            }
        }
        if self.b.len() != n {
            bail!(
                "model.b must have {n} entries (one per state), has {}",
                self.b.len()
            );
        }
        if self.c.len() != n {
            bail!(
                "model.c must have {n} entries (one per state), has {}",
                self.c.len()
            );
        }
        if self.gamma.len() != n {
            bail!(
                "model.gamma must have {n} rows (one per state), has {}",
                self.gamma.len()
            );
        }
        let m = self.sigma2_w.len();
        for (i, row) in self.gamma.iter().enumerate() {
            if row.len() != m {
                bail!(
                    "model.gamma row {i} has {} entries but model.sigma2_w has {m}: they must match",
                    row.len()
                );
            }
        }
        let all = self
            .a
            .iter()
            .flatten()
            .chain(&self.b)
            .chain(&self.c)
            .chain(self.gamma.iter().flatten())
            .chain(&self.sigma2_w)
            .chain(std::iter::once(&self.sigma2_v));
        if all.clone().any(|v| !v.is_finite()) {
            bail!("the model has a non-finite entry (NaN or infinity)");
        }
        if self.sigma2_w.iter().any(|v| *v < 0.0) || self.sigma2_v < 0.0 {
            bail!("model variances must be >= 0");
        }
        Ok(())
    }
}

/// `[plant]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantConfig {
    /// Initial altitude x1(0) in metres.
    pub y0_m: f64,
    /// Process and measurement noise on (seeded by graph.seed).
    pub noise: bool,
    /// σ of the noise on the published vertical velocity x2 (m/s; with `noise`). Drawn from a
    /// stream of its own, so the altitude samples of a seed are the same with any value
    /// (ARCHITECTURE.md, "Where this differs from DESIGN.md", says why 0.05).
    pub velocity_noise_sd: f64,
    /// A named drone that is not the identified model ([`PlantConfig::SCENARIOS`]); its values
    /// fill the mismatch keys left at their neutral value. Empty: the model itself.
    pub scenario: String,
    /// Thrust gain of the flown drone relative to the model's B (1: the model).
    pub gain: f64,
    /// Its vertical-velocity time constant relative to the model's (1: the model): the pole
    /// `A[1][1]` becomes a^(1/factor), `B[1]` keeps the velocity loop's static gain.
    pub time_constant: f64,
    /// Samples more before a command acts (0: the model's one-step hold only).
    pub extra_delay_samples: u32,
    /// A constant thrust offset the model does not know (gaz units): the drone needs
    /// u = −bias to hover. P's lack of integral action shows against it.
    pub thrust_bias: f64,
    /// The offset's drift per second (a draining battery: negative).
    pub bias_drift_per_s: f64,
    /// Ground effect: below this altitude (m) the ground pushes up (0: none) …
    pub ground_effect_m: f64,
    /// … with an extra thrust of `ground_effect_gain` · (1 − y / ground_effect_m).
    pub ground_effect_gain: f64,
    /// Turbulence: a burst of process noise every this many seconds (0: none) …
    pub turbulence_every_s: f64,
    /// … lasting this long …
    pub turbulence_s: f64,
    /// … with the process noise's σ multiplied by this.
    pub turbulence_gain: f64,
    /// Gusts: a slowly varying thrust disturbance (gaz units, its stationary σ; 0: none), the
    /// air the drone stirs up near the floor and walls. Unlike the turbulence bursts it is low
    /// frequency, so a controller without integral action follows it into an altitude error.
    pub gust_sigma: f64,
    /// Its correlation time in seconds (a first-order, Gauss–Markov process).
    pub gust_tau_s: f64,
    /// `[plant.model]`: the simulated drone's own model, when it is not the `[model]` the
    /// controllers are designed on — e.g. GMVSS designed on a model `althold identify` found,
    /// flown against the drone that was identified. None: the drone is `[model]`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelConfig>,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            y0_m: 0.0,
            noise: true,
            velocity_noise_sd: 0.05,
            scenario: String::new(),
            gain: 1.0,
            time_constant: 1.0,
            extra_delay_samples: 0,
            thrust_bias: 0.0,
            bias_drift_per_s: 0.0,
            ground_effect_m: 0.0,
            ground_effect_gain: 0.0,
            turbulence_every_s: 0.0,
            turbulence_s: 0.0,
            turbulence_gain: 1.0,
            gust_sigma: 0.0,
            gust_tau_s: 0.0,
            model: None,
        }
    }
}

impl PlantConfig {
    /// The named scenarios: (name, what it is).
    pub const SCENARIOS: [(&'static str, &'static str); 4] = [
        (
            "real-flight",
            "a drone that is not its model: 15 % less thrust gain, a 30 % slower velocity loop, \
             one more sample of delay, a thrust offset of -0.05 draining by 0.0002 per second, \
             ground effect below 0.3 m",
        ),
        (
            "battery",
            "a thrust offset draining by 0.001 per second from 0",
        ),
        (
            "turbulence",
            "bursts of 3 s with 4 times the process noise every 15 s",
        ),
        (
            "mismatch",
            "20 % more thrust gain and a 50 % slower velocity loop",
        ),
    ];

    /// This config with its scenario's values in the keys left neutral; an unknown name is an
    /// error naming the known ones.
    pub fn effective(&self) -> Result<PlantConfig> {
        let mut p = self.clone();
        let mut set = |f: fn(&mut PlantConfig) -> &mut f64, v: f64| {
            let neutral = *f(&mut PlantConfig::default());
            let slot = f(&mut p);
            if *slot == neutral {
                *slot = v;
            }
        };
        match self.scenario.as_str() {
            "" => {}
            "real-flight" => {
                set(|p| &mut p.gain, 0.85);
                set(|p| &mut p.time_constant, 1.3);
                set(|p| &mut p.thrust_bias, -0.05);
                set(|p| &mut p.bias_drift_per_s, -0.0002);
                set(|p| &mut p.ground_effect_m, 0.3);
                set(|p| &mut p.ground_effect_gain, 0.1);
                if p.extra_delay_samples == 0 {
                    p.extra_delay_samples = 1;
                }
            }
            "battery" => set(|p| &mut p.bias_drift_per_s, -0.001),
            "turbulence" => {
                set(|p| &mut p.turbulence_every_s, 15.0);
                set(|p| &mut p.turbulence_s, 3.0);
                set(|p| &mut p.turbulence_gain, 4.0);
            }
            "mismatch" => {
                set(|p| &mut p.gain, 1.2);
                set(|p| &mut p.time_constant, 1.5);
            }
            other => bail!(
                "plant.scenario = {other:?}: not a scenario ({})",
                Self::SCENARIOS.map(|s| s.0).join(", ")
            ),
        }
        Ok(p)
    }

    /// Checks the values (after the scenario).
    pub fn validate(&self) -> Result<()> {
        let p = self.effective()?;
        // A drone starts on the floor or within reach above it (the band's reference limits
        // are the controller's; this is the plant's own).
        if !(p.y0_m.is_finite() && (0.0..=MAX_Y0_M).contains(&p.y0_m)) {
            bail!(
                "plant.y0_m = {:?} m: the drone starts between the floor (0) and {MAX_Y0_M} m",
                p.y0_m
            );
        }
        let finite = [
            p.y0_m,
            p.gain,
            p.time_constant,
            p.thrust_bias,
            p.bias_drift_per_s,
            p.ground_effect_m,
            p.ground_effect_gain,
            p.turbulence_every_s,
            p.turbulence_s,
            p.turbulence_gain,
            p.gust_sigma,
            p.gust_tau_s,
            p.velocity_noise_sd,
        ];
        if finite.iter().any(|v| !v.is_finite()) {
            bail!("[plant]: every value must be finite");
        }
        if !(0.1..=10.0).contains(&p.gain) || !(0.1..=10.0).contains(&p.time_constant) {
            bail!("plant.gain and plant.time_constant must be between 0.1 and 10");
        }
        if p.extra_delay_samples > 100 {
            bail!("plant.extra_delay_samples must be at most 100");
        }
        if p.ground_effect_m < 0.0
            || p.turbulence_every_s < 0.0
            || p.turbulence_s < 0.0
            || p.turbulence_gain < 0.0
            || p.gust_sigma < 0.0
            || p.velocity_noise_sd < 0.0
        {
            bail!(
                "plant.ground_effect_m, the turbulence values, plant.gust_sigma and \
                 plant.velocity_noise_sd must be >= 0"
            );
        }
        if p.gust_sigma > 0.0 && p.gust_tau_s <= 0.0 {
            bail!(
                "plant.gust_sigma = {} needs plant.gust_tau_s > 0 (the gusts' correlation time, s)",
                p.gust_sigma
            );
        }
        Ok(())
    }
}

/// The link's impairment per direction, in netem's words (see `althold_wire::spec`). The
/// defaults are fixed delays that, with the plant's own one-step hold, make the paper's loop delay
/// d = 1 + (130 + 195) / 65 = 6 samples (0.39 s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkConfig {
    /// Measurements, drone → ground.
    pub downlink: String,
    /// Commands, ground → drone.
    pub uplink: String,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            downlink: "delay 130ms".into(),
            uplink: "delay 195ms".into(),
        }
    }
}

impl LinkConfig {
    /// Checks that both specs parse.
    pub fn validate(&self) -> Result<()> {
        self.downlink_spec()?;
        self.uplink_spec()?;
        Ok(())
    }

    /// The downlink's spec, parsed.
    pub fn downlink_spec(&self) -> Result<Spec> {
        Spec::parse(&self.downlink).map_err(|e| {
            anyhow::anyhow!(
                "link.downlink {:?}: {e}",
                althold_wire::spec::shorten(&self.downlink)
            )
        })
    }

    /// The uplink's spec, parsed.
    pub fn uplink_spec(&self) -> Result<Spec> {
        Spec::parse(&self.uplink).map_err(|e| {
            anyhow::anyhow!(
                "link.uplink {:?}: {e}",
                althold_wire::spec::shorten(&self.uplink)
            )
        })
    }

    /// Total loop delay d in samples without jitter: the link's base delays rounded up to whole
    /// periods (a sample due between two ticks is used at the next one), plus the plant's hold.
    pub fn loop_delay_samples(&self, ts_ns: u64) -> u64 {
        let base = |s: Result<Spec>| s.map(|s| s.delay_ns).unwrap_or(0);
        1 + (base(self.downlink_spec()) + base(self.uplink_spec())).div_ceil(ts_ns)
    }
}

/// `[controller]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    /// `gmvss`, `p`, or `openloop` (a scripted thrust step, for identification and delay tests).
    pub kind: String,
    /// Altitude reference y_r in metres.
    pub reference_m: f64,
    /// Lowest reference `ref` accepts (m).
    pub reference_min_m: f64,
    /// Highest reference `ref` accepts (m).
    pub reference_max_m: f64,
    /// Loss-aware control: a lost measurement is a pure prediction step, and the filter takes in
    /// the thrust the plant reports it applied (not the one commanded). false = naive.
    pub loss_aware: bool,
    /// `[controller.gmvss]`: Ny, λ.
    pub gmvss: GmvssConfig,
    /// `[controller.p]`: the baseline's gain and bumpless transfer.
    pub p: PConfig,
    /// `[controller.openloop]`: the scripted step.
    pub openloop: OpenLoopConfig,
    /// `[controller.external]`: deadline, fallback and transfer of external controllers.
    pub external: ExternalConfig,
    /// `[controller.adaptive]`: the self-tuning GMVSS (identify in flight, redesign, swap).
    pub adaptive: AdaptiveConfig,
    /// A reference profile: `steps:A,B,C@20s` (A from the start, then the next every 20 s),
    /// `ramp:A,B,C@20s` (from A to B in 20 s, then on to C in 20 s), `file:PATH` (lines
    /// `t_s ref_m`, a step at t; `t_s ref_m ramp`, a ramp from the line before to it), or the
    /// preset `fig5` (steps between several altitudes, as the paper's Fig. 5). `up` turns it into
    /// scheduled `ref=` actions, one per sample along a ramp ([`GraphConfig::expand_profile`]).
    /// Empty: `reference_m` throughout.
    pub profile: String,
}

/// `[controller.external]`: how the bank runs an external controller (`[[node]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExternalConfig {
    /// Real time: how long after a measurement the active external controller's proposal may
    /// come (ms); later, the fallback answers that sample. Lockstep waits for it.
    pub deadline_ms: f64,
    /// Consecutive samples it may miss before the bank switches back to the fallback.
    pub max_misses: u32,
    /// The built-in controller that answers a missed sample and takes over (`gmvss` or `p`).
    pub fallback: String,
    /// Switching to an external controller: a bias starting at the gap between its first
    /// proposal and the last applied thrust decays with this time constant (s). 0: hard switch.
    pub bumpless_tau_s: f64,
}

impl Default for ExternalConfig {
    fn default() -> Self {
        Self {
            deadline_ms: 20.0,
            max_misses: 3,
            fallback: "gmvss".into(),
            bumpless_tau_s: 2.0,
        }
    }
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            kind: "gmvss".into(),
            reference_m: 1.0,
            reference_min_m: 0.0,
            reference_max_m: 3.0,
            loss_aware: true,
            gmvss: GmvssConfig::default(),
            p: PConfig::default(),
            openloop: OpenLoopConfig::default(),
            external: ExternalConfig::default(),
            adaptive: AdaptiveConfig::default(),
            profile: String::new(),
        }
    }
}

/// `[controller.adaptive]`: the self-tuning GMVSS. A recursive estimator
/// (`althold_controller::rls`, the second pass of `identify` made recursive) runs in the
/// controller process on every sample; when adaptation is on, a new GMVSS design is made from
/// its estimate when the estimate has moved enough from the model flown, is supported by the
/// data, and `period_s` has passed since the last; it flies only if it passes the closed-loop
/// check a `tune` passes and its law is no less stable than the one flying.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptiveConfig {
    /// Adapt from the start (also `--at K:adapt=on|off`, `althold adapt on|off`).
    pub enabled: bool,
    /// Run the in-flight estimator (and record its estimate) with adaptation off, so that
    /// `althold adapt on` acts on an estimate that has seen the flight. Implied by `enabled`
    /// and by a scheduled `adapt=`.
    pub estimator: bool,
    /// The estimator's forgetting factor λf in (0, 1]: memory about 1 / (1 − λf) samples.
    pub forgetting: f64,
    /// The estimator's loop delay d in samples; 0: the link's (its delays plus the hold).
    pub delay_samples: u64,
    /// Estimators for d + 1, …, d + delay_search run beside the one at d, and the estimate is
    /// the one whose velocity equation predicts best: a drone or a network slower than d says
    /// (at most 8; 0: d alone).
    pub delay_search: u64,
    /// Estimator updates before the first redesign.
    pub min_samples: u64,
    /// Seconds between redesigns, at least.
    pub period_s: f64,
    /// "Moved enough": some parameter of the estimate is this many of its standard errors
    /// away from the model the flying design was made from.
    pub move_se: f64,
    /// "Supported by the data": the velocity loop's gain b21 is known to this relative
    /// standard error or better (a design from a gain the data do not pin is refused).
    pub max_rel_se: f64,
    /// Excitation on demand (dual control, simply): this signal (`[excite]`'s syntax) is added
    /// to the thrust while adaptation is on and b21 is known worse than `max_rel_se`, until it
    /// is known to half that; empty: never. Recorded in every command's `excitation`; a user's
    /// own excitation (`--excite`, `excite=`) takes precedence and is never stopped by it.
    pub excite: String,
}

impl Default for AdaptiveConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            estimator: false,
            forgetting: 0.999,
            delay_samples: 0,
            delay_search: 2,
            min_samples: 600,
            period_s: 10.0,
            move_se: 3.0,
            max_rel_se: 0.05,
            excite: String::new(),
        }
    }
}

pub use althold_wire::sample::ControllerKind;

/// `[controller.gmvss]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GmvssConfig {
    /// Virtual delay / prediction horizon Ny (paper sec. 4.2).
    pub ny: usize,
    /// Control increment weight λ (eq. 7).
    pub lambda: f64,
    /// Riccati iteration (eq. 11) stops when max |S(k+1) − S(k)| < tol ...
    pub riccati_tol: f64,
    /// ... or fails after this many iterations.
    pub riccati_max_iter: usize,
}

impl Default for GmvssConfig {
    fn default() -> Self {
        Self {
            ny: 25,
            lambda: 5.0,
            riccati_tol: 1e-12,
            riccati_max_iter: 100_000,
        }
    }
}

/// `[controller.p]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PConfig {
    /// Proportional gain of the AR Drone Simulink Development-Kit baseline: u = sat(kp (y_r − y)).
    pub kp: f64,
    /// Bumpless transfer to P: a bias that starts at the gap to the last applied thrust decays with
    /// this time constant (s). 0 switches hard.
    pub bumpless_tau_s: f64,
}

impl Default for PConfig {
    fn default() -> Self {
        Self {
            kp: 1.0,
            bumpless_tau_s: 2.0,
        }
    }
}

/// `[controller.openloop]`: u0 until `step_at`, u1 after.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenLoopConfig {
    /// Thrust before the step.
    pub u0: f64,
    /// Thrust from measurement `step_at` on.
    pub u1: f64,
    /// The sample the step happens at.
    pub step_at: u64,
}

impl Default for OpenLoopConfig {
    fn default() -> Self {
        Self {
            u0: 0.0,
            u1: 0.2,
            step_at: 20,
        }
    }
}

/// How long the launcher waits for the graph's processes to report (`althold_runtime::runtime::wait_for_roles`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Patience {
    /// Fail after this long, naming the roles that did not report.
    For(core::time::Duration),
    /// Until they report or a signal comes, saying every this long who is still awaited: the
    /// drone part of a split graph waits for its ground part, which may start much later on
    /// the other host (nothing flies meanwhile).
    Forever(core::time::Duration),
}

impl GraphConfig {
    /// What this graph records beyond the fixed services ([`althold_wire::graph::Optional`]).
    pub fn optional(&self) -> althold_wire::graph::Optional {
        althold_wire::graph::Optional {
            external_controllers: self.external_controllers().next().is_some(),
            adaptive: self.adapts(),
            simulated_plant: self.drone.host.trim().is_empty(),
        }
    }

    /// What a node of this graph needs to know and cannot read from the table
    /// (docs/node-protocol.md): the protocol version, the environment, the lifecycle, the timing.
    pub fn node_protocol(&self) -> serde_json::Value {
        let ts_ns = self.model.ts_ns();
        let ext = &self.controller.external;
        serde_json::json!({
            "version": althold_wire::graph::NODE_PROTOCOL_VERSION,
            "document": "docs/node-protocol.md",
            "environment": {
                "ALTHOLD_GRAPH": "the graph name",
                "ALTHOLD_NODE": "the node's [[node]] name (the proposals' `node`, ext:NAME)",
                "ALTHOLD_DRONE_ID": "the drone it serves ({id} in service names)",
                "ALTHOLD_DRONE_INDEX": "that drone's index among up --drones N",
                "ALTHOLD_LOCKSTEP": "1 in lockstep, 0 in real time",
                "ALTHOLD_CONFIG": "the graph's config file (TOML)",
                "ALTHOLD_BIN": "the althold executable",
                "ALTHOLD_RESTARTED": "1 when it replaces a node of its name that died",
            },
            "states": {
                "starting": althold_wire::sample::state::STARTING,
                "ready": althold_wire::sample::state::READY,
                "running": althold_wire::sample::state::RUNNING,
                "finished": althold_wire::sample::state::FINISHED,
                "stopping": althold_wire::sample::state::STOPPING,
            },
            "heartbeat_period_ms": althold_wire::graph::HEARTBEAT_PERIOD.as_millis() as u64,
            "hung_after_beats": self.supervision.hung_after_beats,
            "ready_timeout_s": self.graph.connect_timeout_s,
            "stop_grace_ms": althold_wire::graph::NODE_STOP_GRACE.as_millis() as u64,
            "stop_signals": ["SIGTERM", "SIGINT"],
            "ts_s": self.model.ts_s,
            "loop_delay_samples": self.link.loop_delay_samples(ts_ns),
            "deadline_ms": ext.deadline_ms,
            "max_misses": ext.max_misses,
            "history_request": 0,
            "lockstep": "answer every request in order; proposal Stamp.sent_ns = the request's; pid 0",
            "real_time": "answer the newest request within deadline_ms of its Stamp.sent_ns; \
                          Stamp.sent_ns = CLOCK_MONOTONIC; pid = the node's own",
        })
    }

    /// Whether the controller runs the self-tuning GMVSS's estimator: adaptation on from the
    /// start, the estimator asked for, or a scheduled `adapt=` action.
    pub fn adapts(&self) -> bool {
        self.controller.adaptive.enabled
            || self.controller.adaptive.estimator
            || self
                .schedule
                .iter()
                .any(|a| matches!(Action::parse(&a.action), Ok(Action::Adapt(_))))
    }

    /// The model the simulated drone (plant or emulator) flies: `[plant.model]`, else `[model]`.
    pub fn plant_model(&self) -> &ModelConfig {
        self.plant.model.as_ref().unwrap_or(&self.model)
    }

    /// How long the drone side (plant or gateway) waits for the ground side's roles: the
    /// connect timeout, except in a drone part, which waits for its ground part as long as it
    /// takes (the other host may start much later; nothing flies meanwhile).
    pub fn connect_patience(&self) -> Patience {
        let timeout = std::time::Duration::from_secs_f64(self.graph.connect_timeout_s);
        if self.tunnel.part == Part::Drone {
            Patience::Forever(timeout)
        } else {
            Patience::For(timeout)
        }
    }

    /// Parses a config file; errors name the file, line and key.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = crate::files::read_to_string(path, crate::files::CONFIG)?;
        Self::from_toml(&text).with_context(|| format!("in config file {}", path.display()))
    }

    /// Parses and validates a config file's text.
    pub fn from_toml(text: &str) -> Result<Self> {
        let config: GraphConfig = toml::from_str(text).context("")?;
        config.validate()?;
        Ok(config)
    }

    /// The reference profile's preset `fig5`: steps between several altitudes, 20 s each.
    pub const FIG5_PROFILE: &'static str = "steps:1.0,1.5,0.7,1.2,1.0@20s";

    /// Turns `controller.profile` into the reference at the start and scheduled `ref=` actions
    /// (appended to the schedule), and clears it: the effective config says what will be flown,
    /// and a recording's replay finds its reference changes among the recorded events.
    pub fn expand_profile(&mut self) -> Result<()> {
        let text = std::mem::take(&mut self.controller.profile);
        let text = text.trim();
        if text.is_empty() {
            return Ok(());
        }
        let text = if text == "fig5" {
            Self::FIG5_PROFILE.to_string()
        } else {
            text.to_string()
        };
        // (t, y, reached by a ramp from the point before rather than a step).
        let steps = text.strip_prefix("steps:");
        let ramps = text.strip_prefix("ramp:");
        let points: Vec<(f64, f64, bool)> = if let Some(rest) = steps.or(ramps) {
            let (values, every) = rest.split_once('@').with_context(|| {
                format!(
                    "controller.profile {text:?}: expected steps:A,B,…@DURATION or ramp:A,B,…@DURATION, e.g. steps:1,1.5@20s"
                )
            })?;
            let every = crate::duration::parse_duration(every)
                .with_context(|| format!("controller.profile {text:?}: the step duration"))?
                .as_secs_f64();
            if every <= 0.0 {
                bail!("controller.profile {text:?}: the step duration must be > 0");
            }
            values
                .split(',')
                .enumerate()
                .map(|(i, v)| {
                    let v: f64 = v.trim().parse().with_context(|| {
                        format!("controller.profile {text:?}: {v:?} is not an altitude")
                    })?;
                    Ok((i as f64 * every, v, ramps.is_some() && i > 0))
                })
                .collect::<Result<_>>()?
        } else if let Some(path) = text.strip_prefix("file:") {
            let body = crate::files::read_to_string(Path::new(path), crate::files::PROFILE)
                .context("controller.profile")?;
            let mut points = Vec::new();
            for (n, line) in body.lines().enumerate() {
                let line = line.split('#').next().unwrap_or("").trim();
                if line.is_empty() {
                    continue;
                }
                let mut f = line.split_whitespace();
                let mut num = || f.next().map(str::parse::<f64>);
                let (t, y) = (num(), num());
                let ramp = match f.next() {
                    None => Some(false),
                    Some("ramp") if f.next().is_none() => Some(true),
                    Some(_) => None,
                };
                match (t, y, ramp) {
                    (Some(Ok(t)), Some(Ok(y)), Some(ramp)) if t.is_finite() && t >= 0.0 => {
                        points.push((t, y, ramp))
                    }
                    _ => bail!(
                        "{path}:{}: expected `t_s ref_m` or `t_s ref_m ramp`, got {line:?}",
                        n + 1
                    ),
                }
            }
            points
        } else {
            bail!(
                "controller.profile {text:?}: expected steps:A,B,…@DURATION, ramp:A,B,…@DURATION, file:PATH or fig5"
            );
        };
        if points.is_empty() {
            bail!("controller.profile {text:?}: no reference in it");
        }
        let c = &self.controller;
        if let Some((_, y, _)) = points.iter().find(|(_, y, _)| {
            !(y.is_finite() && (c.reference_min_m..=c.reference_max_m).contains(y))
        }) {
            bail!(
                "controller.profile: reference {y} m is outside [{}, {}] m",
                c.reference_min_m,
                c.reference_max_m
            );
        }
        let ts = self.model.ts_s;
        let mut points = points;
        points.sort_by(|a, b| a.0.total_cmp(&b.0));
        if points[0].2 {
            bail!(
                "controller.profile: the first point cannot be a ramp (a ramp starts from the point before)"
            );
        }
        let mut before: Option<(u64, f64)> = None;
        for (t, y, ramp) in points {
            let k = (t / ts).round() as u64;
            // A ramp: one reference per sample from the point before to this one, ending on it
            // (a ramp of no duration is a step).
            let ramp_from = before.filter(|(k0, _)| ramp && k > *k0);
            let from = ramp_from.map_or(k, |(k0, _)| k0 + 1);
            for at in from..=k {
                let y = ramp_from.map_or(y, |(k0, y0)| {
                    y0 + (y - y0) * (at - k0) as f64 / (k - k0) as f64
                });
                if at == 0 {
                    self.controller.reference_m = y;
                } else {
                    self.schedule.push(ScheduledAction {
                        at,
                        action: format!("ref={y}"),
                    });
                }
            }
            before = Some((k, y));
        }
        Ok(())
    }

    /// The config as TOML (every key; `graph.lockstep_cpus` only when set, so that a recording,
    /// which holds this text, keeps its bytes when it is not).
    pub fn to_toml(&self) -> String {
        // Serializing plain data with string keys cannot fail.
        toml::to_string(self).unwrap_or_default()
    }

    /// Checks every section; the error names the key.
    pub fn validate(&self) -> Result<()> {
        althold_wire::iceoryx::validate_graph_name(&self.graph.name)?;
        if self.graph.spin_us > 1_000_000 || self.graph.lockstep_spin_us > 1_000_000 {
            bail!("graph.spin_us and graph.lockstep_spin_us must be at most 1000000 (1 s)");
        }
        if let Some(c) = self
            .graph
            .lockstep_cpus
            .iter()
            .find(|&&c| c >= rustix::thread::CpuSet::MAX_CPU)
        {
            bail!("graph.lockstep_cpus: CPU {c} is out of range");
        }
        if !(self.graph.connect_timeout_s.is_finite() && self.graph.connect_timeout_s > 0.0) {
            bail!("graph.connect_timeout_s must be > 0");
        }
        self.model.validate()?;
        self.link.validate()?;
        self.drone.validate()?;
        self.realtime.validate()?;
        self.tunnel.validate()?;
        self.plant.validate()?;
        if let Some(m) = &self.plant.model {
            m.validate().context("[plant.model]")?;
        }
        if !self.excite.signal.trim().is_empty() {
            althold_controller_spec::excite::Excitation::parse(
                &self.excite.signal,
                self.model.ts_s,
            )
            .context("excite.signal")?;
        }
        for a in &self.schedule {
            if let Ok(Action::Excite(Some(spec))) = Action::parse(&a.action) {
                althold_controller_spec::excite::Excitation::parse(&spec, self.model.ts_s)
                    .with_context(|| format!("the action at k = {}", a.at))?;
            }
        }
        let c = &self.controller;
        if ControllerKind::parse(&c.kind).is_none() {
            bail!(
                "controller.kind = {:?}: must be one of {}",
                c.kind,
                ControllerKind::NAMES.join(", ")
            );
        }
        if !(c.reference_min_m.is_finite()
            && c.reference_max_m.is_finite()
            && c.reference_min_m <= c.reference_max_m)
        {
            bail!("controller.reference_min_m must be <= controller.reference_max_m");
        }
        if !(c.reference_m.is_finite()
            && (c.reference_min_m..=c.reference_max_m).contains(&c.reference_m))
        {
            bail!(
                "controller.reference_m = {}: outside [{}, {}]",
                c.reference_m,
                c.reference_min_m,
                c.reference_max_m
            );
        }
        if c.gmvss.ny == 0 {
            bail!("controller.gmvss.ny must be >= 1 (Ny = 0 has no prediction horizon)");
        }
        if !(c.gmvss.lambda.is_finite() && c.gmvss.lambda >= 0.0) {
            bail!("controller.gmvss.lambda = {}: must be >= 0", c.gmvss.lambda);
        }
        if !(c.gmvss.riccati_tol.is_finite() && c.gmvss.riccati_tol > 0.0) {
            bail!("controller.gmvss.riccati_tol must be > 0");
        }
        if c.gmvss.riccati_max_iter == 0 {
            bail!("controller.gmvss.riccati_max_iter must be >= 1");
        }
        if !c.p.kp.is_finite() {
            bail!("controller.p.kp must be finite");
        }
        if !(c.p.bumpless_tau_s.is_finite() && c.p.bumpless_tau_s >= 0.0) {
            bail!("controller.p.bumpless_tau_s must be >= 0");
        }
        self.validate_nodes()?;
        let sv = &self.supervision;
        for role in sv.policy.keys() {
            let started = althold_wire::graph::Role::parse(role).is_some_and(|r| {
                r.spec().phase != althold_wire::graph::Phase::NotStarted
                    && r != althold_wire::graph::Role::External
            }) || self.node.iter().any(|n| &n.name == role);
            if !started {
                bail!(
                    "supervision.policy: {role:?} is not a process ({}, or a [[node]] name)",
                    althold_wire::graph::Role::process_names()
                );
            }
        }
        if sv.backoff_ms > 60_000
            || sv.max_backoff_ms > 600_000
            || sv.backoff_ms > sv.max_backoff_ms
        {
            bail!("supervision.backoff_ms must be <= max_backoff_ms <= 600000");
        }
        if !(sv.failsafe_land_after_s.is_finite() && sv.failsafe_land_after_s > 0.0) {
            bail!("supervision.failsafe_land_after_s must be > 0");
        }
        if !(sv.lockstep_stall_s.is_finite() && (0.0..=86_400.0).contains(&sv.lockstep_stall_s)) {
            bail!("supervision.lockstep_stall_s must be 0 (off) to 86400 s");
        }
        for a in &self.schedule {
            match Action::parse(&a.action).with_context(|| format!("schedule entry at {}", a.at))? {
                Action::Reference(v) if !(c.reference_min_m..=c.reference_max_m).contains(&v) => {
                    bail!(
                        "schedule entry at {}: reference {v} m outside [{}, {}]",
                        a.at,
                        c.reference_min_m,
                        c.reference_max_m
                    )
                }
                Action::Tune { ny: Some(0), .. } => {
                    bail!("schedule entry at {}: Ny must be >= 1", a.at)
                }
                Action::Tune {
                    lambda: Some(l), ..
                } if l < 0.0 || !l.is_finite() => {
                    bail!("schedule entry at {}: lambda must be >= 0", a.at)
                }
                Action::Plant { .. } if !self.drone.host.trim().is_empty() => {
                    bail!(
                        "schedule entry at {}: {:?} changes a simulated drone; a real one \
                         (drone.host = {:?}) cannot be changed from here",
                        a.at,
                        a.action,
                        self.drone.host
                    )
                }
                _ => {}
            }
        }
        for a in &self.schedule {
            if let Ok(Action::Switch(SwitchTarget::External(name))) = Action::parse(&a.action) {
                self.external_index(&name)
                    .with_context(|| format!("schedule entry at {}", a.at))?;
            }
        }
        let ad = &c.adaptive;
        if !(ad.forgetting > 0.0 && ad.forgetting <= 1.0) {
            bail!(
                "controller.adaptive.forgetting = {}: must be in (0, 1]",
                ad.forgetting
            );
        }
        if !(ad.period_s.is_finite() && ad.period_s > 0.0) {
            bail!(
                "controller.adaptive.period_s = {}: must be > 0",
                ad.period_s
            );
        }
        if !(ad.move_se.is_finite() && ad.move_se >= 0.0) {
            bail!("controller.adaptive.move_se = {}: must be >= 0", ad.move_se);
        }
        if !(ad.max_rel_se.is_finite() && ad.max_rel_se > 0.0) {
            bail!(
                "controller.adaptive.max_rel_se = {}: must be > 0",
                ad.max_rel_se
            );
        }
        if !ad.excite.trim().is_empty() {
            althold_controller_spec::excite::Excitation::parse(&ad.excite, self.model.ts_s)
                .context("controller.adaptive.excite")?;
        }
        if ad.delay_samples > 200 {
            bail!(
                "controller.adaptive.delay_samples = {}: at most 200",
                ad.delay_samples
            );
        }
        for (n, v) in [("u0", c.openloop.u0), ("u1", c.openloop.u1)] {
            if !(v.is_finite() && (-1.0..=1.0).contains(&v)) {
                bail!("controller.openloop.{n} = {v}: must be in [-1, 1]");
            }
        }
        Ok(())
    }
}

impl GraphConfig {
    fn validate_nodes(&self) -> Result<()> {
        let max = althold_wire::control::MAX_NODES;
        if self.node.len() > max {
            bail!(
                "[[node]]: at most {max} external nodes, not {}",
                self.node.len()
            );
        }
        for (i, n) in self.node.iter().enumerate() {
            validate_node_name(&n.name).with_context(|| format!("[[node]] number {}", i + 1))?;
            if self.node[..i].iter().any(|m| m.name == n.name) {
                bail!("[[node]]: the name {:?} is given twice", n.name);
            }
            if n.run.first().is_some_and(|p| p.trim().is_empty()) {
                bail!("[[node]] {:?}: run starts with an empty program", n.name);
            }
        }
        let e = &self.controller.external;
        if !(e.deadline_ms.is_finite()
            && e.deadline_ms > 0.0
            && e.deadline_ms < self.model.ts_s * 1e3)
        {
            bail!(
                "controller.external.deadline_ms = {}: must be > 0 and under the period ({} ms)",
                e.deadline_ms,
                self.model.ts_s * 1e3
            );
        }
        if e.max_misses == 0 {
            bail!("controller.external.max_misses must be >= 1");
        }
        if !matches!(
            ControllerKind::parse(&e.fallback),
            Some(ControllerKind::Gmvss | ControllerKind::P)
        ) {
            bail!(
                "controller.external.fallback = {:?}: must be gmvss or p",
                e.fallback
            );
        }
        if !(e.bumpless_tau_s.is_finite() && e.bumpless_tau_s >= 0.0) {
            bail!("controller.external.bumpless_tau_s must be >= 0");
        }
        Ok(())
    }

    /// The external controllers (`[[node]]` of kind controller), in order: external
    /// controller n has wire id [`althold_wire::sample::EXTERNAL_CONTROLLER_BASE`] + n.
    pub fn external_controllers(&self) -> impl Iterator<Item = &NodeConfig> {
        self.node.iter().filter(|n| n.kind == NodeKind::Controller)
    }

    /// The index of external controller `name`, or an error listing the known ones.
    pub fn external_index(&self, name: &str) -> Result<usize> {
        self.external_controllers()
            .position(|n| n.name == name)
            .ok_or_else(|| anyhow::anyhow!("{}", self.unknown_controller(&format!("ext:{name}"))))
    }

    /// "unknown controller X: known are …".
    pub fn unknown_controller(&self, what: &str) -> String {
        format!(
            "unknown controller {what:?}: known are {}",
            self.controller_names().join(", ")
        )
    }

    /// Every controller a switch may name: `gmvss`, `p`, then `ext:NAME` for each external one.
    pub fn controller_names(&self) -> Vec<String> {
        let mut names = vec!["gmvss".to_string(), "p".to_string()];
        names.extend(
            self.external_controllers()
                .map(|n| format!("ext:{}", n.name)),
        );
        names
    }

    /// The name of controller wire id `id` (`gmvss`, `ext:pd`, …), `unknown` for none.
    pub fn controller_name(&self, id: u32) -> String {
        let base = althold_wire::sample::EXTERNAL_CONTROLLER_BASE;
        if id >= base {
            return self
                .external_controllers()
                .nth((id - base) as usize)
                .map_or_else(|| "unknown".to_string(), |n| format!("ext:{}", n.name));
        }
        ControllerKind::name_of(id).to_string()
    }
}

/// The default config file, with comments. Parses to `GraphConfig::default()`.
pub const DEFAULT_TOML: &str = r#"# althold graph config. Every key is optional: a missing key takes the value shown here.

# Actions at given samples, applied before the command answering y(at): switch=p|gmvss|ext:NAME,
# tune=ny=N,lambda=L, ref=METRES (`althold up --help` lists them all). E.g. [{ at = 1500, action = "switch=p" }].
# Same as `althold up --at 1500:switch=p`.
schedule = []

# External nodes, any language (also `althold up --node NAME=COMMAND`): the launcher starts,
# supervises and stops them like its own processes. A controller proposes u(k) for every
# measurement and becomes active with `althold switch ext:NAME`. E.g.
#   [[node]]
#   name = "pd"
#   kind = "controller"       # controller | observer
#   run = ["python3", "examples/python/pd_controller.py"]   # [] = started by hand
node = []

[graph]
name = "althold"          # iceoryx2 prefix: graphs with different names never see each other
drone_id = 0              # service names are drone/<id>/..., gnc/<id>/...
seed = 1                  # seeds all noise; same seed + config => byte-identical lockstep recording
connect_timeout_s = 20.0  # how long `up` waits for every process to connect
spin_us = 0               # real time: poll this long (us) after each wake-up before sleeping; 0 = sleep at once
lockstep_spin_us = 800    # lockstep: poll shared memory, block after this long (us) idle; 0 = event-driven (slower)
lockstep_cpus = []        # lockstep: pin plant, link, controller here and the recorder elsewhere, e.g. [0]; [] = any

# Identified AR.Drone 2.0 thrust -> altitude model (paper sec. 3.1, eq. 18-19):
#   x(k) = A x(k-1) + B u(k-d) + Gamma w(k-1),  y(k) = C x(k) + v(k)
[model]
ts_s = 0.065
a = [[0.9995, 0.0119], [-0.008, 0.1823]]
b = [0.037, 0.5699]
gamma = [[0.0014, 0.0012], [0.0214, 0.0182]]
c = [1.0, 0.0]
sigma2_w = [0.0016, 0.021]
sigma2_v = 0.0016

[plant]
y0_m = 0.0                # initial altitude
noise = true              # Gaussian process and measurement noise
velocity_noise_sd = 0.05  # sigma of the noise on the published vertical velocity (m/s)
# A drone that is not the identified model (the controllers still use [model]); the emulator flies it too.
scenario = ""             # a preset: real-flight | battery | turbulence | mismatch; fills the keys below left neutral
gain = 1.0                # thrust gain relative to the model's B
time_constant = 1.0       # vertical-velocity time constant relative to the model's
extra_delay_samples = 0   # samples more before a command acts
thrust_bias = 0.0         # a thrust offset the model does not know (gaz units)
bias_drift_per_s = 0.0    # its drift per second (a draining battery: negative)
ground_effect_m = 0.0     # below this altitude the ground pushes up (0 = none) ...
ground_effect_gain = 0.0  # ... by this · (1 - y / ground_effect_m) of thrust
turbulence_every_s = 0.0  # a burst of process noise every this many seconds (0 = none) ...
turbulence_s = 0.0        # ... lasting this long ...
turbulence_gain = 1.0     # ... with the noise's sigma times this
gust_sigma = 0.0          # gusts: a slow thrust disturbance of this sigma (gaz units, 0 = none) ...
gust_tau_s = 0.0          # ... correlated over this many seconds
# [plant.model]: the simulated drone's own model when it is not [model] (the controllers'):
# e.g. GMVSS designed on a model `althold identify` found, flown against the drone identified.
# The same keys as [model]; absent = the drone is [model].

# Impairment per direction in netem's words: delay TIME [JITTER [CORR%]] [distribution uniform|
# normal|pareto|paretonormal], loss random P% [CORR%], loss gemodel P% [R% [1-H% [1-K%]]],
# duplicate P%, reorder P% [gap N], rate Npps, limit N, seed S. With the plant's own one-step
# hold the defaults give the paper's loop delay d = 1 + (130 + 195) / 65 = 6 samples (0.39 s).
[link]
downlink = "delay 130ms"  # measurements, drone -> ground
uplink = "delay 195ms"    # commands, ground -> drone

[controller]
kind = "gmvss"            # gmvss | p | openloop
reference_m = 1.0
reference_min_m = 0.0
reference_max_m = 3.0
loss_aware = true         # lost samples: prediction steps and applied (echoed) thrust; false = naive
profile = ""              # reference profile: steps:1,1.5,0.8@20s | ramp:1,1.5@10s | file:PATH (lines "t_s ref_m [ramp]") | fig5

[controller.gmvss]
ny = 25                   # virtual delay / prediction horizon Ny
lambda = 5.0              # control increment weight
riccati_tol = 1e-12       # Riccati iteration (eq. 11) convergence tolerance
riccati_max_iter = 100000

[controller.p]
kp = 1.0                  # u = sat(kp * (y_r - y)), the AR Drone Simulink Development-Kit baseline
bumpless_tau_s = 2.0      # switching to P: a bias starting at the thrust gap decays with this time constant

[controller.openloop]
u0 = 0.0                  # thrust before the step
u1 = 0.2                  # thrust from measurement step_at on
step_at = 20

# External controllers ([[node]]): real time, a proposal later than deadline_ms after its
# measurement is a miss and the fallback answers that sample; after max_misses in a row (or the
# node's death) the bank switches to the fallback. Lockstep waits for every proposal.
[controller.external]
deadline_ms = 20.0
max_misses = 3
fallback = "gmvss"        # gmvss | p
bumpless_tau_s = 2.0      # switching in: a bias starting at the thrust gap decays with this time constant

# The self-tuning GMVSS: a recursive estimator of the model (identify's instrumental variables,
# made recursive) runs in the controller; with adaptation on, GMVSS is redesigned from its
# estimate when that has moved and the data support it, at most every period_s, and only a
# design that passes tune's closed-loop check flies (also `--at K:adapt=on|off`).
[controller.adaptive]
enabled = false
estimator = false         # run the estimator with adaptation off (for `althold adapt on` later)
forgetting = 0.999        # memory about 1 / (1 - forgetting) samples
delay_samples = 0         # the estimator's d; 0 = the link's loop delay
delay_search = 2          # estimators for d + 1 .. d + 2 too; the best predictor's is the estimate
min_samples = 600         # estimator updates before the first redesign
period_s = 10.0           # at most one redesign per period
move_se = 3.0             # redesign when a parameter moved this many standard errors from the flown model
max_rel_se = 0.05         # ...and b21 is known to this relative standard error
excite = ""               # excitation on demand while b21 is not known, e.g. "prbs:0.2:p=0.5"; "" = never

# What `up` does when a process dies or hangs (real time: restart it; lockstep: stop the run
# and name it), and the drone side's failsafe.
[supervision]
restart = "on-failure"    # always | on-failure | never
policy = {}               # per process, e.g. { recorder = "always", plant = "never" }
backoff_ms = 50           # first restart delay; doubles per restart up to max_backoff_ms
max_backoff_ms = 2000
max_restarts = 10         # per process; then the graph is stopped
hung_after_beats = 10     # heartbeats (200 ms each) missed before a process is killed and restarted; 0 = off
lockstep_stall_s = 10.0   # lockstep: no new sample this long (all beating) stops the run, naming what it waits for; 0 = off
failsafe_hold_samples = 10 # commands stop: hold the last one this many samples, then hover (gaz 0)...
failsafe_land_after_s = 2.0 # ...and land after this long without commands, like the AR.Drone

# A real AR.Drone 2.0 (or `althold emulate-drone`), flown by the gateway with `up --drone HOST`.
[drone]
host = ""                 # empty: the simulated plant
at_port = 5556
navdata_port = 5554
video_port = 5555
on_stop = "land"          # a clean stop with the drone flying: land (hover, then land) | hover

# The live view (`up --live`): a Foxglove WebSocket server in its own process, off the loop's path.
[live]
addr = "127.0.0.1:8765"   # HOST:PORT; it only sends, but anyone who reaches it sees the flight
backlog = 1024            # messages queued per client; a slow client loses the oldest

# The mission-control page (`up --web`): a web process off the loop's path, one page that watches the
# loop and, with control on, commands it (every request carries the token printed at start).
[web]
addr = "127.0.0.1:0"      # HOST:PORT; port 0 = a free port, printed at start; loopback unless meant
control = false           # also `up --web-control`: the page may switch, tune, move the reference, set the link

# Real-time scheduling of the loop's processes (plant or gateway, link, controller) in a real-time
# graph; also `up --realtime`. Needs CAP_SYS_NICE or `ulimit -r` >= priority (and CAP_IPC_LOCK or
# `ulimit -l` for lock_memory): `up` refuses to start without them.
[realtime]
priority = 0              # SCHED_FIFO priority 1..99 of their event loops; 0 = normal scheduling
cpus = []                 # pin them to these CPUs, e.g. [1]; empty = any
lock_memory = false       # mlockall: no page fault on the loop's path

# A graph split over two hosts over Zenoh (`up --part drone|ground`, built with `--features zenoh`).
[tunnel]
part = "whole"            # whole (one host), drone or ground
listen = []               # Zenoh endpoints to listen on, e.g. ["tcp/0.0.0.0:7447"]
connect = []              # endpoints of the other part, e.g. ["tcp/10.0.0.2:7447"]
secret_file = ""          # user:password lines (althold secret); needed beyond loopback
insecure = false          # allow an unauthenticated tunnel beyond loopback
namespace = ""            # the name both parts share on Zenoh; "" = the graph's name

# A known signal on the thrust, for identification (`althold identify`; also `up --excite`,
# `--at K:excite=SPEC|off`). Added to the active controller's thrust inside the saturation, and
# recorded in every command's `excitation`.
[excite]
signal = ""               # prbs:AMP[:p=P] (+-AMP, sign change with probability P per sample) | steps:AMP@PERIOD; "" = none

# The recording (RUN/recording.mcap). Every reader reads every combination: althold's own
# (report, plot, export, replay, identify), Foxglove, Python `mcap` (+ `mcap-ros2-support` for cdr).
[recorder]
encoding = "cdr"          # cdr (ROS 2 CDR, ros2msg schema) | json (JSON Schema: 2x the bytes, slower to write)
compression = "auto"      # chunk compression: auto (zstd in real time, none in lockstep) | none | zstd | lz4
"#;

#[cfg(test)]
mod tests {
    use super::*;

    /// An excitation period in time is judged against the graph's Ts, not a fixed one: 10 ms is
    /// one sample at Ts = 10 ms and less than one at the paper's 65 ms.
    #[test]
    fn an_excitation_period_is_checked_against_the_graphs_ts() {
        assert!(Action::parse("excite=steps:0.1@10ms").is_ok());
        let fast = GraphConfig::from_toml(
            "[model]\nts_s = 0.01\n[controller.external]\ndeadline_ms = 5\n[[schedule]]\nat = 5\naction = \"excite=steps:0.1@10ms\"\n",
        )
        .unwrap();
        fast.validate().unwrap();
        let mut slow = fast.clone();
        slow.model.ts_s = 0.065;
        slow.controller.external.deadline_ms = 20.0;
        let e = format!("{:#}", slow.validate().unwrap_err());
        assert!(e.contains("at least one sample"), "{e}");
    }

    #[test]
    fn default_file_parses_to_default() {
        assert_eq!(
            GraphConfig::from_toml(DEFAULT_TOML).unwrap(),
            GraphConfig::default()
        );
    }

    /// A profile becomes the starting reference and scheduled `ref=` actions at the nearest
    /// sample; a bad one is refused naming what is wrong.
    #[test]
    fn reference_profiles_expand_into_the_schedule() {
        let mut c = GraphConfig::default();
        c.controller.profile = "fig5".into();
        c.expand_profile().unwrap();
        assert!(c.controller.profile.is_empty());
        assert_eq!(c.controller.reference_m, 1.0);
        let at: Vec<(u64, &str)> = c
            .schedule
            .iter()
            .map(|a| (a.at, a.action.as_str()))
            .collect();
        assert_eq!(
            at,
            [
                (308, "ref=1.5"),
                (615, "ref=0.7"),
                (923, "ref=1.2"),
                (1231, "ref=1")
            ]
        );
        let path = std::env::temp_dir().join(format!("althold-profile-{}.txt", std::process::id()));
        std::fs::write(&path, "# t ref\n0 0.5\n\n6.5 2.0  # climb\n").unwrap();
        let mut c = GraphConfig::default();
        c.controller.profile = format!("file:{}", path.display());
        c.expand_profile().unwrap();
        assert_eq!(c.controller.reference_m, 0.5);
        assert_eq!(
            (c.schedule[0].at, c.schedule[0].action.as_str()),
            (100, "ref=2")
        );
        // Ramps: one reference per sample, ending exactly on the point.
        let mut c = GraphConfig::default();
        c.controller.profile = "ramp:1,1.5@6.5s".into();
        c.expand_profile().unwrap();
        assert_eq!(c.controller.reference_m, 1.0);
        assert_eq!(c.schedule.len(), 100);
        assert_eq!(
            (c.schedule[0].at, c.schedule[0].action.as_str()),
            (1, "ref=1.005")
        );
        assert_eq!(
            (c.schedule[99].at, c.schedule[99].action.as_str()),
            (100, "ref=1.5")
        );
        std::fs::write(&path, "0 1.0\n20 1.0\n30 1.5 ramp\n40 0.8\n").unwrap();
        let mut c = GraphConfig::default();
        c.controller.profile = format!("file:{}", path.display());
        c.expand_profile().unwrap();
        let ks: Vec<u64> = c.schedule.iter().map(|a| a.at).collect();
        // The hold at 20 s (k 308), the ramp over k 309..=462, the step at 40 s (k 615).
        assert_eq!(ks.len(), 1 + 154 + 1);
        assert_eq!((ks[0], ks[1], ks[154], ks[155]), (308, 309, 462, 615));
        assert_eq!(c.schedule[154].action, "ref=1.5");
        std::fs::write(&path, "0 1.0 ramp\n").unwrap();
        let mut c = GraphConfig::default();
        c.controller.profile = format!("file:{}", path.display());
        let e = c.expand_profile().unwrap_err().to_string();
        assert!(e.contains("first point cannot be a ramp"), "{e}");
        std::fs::write(&path, "0 0.5\n1 two\n").unwrap();
        let mut c = GraphConfig::default();
        c.controller.profile = format!("file:{}", path.display());
        let e = c.expand_profile().unwrap_err().to_string();
        assert!(e.contains(":2: expected `t_s ref_m`"), "{e}");
        let _ = std::fs::remove_file(&path);
        for bad in [
            "steps:1,9@1s",
            "steps:1,2",
            "ramp:1",
            "steps:1,x@2s",
            "steps:1@0s",
        ] {
            let mut c = GraphConfig::default();
            c.controller.profile = bad.into();
            assert!(c.expand_profile().is_err(), "{bad}");
        }
    }

    #[test]
    fn default_loop_delay_is_six() {
        let c = GraphConfig::default();
        assert_eq!(c.link.loop_delay_samples(c.model.ts_ns()), 6);
    }

    #[test]
    fn serialized_config_round_trips() {
        let c = GraphConfig::default();
        assert_eq!(GraphConfig::from_toml(&c.to_toml()).unwrap(), c);
        let mut pinned = c.clone();
        pinned.graph.lockstep_cpus = vec![0];
        assert_eq!(GraphConfig::from_toml(&pinned.to_toml()).unwrap(), pinned);
    }

    /// A recording holds the config's TOML: a key added unset must not change it.
    #[test]
    fn lockstep_cpus_is_written_only_when_set() {
        let mut c = GraphConfig::default();
        assert!(!c.to_toml().contains("lockstep_cpus"));
        c.graph.lockstep_cpus = vec![1];
        assert!(c.to_toml().contains("lockstep_cpus = [1]"));
        c.graph.lockstep_cpus = vec![rustix::thread::CpuSet::MAX_CPU];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("graph.lockstep_cpus"), "{e}");
    }

    #[test]
    fn actions_parse_with_clear_errors() {
        assert_eq!(
            Action::parse("switch=p").unwrap(),
            Action::Switch(SwitchTarget::Builtin(ControllerKind::P))
        );
        assert_eq!(
            Action::parse("switch=ext:pd").unwrap(),
            Action::Switch(SwitchTarget::External("pd".into()))
        );
        assert_eq!(Action::parse("ref=1.5").unwrap(), Action::Reference(1.5));
        assert_eq!(
            Action::parse("tune=ny=30,lambda=4").unwrap(),
            Action::Tune {
                ny: Some(30),
                lambda: Some(4.0)
            }
        );
        assert_eq!(
            ScheduledAction::parse_at("1500:switch=gmvss").unwrap(),
            ScheduledAction {
                at: 1500,
                action: "switch=gmvss".into()
            }
        );
        for bad in [
            "switch=pid",
            "switch=ext:",
            "switch=ext:Bad Name",
            "switch=openloop",
            "ref=high",
            "tune=nx=3",
            "tune=ny=-1",
            "jump=1",
            "switch",
        ] {
            assert!(Action::parse(bad).is_err(), "{bad}");
        }
        assert!(ScheduledAction::parse_at("soon:switch=p").is_err());
        let e = GraphConfig::from_toml("schedule = [{ at = 5, action = \"ref=9\" }]").unwrap_err();
        assert!(format!("{e:#}").contains("outside"), "{e:#}");
        let e = GraphConfig::from_toml("schedule = [{ at = 5, action = \"switch=ext:pd\" }]")
            .unwrap_err();
        assert!(format!("{e:#}").contains("known are gmvss, p"), "{e:#}");
        let c = GraphConfig::from_toml(
            "schedule = [{ at = 5, action = \"switch=ext:pd\" }]\n[[node]]\nname = \"pd\"\n",
        )
        .unwrap();
        assert_eq!(c.controller_name(16), "ext:pd");
        assert_eq!(c.controller_name(2), "gmvss");
        assert_eq!(c.external_index("pd").unwrap(), 0);
    }

    /// `plant=…` (and `althold plant set`): any of gain, mass, extra_delay, each once, within
    /// its range; a drone flown through the gateway refuses it in its schedule.
    #[test]
    fn plant_changes_parse_within_their_ranges() {
        assert_eq!(
            Action::parse("plant=gain=0.7").unwrap(),
            Action::Plant(PlantChange {
                gain: Some(0.7),
                ..PlantChange::default()
            })
        );
        let c = PlantChange::parse("mass=1.3, extra_delay=2,gain=0.9").unwrap();
        assert_eq!(
            (c.gain, c.mass, c.extra_delay),
            (Some(0.9), Some(1.3), Some(2))
        );
        assert_eq!(c.text(), "gain=0.9,mass=1.3,extra_delay=2");
        assert_eq!(PlantChange::parse(&c.text()).unwrap(), c);
        for (bad, why) in [
            ("gain=0", "must be in"),
            ("gain=9", "must be in"),
            ("mass=nan", "must be in"),
            ("extra_delay=21", "at most 20"),
            ("extra_delay=-1", "whole number"),
            ("gain=0.5,gain=0.6", "given twice"),
            ("weight=2", "unknown plant key"),
            ("gain", "not key=value"),
        ] {
            let e = PlantChange::parse(bad).unwrap_err();
            assert!(format!("{e:#}").contains(why), "{bad}: {e:#}");
        }
        let e = GraphConfig::from_toml(
            "schedule = [{ at = 5, action = \"plant=mass=1.2\" }]\n[drone]\nhost = \"127.0.0.1\"\n",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("simulated drone"), "{e:#}");
    }

    #[test]
    fn errors_name_key_and_line() {
        let e = GraphConfig::from_toml("[graph]\nseed = 1\nsede = 2\n").unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("sede") && msg.contains("line 3"), "{msg}");
        let e = GraphConfig::from_toml("[controller.gmvss]\nny = \"x\"\n").unwrap_err();
        assert!(format!("{e:#}").contains("ny"), "{e:#}");
        let e = GraphConfig::from_toml("[controller.gmvss]\nny = 0\n").unwrap_err();
        assert!(format!("{e:#}").contains("ny"), "{e:#}");
        let e = GraphConfig::from_toml("[controller]\nkind = \"pid\"\n").unwrap_err();
        assert!(format!("{e:#}").contains("pid"), "{e:#}");
        let e = GraphConfig::from_toml("[model]\nb = [1.0]\n").unwrap_err();
        assert!(format!("{e:#}").contains("model.b"), "{e:#}");
        let e = GraphConfig::from_toml("[link]\nuplink = \"delay -5ms\"\n").unwrap_err();
        assert!(
            format!("{e:#}").contains("uplink") && format!("{e:#}").contains("-5ms"),
            "{e:#}"
        );
    }

    #[test]
    fn a_tunnel_lives_under_its_graph_namespace() {
        let mut t = TunnelConfig {
            part: Part::Ground,
            listen: vec!["tcp/127.0.0.1:7447".into()],
            ..TunnelConfig::default()
        };
        assert_eq!(t.zenoh_namespace("g1"), "althold/g1");
        t.validate().unwrap();
        t.namespace = "fleet-2".into();
        assert_eq!(t.zenoh_namespace("g1"), "althold/fleet-2");
        t.validate().unwrap();
        // A wildcard would reach other graphs' keys.
        t.namespace = "**".into();
        let e = t.validate().unwrap_err();
        assert!(format!("{e:#}").contains("tunnel.namespace"), "{e:#}");
    }
}
