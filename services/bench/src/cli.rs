//! The command line of `althold bench` (`althold-bench`): every benchmark and its flags.

use clap::{Args, Parser, Subcommand};

#[derive(Subcommand)]
pub enum BenchCmd {
    /// Real-time precision of a link delay: each sample's delay minus the one asked, vs. delay 0
    Link(BenchLinkArgs),
    /// The recorder process at a given rate on every channel: drops and CPU share
    Recorder(BenchRecorderArgs),
    /// One-way latency of a 64-byte sample between processes: iceoryx2 (event, polling) vs UDP
    Hop(BenchHopArgs),
    /// The whole graph in lockstep vs the same models in one process, and vs real time
    Lockstep(BenchLockstepArgs),
    /// `up --drones N` in real time at each N: CPU share, RSS per process, loop overhead, missed periods
    Scale(BenchScaleArgs),
    /// The live view (`up --live`) at each drone count, with a reading and a stalled Foxglove
    /// client, against the same graph without it (interleaved): the viewer's CPU and memory, the
    /// loop's round trip and missed periods
    Live(BenchLiveArgs),
    /// Mission control (`up --web`) with one open page polling it, against the same graph
    /// without it (interleaved): the web process's CPU and memory, the loop's round trip and
    /// missed periods
    Web(BenchWebArgs),
    /// The loop with CPU-bound hog processes on the machine, without and with real-time
    /// scheduling (`up --realtime`; interleaved pairs): missed periods, jitter, loop round trip
    Realtime(BenchRealtimeArgs),
    /// External controllers (the Rust and Python PD examples) active: lockstep steps/s and the
    /// real-time hop to the node, vs the built-in GMVSS
    External(BenchExternalArgs),
    /// The loop split over two parts joined by the Zenoh tunnel on loopback (`up --part`) vs the
    /// same graph on one host and vs the gateway flying `emulate-drone` over UDP (interleaved),
    /// with the one-way hop over iceoryx2 and UDP of the same run: what the tunnel adds to the
    /// loop's round trip. Needs `--features zenoh`
    Tunnel(BenchTunnelArgs),
    /// The controllers' own cost, in this process: a GMVSS step against a P step, a design,
    /// the self-tuning GMVSS's estimator update against a GMVSS step, and one adaptive
    /// redesign with its closed-loop check
    Controller(BenchControllerArgs),
}

#[derive(Args)]
pub struct BenchControllerArgs {
    /// Fewer repetitions (seconds instead of a minute)
    #[arg(long)]
    pub quick: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct BenchTunnelArgs {
    /// Real-time run per configuration
    #[arg(long, default_value = "20s")]
    pub duration: String,
    /// Pairs of runs (one host, split)
    #[arg(long, default_value_t = 2)]
    pub rounds: u32,
    #[arg(long, default_value = "althold-bench-tunnel")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct BenchExternalArgs {
    /// Lockstep steps per run
    #[arg(long, default_value_t = 20_000)]
    pub steps: u64,
    /// Real-time run per node
    #[arg(long, default_value = "20s")]
    pub duration: String,
    /// A Python interpreter with PyPI iceoryx2 0.10.0, to measure examples/python/pd_controller.py
    /// too (run from the repository's root); without it only the Rust example is measured
    #[arg(long, value_name = "PYTHON")]
    pub python: Option<String>,
    #[arg(long, default_value = "althold-bench-ext")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}

/// Measure the real graph, against a baseline in the same run (without a subcommand: every
/// figure, in one run)
#[derive(Parser)]
#[command(
    name = "althold bench",
    bin_name = "althold bench",
    version = althold_recorder::VERSION,
    args_conflicts_with_subcommands = true
)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub which: Option<BenchCmd>,
    /// Every figure as JSON on stdout (progress goes to stderr)
    #[arg(long)]
    pub json: bool,
    /// Shorter runs (about 1 minute instead of about 3): fewer samples, N = 1 and 10 only
    #[arg(long)]
    pub quick: bool,
    /// Graph-name prefix of the benchmark's graphs
    #[arg(long, default_value = "althold-bench")]
    pub name: String,
    /// A Python interpreter with PyPI iceoryx2 0.10.0: also measure the Python example
    /// controller (see `bench external`)
    #[arg(long, value_name = "PYTHON")]
    pub python: Option<String>,
}

