//! `althold up`: starts every process of the graph as a child, streams their logs with a prefix,
//! and stops them all — on Ctrl-C/SIGTERM, at the end of `--duration`, when a lockstep run is done,
//! or when a child dies — leaving no process and no iceoryx2 resource behind.
//!
//! The steps, in order: `check_options`, `claim` (the graph's lock, what dead runs left),
//! `start_graph` (the role table's start order), the supervision loop of `run` (`reap`
//! deaths and back off, `restart_due`, `kill_hung`, answer `status` with `figures`), then
//! `shutdown` (the table's stop order: the drone side first, so no new samples; then link and
//! controller; the recorder last, which drains what is still queued) and `exit_code_of`.
//! Children run in their own process group (so a terminal Ctrl-C reaches only the launcher, which
//! orders the shutdown) and get SIGTERM from the kernel if the launcher itself dies
//! (PR_SET_PDEATHSIG).

use althold_config::config::{GraphConfig, RestartPolicy};
use althold_runtime::control::{self, SupervisorResponse, SupervisorServer};
use althold_runtime::control::{ControlOp, LinkOp};
use althold_runtime::ports;
use althold_runtime::sys::Signal;
use althold_wire::graph;
use althold_wire::graph::Part;
use althold_wire::graph::Role;
use althold_wire::graph::{Phase, Program, ROLES, Scope};
use althold_wire::sample::{Status, state};
use althold_wire::sample::{SupervisionEvent, supervision_kind};
use anyhow::{Context, Result, bail};
use core::time::Duration;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::Instant;

/// What `up` runs.
#[derive(Debug, Clone)]
pub struct UpOptions {
    pub config: GraphConfig,
    pub lockstep: bool,
    pub steps: Option<u64>,
    pub duration: Option<Duration>,
    pub record_dir: PathBuf,
    /// Independent drone loops in the graph: a plant, a link and a controller process each, one
    /// recorder for all (`--drones N`).
    pub drones: u32,
    /// The run folder is a benchmark's scratch space, removed after the run: do not point the
    /// user to it.
    pub scratch: bool,
    /// Optional roles to start too (`up --with NAME`).
    pub with: Vec<Role>,
}

/// How the launcher starts an external node (`[[node]]`) again.
#[derive(Debug, Clone)]
struct NodeLaunch {
    /// Its index in the config's `[[node]]` list.
    index: usize,
    run: Vec<String>,
    env: Vec<(String, String)>,
}

struct Proc {
    role: Role,
    /// Its name in logs and messages: the role (`controller`, `plant.3`) or the node's name.
    label: String,
    /// An external node: what it runs.
    node: Option<NodeLaunch>,
    /// Which of the graph's drones it serves (0 .. drones), i.e. `--drone-index`.
    drone: u32,
    child: Child,
    status: Option<ExitStatus>,
    asked_to_stop: bool,
    /// The arguments it was started with (to start it again).
    args: Vec<String>,
    restarts: u32,
    hung_kills: u32,
    /// When a dead process is due to be started again.
    restart_at: Option<Instant>,
    /// Its last heartbeat, and the plant's sample count in it.
    last_beat: Option<Instant>,
    last_processed: u64,
    started: Instant,
    /// Time since its last heartbeat (or its start, before the first) that the supervisor
    /// itself was not running: the process's silence then is not the process's. A machine that
    /// freezes or starves stops the supervisor too, and the heartbeats due meanwhile come only
    /// once it runs again (a frozen lockstep run was stopped as hung at once: 3 s without a beat).
    unwatched: Duration,
    /// Whether its silence since its last heartbeat is for want of a CPU.
    starvation: Starvation,
}

/// A silent process's time on and waiting for a CPU ([`crate::procfs::cpu_sched_ns`]), read
/// from when it has been silent half its hung limit: a process that spent its silence runnable
/// but hardly running (a niced graph beside busy ones) is starved, not hung. A nice-19 lockstep
/// run beside three nice-0 hogs was stopped with "the plant process sent no heartbeat for 2.0 s".
#[derive(Debug, Default)]
struct Starvation {
    /// When it was first seen silent half the limit, and its CPU times then.
    suspected: Option<(Instant, crate::procfs::Sched)>,
    /// How often since then it was found silent but starved.
    looks: u32,
}

impl Starvation {
    /// Whether a process silent past half its limit (`past_half`) and past its limit
    /// (`past_limit`) is hung at `now`: not before it was watched half the limit, and not if it
    /// waited for a CPU half that time or more and ran less than a tenth of it, up to
    /// [`STARVED_GRACES`] times (each another half limit). A stopped or blocked process does
    /// not wait for a CPU, and a spinning one runs (half the time when two share a CPU), so
    /// both are found as before. `sched` is read only when it is needed.
    fn hung(
        &mut self,
        past_half: bool,
        past_limit: bool,
        half: Duration,
        now: Instant,
        sched: impl Fn() -> crate::procfs::Sched,
    ) -> Option<Verdict> {
        if !past_half {
            return None;
        }
        let Some((since, at)) = self.suspected else {
            self.suspected = Some((now, sched()));
            return None;
        };
        let span = now.saturating_duration_since(since);
        if !past_limit || span < half {
            return None;
        }
        let then = sched();
        let waited = Duration::from_nanos(then.wait_ns.saturating_sub(at.wait_ns));
        let ran = Duration::from_nanos(then.run_ns.saturating_sub(at.run_ns));
        if waited >= span / 2 && ran < span / 10 && self.looks < STARVED_GRACES {
            self.looks += 1;
            self.suspected = Some((now, then));
            return Some(Verdict::Starved { waited, span });
        }
        Some(Verdict::Hung)
    }
}

/// What [`Starvation::hung`] found of a silent process.
#[derive(Debug, PartialEq)]
enum Verdict {
    /// Not hung but starved: it waited `waited` of the last `span` for a CPU; given more time.
    Starved {
        waited: Duration,
        span: Duration,
    },
    Hung,
}

impl Proc {
    /// How long it has been silent while the supervisor watched.
    fn quiet(&self) -> Duration {
        self.last_beat
            .map_or(self.started.elapsed(), |b| b.elapsed())
            .saturating_sub(self.unwatched)
    }

    /// Whether it is silent past `limit`, and had the time to beat at all (its first beat may
    /// take the graph's connect timeout).
    fn silent_past(&self, limit: Duration, connect_timeout: Duration) -> bool {
        let had_time =
            self.started.elapsed().saturating_sub(self.unwatched) > limit + connect_timeout;
        self.quiet() > limit && (self.last_beat.is_some() || had_time)
    }

    /// Whether it is hung: silent past `limit` ([`Proc::silent_past`]), and not because it
    /// could not get a CPU ([`Starvation`]).
    fn hung(&mut self, limit: Duration, connect_timeout: Duration) -> bool {
        let half = limit / 2;
        let (past_half, past_limit) = (
            self.silent_past(half, connect_timeout),
            self.silent_past(limit, connect_timeout),
        );
        let pid = self.child.id();
        let sched = || crate::procfs::cpu_sched_ns(pid).unwrap_or_default();
        match self
            .starvation
            .hung(past_half, past_limit, half, Instant::now(), sched)
        {
            None => false,
            Some(Verdict::Starved { waited, span }) => {
                tracing::info!(
                    "the {} process sent no heartbeat for {:.1} s but waited {:.1} s of the \
                     last {:.1} s for a CPU: given more time",
                    self.label,
                    self.quiet().as_secs_f64(),
                    waited.as_secs_f64(),
                    span.as_secs_f64()
                );
                false
            }
            Some(Verdict::Hung) => true,
        }
    }

    /// How long its threads have waited for a CPU in all (ns; 0 if it cannot be read).
    fn cpu_wait_ns(&self) -> u64 {
        crate::procfs::cpu_wait_ns(self.child.id()).unwrap_or(0)
    }

    /// A heartbeat from it.
    fn beat(&mut self) {
        self.last_beat = Some(Instant::now());
        self.unwatched = Duration::ZERO;
        self.starvation = Starvation::default();
    }

    fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none()
            && let Ok(Some(s)) = self.child.try_wait()
        {
            self.status = Some(s);
        }
        self.status
    }

    fn signal(&mut self, sig: Signal) {
        // Not reaped yet, so the pid is still our child's.
        if self.poll().is_none() {
            althold_runtime::sys::signal_or_log(self.child.id(), sig, "a graph process");
        }
    }
}

/// The progress bar of a long run, if one is shown; log lines go through it so they don't tear it.
static PROGRESS: std::sync::OnceLock<indicatif::ProgressBar> = std::sync::OnceLock::new();

fn forward_logs<R: std::io::Read + Send + 'static>(label: String, stream: R) {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            let line = format!("[{label:<10}] {line}");
            match PROGRESS.get() {
                Some(bar) if !bar.is_hidden() => bar.println(line),
                // A closed or full stderr must not stop the flight: the line is dropped, and the
                // child's pipe keeps being read so it never blocks on its log.
                _ => {
                    use std::io::Write;
                    let _ = writeln!(std::io::stderr().lock(), "{line}");
                }
            }
        }
    });
}

/// A bar over the plant's samples (`--steps`) or the run's seconds (`--duration`), with the live
/// status line as its message; drawn only on a terminal (indicatif hides it elsewhere).
fn progress_bar(opts: &UpOptions) -> indicatif::ProgressBar {
    use indicatif::{ProgressBar, ProgressStyle};
    let (bar, template) = match (opts.steps, opts.duration) {
        (Some(n), _) => (
            ProgressBar::new(n),
            "{bar:30} {pos}/{len} samples, {per_sec}, eta {eta}  {msg}",
        ),
        (None, Some(d)) => (
            ProgressBar::new(d.as_secs().max(1)),
            "{bar:30} {pos}/{len} s  {msg}",
        ),
        (None, None) => (ProgressBar::new_spinner(), "{elapsed:>5}  {msg}"),
    };
    if let Ok(style) = ProgressStyle::with_template(template) {
        // indicatif's own {per_sec} prints four decimals ("33,874.2124/s").
        bar.set_style(style.with_key(
            "per_sec",
            |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{:.0} samples/s", s.per_sec());
            },
        ));
    }
    bar
}

/// The one-line live status of a real-time run (drone 0): sample, altitude, reference,
/// controller, link loss and the loop's round trip p99. Asked of the controller and the link
/// without blocking the supervisor, twice a second; shown in place on a terminal, and as a log
/// line every 10 s elsewhere.
struct LiveLine {
    ctl: control::ControlClient,
    link: control::LinkClient,
    asked: Option<(
        control::Asked<control::ControlRequest, control::ControlResponse>,
        control::Asked<control::LinkRequest, control::LinkResponse>,
    )>,
    answers: (
        Option<control::ControlResponse>,
        Option<control::LinkResponse>,
    ),
    last_ask: Option<Instant>,
    last_log: Instant,
    /// From the plant's heartbeat.
    loop_p99_us: u32,
    /// The run's config: it names the controllers (`ext:NAME`).
    config: GraphConfig,
}

impl LiveLine {
    fn new(
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        id: u32,
        config: &GraphConfig,
    ) -> Result<Self> {
        Ok(Self {
            ctl: control::ControlClient::new(node, graph::GNC_CONTROL, id)?,
            link: control::LinkClient::new(node, graph::LINK_CONTROL, id)?,
            asked: None,
            answers: (None, None),
            last_ask: None,
            last_log: Instant::now(),
            loop_p99_us: 0,
            config: config.clone(),
        })
    }

    fn tick(&mut self, bar: &indicatif::ProgressBar) {
        if let Some((c, l)) = &self.asked {
            if self.answers.0.is_none() {
                self.answers.0 = c.answer();
            }
            if self.answers.1.is_none() {
                self.answers.1 = l.answer();
            }
            let stale = c.since.elapsed() > Duration::from_secs(2);
            if (self.answers.0.is_some() && self.answers.1.is_some()) || stale {
                self.asked = None;
                if let Some(text) = self.render() {
                    if bar.is_hidden() {
                        if self.last_log.elapsed() >= Duration::from_secs(10) {
                            self.last_log = Instant::now();
                            tracing::info!("{text}");
                        }
                    } else {
                        bar.set_message(text);
                    }
                }
            }
        }
        if self.asked.is_none()
            && self
                .last_ask
                .is_none_or(|t| t.elapsed() >= Duration::from_millis(500))
        {
            self.last_ask = Some(Instant::now());
            self.answers = (None, None);
            let ask = self.ctl.ask(control::ControlRequest {
                op: ControlOp::Status as u32,
                ..Default::default()
            });
            let ask_link = self.link.ask(control::LinkRequest {
                op: LinkOp::Show as u32,
                ..Default::default()
            });
            if let (Ok(c), Ok(l)) = (ask, ask_link) {
                self.asked = Some((c, l));
            }
        }
    }

    fn render(&self) -> Option<String> {
        use althold_runtime::control::LinkDirection;
        let c = self.answers.0?;
        if c.last_seq == u64::MAX {
            return None;
        }
        let loss = |d: &LinkDirection| {
            if d.sent == 0 {
                0.0
            } else {
                (d.dropped_model + d.dropped_limit) as f64 / d.sent as f64 * 100.0
            }
        };
        // In flight, and how many of them the spec in force would not hold so long (an earlier
        // spec's or a rate's): a link that delivers nothing shows it here, not as 0 % loss.
        let flight = |d: &LinkDirection| match d.overdue {
            0 => format!("{} in flight", d.queued),
            n => format!("{} in flight ({n} overdue)", d.queued),
        };
        let link = self.answers.1.map_or_else(
            || "link ?".to_string(),
            |l| {
                format!(
                    "down {:.1}% lost {}, up {:.1}% lost {}",
                    loss(&l.downlink),
                    flight(&l.downlink),
                    loss(&l.uplink),
                    flight(&l.uplink)
                )
            },
        );
        let p99 = if self.loop_p99_us == 0 {
            "-".to_string()
        } else {
            format!("{:.2} ms", f64::from(self.loop_p99_us) / 1e3)
        };
        let y = if c.last_y_m.is_finite() {
            format!("{:.3} m", c.last_y_m)
        } else {
            "-".to_string()
        };
        Some(format!(
            "k {}  y {y}  ref {:.3} m  {}  u {:+.3}  {link}  round trip p99 {p99}",
            c.last_seq,
            c.y_r_m,
            self.config.controller_name(c.active),
            c.last_u
        ))
    }
}

/// The althold executable the graph's processes run: this one, or, in a tool built on its own
/// that launches graphs (`althold-bench`, which `althold bench` starts), the althold that
/// started it (`ALTHOLD_BIN`, the node protocol's name for it).
pub fn althold_exe() -> Result<PathBuf> {
    match std::env::var_os("ALTHOLD_BIN") {
        Some(p) if !p.is_empty() => Ok(PathBuf::from(p)),
        _ => std::env::current_exe().context("cannot find the althold executable"),
    }
}

fn spawn(role: Role, drone: u32, args: &[String]) -> Result<Proc> {
    let althold = althold_exe()?;
    let mut cmd = match role.spec().program {
        Program::Node => {
            let mut cmd = Command::new(althold);
            cmd.arg("node").arg(role.name());
            cmd
        }
        Program::Executable(name) => {
            let exe = althold.with_file_name(name);
            if !exe.exists() {
                bail!(
                    "the {} node is {}, which is missing (`cargo build -p althold` builds it)",
                    role.name(),
                    exe.display()
                );
            }
            Command::new(exe)
        }
        Program::Configured | Program::None => {
            bail!("{} is not a process the launcher starts", role.name())
        }
    };
    cmd.args(args);
    let label = if drone == 0 || role.spec().scope == Scope::Graph {
        role.name().to_string()
    } else {
        format!("{}.{drone}", role.name())
    };
    let mut p = start(cmd, role, drone, label, None)?;
    p.args = args.to_vec();
    Ok(p)
}

