//! The command line: every command, flag and help text of `althold`, and nothing else.

use althold_config::config::ControllerKind;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "althold",
    version = althold_recorder::VERSION,
    about = "Networked altitude-hold autopilot: plant, link, P/GMVSS controller and recorder as processes over iceoryx2",
    long_about = "althold runs the altitude-hold loop of a quadcopter as a graph of processes that exchange \
samples over iceoryx2 shared memory: a simulated AR.Drone 2.0 plant, a link that delays measurements and \
commands like the paper's Wi-Fi (d = 6 samples, 0.39 s), a controller (the P baseline or GMVSS), and a \
recorder that writes every sample to MCAP.\n\nStart with `althold up` (real time, GMVSS, until Ctrl-C) or \
`althold up --lockstep --steps 3000` (simulated time, as fast as possible), then `althold report RUN_DIR`."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Cmd,
}

#[derive(Subcommand)]
pub enum Cmd {
    /// Launch the whole graph and supervise it until Ctrl-C, --duration, or the end of --steps
    Up(Box<UpArgs>),
    /// Print the GMVSS design of a config: L, F, the R(q^-1) coefficients and a closed-loop check
    Design(DesignArgs),
    /// Print the paper's Table 1 indexes per controller segment of a recording
    Report(ReportArgs),
    /// Prove a recorded flight by running it again: its lockstep twin compared sample by sample
    /// (every difference with its k, channel and cause), and its controller re-fed the recorded
    /// measurements open loop (as recorded: bit for bit; or with other settings)
    Replay(ReplayArgs),
    /// A grid of lockstep runs (seeds × controller × Ny × lambda × loss), in parallel: one CSV
    /// row per run, the trade-off of chattering against tracking over lambda and out-of-band
    /// against loss, plotted; an interrupted sweep keeps its rows and a rerun skips them
    Sweep(SweepArgs),
    /// Reproduce the paper in one folder with a Markdown report: the design, Table 1 and
    /// Figs 3-4 (lockstep), a Table 2 analogue and Figs 5-6 from real-time flights of a drone
    /// that is not its model through the gateway and the emulator, each next to the paper's
    Paper(PaperArgs),
    /// Draw a recording in the paper's layout: altitude with the ±0.2 m band, thrust u, du
    Plot(PlotArgs),
    /// Export a recording: one CSV per channel, SI units in the column names
    Export(ExportArgs),
    /// Identify the drone from its own flight (paper sec. 3.1): the thrust -> altitude model
    /// by least squares on the ground side's view (plain, instrumental variables, then maximum
    /// likelihood), its delay d, noises and fit;
    /// `--out` writes a [model] that `--config` takes
    Identify(IdentifyArgs),
    /// Print the default config file (every key, with comments)
    Config,
    /// Make the credential of a split graph's tunnel (`up --part … --secret FILE`): a
    /// `user:password` line with a random password, readable by its owner only. Copy the same
    /// file to both hosts
    Secret(SecretArgs),
    /// Print the graph's wire spec: every service, type layout, QoS and the iceoryx2 config a
    /// process in any language needs to join a graph
    Graph(GraphArgs),
    /// Switch the running graph's active controller at the next sample, bumplessly
    Switch(SwitchArgs),
    /// Retune the running graph's GMVSS (new design computed off the loop, swapped in if valid)
    Tune(TuneArgs),
    /// Move the running graph's altitude reference (metres, within the config's limits)
    Ref(RefArgs),
    /// Turn the running graph's self-tuning GMVSS on or off, or show it: the in-flight
    /// estimate, its uncertainty, the redesigns and refusals (`[controller.adaptive]`)
    Adapt(AdaptArgs),
    /// Show the running graph: active controller, parameters, reference, last sample, processes
    Status(StatusArgs),
    /// Watch the running graph live in the terminal: per process CPU, memory, rate, restarts;
    /// per drone controller, reference, altitude, band, loop round trip, link, failsafe
    Top(TopArgs),
    /// Change or show the running graph's link impairments (netem words)
    #[command(subcommand)]
    Link(LinkCmd),
    /// Measure the real graph, against a baseline in the same run (without a subcommand: every
    /// figure, in one run). The benchmarks are `althold-bench`, built next to althold
    /// (`cargo build --release -p althold-bench`): `althold bench --help` is theirs
    #[command(disable_help_flag = true)]
    Bench(BenchArgs),
    /// Take off, land, cut the motors, or show the link of a real drone flown with `up --drone`
    #[command(subcommand)]
    Drone(DroneCmd),
    /// Change the simulated drone in flight (a payload, a sagging battery, more delay), or show
    /// it: its thrust gain, mass and extra delay, from the next sample on, recorded
    #[command(subcommand)]
    Plant(PlantCmd),
    /// Be an AR.Drone 2.0 on UDP (AT 5556, navdata 5554, video 5555) flying the paper's model
    EmulateDrone(EmulateArgs),
    /// Check a node of your own against the node protocol (`node check -- COMMAND`,
    /// docs/node-protocol.md); `node ROLE` runs one process of the graph as `up` starts it
    Node(NodeCmd),
}