#[derive(Args)]
pub struct BenchScaleArgs {
    /// Drone counts to run, one graph each
    #[arg(long, value_delimiter = ',', default_value = "1,10,100")]
    pub drones: Vec<u32>,
    /// Measured window per run, once every process runs
    #[arg(long, default_value = "20s")]
    pub window: String,
    #[arg(long, default_value = "althold-bench-scale")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct BenchRealtimeArgs {
    /// Real-time run per configuration
    #[arg(long, default_value = "30s")]
    pub duration: String,
    /// Pairs of runs (normal, real-time scheduling)
    #[arg(long, default_value_t = 2)]
    pub rounds: u32,
    /// CPU-bound processes spinning during each run (the machine's cores is the hard case)
    #[arg(long, default_value_t = 2)]
    pub hogs: u32,
    /// SCHED_FIFO priority of the real-time runs
    #[arg(long, default_value_t = 50)]
    pub priority: u32,
    #[arg(long, default_value = "althold-bench-rt")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct BenchLiveArgs {
    /// Drone counts to run
    #[arg(long, value_delimiter = ',', default_value = "1,100")]
    pub drones: Vec<u32>,
    /// Measured window per run, once every process runs
    #[arg(long, default_value = "20s")]
    pub window: String,
    /// Pairs of runs (without, with the live view) per drone count
    #[arg(long, default_value_t = 2)]
    pub rounds: u32,
    #[arg(long, default_value = "althold-bench-live")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct BenchWebArgs {
    /// Drone counts to run
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub drones: Vec<u32>,
    /// Measured window per run, once every process runs
    #[arg(long, default_value = "20s")]
    pub window: String,
    /// Pairs of runs (without, with the page) per drone count
    #[arg(long, default_value_t = 3)]
    pub rounds: u32,
    #[arg(long, default_value = "althold-bench-web")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct BenchHopArgs {
    #[arg(long, default_value_t = 20_000)]
    pub samples: u64,
    /// Samples per second
    #[arg(long, default_value_t = 2000.0)]
    pub rate: f64,
    #[arg(long, default_value = "althold-bench-hop")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct BenchLockstepArgs {
    #[arg(long, default_value_t = 20_000)]
    pub steps: u64,
    #[arg(long, default_value = "althold-bench-ls")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
    /// Instead: the graph recording in every recorder.encoding × recorder.compression against
    /// the polling ring, rounds interleaved
    #[arg(long)]
    pub formats: bool,
}

#[derive(Args)]
pub struct BenchRecorderArgs {
    /// Samples per second on each channel
    #[arg(long, default_value_t = 10_000.0)]
    pub rate: f64,
    #[arg(long, default_value = "10s")]
    pub duration: String,
    #[arg(long, default_value = "althold-bench-rec")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
    /// The recording's format, ENCODING+COMPRESSION (json|cdr, none|zstd|lz4), repeatable;
    /// `all` for every one; default: the config's default
    #[arg(long = "format", value_name = "FORMAT")]
    pub formats: Vec<String>,
    /// Then fly `up --drones N` in real time for each N (comma-separated, e.g. 1,100), as
    /// `bench scale` does, and print its recording (the real-time default format) in MB per
    /// hour of flight
    #[arg(long, value_delimiter = ',', value_name = "N,...")]
    pub flights: Vec<u32>,
    /// Each flight's measured window
    #[arg(long, default_value = "30s")]
    pub flight_window: String,
}

#[derive(Args)]
pub struct BenchLinkArgs {
    /// The delay to measure, in netem words
    #[arg(long, default_value = "delay 325ms")]
    pub spec: String,
    /// Real time per phase (two phases)
    #[arg(long, default_value = "30s")]
    pub duration: String,
    /// Graph name used for the runs
    #[arg(long, default_value = "althold-bench")]
    pub name: String,
    #[arg(long)]
    pub json: bool,
}