/// Starts external node `launch` (its `[[node]]` command) for drone index `drone`.
fn spawn_node(name: &str, drone: u32, launch: &NodeLaunch, restarted: bool) -> Result<Proc> {
    let (program, rest) = launch
        .run
        .split_first()
        .with_context(|| format!("node {name:?} has no command"))?;
    let mut cmd = Command::new(program);
    cmd.args(rest).envs(launch.env.iter().map(|(k, v)| (k, v)));
    if restarted {
        cmd.env("ALTHOLD_RESTARTED", "1");
    }
    let label = if drone == 0 {
        name.to_string()
    } else {
        format!("{name}.{drone}")
    };
    start(cmd, Role::External, drone, label, Some(launch.clone()))
        .with_context(|| format!("node {name:?}: cannot run {:?}", launch.run.join(" ")))
}

fn start(
    mut cmd: Command,
    role: Role,
    drone: u32,
    label: String,
    node: Option<NodeLaunch>,
) -> Result<Proc> {
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0);
    // SAFETY: the hook runs between fork and exec, where only async-signal-safe calls are
    // allowed: rustix's prctl is one system call, allocating nothing.
    unsafe {
        cmd.pre_exec(|| {
            rustix::process::set_parent_process_death_signal(Some(Signal::TERM))?;
            Ok(())
        });
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start the {label} process"))?;
    if let Some(out) = child.stdout.take() {
        forward_logs(label.clone(), out);
    }
    if let Some(err) = child.stderr.take() {
        forward_logs(label.clone(), err);
    }
    Ok(Proc {
        role,
        label,
        node,
        drone,
        child,
        status: None,
        asked_to_stop: false,
        args: Vec::new(),
        restarts: 0,
        hung_kills: 0,
        restart_at: None,
        last_beat: None,
        last_processed: 0,
        started: Instant::now(),
        unwatched: Duration::ZERO,
        starvation: Starvation::default(),
    })
}

/// The launches of the config's external nodes that the launcher runs (a `run` command),
/// for drone index `drone`: the node learns its graph from the environment.
fn node_launches(opts: &UpOptions, config_path: &Path, drone: u32) -> Result<Vec<NodeLaunch>> {
    let althold = althold_exe()?;
    Ok(opts
        .config
        .node
        .iter()
        .enumerate()
        .filter(|(_, n)| !n.run.is_empty())
        .map(|(index, n)| NodeLaunch {
            index,
            run: n.run.clone(),
            env: vec![
                ("ALTHOLD_CONFIG".into(), path_arg(config_path)),
                ("ALTHOLD_NODE".into(), n.name.clone()),
                ("ALTHOLD_GRAPH".into(), opts.config.graph.name.clone()),
                ("ALTHOLD_DRONE_INDEX".into(), drone.to_string()),
                (
                    "ALTHOLD_DRONE_ID".into(),
                    (opts.config.graph.drone_id + drone).to_string(),
                ),
                (
                    "ALTHOLD_LOCKSTEP".into(),
                    if opts.lockstep { "1" } else { "0" }.into(),
                ),
                ("ALTHOLD_BIN".into(), path_arg(&althold)),
            ],
        })
        .collect())
}

fn supervise_event(tx: &ports::Tx<SupervisionEvent>, kind: u32, p: &Proc, code: i32, base: u32) {
    let now = althold_runtime::clock::monotonic_ns();
    let _ = tx.send(
        &SupervisionEvent {
            time_ns: now,
            k: 0,
            kind,
            role: p.role as u32,
            pid: p.child.id(),
            count: p.restarts,
            code,
            drone_id: base + p.drone,
        },
        now,
    );
}

/// Waits until every process in `procs` has reported READY (or later) on the status service.
fn wait_ready(
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    status_rx: &ports::Rx<Status>,
    procs: &mut [Proc],
    timeout: Duration,
) -> Result<()> {
    let start = Instant::now();
    let mut ready = vec![false; procs.len()];
    while !ready.iter().all(|&r| r) {
        if althold_runtime::runtime::sleep_or_stop(node, Duration::from_millis(10)) {
            bail!("stopped by signal while the graph was starting");
        }
        status_rx.drain(|_, s| {
            if s.state >= state::READY
                && let Some(i) = procs
                    .iter()
                    .position(|p| p.child.id() == s.pid && p.role as u32 == s.role)
            {
                ready[i] = true;
                // Its first beat: a process that goes silent before its next one is seen.
                procs[i].beat();
            }
        })?;
        for p in procs.iter_mut() {
            if p.poll().is_some() {
                bail!(
                    "the {} process exited while the graph was starting",
                    p.label
                );
            }
        }
        if start.elapsed() > timeout {
            let waiting: Vec<String> = procs
                .iter()
                .zip(&ready)
                .filter(|(_, r)| !**r)
                .map(|(p, _)| format!("{} (pid {})", p.label, p.child.id()))
                .collect();
            bail!(
                "the graph did not connect within {:.1} s: {} did not report ready (a \
                 heartbeat on graph/status with state READY and its own pid; see `althold \
                 graph --json`)",
                timeout.as_secs_f64(),
                waiting.join(", ")
            );
        }
    }
    Ok(())
}

fn exit_code(s: &ExitStatus) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    s.code().unwrap_or_else(|| -s.signal().unwrap_or(0))
}

/// Why the run ended.
#[derive(Debug)]
enum End {
    Finished,
    Duration,
    Signal,
    ChildDied(String, ExitStatus),
    /// Lockstep: a process stopped beating, or the run stopped stepping; why, in words.
    Stalled(String),
}

/// Lockstep restarts nothing and every step waits for every process: a process that stops
/// beating, or a run that stops stepping while every process beats (a node that answers
/// nothing), would hang the run silently. This watches both.
struct StallWatch {
    /// The plant's last sample count and when it last moved.
    k: u64,
    since: Instant,
    /// The drone side's count from its newest heartbeat (seen through the tunnel too: the
    /// ground part of a split graph has no plant of its own).
    plant_k: u64,
}

impl StallWatch {
    fn new() -> Self {
        StallWatch {
            k: 0,
            since: Instant::now(),
            plant_k: 0,
        }
    }

    /// Why the run cannot go on, if it cannot.
    fn check(
        &mut self,
        procs: &mut [Proc],
        ctx: &Ctx,
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    ) -> Option<String> {
        let cfg = &ctx.opts.config;
        let sv = &cfg.supervision;
        if sv.hung_after_beats > 0 {
            let limit = althold_wire::graph::HEARTBEAT_PERIOD * sv.hung_after_beats;
            let connect_timeout = Duration::from_secs_f64(cfg.graph.connect_timeout_s);
            for p in procs.iter_mut() {
                if p.restart_at.is_none() && p.poll().is_none() && p.hung(limit, connect_timeout) {
                    let quiet = p.quiet();
                    return Some(format!(
                        "the {} process (pid {}) sent no heartbeat for {:.1} s (stopped, or stuck \
                         in its work): every lockstep step waits for it, and lockstep restarts \
                         nothing",
                        p.label,
                        p.child.id(),
                        quiet.as_secs_f64()
                    ));
                }
            }
        }
        let k = self.plant_k;
        if k != self.k {
            (self.k, self.since) = (k, Instant::now());
            return None;
        }
        let stalled = self.since.elapsed();
        if sv.lockstep_stall_s == 0.0 || stalled.as_secs_f64() < sv.lockstep_stall_s {
            return None;
        }
        if cfg.tunnel.part == Part::Drone {
            return Some(format!(
                "lockstep stalled: no new sample for {:.1} s after k = {k} \
                 (supervision.lockstep_stall_s = {}); every process of this part beats: the \
                 ground part's (its link and controller) answers do not come through the tunnel",
                stalled.as_secs_f64(),
                sv.lockstep_stall_s
            ));
        }
        // Every process beats: ask the controller what the sample it answers waits for.
        let waits = control::ControlClient::new(node, graph::GNC_CONTROL, cfg.graph.drone_id)
            .and_then(|c| {
                c.call(
                    control::ControlRequest {
                        op: ControlOp::Status as u32,
                        ..Default::default()
                    },
                    Duration::from_secs(1),
                )
            });
        let why = match waits {
            Ok(r) if !r.waiting_for.as_str().is_empty() => {
                let name = r.waiting_for.as_str();
                let node = procs
                    .iter()
                    .find(|p| p.label.starts_with(name) && p.node.is_some());
                let pid = node.map_or(String::new(), |p| format!(" (pid {})", p.child.id()));
                let quiet = node.and_then(|p| p.last_beat).map(|b| b.elapsed());
                let k = r.last_seq.wrapping_add(1);
                match quiet {
                    Some(q) if q > althold_wire::graph::HEARTBEAT_PERIOD * 3 => format!(
                        "the external controller {name}{pid} sent no heartbeat for {:.1} s and \
                         no proposal for sample k = {k} (stopped, or stuck in its work): the \
                         controller waits for every node's proposal in lockstep",
                        q.as_secs_f64()
                    ),
                    _ => format!(
                        "the external controller {name}{pid} beats (last {}) but sent no \
                         proposal for sample k = {k}: the controller waits for every node's \
                         proposal in lockstep",
                        quiet.map_or("never seen".into(), |q| format!(
                            "{:.1} s ago",
                            q.as_secs_f64()
                        ))
                    ),
                }
            }
            Ok(r) => format!(
                "the controller answered up to k = {} and waits for nothing: the link or the \
                 plant is stuck",
                r.last_seq
            ),
            Err(e) => format!("the controller does not answer ({e})"),
        };
        Some(format!(
            "lockstep stalled: no new sample for {:.1} s after k = {k} \
             (supervision.lockstep_stall_s = {}); {why}",
            stalled.as_secs_f64(),
            sv.lockstep_stall_s
        ))
    }
}