#[derive(Args)]
pub struct SecretArgs {
    /// The file to write
    pub file: PathBuf,
    /// The user name in it
    #[arg(long, default_value = "althold")]
    pub user: String,
    /// Replace the file if it exists
    #[arg(long)]
    pub force: bool,
}

#[derive(Args)]
pub struct UpArgs {
    /// Graph config file (TOML); without it the embedded default is used (see `althold config`)
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Controller to run (overrides controller.kind)
    #[arg(long, value_parser = ControllerKind::NAMES)]
    pub controller: Option<String>,
    /// Stop after this long in real time once the graph is connected, e.g. 30s, 2m
    #[arg(long, value_name = "D", allow_hyphen_values = true)]
    pub duration: Option<String>,
    /// Directory for the recording and the effective config [default: runs/<UTC timestamp>]
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Seed of all noise (overrides graph.seed)
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Simulated time: run as fast as the graph allows (needs --steps); same seed => same recording
    #[arg(long, requires = "steps")]
    pub lockstep: bool,
    /// Number of plant samples to run, then stop (exit 0)
    #[arg(long, value_name = "N")]
    pub steps: Option<u64>,
    /// Graph name, i.e. the iceoryx2 prefix (overrides graph.name); graphs with different names are isolated
    #[arg(long, value_name = "NAME")]
    pub name: Option<String>,
    /// Fly a real AR.Drone 2.0 (or `althold emulate-drone`) at HOST instead of the simulated plant
    #[arg(long, value_name = "HOST")]
    pub drone: Option<String>,
    /// The drone's AT command port (with --drone)
    #[arg(long, value_name = "PORT", requires = "drone")]
    pub at_port: Option<u16>,
    /// The drone's navdata port (with --drone)
    #[arg(long, value_name = "PORT", requires = "drone")]
    pub navdata_port: Option<u16>,
    /// Schedule an action at sample K (repeatable): K:switch=p|gmvss|ext:NAME,
    /// K:tune=ny=N,lambda=L, K:ref=M, K:excite=SPEC|off, K:adapt=on|off (the self-tuning
    /// GMVSS), K:plant=gain=G,mass=M,extra_delay=N (the simulated drone from K on, any of
    /// the keys: a sagging battery, a payload, more delay; as `althold plant set`)
    #[arg(long = "at", value_name = "K:ACTION", allow_hyphen_values = true)]
    pub at: Vec<String>,
    /// Add a known excitation to the active controller's thrust from the start, for
    /// `althold identify` (overrides excite.signal): prbs:AMP[:p=P] (±AMP, changing sign with
    /// probability P per sample, default 0.05; seeded by the run's seed) or steps:AMP@PERIOD
    /// (PERIOD in samples or a time: 2s). AMP at most 0.5; inside the saturation
    #[arg(long, value_name = "SPEC")]
    pub excite: Option<String>,
    /// Link impairment for commands, ground -> drone, in netem words (overrides link.uplink)
    #[arg(long, value_name = "SPEC")]
    pub uplink: Option<String>,
    /// Link impairment for measurements, drone -> ground (overrides link.downlink)
    #[arg(long, value_name = "SPEC")]
    pub downlink: Option<String>,
    /// Naive control under loss: no prediction steps for lost measurements, commanded (not
    /// applied) increments in the filter; for comparison with the loss-aware default
    #[arg(long)]
    pub naive_loss: bool,
    /// Independent drone loops in one graph (real time, simulated plant): drones graph.drone_id ..
    /// +N, each its own plant, link and controller process, seeded graph.seed + index; one
    /// recorder records them all
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub drones: u32,
    /// Fly GMVSS tunings (config or --at) that fail the closed-loop check of `althold design`
    #[arg(long)]
    pub force: bool,
    /// Also start these optional nodes of the graph table (e.g. observer); repeat or separate
    /// with commas
    #[arg(long, value_name = "NODE", value_delimiter = ',')]
    pub with: Vec<String>,
    /// Serve the graph live over the Foxglove WebSocket protocol (real time): every recorded
    /// channel plus view/<id>/loop and view/<id>/link; in Foxglove, Open connection → Foxglove
    /// WebSocket → ws://ADDR. Without a value: live.addr of the config (127.0.0.1:8765)
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = "")]
    pub live: Option<String>,
    /// Serve the mission-control page (real time): live plots of altitude, thrust, the link and
    /// the processes, in a browser, from a process of its own off the loop's path. Without a
    /// value: web.addr of the config (127.0.0.1 and a free port, printed at start)
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = "")]
    pub web: Option<String>,
    /// Let the page command the graph (switch, tune, reference, link, excitation, adaptation,
    /// takeoff/land); each request needs the token printed at start (in the page's URL)
    #[arg(long, requires = "web")]
    pub web_control: bool,
    /// Run the loop's processes (plant or gateway, link, controller) with real-time scheduling:
    /// SCHED_FIFO at PRIO (default: realtime.priority of the config, else 50) and memory locked;
    /// pin them with realtime.cpus. Needs CAP_SYS_NICE / `ulimit -r` and CAP_IPC_LOCK /
    /// `ulimit -l`: refused before anything starts when not permitted. Real time only
    #[arg(long, value_name = "PRIO", num_args = 0..=1, default_missing_value = "")]
    pub realtime: Option<String>,
    /// Reference profile (overrides controller.profile): steps:1,1.5,0.8@20s (the first from
    /// the start, then the next every 20 s), ramp:1,1.5,0.8@20s (linear from each to the next
    /// in 20 s), file:PATH (lines `t_s ref_m` for a step, `t_s ref_m ramp` for a ramp from the
    /// line before), or fig5 (the paper's Fig. 5: steps between several altitudes)
    #[arg(long, value_name = "PROFILE")]
    pub profile: Option<String>,
    /// An external controller the bank can switch to (`switch ext:NAME`), as a `[[node]]` entry
    /// of the config: NAME=COMMAND runs COMMAND (split at spaces, no shell; it must be the node
    /// itself, not a wrapper such as `cargo run`) and supervises it; NAME alone is a node you
    /// start yourself (real time only). Repeatable
    #[arg(long, value_name = "NAME[=COMMAND]")]
    pub node: Vec<String>,
    /// Run only this host's part of a graph split over two hosts, joined over Zenoh by a tunnel
    /// process on each: drone (the plant, or the gateway with --drone, and the tunnel) or
    /// ground (link, controller bank, recorder, nodes, tunnel; switch/tune/ref/link/status work
    /// here). Start both, with --listen on one and --connect on the other. Needs a build with
    /// `--features zenoh`
    #[arg(long, value_name = "PART", value_parser = ["drone", "ground"])]
    pub part: Option<String>,
    /// With --part: Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)
    #[arg(long, value_name = "ENDPOINT", requires = "part")]
    pub listen: Vec<String>,
    /// With --part: Zenoh endpoint of the other part, e.g. tcp/10.0.0.2:7447 (repeatable)
    #[arg(long, value_name = "ENDPOINT", requires = "part")]
    pub connect: Vec<String>,
    /// With --part: authenticate both ends with the user:password lines of FILE (make it with
    /// `althold secret FILE` and copy it to the other host); required beyond loopback
    #[arg(long, value_name = "FILE", requires = "part")]
    pub secret: Option<PathBuf>,
    /// With --part: allow an unauthenticated tunnel beyond loopback (anyone who reaches it can
    /// read the samples and inject commands)
    #[arg(long, requires = "part")]
    pub insecure: bool,
    /// With --part: the name both parts share on the Zenoh network (default: the graph's
    /// --name, which is then the same on both hosts); parts of graphs with another name never
    /// see each other's samples
    #[arg(long, value_name = "NAME", requires = "part")]
    pub namespace: Option<String>,
}

