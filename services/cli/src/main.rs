//! `althold`: run a networked altitude-hold autopilot (paper: "Predictive Minimum Variance Control:
//! a Case Study on Wireless Altitude Hold Autopilot") as a graph of processes over iceoryx2.

use althold::launcher::{self, UpOptions};
use althold::sim;
use althold_services::config::{CONTROLLER_KINDS, DEFAULT_TOML, GraphConfig};
use althold_services::runtime::NodeArgs;
use althold_services::sample::Role;
use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "althold",
    version,
    about = "Networked altitude-hold autopilot: plant, link, P/GMVSS controller and recorder as processes over iceoryx2",
    long_about = "althold runs the altitude-hold loop of a quadcopter as a graph of processes that exchange \
samples over iceoryx2 shared memory: a simulated AR.Drone 2.0 plant, a link that delays measurements and \
commands like the paper's Wi-Fi (d = 6 samples, 0.39 s), a controller (the P baseline or GMVSS), and a \
recorder that writes every sample to MCAP.\n\nStart with `althold up` (real time, GMVSS, until Ctrl-C) or \
`althold up --lockstep --steps 3000` (simulated time, as fast as possible), then `althold report RUN_DIR`."
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Launch the whole graph and supervise it until Ctrl-C, --duration, or the end of --steps
    Up(UpArgs),
    /// Print the GMVSS design of a config: L, F, the R(q^-1) coefficients and a closed-loop check
    Design(DesignArgs),
    /// Print the paper's Table 1 indexes per controller segment of a recording
    Report(ReportArgs),
    /// Draw a recording in the paper's layout: altitude with the ±0.2 m band, thrust u, du
    Plot(PlotArgs),
    /// Export a recording: one CSV per channel, SI units in the column names
    Export(ExportArgs),
    /// Print the default config file (every key, with comments)
    Config,
    /// Switch the running graph's active controller at the next sample, bumplessly
    Switch(SwitchArgs),
    /// Retune the running graph's GMVSS (new design computed off the loop, swapped in if valid)
    Tune(TuneArgs),
    /// Move the running graph's altitude reference (metres, within the config's limits)
    Ref(RefArgs),
    /// Show the running graph: active controller, parameters, reference, last sample, processes
    Status(StatusArgs),
    /// Change or show the running graph's link impairments (netem words)
    #[command(subcommand)]
    Link(LinkCmd),
    /// Measure the real graph, against a baseline in the same run (without a subcommand: every
    /// figure, in one run)
    Bench(BenchArgs),
    /// Take off, land, cut the motors, or show the link of a real drone flown with `up --drone`
    #[command(subcommand)]
    Drone(DroneCmd),
    /// Be an AR.Drone 2.0 on UDP (AT 5556, navdata 5554, video 5555) flying the paper's model
    EmulateDrone(EmulateArgs),
    /// Run one process of the graph (started by `althold up`; not for direct use)
    #[command(hide = true)]
    Node(NodeCmd),
}

#[derive(Args)]
struct UpArgs {
    /// Graph config file (TOML); without it the embedded default is used (see `althold config`)
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Controller to run (overrides controller.kind)
    #[arg(long, value_parser = CONTROLLER_KINDS)]
    controller: Option<String>,
    /// Stop after this long in real time once the graph is connected, e.g. 30s, 2m
    #[arg(long, value_name = "D")]
    duration: Option<String>,
    /// Directory for the recording and the effective config [default: runs/<UTC timestamp>]
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Seed of all noise (overrides graph.seed)
    #[arg(long, value_name = "S")]
    seed: Option<u64>,
    /// Simulated time: run as fast as the graph allows (needs --steps); same seed => same recording
    #[arg(long, requires = "steps")]
    lockstep: bool,
    /// Number of plant samples to run, then stop (exit 0)
    #[arg(long, value_name = "N")]
    steps: Option<u64>,
    /// Graph name, i.e. the iceoryx2 prefix (overrides graph.name); graphs with different names are isolated
    #[arg(long, value_name = "NAME")]
    name: Option<String>,
    /// Fly a real AR.Drone 2.0 (or `althold emulate-drone`) at HOST instead of the simulated plant
    #[arg(long, value_name = "HOST")]
    drone: Option<String>,
    /// The drone's AT command port (with --drone)
    #[arg(long, value_name = "PORT", requires = "drone")]
    at_port: Option<u16>,
    /// The drone's navdata port (with --drone)
    #[arg(long, value_name = "PORT", requires = "drone")]
    navdata_port: Option<u16>,
    /// Schedule an action at sample K (repeatable): K:switch=p|gmvss, K:tune=ny=N,lambda=L, K:ref=M
    #[arg(long = "at", value_name = "K:ACTION")]
    at: Vec<String>,
    /// Link impairment for commands, ground -> drone, in netem words (overrides link.uplink)
    #[arg(long, value_name = "SPEC")]
    uplink: Option<String>,
    /// Link impairment for measurements, drone -> ground (overrides link.downlink)
    #[arg(long, value_name = "SPEC")]
    downlink: Option<String>,
    /// Naive control under loss: no prediction steps for lost measurements, commanded (not
    /// applied) increments in the filter; for comparison with the loss-aware default
    #[arg(long)]
    naive_loss: bool,
    /// Independent drone loops in one graph (real time, simulated plant): drones graph.drone_id ..
    /// +N, each its own plant, link and controller process, seeded graph.seed + index; one
    /// recorder records them all
    #[arg(long, value_name = "N", default_value_t = 1)]
    drones: u32,
    /// Fly GMVSS tunings (config or --at) that fail the closed-loop check of `althold design`
    #[arg(long)]
    force: bool,
}