fn wait_all(procs: &mut [Proc], roles: &[Role], timeout: Duration) {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if procs
            .iter_mut()
            .filter(|p| roles.contains(&p.role))
            .all(|p| p.poll().is_some())
        {
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Grace periods more that [`stop`] gives a process that spent its grace waiting for a CPU, and
/// half hung limits more that a silent one gets ([`Starvation`]).
const STARVED_GRACES: u32 = 10;

fn stop(procs: &mut [Proc], roles: &[Role], timeout: Duration) {
    let mut before = Vec::new();
    for p in procs.iter_mut().filter(|p| roles.contains(&p.role)) {
        p.asked_to_stop = true;
        before.push((p.child.id(), p.cpu_wait_ns()));
        p.signal(Signal::TERM);
    }
    wait_all(procs, roles, timeout);
    // A process that spent half its grace or more waiting for a CPU (a starved machine; a niced
    // graph beside busy ones) was not given the time to stop: it gets the grace again, and is
    // killed once it had the CPU for a grace and did not stop. A lockstep run at nice 19 in CI
    // had its controller killed 2 s after it had said "stopped", and failed (at 875c82f).
    for _ in 0..STARVED_GRACES {
        let mut starved = false;
        for p in procs.iter_mut().filter(|p| roles.contains(&p.role)) {
            let Some(at) = before.iter_mut().find(|(pid, _)| *pid == p.child.id()) else {
                continue;
            };
            let now = p.cpu_wait_ns();
            if p.poll().is_none() && now.saturating_sub(at.1) >= timeout.as_nanos() as u64 / 2 {
                tracing::info!(
                    "{} waited {:.1} s of its {:?} to stop for a CPU: given more time",
                    p.label,
                    now.saturating_sub(at.1) as f64 / 1e9,
                    timeout
                );
                starved = true;
            }
            at.1 = now;
        }
        if !starved {
            break;
        }
        wait_all(procs, roles, timeout);
    }
    for p in procs.iter_mut().filter(|p| roles.contains(&p.role)) {
        if p.poll().is_none() {
            tracing::warn!("{} did not stop within {:?}: killing it", p.label, timeout);
            p.signal(Signal::KILL);
            let _ = p.child.wait().map(|s| p.status = Some(s));
        }
    }
}

/// The drone side of every drone (plant or gateway), once the ground side is ready.
fn start_drone_side(
    procs: &mut Vec<Proc>,
    opts: &UpOptions,
    common: &[String],
    drone_side: Role,
) -> Result<()> {
    let cfg = &opts.config;
    let (id, drones) = (cfg.graph.drone_id, opts.drones);
    let real_drone = !cfg.drone.host.is_empty();
    let part = cfg.tunnel.part;
    let drone_args = |j: u32| {
        let mut args = common.to_vec();
        if j > 0 {
            args.extend(["--drone-index".into(), j.to_string()]);
        }
        args
    };
    // Many drones: one schedule, the plants' ticks spread evenly over the period (no
    // thundering herd at the same instant), starting 0.5 s + 20 ms per drone from now, once
    // most have been spawned (one that starts late joins the schedule at its next period
    // boundary).
    let ts_ns = cfg.model.ts_ns();
    let start_at =
        althold_runtime::clock::monotonic_ns() + 500_000_000 + 20_000_000 * u64::from(drones);
    for j in 0..drones {
        let mut drone_args = drone_args(j);
        if drones > 1 {
            let phase = ts_ns * u64::from(j) / u64::from(drones);
            drone_args.extend(["--start-at".into(), (start_at + phase).to_string()]);
        }
        if let Some(n) = opts.steps {
            drone_args.extend(["--steps".into(), n.to_string()]);
        }
        if part == Part::Drone {
            // Its tunnel is ready: every crossing service is bridged. The ground's processes
            // are seen through it once the ground's tunnel is ready too; until then no sample
            // would reach them.
            let ground: Vec<&str> = ROLES
                .iter()
                .filter(|r| {
                    r.side == althold_wire::graph::Side::Ground
                        && r.phase == Phase::Ground
                        && !r.optional
                        && r.program == Program::Node
                        && r.exists_in(opts.lockstep, real_drone)
                })
                .map(|r| r.name)
                .collect();
            drone_args.extend(["--wait-for".into(), ground.join(",")]);
        }
        let stats = opts.record_dir.join(loop_stats_file(id + j));
        drone_args.extend(["--output".into(), path_arg(&stats)]);
        if drone_side == Role::Plant && !opts.lockstep {
            // What a restarted plant continues the flight from (lockstep restarts nothing).
            let state = opts.record_dir.join(state_file(Role::Plant, id + j));
            drone_args.extend(["--state".into(), path_arg(&state)]);
        }
        procs.push(spawn(drone_side, j, &drone_args)?);
    }
    Ok(())
}

/// Starts the graph's processes: the ground side in the role table's order (the graph-wide
/// roles once, the per-drone ones for every drone), then — once all of it reported ready — the
/// drone side.
fn start_graph(
    procs: &mut Vec<Proc>,
    opts: &UpOptions,
    common: &[String],
    recording: &Path,
    drone_side: Role,
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    status_rx: &ports::Rx<Status>,
) -> Result<()> {
    let config_path = &opts.record_dir.join(CONFIG_FILE);
    let cfg = &opts.config;
    let (id, drones) = (cfg.graph.drone_id, opts.drones);
    let real_drone = !cfg.drone.host.is_empty();
    let common = common.to_vec();
    let mut rec_args = common.clone();
    rec_args.extend(["--output".into(), path_arg(recording)]);
    if let Some(n) = opts.steps {
        rec_args.extend(["--steps".into(), n.to_string()]);
    }
    if drones > 1 {
        rec_args.extend(["--drones".into(), drones.to_string()]);
    }
    // The ground side, in the role table's order: the graph-wide roles once, the per-drone
    // ones for every drone; of a split graph, those of this host's part (the drone part: only
    // its tunnel), the tunnel with them.
    let part = cfg.tunnel.part;
    let ground = |scope| {
        ROLES.iter().filter(move |r| {
            r.phase == Phase::Ground
                && r.scope == scope
                && r.exists_in(opts.lockstep, real_drone)
                && r.side.on(part)
                && if r.role == Role::Tunnel {
                    part != Part::Whole
                } else {
                    !r.optional || opts.with.contains(&r.role)
                }
        })
    };
    for r in ground(Scope::Graph) {
        let mut args = if r.role == Role::Recorder {
            rec_args.clone()
        } else {
            common.clone()
        };
        if matches!(r.role, Role::Viewer | Role::Tunnel | Role::Web) && drones > 1 {
            args.extend(["--drones".into(), drones.to_string()]);
        }
        procs.push(spawn(r.role, 0, &args)?);
    }
    let timeout = Duration::from_secs_f64(cfg.graph.connect_timeout_s);
    // Lockstep: the recorder subscribes before anyone else, so that it is every recorded
    // service's first subscriber and every publisher delivers to it first (iceoryx2 delivers in
    // subscriber order): a sample the next process of the chain sees is in the recorder's queue
    // already, which its (log_time, channel) order relies on (docs/internals.md, "Recording order and determinism").
    let mut ready_before = 0;
    if opts.lockstep {
        wait_ready(node, status_rx, procs, timeout)?;
        ready_before = procs.len();
    }
    let drone_args = |j: u32| {
        let mut args = common.clone();
        if j > 0 {
            args.extend(["--drone-index".into(), j.to_string()]);
        }
        args
    };
    for j in 0..drones {
        for r in ground(Scope::PerDrone) {
            if r.program == Program::Configured {
                for launch in node_launches(opts, config_path, j)? {
                    let name = &cfg.node[launch.index].name;
                    procs.push(spawn_node(name, j, &launch, false)?);
                }
                continue;
            }
            let mut args = drone_args(j);
            if matches!(r.role, Role::Controller | Role::Link) && !opts.lockstep {
                // What the operator set (switch, tune, ref, link set), for a restarted one.
                let state = opts.record_dir.join(state_file(r.role, id + j));
                args.extend(["--state".into(), path_arg(&state)]);
            }
            procs.push(spawn(r.role, j, &args)?);
        }
    }
    // The drone side starts once the whole ground side is ready: its first sample then finds
    // every subscriber in place, and with many drones no loop runs while hundreds of
    // processes are still starting on the same cores.
    wait_ready(node, status_rx, &mut procs[ready_before..], timeout)?;
    // The drone side of a split graph runs on the other host.
    if !drone_side.spec().side.on(part) {
        return Ok(());
    }
    start_drone_side(procs, opts, &common, drone_side)
}

/// The file in the run directory where role `role` of drone `id` keeps what a restarted
/// process of it continues from (the plant its flight, the controller and the link the
/// operator's settings).
pub fn state_file(role: Role, id: u32) -> String {
    format!("{}-{id}.state", role.name())
}

/// Refuses what `up` cannot run before anything is touched.
fn check_options(opts: &UpOptions) -> Result<()> {
    let cfg = &opts.config;
    let id = cfg.graph.drone_id;
    let drones = opts.drones;
    if drones == 0 || drones as usize > ports::MAX_DRONES {
        bail!("--drones must be 1 to {}, not {drones}", ports::MAX_DRONES);
    }
    if drones > 1 && opts.lockstep {
        bail!("--drones {drones} runs in real time: a lockstep run steps one drone");
    }
    if drones > 1 && !cfg.drone.host.is_empty() {
        bail!("--drones {drones} needs the simulated plant: a gateway flies one real drone");
    }
    let part = cfg.tunnel.part;
    if part != Part::Whole && !crate::tunnel::AVAILABLE {
        bail!(
            "tunnel.part = {:?}: {}",
            part.name(),
            crate::tunnel::MISSING
        );
    }
    for r in &opts.with {
        let spec = r.spec();
        if *r == Role::Tunnel {
            bail!("--with tunnel: the tunnel runs in a split graph; use up --part drone|ground");
        }
        if !spec.optional {
            bail!(
                "--with {}: it is not an optional node (it runs anyway, or never)",
                r.name()
            );
        }
        if !spec.exists_in(opts.lockstep, !cfg.drone.host.is_empty()) {
            bail!("--with {}: it does not run in this kind of graph", r.name());
        }
    }
    if opts.lockstep
        && let Some(n) = cfg.node.iter().find(|n| n.run.is_empty())
    {
        bail!(
            "node {:?} has no command: in lockstep the controller waits for every node from the \
             first sample, so the launcher must start each one (give it a run command)",
            n.name
        );
    }
    if id.checked_add(drones).is_none() {
        bail!("graph.drone_id {id} + --drones {drones} is out of range");
    }
    Ok(())
}

/// Takes graph `graph`'s lock and clears what dead runs of it left; refuses a graph that runs.
fn claim(graph: &str) -> Result<althold_runtime::node::GraphLock> {
    let lock = althold_runtime::node::GraphLock::acquire(graph)?;
    let cleanup = althold_runtime::node::cleanup_dead_nodes(graph)?;
    if cleanup.removed > 0 {
        tracing::info!(
            "removed the resources of {} dead process(es) of graph {graph:?}",
            cleanup.removed
        );
    }
    if cleanup.alive > 0 {
        bail!(
            "a graph named {graph:?} is already running ({} live processes); stop it first or pick \
             another name with --name",
            cleanup.alive
        );
    }
    // Nothing of the graph is alive and this launcher holds its lock: whatever an earlier run
    // left (iceoryx2's node counter, orphaned node files) goes now.
    if let Err(e) = althold_runtime::node::remove_leftovers(graph) {
        tracing::warn!("cleanup of graph {graph:?} before the start: {e:#}");
    }
    Ok(lock)
}

/// `up`'s exit code: 1 if a process died or failed, or the recording is incomplete.
fn exit_code_of(procs: &[Proc], end: &End, recording_fault: u32) -> i32 {
    let mut code = 0;
    if let End::ChildDied(label, s) = end {
        tracing::error!("the {label} process exited unexpectedly ({s}); stopped the graph");
        code = 1;
    }
    if let End::Stalled(why) = end {
        tracing::error!("{why}; stopped the graph");
        code = 1;
    }
    for p in procs {
        match p.status {
            Some(s) if s.success() => {}
            Some(s) => {
                if !matches!(end, End::ChildDied(l, _) if *l == p.label) {
                    tracing::error!("the {} process ended with {s}", p.label);
                }
                code = 1;
            }
            None => code = 1,
        }
    }
    if recording_fault != 0 {
        tracing::error!(
            "the recording is incomplete ({}): it holds what was written before",
            althold_wire::sample::RecorderFault::describe(recording_fault)
        );
        code = 1;
    }
    code
}

/// What the supervisor's steps need of the run.
struct Ctx<'a> {
    opts: &'a UpOptions,
    events_tx: &'a ports::Tx<SupervisionEvent>,
    /// The plant, or the gateway with `--drone`.
    drone_side: Role,
}

/// Looks at every child that exited since the last look: a finished run, a death that ends the
/// run (policy, or too many restarts), or a restart after a backoff.
fn reap(procs: &mut [Proc], ctx: &Ctx, now: Instant) -> Option<End> {
    let opts = ctx.opts;
    let sv = &opts.config.supervision;
    let id = opts.config.graph.drone_id;
    // With --steps the plant exits 0 when done and the recorder exits 0 once it has seen that
    // (either may be noticed first); any other exit is a failure.
    let finishing =
        |p: &Proc, s: ExitStatus| opts.steps.is_some() && s.success() && p.role.spec().finishes;
    let mut died = None;
    let mut finished = false;
    for p in procs.iter_mut() {
        if p.restart_at.is_some() {
            continue;
        }
        let Some(s) = p.poll() else { continue };
        if finishing(p, s) {
            finished = true;
            continue;
        }
        let policy_key = match &p.node {
            Some(n) => opts.config.node[n.index].name.as_str(),
            None => p.role.name(),
        };
        let may_restart = !opts.lockstep
            && match sv.policy_of(policy_key) {
                RestartPolicy::Always => true,
                RestartPolicy::OnFailure => !s.success(),
                RestartPolicy::Never => false,
            };
        supervise_event(ctx.events_tx, supervision_kind::DIED, p, exit_code(&s), id);
        if !may_restart {
            died.get_or_insert((p.label.clone(), s));
        } else if p.restarts >= sv.max_restarts {
            supervise_event(
                ctx.events_tx,
                supervision_kind::GAVE_UP,
                p,
                exit_code(&s),
                id,
            );
            tracing::error!(
                "the {} process died {} times: giving up",
                p.label,
                p.restarts + 1
            );
            died.get_or_insert((p.label.clone(), s));
        } else {
            let backoff = (sv.backoff_ms << p.restarts.min(16)).min(sv.max_backoff_ms);
            tracing::warn!(
                "the {} process died ({s}); restarting it in {backoff} ms",
                p.label
            );
            p.restart_at = Some(now + Duration::from_millis(backoff));
        }
    }
    match died {
        Some((label, s)) => Some(End::ChildDied(label, s)),
        None => finished.then_some(End::Finished),
    }
}

/// Starts again every dead child whose backoff is over.
fn restart_due(procs: &mut [Proc], ctx: &Ctx, now: Instant) {
    let cfg = &ctx.opts.config;
    let id = cfg.graph.drone_id;
    let plant_k: Vec<(u64, Option<Instant>)> = (0..ctx.opts.drones)
        .map(|j| {
            procs
                .iter()
                .find(|p| p.role == ctx.drone_side && p.drone == j)
                .map_or((0, None), |p| (p.last_processed, p.last_beat))
        })
        .collect();
    for p in procs.iter_mut() {
        if p.restart_at.is_none_or(|t| t > now) {
            continue;
        }
        let mut args = p.args.clone();
        args.retain(|a| a != "--restarted");
        args.push("--restarted".into());
        if p.role == Role::Plant {
            // Continue the sample numbering past what the plant reached (it beat every
            // 200 ms; count the periods since), so the controller takes the new samples.
            let (k, beat) = plant_k[p.drone as usize];
            let since = beat.map_or(0.0, |b| b.elapsed().as_secs_f64());
            let start = k + (since / cfg.model.ts_s).ceil() as u64 + 2;
            if let Some(i) = args.iter().position(|a| a == "--start-seq") {
                args.drain(i..i + 2);
            }
            args.extend(["--start-seq".into(), start.to_string()]);
        }
        let fresh = match &p.node {
            Some(launch) => spawn_node(&cfg.node[launch.index].name, p.drone, launch, true),
            None => spawn(p.role, p.drone, &args),
        };
        match fresh {
            Ok(mut fresh) => {
                fresh.restarts = p.restarts + 1;
                fresh.hung_kills = p.hung_kills;
                fresh.args = p.args.clone();
                *p = fresh;
                supervise_event(ctx.events_tx, supervision_kind::RESTARTED, p, 0, id);
                tracing::warn!(
                    "restarted the {} process (pid {}, restart {})",
                    p.label,
                    p.child.id(),
                    p.restarts
                );
            }
            Err(e) => {
                tracing::error!("cannot restart the {} process: {e:#}", p.label);
                p.restart_at = Some(now + Duration::from_millis(cfg.supervision.max_backoff_ms));
            }
        }
    }
}

/// Kills the children that are alive but sent no heartbeat for too long (stopped or spinning):
/// the next look restarts them like any death.
fn kill_hung(procs: &mut [Proc], ctx: &Ctx) {
    let cfg = &ctx.opts.config;
    let sv = &cfg.supervision;
    if ctx.opts.lockstep || sv.hung_after_beats == 0 {
        return;
    }
    let limit = althold_wire::graph::HEARTBEAT_PERIOD * sv.hung_after_beats;
    let connect_timeout = Duration::from_secs_f64(cfg.graph.connect_timeout_s);
    for p in procs.iter_mut() {
        if p.restart_at.is_none() && p.poll().is_none() && p.hung(limit, connect_timeout) {
            let quiet = p.quiet();
            tracing::warn!(
                "the {} process sent no heartbeat for {:?}: killing it",
                p.label,
                quiet
            );
            p.hung_kills += 1;
            supervise_event(
                ctx.events_tx,
                supervision_kind::HUNG,
                p,
                0,
                cfg.graph.drone_id,
            );
            p.signal(Signal::KILL);
            p.last_beat = None;
        }
    }
}

/// What `althold status` asks the supervisor: per role, restarts summed over the drones and
/// the pid of drone 0's process; the run.
fn figures(procs: &[Proc], ctx: &Ctx) -> SupervisorResponse {
    let opts = ctx.opts;
    let mut r = SupervisorResponse {
        launcher_pid: std::process::id(),
        first_drone: opts.config.graph.drone_id,
        drones: opts.drones,
        has_gateway: u32::from(ctx.drone_side == Role::Gateway),
        run_dir: control::RunDirText::new(&opts.record_dir.display().to_string()),
        ..SupervisorResponse::default()
    };
    for p in procs {
        let i = p.role.index();
        r.restarts[i] += p.restarts;
        r.hung_kills[i] += p.hung_kills;
        if p.drone == 0 {
            r.pids[i] = p.child.id();
        }
        if let (Some(n), 0) = (&p.node, p.drone)
            && n.index < r.node_pids.len()
        {
            r.node_pids[n.index] = if p.status.is_none() && p.restart_at.is_none() {
                p.child.id()
            } else {
                0
            };
            r.node_restarts[n.index] = p.restarts;
        }
    }
    let names: Vec<&str> = opts.config.node.iter().map(|n| n.name.as_str()).collect();
    r.nodes = names.len() as u32;
    r.node_names = control::NodeListText::cut(&names.join(","));
    r
}

/// Stops every child in the role table's stop order: the drone side first (no new samples),
/// the recorder last (it drains what is queued). A finished run first lets the roles that
/// finish by themselves do so.
fn shutdown(procs: &mut [Proc], end: &End, drones: u32) {
    let finished = matches!(end, End::Finished);
    // Many processes stopping at once on two cores take longer than one.
    let grace = if finished {
        Duration::from_secs(2)
    } else {
        Duration::from_secs(1) + Duration::from_millis(50) * drones
    };
    let stop_grace = |role: Role| match role.spec().stop_grace_ms {
        0 => grace,
        ms => Duration::from_millis(ms),
    };
    if finished {
        let finishing: Vec<Role> = ROLES
            .iter()
            .filter(|r| r.finishes)
            .map(|r| r.role)
            .collect();
        wait_all(procs, &finishing, Duration::from_secs(60));
    }
    let mut orders: Vec<u8> = procs.iter().map(|p| p.role.spec().stop_order).collect();
    orders.sort_unstable();
    orders.dedup();
    for order in orders {
        let roles: Vec<Role> = ROLES
            .iter()
            .filter(|r| r.stop_order == order && procs.iter().any(|p| p.role == r.role))
            .map(|r| r.role)
            .collect();
        let timeout = roles.iter().map(|r| stop_grace(*r)).max().unwrap_or(grace);
        stop(procs, &roles, timeout);
    }
}

/// Runs the graph; returns the process exit code.
pub fn up(opts: &UpOptions) -> Result<i32> {
    Ok(run(opts)?.code)
}

/// How a run ended.
#[derive(Debug, Clone, Copy)]
pub struct Outcome {
    /// The process exit code `up` returns.
    pub code: i32,
    /// From the plant's first sample (as the launcher saw it, ±10 ms) to the end of the run: what
    /// a lockstep run's throughput is measured over (process start-up excluded).
    pub running: Option<Duration>,
    /// Lockstep: from tick 0 to the last step, as the plant measured it (its final status).
    pub stepping: Option<Duration>,
}

/// [`up`], telling also how long the graph ran.
pub fn run(opts: &UpOptions) -> Result<Outcome> {
    let cfg = &opts.config;
    let graph = cfg.graph.name.clone();
    check_options(opts)?;
    // Held until this function returns: exactly one launcher per graph name, whatever the timing.
    let _lock = claim(&graph)?;
    let (recording, config_path) = claim_run_dir(opts)?;
    let ports = LauncherPorts::open(&graph, cfg)?;
    let mut common = vec!["--config".to_string(), path_arg(&config_path)];
    if opts.lockstep {
        common.push("--lockstep".into());
    }
    let drone_side = drone_side_of(opts)?;
    let mut procs = Vec::new();
    if let Err(e) = start_graph(
        &mut procs,
        opts,
        &common,
        &recording,
        drone_side,
        &ports.node,
        &ports.status_rx,
    ) {
        stop(&mut procs, &Role::ALL, Duration::from_secs(2));
        // As at the end of a run: nothing of the graph is left in /dev/shm.
        ports.close(&graph, false);
        return Err(e);
    }
    // A drone part runs no recorder: the ground part records what crosses.
    let records = Role::Recorder.spec().side.on(cfg.tunnel.part);
    announce_start(opts, &recording, records);
    let ctx = Ctx {
        opts,
        events_tx: &ports.events_tx,
        drone_side,
    };
    let mut watch = Watch::new(opts, &ports.node);
    let end = supervise(&mut procs, &ctx, &ports, &mut watch);
    let running = watch.running_since.map(|t| t.elapsed());
    watch.bar.finish_and_clear();
    shutdown(&mut procs, &end, opts.drones);
    // The plant's last status may have come after the last look.
    let _ = ports.status_rx.drain(|_, s| watch.take_stepping(&s, opts));
    let (stepping, recording_fault) = (watch.stepping, watch.recording_fault);
    drop(watch);
    ports.close(&graph, true);
    let code = exit_code_of(&procs, &end, recording_fault);
    let why = match end {
        End::Finished => "run finished",
        End::Duration => "duration reached",
        End::Signal => "stopped by signal",
        End::ChildDied(..) => "a process died",
        End::Stalled(..) => "the lockstep run stalled",
    };
    if opts.scratch || !records {
        tracing::info!("{why}");
    } else {
        tracing::info!(
            "{why}; recording in {} (read it with: althold report {})",
            opts.record_dir.display(),
            opts.record_dir.display()
        );
    }
    Ok(Outcome {
        code,
        running,
        stepping,
    })
}

/// Makes the run folder and claims it: its recording must not exist, and the run's config is
/// created exclusively, so of two runs started into one folder at the same instant (with
/// different graph names, so no graph lock tells them apart) exactly one gets it. Returns the
/// recording's path and the config's.
fn claim_run_dir(opts: &UpOptions) -> Result<(PathBuf, PathBuf)> {
    use std::io::Write;
    let cfg = &opts.config;
    std::fs::create_dir_all(&opts.record_dir)
        .with_context(|| format!("cannot create {}", opts.record_dir.display()))?;
    let recording = opts
        .record_dir
        .join(althold_recorder::mcap_io::RECORDING_FILE);
    if recording.exists() {
        bail!(
            "{} already holds a run (its recording); choose another --record directory (a run \
             is never overwritten)",
            opts.record_dir.display()
        );
    }
    // A restarted recorder receives what was published while it was down from the publishers'
    // history, which lasts a fixed number of samples: say so when the restart may take longer.
    let down = Duration::from_secs(2) + Duration::from_millis(cfg.supervision.max_backoff_ms);
    let window = graph::history_window(cfg.model.ts_ns());
    if !opts.lockstep && down > window {
        tracing::warn!(
            "a restarted recorder may lose samples: it can be down {:.1} s (1 s unflushed, \
             supervision.max_backoff_ms, its start) but the publishers keep {:.1} s of history \
             at model.ts_s = {}",
            down.as_secs_f64(),
            window.as_secs_f64(),
            cfg.model.ts_s
        );
    }
    let config_path = opts.record_dir.join(CONFIG_FILE);
    let mut file = match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&config_path)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => bail!(
            "{} already holds a run (its {CONFIG_FILE}); choose another --record directory \
             (a run is never overwritten)",
            opts.record_dir.display()
        ),
        Err(e) => {
            return Err(e).with_context(|| format!("cannot create {}", config_path.display()));
        }
    };
    file.write_all(cfg.to_toml().as_bytes())
        .with_context(|| format!("cannot write {}", config_path.display()))?;
    Ok((recording, config_path))
}