#[derive(Subcommand)]
pub enum LinkCmd {
    /// Replace the impairment of one or both directions (both are checked before either changes)
    #[command(after_help = SPEC_HELP)]
    Set(LinkSetArgs),
    /// Print the active specs and live counters per direction
    Show(LinkShowArgs),
}

const SPEC_HELP: &str = "SPEC, in netem's words (times need a unit, % may be left out):
  delay TIME [JITTER [CORR%]] [distribution uniform|normal|pareto|paretonormal]
  loss random P% [CORR%]            loss gemodel P% [R% [1-H% [1-K%]]]
  duplicate P%    reorder P% [gap N]    rate Npps    limit N    seed S
Examples:
  --uplink \"delay 195ms\" --downlink \"delay 130ms\"          the paper's 0.39 s loop (the default)
  --uplink \"delay 195ms 20ms loss gemodel 1% 30% 80%\"      bursty Wi-Fi loss
  --uplink \"delay 300ms 80ms 25% distribution pareto loss random 10% duplicate 1% reorder 5%\"
Jitter never reorders samples (a delayed sample leaves after the one before it); use reorder.";

#[derive(Args)]
pub struct LinkSetArgs {
    /// Spec for commands, ground -> drone ("" = clean)
    #[arg(long, value_name = "SPEC")]
    pub uplink: Option<String>,
    /// Spec for measurements, drone -> ground ("" = clean)
    #[arg(long, value_name = "SPEC")]
    pub downlink: Option<String>,
    /// A perfect link both ways: no delay, no loss
    #[arg(long, conflicts_with_all = ["uplink", "downlink", "reset"])]
    pub clear: bool,
    /// Back to the specs the graph started with
    #[arg(long, conflicts_with_all = ["uplink", "downlink", "clear"])]
    pub reset: bool,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Subcommand)]