#[derive(Subcommand)]
enum LinkCmd {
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
struct LinkSetArgs {
    /// Spec for commands, ground -> drone ("" = clean)
    #[arg(long, value_name = "SPEC")]
    uplink: Option<String>,
    /// Spec for measurements, drone -> ground ("" = clean)
    #[arg(long, value_name = "SPEC")]
    downlink: Option<String>,
    /// A perfect link both ways: no delay, no loss
    #[arg(long, conflicts_with_all = ["uplink", "downlink", "reset"])]
    clear: bool,
    /// Back to the specs the graph started with
    #[arg(long, conflicts_with_all = ["uplink", "downlink", "clear"])]
    reset: bool,
    #[command(flatten)]
    target: Target,
}

#[derive(Subcommand)]
enum DroneCmd {
    /// AT*REF takeoff
    Takeoff(Target),
    /// AT*REF land
    Land(Target),
    /// AT*REF emergency: cuts the motors at once (the drone falls); send again to reset
    Emergency(Target),
    /// The gateway's view of the link: navdata rate, last seq, state bits, drops
    Show(DroneShowArgs),
}

#[derive(Args)]
struct DroneShowArgs {
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    target: Target,
}

#[derive(Args)]
struct EmulateArgs {
    /// Address to listen on (only 127.0.0.0/8 is used by the tests)
    #[arg(long, default_value = "127.0.0.1")]
    bind: String,
    #[arg(long, default_value_t = 5556)]
    at_port: u16,
    #[arg(long, default_value_t = 5554)]
    navdata_port: u16,
    #[arg(long, default_value_t = 5555)]
    video_port: u16,
    /// Seed of the model's noise
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Graph config whose [model] the emulator flies (default: the paper's)
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// No process or measurement noise
    #[arg(long)]
    no_noise: bool,
}

#[derive(Subcommand)]
enum BenchCmd {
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
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
struct BenchArgs {
    #[command(subcommand)]
    which: Option<BenchCmd>,
    /// Every figure as JSON on stdout (progress goes to stderr)
    #[arg(long)]
    json: bool,
    /// Shorter runs (about 1 minute instead of about 3): fewer samples, N = 1 and 10 only
    #[arg(long)]
    quick: bool,
    /// Graph-name prefix of the benchmark's graphs
    #[arg(long, default_value = "althold-bench")]
    name: String,
}

#[derive(Args)]
struct BenchScaleArgs {
    /// Drone counts to run, one graph each
    #[arg(long, value_delimiter = ',', default_value = "1,10,100")]
    drones: Vec<u32>,
    /// Measured window per run, once every process runs
    #[arg(long, default_value = "20s")]
    window: String,
    #[arg(long, default_value = "althold-bench-scale")]
    name: String,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchHopArgs {
    #[arg(long, default_value_t = 20_000)]
    samples: u64,
    /// Samples per second
    #[arg(long, default_value_t = 2000.0)]
    rate: f64,
    #[arg(long, default_value = "althold-bench-hop")]
    name: String,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchLockstepArgs {
    #[arg(long, default_value_t = 20_000)]
    steps: u64,
    #[arg(long, default_value = "althold-bench-ls")]
    name: String,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchRecorderArgs {
    /// Samples per second on each channel
    #[arg(long, default_value_t = 10_000.0)]
    rate: f64,
    #[arg(long, default_value = "10s")]
    duration: String,
    #[arg(long, default_value = "althold-bench-rec")]
    name: String,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchLinkArgs {
    /// The delay to measure, in netem words
    #[arg(long, default_value = "delay 325ms")]
    spec: String,
    /// Real time per phase (two phases)
    #[arg(long, default_value = "30s")]
    duration: String,
    /// Graph name used for the runs
    #[arg(long, default_value = "althold-bench")]
    name: String,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct LinkShowArgs {
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    target: Target,
}

#[derive(Args)]
struct Target {
    /// Graph name (as given to `up --name`)
    #[arg(long, value_name = "NAME", default_value = "althold")]
    name: String,
    /// Drone id within the graph
    #[arg(long = "drone-id", value_name = "ID", default_value_t = 0)]
    drone_id: u32,
}

#[derive(Args)]
struct SwitchArgs {
    /// Controller to activate: p or gmvss
    controller: String,
    #[command(flatten)]
    target: Target,
}

#[derive(Args)]
struct TuneArgs {
    /// Prediction horizon Ny (>= 1); keeps the current one if left out
    #[arg(long)]
    ny: Option<u64>,
    /// Control increment weight lambda (>= 0); keeps the current one if left out
    #[arg(long, allow_negative_numbers = true)]
    lambda: Option<f64>,
    /// Apply a tuning even if it fails the closed-loop check (see `althold design`)
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    target: Target,
}

#[derive(Args)]
struct RefArgs {
    /// Altitude reference in metres
    #[arg(allow_negative_numbers = true)]
    metres: f64,
    #[command(flatten)]
    target: Target,
}

#[derive(Args)]
struct StatusArgs {
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    target: Target,
}

#[derive(Args)]
struct DesignArgs {
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Machine-readable output: {"L":[..],"F":[..],"R":[..],"Ny":..,"lambda":..}
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct PlotArgs {
    /// Run directory or .mcap file
    run: PathBuf,
    /// Output file, .png or .svg [default: RUN/plot.png]
    #[arg(short, long, value_name = "FILE")]
    output: Option<PathBuf>,
    /// Zoom on the transient: the first 20 s (the paper's Figs. 4 and 6)
    #[arg(long, conflicts_with_all = ["from", "to"])]
    transient: bool,
    /// Start of the window, seconds from the first sample
    #[arg(long, value_name = "S")]
    from: Option<f64>,
    /// End of the window, seconds from the first sample
    #[arg(long, value_name = "S")]
    to: Option<f64>,
    #[arg(long, default_value_t = 1400)]
    width: u32,
    #[arg(long, default_value_t = 1000)]
    height: u32,
}

#[derive(Args)]
struct ExportArgs {
    /// Run directory or .mcap file
    run: PathBuf,
    /// Directory for the CSV files (one per channel)
    #[arg(long, value_name = "DIR")]
    csv: PathBuf,
    /// Overwrite CSV files already in DIR
    #[arg(long)]
    force: bool,
}

#[derive(Args)]
struct ReportArgs {
    /// Run directory (from `althold up --record`) or an .mcap file
    run: PathBuf,
    /// A second run, shown side by side with the first
    run_b: Option<PathBuf>,
    /// Ignore samples k < K (the transient), as the paper's indexes do
    #[arg(long, value_name = "K", default_value_t = 0)]
    skip: u64,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct NodeCmd {
    /// plant | link | controller | recorder | gateway
    role: String,
    #[arg(long)]
    config: PathBuf,
    #[arg(long)]
    lockstep: bool,
    #[arg(long)]
    steps: Option<u64>,
    /// Comma-separated roles the plant waits for before its first sample
    #[arg(long, value_delimiter = ',')]
    wait_for: Vec<String>,
    #[arg(long)]
    output: Option<PathBuf>,
    /// loadgen (bench recorder): samples per second on every channel
    #[arg(long)]
    rate: Option<f64>,
    /// Set by the supervisor when this process replaces one that died
    #[arg(long)]
    restarted: bool,
    /// Plant, when restarted: the sample index to continue from
    #[arg(long)]
    start_seq: Option<u64>,
    /// Plant: CLOCK_MONOTONIC ns of the first tick (a common schedule, `up --drones N`)
    #[arg(long)]
    start_at: Option<u64>,
    /// This process serves drone graph.drone_id + INDEX (seeded graph.seed + INDEX): `up --drones N`
    #[arg(long, value_name = "INDEX", default_value_t = 0)]
    drone_index: u32,
    /// Recorder: record drones graph.drone_id .. graph.drone_id + N
    #[arg(long, value_name = "N", default_value_t = 1)]
    drones: u32,
    /// hopper (bench hop): event | poll | udp
    #[arg(long)]
    hop_mode: Option<String>,
    #[arg(long)]
    hop_port: Option<u16>,
    #[arg(long)]
    hop_graph: Option<String>,
}

fn load_config(path: Option<&PathBuf>) -> Result<GraphConfig> {
    match path {
        Some(p) => GraphConfig::from_file(p),
        None => Ok(GraphConfig::default()),
    }
}

fn init_logging(child: bool) {
    let level = match std::env::var("ALTHOLD_LOG").as_deref() {
        Ok("trace") => tracing::Level::TRACE,
        Ok("debug") => tracing::Level::DEBUG,
        Ok("warn") => tracing::Level::WARN,
        Ok("error") => tracing::Level::ERROR,
        _ => tracing::Level::INFO,
    };
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr)
        .with_target(false)
        // A closed or full stderr must not panic a process that flies: its log lines are lost,
        // and tracing-subscriber's own report of that would panic in `eprintln!`.
        .log_internal_errors(false)
        // Colours for a terminal only: a log file or a pipe gets plain text.
        .with_ansi(std::io::stderr().is_terminal());
    // Children's lines get the launcher's prefix and time is the launcher's business.
    if child {
        builder.without_time().with_ansi(false).init();
    } else {
        builder.init();
    }
}

fn up(a: UpArgs) -> Result<i32> {
    let mut config = load_config(a.config.as_ref())?;
    if let Some(host) = a.drone {
        if a.lockstep || a.steps.is_some() {
            bail!("--drone flies in real time: --lockstep and --steps are for the simulated plant");
        }
        config.drone.host = host;
    }
    if let Some(p) = a.at_port {
        config.drone.at_port = p;
    }
    if let Some(p) = a.navdata_port {
        config.drone.navdata_port = p;
    }
    if let Some(k) = a.controller {
        config.controller.kind = k;
    }
    if let Some(s) = a.seed {
        config.graph.seed = s;
    }
    if let Some(n) = a.name {
        config.graph.name = n;
    }
    if let Some(s) = a.uplink {
        config.link.uplink = s;
    }
    if let Some(s) = a.downlink {
        config.link.downlink = s;
    }
    if a.naive_loss {
        config.controller.loss_aware = false;
    }
    for at in &a.at {
        config
            .schedule
            .push(althold_services::config::ScheduledAction::parse_at(at)?);
    }
    config.validate()?;
    if a.steps == Some(0) {
        bail!("--steps must be at least 1");
    }
    // Fail before starting anything if the controller cannot be designed, or if a tuning it
    // would fly does not hold the loop.
    althold_controller_node::build(&config, config.plant.y0_m)?;
    if !a.force {
        sim::check_tunings(&config).map_err(|e| {
            anyhow::anyhow!("{e:#}\n(--force flies it anyway; `althold design` shows the check)")
        })?;
    }
    let duration = a
        .duration
        .as_deref()
        .map(althold_services::clock::parse_duration)
        .transpose()
        .context("--duration")?;
    if duration.is_some_and(|d| d.is_zero()) {
        bail!("--duration must be longer than 0 s (e.g. 30s)");
    }
    if a.lockstep && duration.is_some() {
        bail!("--duration is real time; in lockstep use --steps N");
    }
    let opts = UpOptions {
        config,
        lockstep: a.lockstep,
        steps: a.steps,
        duration,
        record_dir: a.record.unwrap_or_else(launcher::default_record_dir),
        drones: a.drones,
        scratch: false,
    };
    launcher::up(&opts)
}

fn design(a: DesignArgs) -> Result<i32> {
    let config = load_config(a.config.as_ref())?;
    let d = althold_controller_node::gmvss_design(&config)?;
    let check = sim::step_check(&sim::check_config(&config)?, 3000)?;
    if a.json {
        let v = serde_json::json!({
            "L": d.l.as_slice(),
            "F": d.f.as_slice(),
            "R": d.r,
            "Ny": d.tuning.ny,
            "lambda": d.tuning.lambda,
            "riccati_iterations": d.riccati_iterations,
            "closed_loop": check,
        });
        println!("{v}");
        return Ok(0);
    }
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.6}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    println!(
        "GMVSS design: Ny = {}, lambda = {}, Riccati (eq. 11) converged in {} iterations",
        d.tuning.ny, d.tuning.lambda, d.riccati_iterations
    );
    println!(
        "  Kalman gain       L = Aa S Ca' (Ca S Ca' + R)^-1  (eq. 12) = [{}]",
        fmt(d.l.as_slice())
    );
    println!(
        "  predictor gain    F = Aa^(Ny-1) L                 (eq. 9)  = [{}]",
        fmt(d.f.as_slice())
    );
    println!(
        "  state weight      Ca Aa^Ny - Ca F Ca              (eq. 14) = [{}]",
        fmt(&d.kx)
    );
    println!(
        "  R(q^-1) coefficients r_j = Ca Aa^j Ba, j = 0..{} (eq. 27):",
        d.tuning.ny - 1
    );
    for (i, chunk) in d.r.chunks(5).enumerate() {
        println!("    r{:<2}.. {}", i * 5, fmt(chunk));
    }
    println!(
        "closed-loop check (noise-free, the link at its base delays, step 0 -> {} m, loop delay d = {}, {} samples): peak {:.4} m at k = {}, final {:.4} m: {}",
        config.controller.reference_m,
        check.loop_delay_samples,
        check.steps,
        check.peak_m,
        check.peak_k,
        check.final_m,
        if check.settled {
            "settled on the reference"
        } else {
            "NOT settled"
        }
    );
    Ok(0)
}

fn report(a: ReportArgs) -> Result<i32> {
    let rec = althold_recorder::mcap_io::read(&a.run)?;
    let r = althold_recorder::report::build(&rec, a.skip)?;
    let Some(run_b) = a.run_b else {
        if a.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            print!("{}", althold_recorder::report::render(&r));
        }
        return Ok(0);
    };
    let rec_b = althold_recorder::mcap_io::read(&run_b)?;
    let rb = althold_recorder::report::build(&rec_b, a.skip)?;
    if a.json {
        println!("{}", serde_json::json!({ "runs": [r, rb] }));
    } else {
        let names = [a.run.display().to_string(), run_b.display().to_string()];
        print!(
            "{}",
            althold_recorder::report::render_side_by_side(&[&r, &rb], &names)
        );
    }
    Ok(0)
}

fn plot(a: PlotArgs) -> Result<i32> {
    let rec = althold_recorder::mcap_io::read(&a.run)?;
    let out = match a.output {
        Some(o) => o,
        None if a.run.is_dir() => a.run.join(if a.transient {
            "transient.png"
        } else {
            "plot.png"
        }),
        None => a.run.with_extension("png"),
    };
    let window = althold_recorder::plot::Window {
        from_s: a.from.unwrap_or(0.0),
        to_s: if a.transient { Some(20.0) } else { a.to },
    };
    let title = format!(
        "{} — {}, seed {}",
        a.run.display(),
        rec.meta.get("mode").map_or("", |s| s.as_str()),
        rec.meta.get("seed").map_or("", |s| s.as_str())
    );
    althold_recorder::plot::plot(&rec, &out, window, &title, (a.width, a.height))?;
    println!("wrote {}", out.display());
    Ok(0)
}

fn export(a: ExportArgs) -> Result<i32> {
    let files = althold_recorder::export::csv(&a.run, &a.csv, a.force)?;
    for (path, rows) in files {
        println!("{} ({rows} rows)", path.display());
    }
    Ok(0)
}

fn answer(
    (r, info): (
        althold_services::control::ControlResponse,
        althold::ctl::GraphInfo,
    ),
) -> Result<i32> {
    use althold_services::control::Answer;
    if r.is_ok() {
        println!("ok: {} ({info})", r.message());
        Ok(0)
    } else {
        bail!("refused by {info}: {}", r.message())
    }
}

fn switch(a: SwitchArgs) -> Result<i32> {
    use althold_services::control::{ControlRequest, op};
    use althold_services::sample::controller_id;
    let id = match a.controller.as_str() {
        "p" => controller_id::P,
        "gmvss" => controller_id::GMVSS,
        other => bail!("unknown controller {other:?}: p or gmvss"),
    };
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: op::SWITCH,
            controller: id,
            ..Default::default()
        },
    )?;
    answer(r)
}

fn tune(a: TuneArgs) -> Result<i32> {
    use althold_services::control::{ControlRequest, op};
    if a.ny.is_none() && a.lambda.is_none() {
        bail!("give --ny N and/or --lambda L");
    }
    let (current, _) = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: op::STATUS,
            ..Default::default()
        },
    )?;
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: op::TUNE,
            ny: a.ny.unwrap_or(current.ny),
            lambda: a.lambda.unwrap_or(current.lambda),
            force: u32::from(a.force),
            ..Default::default()
        },
    )?;
    answer(r)
}

fn reference(a: RefArgs) -> Result<i32> {
    use althold_services::control::{ControlRequest, op};
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: op::REFERENCE,
            y_r_m: a.metres,
            ..Default::default()
        },
    )?;
    answer(r)
}