/// The drone side of this kind of graph: the simulated plant, or the gateway to a real drone
/// (or the emulator), the one `DroneSide` role of the table.
fn drone_side_of(opts: &UpOptions) -> Result<Role> {
    let real_drone = !opts.config.drone.host.is_empty();
    ROLES
        .iter()
        .find(|r| r.phase == Phase::DroneSide && r.exists_in(opts.lockstep, real_drone))
        .map(|r| r.role)
        .context("the role table has no drone side for this graph")
}

/// What the launcher itself opens: its node, the graph's statuses, the supervision events it
/// publishes and the supervisor's control plane.
struct LauncherPorts {
    node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    status_rx: ports::Rx<Status>,
    events_tx: ports::Tx<SupervisionEvent>,
    supervisor: SupervisorServer,
}

impl LauncherPorts {
    fn open(graph: &str, cfg: &GraphConfig) -> Result<Self> {
        // With the history its part's processes ask for.
        let part = cfg.tunnel.part;
        let node =
            althold_runtime::node::create_status_reader(graph, Role::Launcher, cfg.graph.drone_id)?;
        let status_rx = ports::open_for(&node, graph::STATUS, 0, part)?.subscriber()?;
        let events_tx = ports::open_for(&node, graph::SUPERVISION, 0, part)?
            .publisher(Role::Launcher, ports::Delivery::NeverBlock)?;
        let supervisor = SupervisorServer::new(&node, graph::SUPERVISOR, 0)?;
        Ok(Self {
            node,
            status_rx,
            events_tx,
            supervisor,
        })
    }