pub enum DroneCmd {
    /// AT*REF takeoff
    Takeoff(Target),
    /// AT*REF land
    Land(Target),
    /// AT*REF emergency: cuts the motors at once (the drone falls); send again to reset
    Emergency(Target),
    /// The gateway's view of the link: navdata rate, last seq, state bits, drops
    Show(DroneShowArgs),
}

#[derive(Subcommand)]
pub enum PlantCmd {
    /// Change the keys given from the next sample on: `plant set gain=0.7`, `plant set
    /// mass=1.3 extra_delay=1` (relative to the drone as configured; the others keep their value)
    Set(PlantSetArgs),
    /// The simulated drone's gain, mass and extra delay in force
    Show(PlantShowArgs),
}

#[derive(Args)]
pub struct PlantSetArgs {
    /// KEY=VALUE: gain=G (the factor on the thrust's effect B), mass=M (the mass relative to the
    /// configured one: B is divided by it), extra_delay=N (samples before a command acts, beyond
    /// the loop's d; at most 20)
    #[arg(required = true, value_name = "KEY=VALUE")]
    pub changes: Vec<String>,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct PlantShowArgs {
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct DroneShowArgs {
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct EmulateArgs {
    /// Address to listen on (only 127.0.0.0/8 is used by the tests)
    #[arg(long, default_value = "127.0.0.1")]
    pub bind: String,
    #[arg(long, default_value_t = 5556)]
    pub at_port: u16,
    #[arg(long, default_value_t = 5554)]
    pub navdata_port: u16,
    #[arg(long, default_value_t = 5555)]
    pub video_port: u16,
    /// Seed of the model's noise
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Graph config whose [model] the emulator flies (default: the paper's)
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// No process or measurement noise
    #[arg(long)]
    pub no_noise: bool,
    /// Change the drone in flight at sample K flown since the first takeoff, e.g.
    /// 900:plant=gain=0.7 or 900:plant=mass=1.3,extra_delay=2 (repeatable; the emulator is a drone
    /// on UDP: only plant changes, which `althold plant set` cannot reach)
    #[arg(long, value_name = "K:plant=…")]
    pub at: Vec<String>,
}

/// `althold bench ARGS…`: handed to `althold-bench` as they are.
#[derive(Args)]
pub struct BenchArgs {
    /// The benchmark and its flags (`althold bench --help` lists them)
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
}

#[derive(Args)]
pub struct LinkShowArgs {
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct Target {
    /// Graph name (as given to `up --name`)
    #[arg(long, value_name = "NAME", default_value = "althold")]
    pub name: String,
    /// Drone id within the graph
    #[arg(long = "drone-id", value_name = "ID", default_value_t = 0)]
    pub drone_id: u32,
}

#[derive(Args)]
pub struct SwitchArgs {
    /// Controller to activate: p, gmvss, or ext:NAME (an external controller node of the graph)
    pub controller: String,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct TuneArgs {
    /// Prediction horizon Ny (>= 1); keeps the current one if left out
    #[arg(long, allow_negative_numbers = true)]
    pub ny: Option<i64>,
    /// Control increment weight lambda (>= 0); keeps the current one if left out
    #[arg(long, allow_negative_numbers = true)]
    pub lambda: Option<f64>,
    /// Apply a tuning even if it fails the closed-loop check (see `althold design`)
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct RefArgs {
    /// Altitude reference in metres
    #[arg(allow_negative_numbers = true)]
    pub metres: f64,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct AdaptArgs {
    /// on: redesign GMVSS from the in-flight estimate when it has moved and the data support
    /// it (every design passes tune's closed-loop check first); off: the design flying stays;
    /// status: show the estimate and what adaptation did
    #[arg(value_parser = ["on", "off", "status"])]
    pub what: String,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct StatusArgs {
    /// The state as JSON (the keys of `top --once --json`'s drones)
    #[arg(long)]
    pub json: bool,
    /// Wait up to D (e.g. 10s) for the graph to be running and its controller to answer, for a
    /// script that starts `up` in the background; fails (exit 2) if it is not by then
    #[arg(long, value_name = "D")]
    pub wait: Option<String>,
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct TopArgs {
    /// Print one snapshot and exit (for scripts); with --json as JSON
    #[arg(long)]
    pub once: bool,
    /// With --once: the snapshot as JSON (every drone's entry has the keys of `status --json`)
    #[arg(long, requires = "once")]
    pub json: bool,
    /// Refresh period in milliseconds
    #[arg(long, value_name = "MS", default_value_t = 500)]
    pub refresh_ms: u64,
    /// Graph name and the drone shown first (arrows or Tab move between a graph's drones)
    #[command(flatten)]
    pub target: Target,
}

#[derive(Args)]
pub struct DesignArgs {
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Machine-readable output: {"L":[..],"F":[..],"R":[..],"Ny":..,"lambda":..}
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct PlotArgs {
    /// Run directory or .mcap file
    pub run: PathBuf,
    /// Output file, .png or .svg [default: RUN/plot.png]
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Zoom on the transient: the first 20 s (the paper's Figs. 4 and 6)
    #[arg(long, conflicts_with_all = ["from", "to"])]
    pub transient: bool,
    /// Start of the window, seconds from the first sample
    #[arg(long, value_name = "S")]
    pub from: Option<f64>,
    /// End of the window, seconds from the first sample
    #[arg(long, value_name = "S")]
    pub to: Option<f64>,
    #[arg(long, default_value_t = 1400)]
    pub width: u32,
    #[arg(long, default_value_t = 1000)]
    pub height: u32,
}

#[derive(Args)]
pub struct ExportArgs {
    /// Run directory or .mcap file
    pub run: PathBuf,
    /// Directory for the CSV files (one per channel)
    #[arg(long, value_name = "DIR")]
    pub csv: PathBuf,
    /// Overwrite CSV files already in DIR
    #[arg(long)]
    pub force: bool,
}

#[derive(Args)]
pub struct ReportArgs {
    /// Run directory (from `althold up --record`) or an .mcap file
    pub run: PathBuf,
    /// A second run, shown side by side with the first
    pub run_b: Option<PathBuf>,
    /// Ignore samples k < K (the transient), as the paper's indexes do
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub skip: u64,
    /// The report as JSON: {"segments":[{"controller","from_k","to_k","var_du","var_e",
    /// "var_phi","out_of_band",…}],"events":[…],"faults":[…],…}
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct IdentifyArgs {
    /// Run directory or .mcap file of an excited flight (`up --excite prbs:0.3:p=0.5`)
    pub run: PathBuf,
    /// The loop delay in samples, or auto: the d (1..20) with the least velocity residual
    #[arg(long, value_name = "auto|N", default_value = "auto")]
    pub d: String,
    /// Leave out samples before k = K (a takeoff, a transient)
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub from_k: u64,
    /// The drone to identify in a recording of several (`up --drones N`)
    #[arg(long, value_name = "ID")]
    pub drone_id: Option<u32>,
    /// Another flight of the same drone to compute the fit (NRMSE) on
    #[arg(long, value_name = "RUN2")]
    pub validate: Option<PathBuf>,
    /// Estimate a constant term too: a drone that needs a nonzero thrust to hover (a real
    /// AR.Drone, a battery bias, `plant.scenario = "real-flight"`). The paper's model has none
    #[arg(long)]
    pub offset: bool,
    /// The estimator: pem, maximum likelihood (the prediction-error method, as MATLAB's
    /// ssest) from the instrumental variables' estimate; or iv, those alone (seconds faster,
    /// less precise: on one flight in five the free run drifts)
    #[arg(long, value_name = "pem|iv", default_value = "pem", value_parser = ["pem", "iv"])]
    pub method: String,
    /// The result as JSON: {"d", "method", "theta1":[a11,a12,b11,g11,g12], "theta2", "se1",
    /// "se2", "sigma2_w1", "sigma2_w2", "sigma2_v", "nrmse_pct", "nrmse_one_step_pct",
    /// "samples", "d_curve", "iv_theta1", "naive_theta1", …}; null where the data do not tell
    #[arg(long)]
    pub json: bool,
    /// Write the identified model as a config file with a [model] section (Ts; d in its
    /// comment), for `--config` (refuses to overwrite)
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Draw the paper's Fig. 2: measured against simulated altitude (.png or .svg)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

#[derive(Args)]
pub struct PaperArgs {
    /// Folder for REPORT.md, the figures and the runs (must not hold a report already)
    #[arg(long, value_name = "DIR", default_value = "runs/paper")]
    pub out: PathBuf,
    /// Seconds each real-time flight lasts (P, then GMVSS); the reference profile takes 100
    #[arg(long, value_name = "S", default_value_t = 100)]
    pub flight_s: u64,
    /// Only the lockstep parts (the design, Table 1, Figs 3-4), which a rerun reproduces byte
    /// for byte; no real-time flights, no Table 2
    #[arg(long)]
    pub no_flights: bool,
    /// Print what was measured as JSON (the report is written either way)
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct SweepArgs {
    /// Folder for sweep.csv, summary.csv, tradeoff.png and loss.png (a rerun into it skips the
    /// rows it holds)
    #[arg(long, value_name = "DIR", default_value = "runs/sweep")]
    pub out: PathBuf,
    /// Base config (TOML); the grid overrides seed, controller, tuning and loss
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Seeds: a list (1,2,3) or a range (1..5, inclusive)
    #[arg(long, default_value = "1..5")]
    pub seeds: String,
    /// Controllers: gmvss (loss-aware), gmvss-naive, p
    #[arg(long, value_delimiter = ',', default_value = "gmvss,p")]
    pub controllers: Vec<String>,
    /// GMVSS horizons Ny
    #[arg(long, value_delimiter = ',', default_value = "10,25,40")]
    pub ny: Vec<usize>,
    /// GMVSS lambdas
    #[arg(long, value_delimiter = ',', default_value = "0.5,1,2,5,10,20")]
    pub lambda: Vec<f64>,
    /// Random loss on both directions, percent
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub loss: Vec<f64>,
    /// Drones: model (the identified model itself) and plant.scenario presets (real-flight,
    /// battery, turbulence, mismatch)
    #[arg(long, value_delimiter = ',', default_value = "model")]
    pub scenarios: Vec<String>,
    /// Plant samples per run
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    /// Indexes over k >= K (the transient left out)
    #[arg(long, value_name = "K", default_value_t = 500)]
    pub skip: u64,
    /// Runs at once [default: the number of cores]
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Step the same implementations in this process instead of a lockstep graph per run
    /// (bit-identical to the graph, and far faster)
    #[arg(long)]
    pub in_process: bool,
    /// Print the outcome as JSON
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct ReplayArgs {
    /// Run directory (from `althold up --record`) or an .mcap file
    pub run: PathBuf,
    /// Open loop with another controller: what it would have commanded on this flight's
    /// measurements (never flown), its indexes next to the flight's
    #[arg(long, value_parser = ControllerKind::NAMES)]
    pub controller: Option<String>,
    /// Open loop with GMVSS's horizon Ny
    #[arg(long, value_name = "N")]
    pub ny: Option<usize>,
    /// Open loop with GMVSS's lambda
    #[arg(long, value_name = "L")]
    pub lambda: Option<f64>,
    /// Ignore samples k < K in the indexes (with changes)
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub skip: u64,
    /// The replay as JSON: {"closed_loop":{"channels","differences","unexplained",…},
    /// "open_loop":{…}}
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct NodeCmd {
    #[command(subcommand)]
    pub check: Option<NodeSub>,
    /// plant | link | controller | recorder | gateway | viewer | tunnel (started by `althold
    /// up`; not for direct use)
    #[arg(required = true)]
    pub role: Option<String>,
    #[arg(long, required = true)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub lockstep: bool,
    #[arg(long)]
    pub steps: Option<u64>,
    /// Comma-separated roles the plant waits for before its first sample
    #[arg(long, value_delimiter = ',')]
    pub wait_for: Vec<String>,
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Set by the supervisor when this process replaces one that died
    #[arg(long)]
    pub restarted: bool,
    /// Plant, when restarted: the sample index to continue from
    #[arg(long)]
    pub start_seq: Option<u64>,
    /// Plant: CLOCK_MONOTONIC ns of the first tick (a common schedule, `up --drones N`)
    #[arg(long)]
    pub start_at: Option<u64>,
    /// Real time: keep what a restarted process continues from in FILE (plant: the simulated
    /// drone, every tick; controller, link: the operator's settings, every change); with
    /// --restarted, continue from it
    #[arg(long, value_name = "FILE")]
    pub state: Option<PathBuf>,
    /// This process serves drone graph.drone_id + INDEX (seeded graph.seed + INDEX): `up --drones N`
    #[arg(long, value_name = "INDEX", default_value_t = 0)]
    pub drone_index: u32,
    /// Recorder: record drones graph.drone_id .. graph.drone_id + N
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub drones: u32,
}

#[derive(Subcommand)]
pub enum NodeSub {
    /// Run a node of your own (any language) against a graph of its own and report, rule by rule
    /// of docs/node-protocol.md, PASS or FAIL with what was seen: ready in time, heartbeats,
    /// samples held, answers (fields, finite, the real-time deadline, lockstep order and
    /// determinism over two runs), SIGSTOP/SIGCONT, SIGTERM, a restart after SIGKILL. The node
    /// is started as `up` starts a [[node]] (ALTHOLD_* environment, no arguments). Exit 0 only
    /// if every rule passes, 1 if one fails or could not be checked. Takes 5–15 s
    Check(NodeCheckArgs),
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum NodeKindArg {
    /// Answers every proposal request (`[[node]] kind = "controller"`)
    Controller,
    /// Reads services, publishes only its heartbeat (`kind = "observer"`)
    Observer,
}

#[derive(Args)]
pub struct NodeCheckArgs {
    /// What the node is
    #[arg(long, value_enum, default_value = "controller")]
    pub kind: NodeKindArg,
    /// Its [[node]] name (ALTHOLD_NODE; the `node` field of its proposals)
    #[arg(long = "node-name", value_name = "NAME", default_value = "check")]
    pub node_name: String,
    /// A graph config to give it (Ts, controller.external.deadline_ms, graph.connect_timeout_s
    /// as the ready timeout); default: the built-in config
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Requests in each of the two lockstep runs
    #[arg(long, value_name = "N", default_value_t = 100)]
    pub lockstep_samples: u64,
    /// Requests, one per Ts, of the real-time deadline check
    #[arg(long, value_name = "N", default_value_t = 60)]
    pub realtime_samples: u64,
    /// The node's command: program and arguments, no shell (as a [[node]]'s `run`)
    #[arg(last = true, required = true, value_name = "COMMAND")]
    pub command: Vec<String>,
}

#[derive(Args)]
pub struct GraphArgs {
    /// The whole spec as JSON (what a foreign process reads: sizes, offsets, QoS, event ids,
    /// and `node_protocol`: docs/node-protocol.md's version, environment, states and timing)
    #[arg(long, conflicts_with_all = ["mermaid", "dot"])]
    pub json: bool,
    /// The graph as a picture in Mermaid (GitHub renders it; the README's is this output): every
    /// role, every service between who publishes and who subscribes, the control plane dashed
    #[arg(long, conflicts_with = "dot")]
    pub mermaid: bool,
    /// The same picture in Graphviz DOT (`althold graph --dot | dot -Tsvg > graph.svg`)
    #[arg(long)]
    pub dot: bool,
    /// With --mermaid or --dot: only the loop's path (plant or gateway, link, controller,
    /// external controllers), and one node for what the recorder and the viewer read
    #[arg(long = "loop")]
    pub loop_only: bool,
    /// The graph's config file (a node gets it as ALTHOLD_CONFIG): Ts, the deadline and the
    /// supervision in `node_protocol` are its own (default: the built-in config). --name wins
    /// over its graph.name
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub target: Target,
}