fn status(a: StatusArgs) -> Result<i32> {
    let s = althold::ctl::status(&a.target.name, a.target.drone_id)?;
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        print!("{}", althold::ctl::render_status(&s));
    }
    Ok(0)
}

fn link(cmd: LinkCmd) -> Result<i32> {
    use althold_services::control::{Answer, LinkRequest, SpecText, link_op};
    let text = |s: &str| {
        SpecText::new(s).ok_or_else(|| {
            anyhow::anyhow!(
                "spec {:?} is longer than {} bytes",
                althold_services::spec::shorten(s),
                althold_services::control::SPEC_LEN
            )
        })
    };
    let (target, request, json) = match cmd {
        LinkCmd::Show(a) => (
            a.target,
            LinkRequest {
                op: link_op::SHOW,
                ..Default::default()
            },
            a.json,
        ),
        LinkCmd::Set(a) => {
            let op = if a.clear {
                link_op::CLEAR
            } else if a.reset {
                link_op::RESET
            } else if a.uplink.is_none() && a.downlink.is_none() {
                bail!("give --uplink SPEC and/or --downlink SPEC, or --clear, or --reset");
            } else {
                link_op::SET
            };
            // Check the words here too, for an error before anything is sent.
            for (name, s) in [("--uplink", &a.uplink), ("--downlink", &a.downlink)] {
                if let Some(s) = s {
                    althold_services::spec::Spec::parse(s).map_err(|e| {
                        anyhow::anyhow!("{name} {:?}: {e}", althold_services::spec::shorten(s))
                    })?;
                }
            }
            let request = LinkRequest {
                op,
                set_uplink: u32::from(a.uplink.is_some()),
                set_downlink: u32::from(a.downlink.is_some()),
                _reserved: 0,
                uplink: text(a.uplink.as_deref().unwrap_or(""))?,
                downlink: text(a.downlink.as_deref().unwrap_or(""))?,
            };
            (a.target, request, false)
        }
    };
    let (r, info) = althold::ctl::link_call(&target.name, target.drone_id, request)?;
    if !r.is_ok() {
        bail!("refused by {info}: {}", r.message());
    }
    let view = althold::ctl::link_view(&r);
    if json {
        println!("{}", serde_json::to_string(&view)?);
    } else {
        if request.op != link_op::SHOW {
            println!("ok: {} ({info})", r.message());
        } else {
            println!("{info}, drone {}", target.drone_id);
        }
        print!("{}", althold::ctl::render_link(&view));
    }
    Ok(0)
}