    /// Closes them and removes the graph's resources, if no process of it is left (`say_alive`:
    /// warn when one is).
    fn close(self, graph: &str, say_alive: bool) {
        let Self {
            node,
            status_rx,
            events_tx,
            supervisor,
        } = self;
        drop((status_rx, events_tx, supervisor));
        // Dropping the node cleans up dead nodes' resources, which hangs on a segment a killed
        // child left empty (see `remove_abandoned_segments`).
        althold_runtime::node::remove_abandoned_segments(graph);
        drop(node);
        match althold_runtime::node::remove_graph_resources(graph) {
            Ok(true) => {}
            Ok(false) if say_alive => {
                tracing::warn!("graph {graph:?} still has live processes: left its resources")
            }
            Ok(false) => {}
            Err(e) => tracing::warn!("cleanup of graph {graph:?}: {e:#}"),
        }
    }
}

fn announce_start(opts: &UpOptions, recording: &Path, records: bool) {
    let cfg = &opts.config;
    tracing::info!(
        "graph {:?} starting: {} drone(s), {} mode, controller {}, {}",
        cfg.graph.name,
        opts.drones,
        if opts.lockstep {
            "lockstep"
        } else {
            "real-time"
        },
        cfg.controller.kind,
        if records {
            format!("recording to {}", recording.display())
        } else {
            format!(
                "the drone part (the ground part records; loop statistics in {})",
                opts.record_dir.display()
            )
        }
    );
}

/// What the supervisor learns from the graph's heartbeats while it runs.
struct Watch {
    running_since: Option<Instant>,
    /// Lockstep: the plant's stepping time, from its final status.
    stepping: Option<Duration>,
    /// Set once the recorder reports that it stopped recording (a full disk): the graph flies on.
    recording_fault: u32,
    stall: StallWatch,
    /// Real time only: in lockstep the bar counts samples and nothing else talks to the loop.
    live: Option<LiveLine>,
    bar: &'static indicatif::ProgressBar,
}

impl Watch {
    fn new(
        opts: &UpOptions,
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    ) -> Self {
        let cfg = &opts.config;
        Self {
            running_since: None,
            stepping: None,
            recording_fault: 0,
            stall: StallWatch::new(),
            live: if opts.lockstep {
                None
            } else {
                LiveLine::new(node, cfg.graph.drone_id, cfg).ok()
            },
            bar: PROGRESS.get_or_init(|| progress_bar(opts)),
        }
    }

    fn take_stepping(&mut self, s: &Status, opts: &UpOptions) {
        if opts.lockstep
            && s.role == Role::Plant as u32
            && s.drone_id == opts.config.graph.drone_id
            && s.state == state::FINISHED
        {
            self.stepping = Some(Duration::from_micros(u64::from(s.detail)));
        }
    }