fn drone(cmd: DroneCmd) -> Result<i32> {
    use althold_services::control::{Answer, DroneRequest, drone_op};
    let (op, target, json) = match cmd {
        DroneCmd::Takeoff(t) => (drone_op::TAKEOFF, t, false),
        DroneCmd::Land(t) => (drone_op::LAND, t, false),
        DroneCmd::Emergency(t) => (drone_op::EMERGENCY, t, false),
        DroneCmd::Show(a) => (drone_op::SHOW, a.target, a.json),
    };
    let (r, info) = althold::ctl::drone_call(
        &target.name,
        target.drone_id,
        DroneRequest { op, _reserved: 0 },
    )?;
    if !r.is_ok() {
        bail!("{info}: {}", r.message());
    }
    let view = althold::ctl::drone_view(&r);
    if json {
        println!("{}", serde_json::to_string(&view)?);
    } else {
        if op != drone_op::SHOW {
            println!("ok: {} ({info})", r.message());
        } else {
            println!("{info}, drone {}", target.drone_id);
        }
        print!("{}", althold::ctl::render_drone(&view));
    }
    Ok(0)
}

fn emulate(a: EmulateArgs) -> Result<i32> {
    let config = load_config(a.config.as_ref())?;
    althold_drone_gateway::emulator::run(&althold_drone_gateway::emulator::EmulatorOptions {
        bind: a.bind,
        at_port: a.at_port,
        navdata_port: a.navdata_port,
        video_port: a.video_port,
        seed: a.seed,
        model: config.model,
        noise: !a.no_noise,
    })?;
    Ok(0)
}

fn node(a: NodeCmd) -> Result<i32> {
    if a.role == "hopper" {
        althold::bench::hop_receiver(
            a.hop_graph.as_deref().unwrap_or("althold-bench-hop"),
            a.hop_mode.as_deref().unwrap_or("event"),
            a.steps.unwrap_or(1000),
            a.hop_port.unwrap_or(0),
        )?;
        return Ok(0);
    }
    if a.role == "loadgen" {
        let args = NodeArgs {
            config: GraphConfig::from_file(&a.config)?,
            lockstep: false,
            steps: a.steps,
            wait_for: Vec::new(),
            drones: 1,
            output: None,
            restarted: false,
            start_seq: None,
            start_at: None,
        };
        althold::bench::loadgen(&args, a.rate.unwrap_or(10_000.0))?;
        return Ok(0);
    }
    let Some(role) = Role::parse(&a.role) else {
        bail!(
            "unknown role {:?}: plant, link, controller, recorder or gateway",
            a.role
        );
    };
    let mut wait_for = Vec::new();
    for r in &a.wait_for {
        wait_for.push(Role::parse(r).with_context(|| format!("unknown role {r:?} in --wait-for"))?);
    }
    let mut config = GraphConfig::from_file(&a.config)?;
    if a.drone_index > 0 {
        // Drone j of `up --drones N`: its own services and its own noise.
        config.graph.drone_id = config
            .graph
            .drone_id
            .checked_add(a.drone_index)
            .context("--drone-index: drone id out of range")?;
        config.graph.seed = config.graph.seed.wrapping_add(u64::from(a.drone_index));
    }
    althold_services::runtime::set_spin(std::time::Duration::from_micros(if a.lockstep {
        config.graph.lockstep_spin_us
    } else {
        config.graph.spin_us
    }));
    let args = NodeArgs {
        config,
        drones: a.drones,
        lockstep: a.lockstep,
        steps: a.steps,
        wait_for,
        output: a.output,
        restarted: a.restarted,
        start_seq: a.start_seq,
        start_at: a.start_at,
    };
    match role {
        Role::Plant => althold_plant_sim::node::run(&args)?,
        Role::Link => althold_link::node::run(&args)?,
        Role::Controller => althold_controller_node::run(&args, sim::tuning_check)?,
        Role::Recorder => althold_recorder::node::run(&args)?,
        Role::Gateway => althold_drone_gateway::gateway::run(&args)?,
        Role::Launcher | Role::Tool => bail!("{} is not a graph process", role.name()),
    }
    Ok(0)
}