    /// One heartbeat of the graph.
    fn take(&mut self, s: &Status, procs: &mut [Proc], ctx: &Ctx) {
        let (opts, drone_side) = (ctx.opts, ctx.drone_side);
        let id = opts.config.graph.drone_id;
        if s.role == Role::Recorder as u32 && s.fault != 0 && self.recording_fault == 0 {
            self.recording_fault = s.fault;
            tracing::error!(
                "{}: the graph keeps flying without a recording",
                althold_wire::sample::RecorderFault::describe(s.fault)
            );
        }
        // By pid and role: in a split graph the other host's heartbeats come through the
        // tunnel, and a pid is unique on its own host only.
        if let Some(p) = procs
            .iter_mut()
            .find(|p| p.child.id() == s.pid && p.role as u32 == s.role)
        {
            p.beat();
            if s.role == drone_side as u32 && s.drone_id == p.drone + id {
                p.last_processed = s.processed;
            }
        }
        if s.role == drone_side as u32
            && s.drone_id == id
            && let Some(l) = self.live.as_mut()
        {
            l.loop_p99_us = s.detail;
        }
        self.take_stepping(s, opts);
        if s.role == drone_side as u32 && s.drone_id == id {
            self.stall.plant_k = self.stall.plant_k.max(s.processed);
        }
        if s.role == drone_side as u32 && s.drone_id == id && s.state == state::RUNNING {
            if self.running_since.is_none() {
                self.running_since = Some(Instant::now());
                tracing::info!("graph connected: plant running");
            }
            if opts.steps.is_some() {
                self.bar.set_position(s.processed);
            }
        }
    }

    /// The progress bar and the live line, after each look.
    fn show(&mut self, opts: &UpOptions) {
        if let (None, Some(t)) = (opts.steps, self.running_since) {
            self.bar.set_position(t.elapsed().as_secs());
        }
        if self.running_since.is_some()
            && let Some(l) = self.live.as_mut()
        {
            l.tick(self.bar);
        }
        if opts.steps.is_none() && opts.duration.is_none() {
            self.bar.tick();
        }
    }
}

/// A look at the graph this much later than due means the supervisor was not running: the
/// time is not counted against a child's heartbeats or a lockstep run's steps
/// ([`Proc::unwatched`]). A look that is merely slow is discounted too, which only delays
/// finding a hung child by as long.
const AWAY: Duration = Duration::from_millis(100);

/// The supervisor's loop: looks at the graph every tick until the run ends, and says how.
fn supervise(procs: &mut [Proc], ctx: &Ctx, ports: &LauncherPorts, watch: &mut Watch) -> End {
    let opts = ctx.opts;
    let events_reconnect = ports.events_tx.reconnect();
    // How often the supervisor looks at its children and their heartbeats: with hundreds of
    // processes, every look (a waitpid each, hundreds of heartbeats) costs more.
    let tick = if opts.drones > 1 {
        Duration::from_millis(50)
    } else {
        Duration::from_millis(10)
    };
    let mut looked = Instant::now();
    loop {
        if althold_runtime::runtime::sleep_or_stop(&ports.node, tick) {
            return End::Signal;
        }
        // A look that came long after the last one: the supervisor did not run meanwhile (the
        // machine froze, or starved it), and neither, maybe, did its children.
        let away = looked.elapsed().saturating_sub(tick);
        looked = Instant::now();
        if away >= AWAY {
            for p in procs.iter_mut() {
                p.unwatched += away;
            }
            watch.stall.since += away;
        }
        let _ = ports.status_rx.drain(|_, s| watch.take(&s, procs, ctx));
        watch.show(opts);
        if let (Some(d), Some(t)) = (opts.duration, watch.running_since)
            && t.elapsed() >= d
        {
            return End::Duration;
        }
        let now = Instant::now();
        if let Some(end) = reap(procs, ctx, now) {
            return end;
        }
        restart_due(procs, ctx, now);
        kill_hung(procs, ctx);
        if opts.lockstep
            && watch.running_since.is_some()
            && let Some(why) = watch.stall.check(procs, ctx, &ports.node)
        {
            return End::Stalled(why);
        }
        // A restarted recorder gets the supervision events it missed (the death that restarted
        // it among them) from the history, delivered when the publisher updates its connections.
        events_reconnect.update();
        let _ = ports
            .supervisor
            .drain(|request| control::answer(request, figures(procs, ctx)));
    }
}

/// The effective config every process of a run reads, in its run folder.
pub const CONFIG_FILE: &str = "config.toml";

/// Where the plant (or gateway) of drone `id` writes its loop statistics in the run directory
/// (real time).
pub fn loop_stats_file(id: u32) -> String {
    format!("loop-{id}.json")
}

fn path_arg(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// `runs/<UTC timestamp>`, e.g. `runs/20261214-153012`.
pub fn default_record_dir() -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    PathBuf::from("runs").join(format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    ))
}

/// Days since 1970-01-01 → (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    #[test]
    fn civil_dates() {
        assert_eq!(super::civil_from_days(0), (1970, 1, 1));
        assert_eq!(super::civil_from_days(20_801), (2026, 12, 14));
        assert_eq!(super::civil_from_days(11_016), (2000, 2, 29));
    }

    use super::{STARVED_GRACES, Starvation, Verdict};
    use crate::procfs::Sched;
    use std::cell::Cell;
    use std::time::{Duration, Instant};

    const HALF: Duration = Duration::from_secs(1);

    /// Looks at a process silent since `t0` every 10 ms of a fake clock, its CPU wait and run
    /// time growing by `wait` and `run` of the time, until it is found hung (limit 2 s): when,
    /// as seconds of silence.
    fn hung_after(wait: f64, run: f64, max: Duration) -> Option<f64> {
        let t0 = Instant::now();
        let mut s = Starvation::default();
        let mut t = Duration::ZERO;
        while t < max {
            t += Duration::from_millis(10);
            let ns = |share: f64| (t.as_secs_f64() * share * 1e9) as u64;
            let sched = Sched {
                run_ns: ns(run),
                wait_ns: ns(wait),
            };
            let verdict = s.hung(t > HALF, t > HALF * 2, HALF, t0 + t, || sched);
            if verdict == Some(Verdict::Hung) {
                return Some(t.as_secs_f64());
            }
        }
        None
    }

    #[test]
    fn a_silent_process_that_had_the_cpu_or_did_not_want_it_is_hung_at_its_limit() {
        // Stopped or blocked (no wait), spinning alone (runs), spinning beside another spinner
        // (waits half the time, runs the other half).
        for (wait, run) in [(0.0, 0.0), (0.02, 0.98), (0.5, 0.5)] {
            let at = hung_after(wait, run, Duration::from_secs(30)).unwrap();
            assert!((2.0..2.1).contains(&at), "{wait} {run}: hung at {at} s");
        }
    }

    #[test]
    fn a_silent_process_starved_of_the_cpu_is_given_more_time_but_not_for_ever() {
        // Waiting for a CPU nearly all the time: each half limit more, STARVED_GRACES times.
        let at = hung_after(0.9, 0.02, Duration::from_secs(60)).unwrap();
        let most = 2.0 + f64::from(STARVED_GRACES) * HALF.as_secs_f64();
        assert!(
            (most - 0.1..most + 0.1).contains(&at),
            "hung at {at} s, not {most}"
        );
        // And it is not hung before its limit.
        assert_eq!(hung_after(0.9, 0.02, Duration::from_millis(1990)), None);
    }

    #[test]
    fn the_cpu_times_of_a_process_that_beats_are_never_read() {
        let mut s = Starvation::default();
        let read = Cell::new(0);
        let now = Instant::now();
        for _ in 0..100 {
            let verdict = s.hung(false, false, HALF, now, || {
                read.set(read.get() + 1);
                Sched::default()
            });
            assert_eq!(verdict, None);
        }
        assert_eq!(read.get(), 0);
    }
}