/// Counts allocations, for the test that the sample path of every process allocates nothing.
#[global_allocator]
static ALLOCATOR: althold_services::alloc_count::Counting = althold_services::alloc_count::Counting;

fn main() {
    let cli = Cli::parse();
    let child = matches!(cli.command, Cmd::Node(_));
    // Commands that print and end (report, export, design, …) stop quietly when their reader
    // goes away (`| head`), like other Unix tools. Processes that fly or supervise the graph
    // (`up`, `node`, `emulate-drone`, `bench`) keep SIGPIPE ignored and never fail on a closed
    // output.
    if !matches!(
        cli.command,
        Cmd::Up(_) | Cmd::Node(_) | Cmd::EmulateDrone(_) | Cmd::Bench(_)
    ) {
        // SAFETY: restoring a signal's default disposition has no preconditions.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    init_logging(child);
    let result = match cli.command {
        Cmd::Up(a) => up(a),
        Cmd::Design(a) => design(a),
        Cmd::Report(a) => report(a),
        Cmd::Plot(a) => plot(a),
        Cmd::Export(a) => export(a),
        Cmd::Config => {
            print!("{DEFAULT_TOML}");
            Ok(0)
        }
        Cmd::Switch(a) => switch(a),
        Cmd::Tune(a) => tune(a),
        Cmd::Ref(a) => reference(a),
        Cmd::Status(a) => status(a),
        Cmd::Link(c) => link(c),
        Cmd::Bench(BenchArgs {
            which: None,
            json,
            quick,
            name,
        }) => (|| {
            let s = althold::bench::all(quick, &name)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print!("{}", althold::bench::render_all(&s));
            }
            Ok(0)
        })(),
        Cmd::Bench(BenchArgs {
            which: Some(BenchCmd::Hop(a)),
            ..
        }) => (|| {
            if !(a.rate.is_finite() && a.rate > 0.0 && a.rate <= 100_000.0) || a.samples == 0 {
                bail!("--rate must be in (0, 100000] Hz and --samples >= 1");
            }
            let r = althold::bench::hop(&a.name, a.samples, a.rate)?;
            if a.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!("{}", althold::bench::render_hop(&r));
            }
            Ok(0)
        })(),
        Cmd::Bench(BenchArgs {
            which: Some(BenchCmd::Lockstep(a)),
            ..
        }) => (|| {
            if a.steps == 0 {
                bail!("--steps must be >= 1");
            }
            let b = althold::bench::lockstep(a.steps, &a.name)?;
            if a.json {
                println!("{}", serde_json::to_string(&b)?);
            } else {
                println!(
                    "lockstep, {} steps: graph (4 processes) {:.0} steps/s = {:.0}x real time; the same models in one process {:.0} steps/s ({:.1}x the graph)",
                    b.steps,
                    b.graph_steps_per_s,
                    b.graph_vs_real_time,
                    b.in_process_steps_per_s,
                    b.in_process_vs_graph
                );
            }
            Ok(0)
        })(),
        Cmd::Bench(BenchArgs {
            which: Some(BenchCmd::Recorder(a)),
            ..
        }) => (|| {
            if !(a.rate.is_finite() && a.rate > 0.0 && a.rate <= 100_000.0) {
                bail!("--rate must be between 0 and 100000 Hz");
            }
            let d = althold_services::clock::parse_duration(&a.duration)?;
            let b = althold::bench::recorder(a.rate, d, &a.name)?;
            if a.json {
                println!("{}", serde_json::to_string(&b)?);
            } else {
                print!("{}", althold::bench::render_recorder(&b));
            }
            Ok(0)
        })(),
        Cmd::Bench(BenchArgs {
            which: Some(BenchCmd::Scale(a)),
            ..
        }) => (|| {
            let window = althold_services::clock::parse_duration(&a.window)?;
            let mut runs = Vec::new();
            for &n in &a.drones {
                if n == 0 || n as usize > althold_services::ports::MAX_DRONES {
                    bail!(
                        "--drones: each count must be 1 to {}",
                        althold_services::ports::MAX_DRONES
                    );
                }
            }
            for &n in &a.drones {
                eprintln!(
                    "bench scale: {n} drone(s), {:.0} s window ...",
                    window.as_secs_f64()
                );
                runs.push(althold::bench::scale_run(
                    n,
                    window,
                    &format!("{}-{n}", a.name),
                )?);
            }
            if a.json {
                println!("{}", serde_json::to_string_pretty(&runs)?);
            } else {
                print!("{}", althold::bench::render_scale(&runs));
            }
            Ok(0)
        })(),
        Cmd::Bench(BenchArgs {
            which: Some(BenchCmd::Link(a)),
            ..
        }) => (|| {
            let d = althold_services::clock::parse_duration(&a.duration)?;
            let b = althold::bench::link(&a.spec, d, &a.name)?;
            if a.json {
                println!("{}", serde_json::to_string(&b)?);
            } else {
                print!("{}", althold::bench::render(&b));
            }
            Ok(0)
        })(),
        Cmd::Drone(c) => drone(c),
        Cmd::EmulateDrone(a) => emulate(a),
        Cmd::Node(a) => node(a),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            std::process::exit(2);
        }
    }
}
