//! `althold node check`: runs a third-party node against a graph of its own, playing the rest of
//! the graph (the controller that asks, the launcher that supervises), and reports rule by rule
//! of docs/node-protocol.md what it saw.
//!
//! The checker is the node's only peer: it starts the node as the launcher would (environment,
//! own process group), publishes the requests a controller would and reads the heartbeats and
//! proposals. Four sessions, each with a fresh instance of the node: real time (ready, beats,
//! a burst, the deadline, SIGSTOP/SIGCONT, SIGTERM), a SIGKILL and a restart, and two lockstep
//! runs of the same requests (their bytes compared).

use althold_config::config::GraphConfig;
use althold_runtime::clock::monotonic_ns;
use althold_runtime::ports::{Rx, Tx};
use althold_runtime::runtime::{NodeArgs, Process};
use althold_runtime::sys::{self, Signal};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{Measurement, Proposal, ProposalRequest, Status, state};
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What kind of node is checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Answers proposal requests (`[[node]] kind = "controller"`).
    Controller,
    /// Reads services, publishes nothing but its heartbeat.
    Observer,
}

/// `node check`'s inputs.
#[derive(Debug, Clone)]
pub struct CheckOptions {
    /// The node's command (program and arguments, no shell), as a `[[node]]`'s `run`.
    pub command: Vec<String>,
    /// What it is.
    pub kind: Kind,
    /// Its `[[node]]` name (ALTHOLD_NODE).
    pub node: String,
    /// The graph config it is given (Ts, deadline, timeouts); its graph name is replaced.
    pub config: GraphConfig,
    /// Requests per lockstep run.
    pub lockstep_samples: u64,
    /// Requests of the real-time deadline session.
    pub realtime_samples: u64,
}

/// A rule's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Kept.
    Pass,
    /// Broken.
    Fail,
    /// Not checked: a rule it depends on failed.
    Skip,
}

/// One line of the report.
#[derive(Debug, Clone)]
pub struct Finding {
    /// Its number in docs/node-protocol.md.
    pub rule: &'static str,
    /// What the rule asks, in a few words.
    pub title: &'static str,
    /// The outcome.
    pub verdict: Verdict,
    /// What was seen.
    pub seen: String,
}

impl Finding {
    /// The report's line for it.
    pub fn line(&self) -> String {
        let v = match self.verdict {
            Verdict::Pass => "PASS",
            Verdict::Fail => "FAIL",
            Verdict::Skip => "SKIP",
        };
        format!("{v}  {:<3} {}: {}", self.rule, self.title, self.seen)
    }
}

/// Runs every check; `report` is told each finding as it is made. Returns them all.
pub fn run(opts: &CheckOptions, mut report: impl FnMut(&Finding)) -> Result<Vec<Finding>> {
    if opts.command.is_empty() {
        bail!("no node command: althold node check [OPTIONS] -- COMMAND [ARGS...]");
    }
    althold_config::config::validate_node_name(&opts.node)?;
    static RUNS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let run = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let graph = format!("check-{}-{run}", std::process::id());
    // The checker owns its graph as a launcher does: a node leaving does not wait to be the
    // last one out (`node::leave`), and the checker cleans up at the end.
    let _lock = althold_runtime::node::GraphLock::acquire(&graph)?;
    let dir = std::env::temp_dir().join(format!("althold-{graph}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut config = opts.config.clone();
    config.graph.name = graph.clone();
    config.graph.drone_id = 0;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, toml::to_string(&config)?)
        .with_context(|| format!("cannot write {}", config_path.display()))?;
    let mut findings = Vec::new();
    let result = {
        let host = Host::new(&config, opts, config_path.clone())?;
        let mut say = |f: Finding| {
            report(&f);
            findings.push(f);
        };
        let r = check_all(&host, opts, &mut say);
        drop(host);
        r
    };
    if let Err(e) = althold_runtime::node::remove_graph_resources(&graph) {
        tracing::warn!("cleanup of the check's graph {graph:?}: {e:#}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    result?;
    Ok(findings)
}

fn check_all(host: &Host, opts: &CheckOptions, say: &mut impl FnMut(Finding)) -> Result<()> {
    let skip_rest =
        |say: &mut dyn FnMut(Finding), rules: &[(&'static str, &'static str)], why: &str| {
            for (rule, title) in rules {
                say(Finding {
                    rule,
                    title,
                    verdict: Verdict::Skip,
                    seen: why.to_string(),
                });
            }
        };
    // Session 1: real time.
    let mut node = host.start(false, false)?;
    let ready = node.wait_ready(host)?;
    say(ready.clone());
    let controller = opts.kind == Kind::Controller;
    let mut later: Vec<(&'static str, &'static str)> = vec![
        ("H1", "heartbeat period"),
        ("H2", "lifecycle states"),
        ("H3", "constant identity"),
        ("A3", "holds at most 2 samples"),
    ];
    if controller {
        later.extend([
            ("A1", "one proposal per request"),
            ("A2", "finite thrust"),
            ("T1", "real-time deadline"),
        ]);
    }
    later.extend([
        ("X2", "SIGSTOP/SIGCONT is not a stop"),
        ("X1", "stops on SIGTERM"),
        ("S4", "no history"),
        ("S5", "restarts cleanly"),
    ]);
    if controller {
        later.extend([("T2", "lockstep answers"), ("T3", "lockstep determinism")]);
    }
    if ready.verdict != Verdict::Pass {
        skip_rest(say, &later, "the node never became ready (S3)");
        return Ok(());
    }
    // Real-time requests count from here; lockstep run r asks r·LOCKSTEP_BASE + k, so an answer
    // to a request of before an instance's start (taken from the history) is told by its seq.
    let mut k = REALTIME_BASE;
    say(burst(host, &mut node, &mut k, opts.kind)?);
    if controller {
        for f in deadline(host, &mut node, &mut k, opts)? {
            say(f);
        }
    }
    say(stop_and_continue(host, &mut node, &mut k, opts.kind)?);
    let stop = node.terminate(host)?;
    for f in node.beats_findings() {
        say(f);
    }
    say(stop);

    // Session 2: killed, then restarted.
    let [s4, s5] = restart(host, &mut k, opts.kind)?;
    if !controller {
        say(s4);
        say(s5);
        return Ok(());
    }
    // Sessions 3 and 4: lockstep, twice. A lockstep node answers every request it takes, so
    // one that asked for the history shows it here (S4).
    let first = lockstep(host, opts, LOCKSTEP_BASE)?;
    let second = lockstep(host, opts, 2 * LOCKSTEP_BASE)?;
    let history = [&first, &second]
        .into_iter()
        .find_map(|r| r.as_ref().err().filter(|f| f.rule == "S4").cloned());
    match history {
        Some(f) => say(f),
        None => say(s4),
    }
    say(s5);
    {
        match (first, second) {
            (Err(f), _) | (Ok(_), Err(f)) => {
                if f.rule == "S4" {
                    say(Finding {
                        rule: "T2",
                        title: "lockstep answers",
                        verdict: Verdict::Skip,
                        seen: "it answered requests of before its start (S4)".into(),
                    });
                } else {
                    say(f);
                }
                say(Finding {
                    rule: "T3",
                    title: "lockstep determinism",
                    verdict: Verdict::Skip,
                    seen: "the lockstep runs did not answer every request (T2)".into(),
                });
            }
            (Ok(a), Ok(b)) => {
                say(Finding {
                    rule: "T2",
                    title: "lockstep answers",
                    verdict: Verdict::Pass,
                    seen: format!(
                        "two runs of {} requests: each answered once, in order, stamped with the \
                         request's graph time, pid 0",
                        a.len()
                    ),
                });
                say(determinism(&a, &b));
            }
        }
    }
    Ok(())
}

/// The checker's side of the graph: the ports a controller (and, for an observer, a drone) has.
struct Host {
    /// Holds the checker's iceoryx2 node for as long as the ports live.
    _process: Process,
    requests: Tx<ProposalRequest>,
    proposals: Rx<Proposal>,
    measurements: Tx<Measurement>,
    status: Rx<Status>,
    config: GraphConfig,
    config_path: PathBuf,
    opts: CheckOptions,
}

impl Host {
    fn new(config: &GraphConfig, opts: &CheckOptions, config_path: PathBuf) -> Result<Host> {
        // Its publishers never block: a node that does not drain must not hang the checker.
        let process = Process::new(&NodeArgs::new(config.clone(), false), Role::Controller)?;
        Ok(Host {
            requests: process.publisher(graph::GNC_EXT_REQUEST)?,
            proposals: process.subscriber(graph::GNC_EXT_PROPOSAL)?,
            measurements: process.publisher(graph::DRONE_MEASUREMENT)?,
            status: process.subscriber(graph::STATUS)?,
            _process: process,
            config: config.clone(),
            config_path,
            opts: opts.clone(),
        })
    }

    fn ts_ns(&self) -> u64 {
        self.config.model.ts_ns()
    }

    /// Starts an instance of the node as the launcher would.
    fn start(&self, lockstep: bool, restarted: bool) -> Result<NodeProc> {
        let (program, rest) = self.opts.command.split_first().expect("checked");
        let mut cmd = Command::new(program);
        let althold = std::env::current_exe().context("cannot find the althold executable")?;
        cmd.args(rest)
            .env("ALTHOLD_CONFIG", &self.config_path)
            .env("ALTHOLD_NODE", &self.opts.node)
            .env("ALTHOLD_GRAPH", &self.config.graph.name)
            .env("ALTHOLD_DRONE_INDEX", "0")
            .env("ALTHOLD_DRONE_ID", "0")
            .env("ALTHOLD_LOCKSTEP", if lockstep { "1" } else { "0" })
            .env("ALTHOLD_BIN", &althold)
            .env_remove("ALTHOLD_RESTARTED")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if restarted {
            cmd.env("ALTHOLD_RESTARTED", "1");
        }
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        let mut child = cmd
            .spawn()
            .with_context(|| format!("cannot run {:?}", self.opts.command.join(" ")))?;
        let output = Arc::new(Mutex::new(Vec::new()));
        for pipe in [
            child
                .stdout
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
            child
                .stderr
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let output = Arc::clone(&output);
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(|l| l.ok()) {
                    let mut o = output.lock().unwrap_or_else(|e| e.into_inner());
                    o.push(line);
                    if o.len() > 200 {
                        o.remove(0);
                    }
                }
            });
        }
        self.drain_proposals();
        Ok(NodeProc {
            pid: child.id(),
            child,
            started: Instant::now(),
            output,
            beats: Vec::new(),
            others: BTreeMap::new(),
            exit: None,
            stopped_at: None,
        })
    }

    fn drain_proposals(&self) {
        let _ = self.proposals.drain(|_, _| {});
    }

    /// Request `seq` for sample k of the checker's made-up flight (the same every run).
    fn request(&self, seq: u64, k: u64) -> ProposalRequest {
        let x = k as f64;
        ProposalRequest {
            seq,
            time_ns: k * self.ts_ns(),
            y_m: 1.0 + 0.15 * (0.05 * x).sin() + 0.01 * (1.7 * x).sin(),
            y_true_m: f64::NAN,
            vz_m_s: 0.1 * (0.05 * x).cos(),
            applied_u: 0.05 * (0.03 * x).sin(),
            applied_cmd_seq: k.saturating_sub(1),
            y_r_m: if k % 400 < 200 { 1.0 } else { 1.2 },
            u_prev: 0.05 * (0.03 * x).sin(),
            active: althold_wire::sample::EXTERNAL_CONTROLLER_BASE,
            drone_id: 0,
        }
    }

    fn measurement(&self, k: u64) -> Measurement {
        let r = self.request(k, k);
        r.measurement()
    }
}

/// A running instance of the node.
struct NodeProc {
    child: Child,
    pid: u32,
    started: Instant,
    output: Arc<Mutex<Vec<String>>>,
    /// Its beats: when received, state, role, drone id.
    beats: Vec<(Instant, Status)>,
    /// READY beats of other pids with the external role (a wrapper's child).
    others: BTreeMap<u32, u32>,
    exit: Option<std::process::ExitStatus>,
    /// SIGSTOP .. SIGCONT, whose beat gap is not the node's.
    stopped_at: Option<(u64, u64)>,
}

impl Drop for NodeProc {
    fn drop(&mut self) {
        if self.exit.is_none() && matches!(self.child.try_wait(), Ok(None)) {
            // Its process group: what it started goes too. A failure shows in the wait.
            sys::signal_group_or_log(self.pid, Signal::KILL, "the node under check");
            let _ = self.child.wait();
        }
    }
}

impl NodeProc {
    /// Reads the heartbeats that came.
    fn poll(&mut self, host: &Host) {
        let now = Instant::now();
        let pid = self.pid;
        let (beats, others) = (&mut self.beats, &mut self.others);
        let _ = host.status.drain(|_, s| {
            if s.pid == pid {
                beats.push((now, s));
            } else if s.role == Role::External as u32 && s.state >= state::READY {
                others.insert(s.pid, s.state);
            }
        });
        if self.exit.is_none()
            && let Ok(Some(status)) = self.child.try_wait()
        {
            self.exit = Some(status);
        }
    }

    fn alive(&mut self, host: &Host) -> bool {
        self.poll(host);
        self.exit.is_none()
    }

    /// The last lines the node wrote (stdout and stderr).
    fn tail(&self, n: usize) -> String {
        let o = self.output.lock().unwrap_or_else(|e| e.into_inner());
        let from = o.len().saturating_sub(n);
        if o.len() == from {
            return String::new();
        }
        format!("; its last output: {}", o[from..].join(" | "))
    }

    fn exit_text(&self) -> String {
        match self.exit {
            Some(s) => match (s.code(), std::os::unix::process::ExitStatusExt::signal(&s)) {
                (Some(c), _) => format!("exited with code {c}"),
                (_, Some(sig)) => format!("was killed by signal {sig}"),
                _ => "exited".into(),
            },
            None => "still runs".into(),
        }
    }

    /// S3: a READY beat of the right role and drone from the started pid, within the timeout.
    fn wait_ready(&mut self, host: &Host) -> Result<Finding> {
        let timeout = Duration::from_secs_f64(host.config.graph.connect_timeout_s);
        let finding = |verdict, seen: String| Finding {
            rule: "S3",
            title: "ready in time",
            verdict,
            seen,
        };
        loop {
            self.poll(host);
            if let Some((at, s)) = self.beats.iter().find(|(_, s)| s.state >= state::READY) {
                let after = at.duration_since(self.started).as_secs_f64();
                let external = Role::External as u32;
                if s.role != external || s.drone_id != 0 {
                    return Ok(finding(
                        Verdict::Fail,
                        format!(
                            "its READY beat says role {} and drone {} (expected {external}, the \
                             external role, and ALTHOLD_DRONE_ID = 0)",
                            s.role, s.drone_id
                        ),
                    ));
                }
                return Ok(finding(
                    Verdict::Pass,
                    format!("READY from pid {} after {after:.2} s", self.pid),
                ));
            }
            if let Some((pid, _)) = self.others.iter().next() {
                return Ok(finding(
                    Verdict::Fail,
                    format!(
                        "a READY beat came from pid {pid}, not from the started process {} \
                         (S2: the command must be the node itself, not a wrapper that forks it)",
                        self.pid
                    ),
                ));
            }
            if self.exit.is_some() {
                return Ok(finding(
                    Verdict::Fail,
                    format!("{} before it was ready{}", self.exit_text(), self.tail(5)),
                ));
            }
            if self.started.elapsed() > timeout {
                return Ok(finding(
                    Verdict::Fail,
                    format!(
                        "no READY beat from pid {} within {:.0} s (graph.connect_timeout_s){}",
                        self.pid,
                        timeout.as_secs_f64(),
                        self.tail(5)
                    ),
                ));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Waits up to `timeout` for its proposal for `seq`; returns it, when it came, and every
    /// other proposal seen meanwhile.
    fn proposal(
        &mut self,
        host: &Host,
        seq: u64,
        timeout: Duration,
        others: &mut Vec<(u64, Proposal)>,
    ) -> Option<(u64, althold_wire::sample::Stamp, Proposal)> {
        let until = Instant::now() + timeout;
        let mut found = None;
        loop {
            let _ = host.proposals.drain(|stamp, p| {
                if p.seq == seq && found.is_none() {
                    found = Some((monotonic_ns(), stamp, p));
                } else {
                    others.push((p.seq, p));
                }
            });
            if found.is_some() || Instant::now() >= until {
                self.poll(host);
                return found;
            }
            if !self.alive(host) {
                return None;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Sends request k (real time: stamped now).
    fn ask(&self, host: &Host, k: u64) -> Result<u64> {
        let now = monotonic_ns();
        host.requests.send(&host.request(k, k), now)?;
        Ok(now)
    }

    /// Sends sample k of what a node of `kind` takes: a request, or a measurement.
    fn feed(&self, host: &Host, k: u64, kind: Kind) -> Result<()> {
        match kind {
            Kind::Controller => {
                self.ask(host, k)?;
            }
            Kind::Observer => host
                .measurements
                .send(&host.measurement(k), monotonic_ns())?,
        }
        Ok(())
    }

    /// X1: SIGTERM; a STOPPING beat, exit 0 within the grace, its iceoryx2 node gone.
    fn terminate(&mut self, host: &Host) -> Result<Finding> {
        let finding = |verdict, seen: String| Finding {
            rule: "X1",
            title: "stops on SIGTERM",
            verdict,
            seen,
        };
        if !self.alive(host) {
            // The rule that made it exit failed already.
            return Ok(finding(
                Verdict::Skip,
                format!("the node {} before it was told to stop", self.exit_text()),
            ));
        }
        let beats_before = self.beats.len();
        let sent = Instant::now();
        signal(self.pid, Signal::TERM);
        let grace = graph::NODE_STOP_GRACE;
        while self.alive(host) && sent.elapsed() < grace {
            std::thread::sleep(Duration::from_millis(5));
        }
        let took = sent.elapsed();
        if self.exit.is_none() {
            sys::signal_group_or_log(self.pid, Signal::KILL, "the node under check");
            let _ = self.child.wait();
            return Ok(finding(
                Verdict::Fail,
                format!(
                    "still running {:.1} s after SIGTERM (the launcher kills it then){}",
                    grace.as_secs_f64(),
                    self.tail(3)
                ),
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
        self.poll(host);
        let code = self.exit.and_then(|s| s.code());
        if code != Some(0) {
            return Ok(finding(
                Verdict::Fail,
                format!(
                    "{} after SIGTERM (0 expected){}",
                    self.exit_text(),
                    self.tail(5)
                ),
            ));
        }
        let stopping = self.beats[beats_before..]
            .iter()
            .any(|(_, s)| s.state == state::STOPPING);
        if !stopping {
            return Ok(finding(
                Verdict::Fail,
                "exited 0 without a STOPPING beat (state 4) after SIGTERM".into(),
            ));
        }
        if let Some(left) = leftover_node(&host.config.graph.name, self.pid)? {
            return Ok(finding(
                Verdict::Fail,
                format!(
                    "exited 0 but left its iceoryx2 node behind ({left}): drop it before exiting"
                ),
            ));
        }
        Ok(finding(
            Verdict::Pass,
            format!(
                "STOPPING beat, exit 0 after {:.0} ms, its iceoryx2 node removed",
                took.as_secs_f64() * 1e3
            ),
        ))
    }

    /// H1–H3 over every beat of the session.
    fn beats_findings(&self) -> Vec<Finding> {
        [
            ("H1", "heartbeat period", self.h1_period()),
            ("H2", "lifecycle states", self.h2_states()),
            ("H3", "constant identity", self.h3_identity()),
        ]
        .into_iter()
        .map(|(rule, title, (verdict, seen))| Finding {
            rule,
            title,
            verdict,
            seen,
        })
        .collect()
    }

    /// The beats from the first READY on (none without one), and where READY came.
    fn after_ready(&self) -> (Option<usize>, &[(Instant, Status)]) {
        let ready = self.beats.iter().position(|(_, s)| s.state >= state::READY);
        (ready, ready.map_or(&[][..], |i| &self.beats[i..]))
    }

    /// H1: a beat every period after READY, no gap near the launcher's hung limit.
    fn h1_period(&self) -> (Verdict, String) {
        let period = althold_wire::graph::HEARTBEAT_PERIOD;
        // Half the launcher's hung limit: a node beating later is one bad second from a kill.
        let limit = period * host_hung_beats() / 2;
        let (_, after) = self.after_ready();
        let mut gaps: Vec<Duration> = Vec::new();
        // By the node's own clock (CLOCK_MONOTONIC, as the checker's): the checker reads the
        // beats only between its checks.
        let period_ns = period.as_nanos() as u64;
        for w in after.windows(2) {
            let (a, b) = (w[0].1.wall_ns, w[1].1.wall_ns);
            let paused = self
                .stopped_at
                .is_some_and(|(s, c)| a <= c + period_ns && b >= s);
            if !paused {
                gaps.push(Duration::from_nanos(b.saturating_sub(a)));
            }
        }
        gaps.sort_unstable();
        let max = gaps.last().copied().unwrap_or_default();
        let median = gaps.get(gaps.len() / 2).copied().unwrap_or_default();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        if gaps.len() < 5 {
            (Verdict::Fail, format!("{} beats after READY", after.len()))
        } else if max > limit {
            (
                Verdict::Fail,
                format!(
                    "{} beats; a gap of {:.0} ms (median {:.0} ms; beat every {} ms, the \
                     launcher kills a node silent for {} ms)",
                    after.len(),
                    ms(max),
                    ms(median),
                    period.as_millis(),
                    (period * host_hung_beats()).as_millis()
                ),
            )
        } else {
            (
                Verdict::Pass,
                format!(
                    "{} beats, median gap {:.0} ms, longest {:.0} ms",
                    after.len(),
                    ms(median),
                    ms(max)
                ),
            )
        }
    }

    /// H2: READY, then READY/RUNNING, then (on SIGTERM) STOPPING last.
    fn h2_states(&self) -> (Verdict, String) {
        let (ready, after) = self.after_ready();
        let bad_state = after.iter().enumerate().find(|(i, (_, s))| {
            let last = *i + 1 == after.len();
            !(s.state == state::READY
                || s.state == state::RUNNING
                || (s.state == state::STOPPING && last))
        });
        let before_ready = ready.map_or(&self.beats[..], |i| &self.beats[..i]);
        let early = before_ready
            .iter()
            .find(|(_, s)| s.state != state::STARTING);
        match (early, bad_state) {
            (Some((_, s)), _) => (
                Verdict::Fail,
                format!(
                    "state {} before READY (only STARTING, 0, may come first)",
                    s.state
                ),
            ),
            (_, Some((i, (_, s)))) => (
                Verdict::Fail,
                format!(
                    "beat {} after READY has state {} (READY 1 or RUNNING 2; STOPPING 4 only \
                     last; FINISHED 3 never for a controller)",
                    i + 1,
                    s.state
                ),
            ),
            _ => {
                let mut seen: Vec<u32> = after.iter().map(|(_, s)| s.state).collect();
                seen.dedup();
                let names: Vec<&str> = seen
                    .iter()
                    .map(|s| match *s {
                        state::READY => "READY",
                        state::RUNNING => "RUNNING",
                        state::STOPPING => "STOPPING",
                        _ => "?",
                    })
                    .collect();
                (Verdict::Pass, names.join(" → "))
            }
        }
    }

    /// H3: the same role and drone in every beat.
    fn h3_identity(&self) -> (Verdict, String) {
        let first = self.beats.first().map(|(_, s)| *s);
        let changed = first.and_then(|f| {
            self.beats
                .iter()
                .find(|(_, s)| s.role != f.role || s.drone_id != f.drone_id)
                .map(|(_, s)| (f, *s))
        });
        match changed {
            Some((f, s)) => (
                Verdict::Fail,
                format!(
                    "role/drone changed from {}/{} to {}/{}",
                    f.role, f.drone_id, s.role, s.drone_id
                ),
            ),
            None => (
                Verdict::Pass,
                format!("pid {}, role external, drone 0 in every beat", self.pid),
            ),
        }
    }
}

fn host_hung_beats() -> u32 {
    althold_config::config::SupervisionConfig::default().hung_after_beats
}

/// Signals the node under check; one already gone is not an error here (the caller looks at
/// its exit status), any other failure is logged.
fn signal(pid: u32, sig: Signal) {
    sys::signal_or_log(pid, sig, "the node under check");
}

/// An iceoryx2 node of `graph` created by `pid` that is still listed (alive or dead).
fn leftover_node(graph: &str, pid: u32) -> Result<Option<String>> {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    let config = althold_wire::iceoryx::config(graph)?;
    let mut found = None;
    Node::<ipc::Service>::list(&config, |state| {
        let (what, id) = match &state {
            NodeState::Alive(v) => ("alive", *v.id()),
            NodeState::Dead(v) => ("dead", *v.id()),
            _ => return CallbackProgression::Continue,
        };
        if id
            .pid::<ipc::Service>()
            .is_ok_and(|p| p.value() as u32 == pid)
        {
            found = Some(format!("{what} node {id}"));
        }
        CallbackProgression::Continue
    })
    .context("cannot list the check graph's iceoryx2 nodes")?;
    Ok(found)
}

/// A3: a burst of requests (or measurements) queued at once, then single ones: a node that
/// holds samples cannot receive the third.
fn burst(host: &Host, node: &mut NodeProc, k: &mut u64, kind: Kind) -> Result<Finding> {
    let ts = Duration::from_nanos(host.ts_ns());
    let (burst, singles) = (4u64, 5u64);
    let mut answered = 0;
    let mut others = Vec::new();
    for i in 0..burst + singles {
        *k += 1;
        node.feed(host, *k, kind)?;
        if i + 1 < burst {
            continue;
        }
        match kind {
            Kind::Controller => {
                if node.proposal(host, *k, ts * 4, &mut others).is_some() {
                    answered += 1;
                }
            }
            Kind::Observer => std::thread::sleep(ts),
        }
        if !node.alive(host) {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(100));
    let alive = node.alive(host);
    let (verdict, seen) = match (kind, alive) {
        (_, false) => (
            Verdict::Fail,
            format!(
                "after a burst of {burst} samples queued at once the node {} (a node holding more \
                 than subscriber_max_borrowed_samples = 2 cannot receive the third){}",
                node.exit_text(),
                node.tail(4)
            ),
        ),
        (Kind::Controller, true) if answered < singles => (
            Verdict::Fail,
            format!(
                "after a burst of {burst} requests queued at once it answered {answered} of the \
                 {singles} that followed one by one (a node holding more than 2 samples cannot \
                 receive){}",
                node.tail(4)
            ),
        ),
        (Kind::Controller, true) => (
            Verdict::Pass,
            format!("a burst of {burst} requests, then {singles} answered one by one"),
        ),
        (Kind::Observer, true) => (
            Verdict::Pass,
            format!(
                "alive after a burst of {burst} measurements on {} and {singles} more",
                graph::DRONE_MEASUREMENT.name(0)
            ),
        ),
    };
    Ok(Finding {
        rule: "A3",
        title: "holds at most 2 samples",
        verdict,
        seen,
    })
}

/// A1, A2, T1: requests every Ts, each answered within the deadline with the right fields.
fn deadline(
    host: &Host,
    node: &mut NodeProc,
    k: &mut u64,
    opts: &CheckOptions,
) -> Result<Vec<Finding>> {
    let ext = &host.config.controller.external;
    let n = opts.realtime_samples.max(1);
    let mut asked = Asked::new(*k + 1, (ext.deadline_ms * 1e6) as u64);
    for _ in 0..n {
        *k += 1;
        if !asked.ask(host, node, *k, &opts.node)? {
            break;
        }
    }
    let alive = node.alive(host);
    let out = [
        (
            "A1",
            "one proposal per request",
            asked.a1(node, n, alive, *k),
        ),
        ("A2", "finite thrust", asked.a2()),
        ("T1", "real-time deadline", asked.t1(node, n, ext)),
    ];
    Ok(out
        .into_iter()
        .map(|(rule, title, (verdict, seen))| Finding {
            rule,
            title,
            verdict,
            seen,
        })
        .collect())
}

/// What `deadline`'s requests, one every Ts, were answered with.
struct Asked {
    first_k: u64,
    deadline_ns: u64,
    latencies: Vec<u64>,
    misses: u64,
    in_a_row: u32,
    worst_row: u32,
    bad_fields: Option<String>,
    not_finite: u64,
    bad_pid: Option<u32>,
    bad_stamp: Option<(u64, u64)>,
    /// Proposals for other requests than the one waited for.
    others: Vec<(u64, Proposal)>,
    answered_seqs: Vec<u64>,
}

impl Asked {
    fn new(first_k: u64, deadline_ns: u64) -> Self {
        Asked {
            first_k,
            deadline_ns,
            latencies: Vec::new(),
            misses: 0,
            in_a_row: 0,
            worst_row: 0,
            bad_fields: None,
            not_finite: 0,
            bad_pid: None,
            bad_stamp: None,
            others: Vec::new(),
            answered_seqs: Vec::new(),
        }
    }

    /// Asks for k, notes the answer, and waits out the period: false once the node is dead.
    fn ask(&mut self, host: &Host, node: &mut NodeProc, k: u64, name: &str) -> Result<bool> {
        let ts = Duration::from_nanos(host.ts_ns());
        let tick = Instant::now();
        let sent = node.ask(host, k)?;
        match node.proposal(
            host,
            k,
            ts.saturating_sub(Duration::from_millis(2)),
            &mut self.others,
        ) {
            Some((at, stamp, p)) => {
                self.answered_seqs.push(p.seq);
                let latency = at.saturating_sub(sent);
                self.latencies.push(latency);
                if latency > self.deadline_ns {
                    self.misses += 1;
                    self.in_a_row += 1;
                } else {
                    self.in_a_row = 0;
                }
                if p.drone_id != 0 || p.node.as_str() != name {
                    self.bad_fields.get_or_insert(format!(
                        "the proposal for k = {} says drone {} and node {:?} (expected 0 and {:?})",
                        p.seq,
                        p.drone_id,
                        p.node.as_str(),
                        name
                    ));
                }
                if !p.u.is_finite() {
                    self.not_finite += 1;
                }
                if p.pid != node.pid {
                    self.bad_pid.get_or_insert(p.pid);
                }
                if stamp.sent_ns < sent || stamp.sent_ns > at {
                    self.bad_stamp.get_or_insert((stamp.sent_ns, sent));
                }
            }
            None => {
                self.misses += 1;
                self.in_a_row += 1;
            }
        }
        self.worst_row = self.worst_row.max(self.in_a_row);
        if !node.alive(host) {
            return Ok(false);
        }
        if let Some(rest) = ts.checked_sub(tick.elapsed()) {
            std::thread::sleep(rest);
        }
        Ok(true)
    }

    /// Late answers to an earlier request come while the next is waited for; a seq answered
    /// twice, or one never asked (after `last_k`), is a broken answer.
    fn duplicates(&self, last_k: u64) -> usize {
        let mut seen = std::collections::BTreeMap::<u64, u32>::new();
        for seq in self
            .answered_seqs
            .iter()
            .chain(self.others.iter().map(|(s, _)| s))
        {
            *seen.entry(*seq).or_default() += 1;
        }
        seen.iter()
            .filter(|(seq, n)| **n > 1 || !(self.first_k..=last_k).contains(*seq))
            .count()
    }

    fn a1(&self, node: &NodeProc, n: u64, alive: bool, last_k: u64) -> (Verdict, String) {
        let answered = self.latencies.len() as u64;
        let duplicates = self.duplicates(last_k);
        if !alive {
            (
                Verdict::Fail,
                format!(
                    "the node {} while being asked{}",
                    node.exit_text(),
                    node.tail(4)
                ),
            )
        } else if let Some(b) = &self.bad_fields {
            (Verdict::Fail, b.clone())
        } else if duplicates > 0 {
            (
                Verdict::Fail,
                format!("{duplicates} proposals for requests already answered or never asked"),
            )
        } else if answered == 0 {
            (Verdict::Fail, format!("none of {n} requests answered"))
        } else {
            (
                Verdict::Pass,
                format!("{answered} of {n} requests answered, seq, drone and node right"),
            )
        }
    }

    fn a2(&self) -> (Verdict, String) {
        let answered = self.latencies.len();
        let not_finite = self.not_finite;
        if not_finite > 0 {
            (
                Verdict::Fail,
                format!(
                    "{not_finite} proposals with a non-finite u for finite inputs (a miss each)"
                ),
            )
        } else if answered == 0 {
            (Verdict::Skip, "no proposal (A1)".into())
        } else {
            (Verdict::Pass, format!("every u of {answered} finite"))
        }
    }

    fn t1(
        &self,
        node: &NodeProc,
        n: u64,
        ext: &althold_config::config::ExternalConfig,
    ) -> (Verdict, String) {
        let (misses, worst_row) = (self.misses, self.worst_row);
        let mut latencies = self.latencies.clone();
        latencies.sort_unstable();
        let q = |p: f64| {
            latencies
                .get(((latencies.len() as f64 - 1.0) * p).round() as usize)
                .map_or(f64::NAN, |v| *v as f64 / 1e6)
        };
        let figures = format!(
            "p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; {misses} of {n} missed the {} ms deadline",
            q(0.5),
            q(0.99),
            q(1.0),
            ext.deadline_ms
        );
        if latencies.is_empty() {
            (Verdict::Fail, format!("no answer to {n} requests"))
        } else if worst_row >= ext.max_misses {
            (
                Verdict::Fail,
                format!(
                    "{worst_row} misses in a row (the bank falls back after {}): {figures}",
                    ext.max_misses
                ),
            )
        } else if misses * 20 > n {
            (Verdict::Fail, format!("more than 5 % missed: {figures}"))
        } else if let Some(pid) = self.bad_pid {
            (
                Verdict::Fail,
                format!(
                    "proposals carry pid {pid}, not the node's {} (real time)",
                    node.pid
                ),
            )
        } else if let Some((stamp, sent)) = self.bad_stamp {
            (
                Verdict::Fail,
                format!(
                    "a proposal stamped {stamp} ns, before its request was sent ({sent} ns): \
                     Stamp.sent_ns is CLOCK_MONOTONIC in real time"
                ),
            )
        } else {
            (Verdict::Pass, figures)
        }
    }
}

/// X2: three SIGSTOP/SIGCONT cycles, then it must still answer (or, an observer, beat).
fn stop_and_continue(host: &Host, node: &mut NodeProc, k: &mut u64, kind: Kind) -> Result<Finding> {
    let finding = |verdict, seen: String| Finding {
        rule: "X2",
        title: "SIGSTOP/SIGCONT is not a stop",
        verdict,
        seen,
    };
    if !node.alive(host) {
        return Ok(finding(
            Verdict::Skip,
            format!("the node {}", node.exit_text()),
        ));
    }
    let start = monotonic_ns();
    for _ in 0..3 {
        // While it waits: SIGCONT then interrupts the wait (EINTR).
        std::thread::sleep(Duration::from_millis(150));
        signal(node.pid, Signal::STOP);
        std::thread::sleep(Duration::from_millis(150));
        signal(node.pid, Signal::CONT);
    }
    node.stopped_at = Some((start, monotonic_ns()));
    std::thread::sleep(Duration::from_millis(300));
    if !node.alive(host) {
        return Ok(finding(
            Verdict::Fail,
            format!(
                "after SIGSTOP/SIGCONT the node {} (an interrupted wait is not a stop: only \
                 SIGTERM and SIGINT are){}",
                node.exit_text(),
                node.tail(4)
            ),
        ));
    }
    let beats = node.beats.len();
    let tries = 10;
    let (answered, _) = one_by_one(host, node, k, kind, tries)?;
    // A beat is due within a period; give it two.
    let until = Instant::now() + althold_wire::graph::HEARTBEAT_PERIOD * 2;
    while node.alive(host) && node.beats.len() == beats && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(5));
    }
    let alive = node.alive(host);
    let beating = node.beats.len() > beats;
    Ok(match (alive, kind) {
        (false, _) => finding(
            Verdict::Fail,
            format!(
                "the node {} after SIGSTOP/SIGCONT{}",
                node.exit_text(),
                node.tail(4)
            ),
        ),
        (true, Kind::Controller) if answered + 2 < tries => finding(
            Verdict::Fail,
            format!("after three SIGSTOP/SIGCONT it answered {answered} of {tries} requests"),
        ),
        (true, _) if !beating => finding(
            Verdict::Fail,
            "alive but no heartbeat after three SIGSTOP/SIGCONT".into(),
        ),
        (true, Kind::Controller) => finding(
            Verdict::Pass,
            format!("three SIGSTOP/SIGCONT, then {answered} of {tries} requests answered"),
        ),
        (true, Kind::Observer) => finding(
            Verdict::Pass,
            "three SIGSTOP/SIGCONT, then it beats on".into(),
        ),
    })
}

/// Sends `n` samples one per Ts (a controller: requests, each waited for; an observer:
/// measurements); returns how many were answered, and the proposals for other seqs seen.
fn one_by_one(
    host: &Host,
    node: &mut NodeProc,
    k: &mut u64,
    kind: Kind,
    n: u64,
) -> Result<(u64, Vec<(u64, Proposal)>)> {
    let ts = Duration::from_nanos(host.ts_ns());
    let (mut answered, mut others) = (0, Vec::new());
    for _ in 0..n {
        *k += 1;
        node.feed(host, *k, kind)?;
        match kind {
            Kind::Controller => {
                if node.proposal(host, *k, ts, &mut others).is_some() {
                    answered += 1;
                }
            }
            Kind::Observer => std::thread::sleep(ts),
        }
    }
    Ok((answered, others))
}

/// S4, S5: an instance answers, is SIGKILLed, requests pile up in the history, a restarted one
/// becomes ready and answers only what comes after it.
fn restart(host: &Host, k: &mut u64, kind: Kind) -> Result<[Finding; 2]> {
    let mut first = host.start(false, false)?;
    let ready = first.wait_ready(host)?;
    let s4 = |verdict, seen: String| Finding {
        rule: "S4",
        title: "no history",
        verdict,
        seen,
    };
    let s5 = |verdict, seen: String| Finding {
        rule: "S5",
        title: "restarts cleanly",
        verdict,
        seen,
    };
    if ready.verdict != Verdict::Pass {
        return Ok([
            s4(
                Verdict::Skip,
                format!("a second instance was not ready: {}", ready.seen),
            ),
            s5(Verdict::Skip, "as S4".into()),
        ]);
    }
    let stale = kill_and_fill_history(host, &mut first, k, kind)?;
    std::thread::sleep(Duration::from_millis(50));
    let mut second = host.start(false, true)?;
    let ready = second.wait_ready(host)?;
    if ready.verdict != Verdict::Pass {
        return Ok([
            s4(
                Verdict::Skip,
                "the restarted instance was not ready (S5)".into(),
            ),
            s5(
                Verdict::Fail,
                format!("after a SIGKILL, the restarted instance: {}", ready.seen),
            ),
        ]);
    }
    std::thread::sleep(Duration::from_millis(300));
    let tries = 10;
    let (answered, others) = one_by_one(host, &mut second, k, kind, tries)?;
    let history = stale.clone().count();
    let stale = others.iter().filter(|(seq, _)| stale.contains(seq)).count();
    let alive = second.alive(host);
    let (verdict, seen) = no_history(kind, stale, alive, history, &second);
    let s4 = s4(verdict, seen);
    let (verdict, seen) = restarted_cleanly(kind, alive, answered, tries, &second);
    let s5 = s5(verdict, seen);
    let _ = second.terminate(host)?;
    Ok([s4, s5])
}

/// SIGKILLs the node's first instance and fills the history with `kind`'s samples (requests
/// or measurements) that a restarted node must not answer: their seqs.
fn kill_and_fill_history(
    host: &Host,
    first: &mut NodeProc,
    k: &mut u64,
    kind: Kind,
) -> Result<std::ops::RangeInclusive<u64>> {
    sys::signal_group_or_log(first.pid, Signal::KILL, "the node under check");
    let _ = first.child.wait();
    first.exit = Some(std::os::unix::process::ExitStatusExt::from_raw(
        Signal::KILL.as_raw(),
    ));
    // What a restarted node must not answer: requests (or measurements) of before its start.
    let stale_from = *k + 1;
    for _ in 0..20 {
        *k += 1;
        first.feed(host, *k, kind)?;
    }
    Ok(stale_from..=*k)
}

/// S4 of a restarted node that answered `stale` of the `history` samples sent before it started.
fn no_history(
    kind: Kind,
    stale: usize,
    alive: bool,
    history: usize,
    second: &NodeProc,
) -> (Verdict, String) {
    match (kind, stale, alive) {
        (Kind::Controller, 0, _) => (
            Verdict::Pass,
            format!(
                "none of the {} requests sent before the restart (kept in the history) answered",
                history
            ),
        ),
        (Kind::Controller, n, _) => (
            Verdict::Fail,
            format!(
                "the restarted node answered {n} requests sent before it started: it asked for \
                 the publisher's history (subscribe with history 0)"
            ),
        ),
        (Kind::Observer, _, true) => (
            Verdict::Pass,
            format!(
                "alive after a restart with {} measurements in the history",
                history
            ),
        ),
        (Kind::Observer, _, false) => (
            Verdict::Fail,
            format!(
                "the restarted node {} with {} measurements in the history (it asked for them, \
                 and held more than 2?){}",
                second.exit_text(),
                history,
                second.tail(4)
            ),
        ),
    }
}

/// S5 of a restarted node that answered `answered` of `tries` new requests.
fn restarted_cleanly(
    kind: Kind,
    alive: bool,
    answered: u64,
    tries: u64,
    second: &NodeProc,
) -> (Verdict, String) {
    if !alive {
        (
            Verdict::Fail,
            format!(
                "the restarted instance {}{}",
                second.exit_text(),
                second.tail(4)
            ),
        )
    } else if kind == Kind::Controller && answered + 2 < tries {
        (
            Verdict::Fail,
            format!("the restarted instance answered {answered} of {tries} new requests"),
        )
    } else {
        (
            Verdict::Pass,
            match kind {
                Kind::Controller => format!(
                    "SIGKILLed, restarted with ALTHOLD_RESTARTED=1: ready, {answered} of \
                     {tries} new requests answered"
                ),
                Kind::Observer => "SIGKILLed, restarted with ALTHOLD_RESTARTED=1: ready".into(),
            },
        )
    }
}

/// Real-time requests' seqs start after this.
const REALTIME_BASE: u64 = 1_000_000;
/// Lockstep run r asks seqs r·LOCKSTEP_BASE + k.
const LOCKSTEP_BASE: u64 = 10_000;

/// One lockstep run: requests base + 1..=N, sample k stamped with k·Ts, each waited for. Ok:
/// what was answered (k, u bits, pid, drone, node, stamp); Err: the T2 (or S4) finding that says
/// why not.
type Answers = Vec<(u64, u64, u32, u32, String, u64)>;

fn lockstep(
    host: &Host,
    opts: &CheckOptions,
    base: u64,
) -> Result<std::result::Result<Answers, Finding>> {
    let fail = |seen: String| Finding {
        rule: "T2",
        title: "lockstep answers",
        verdict: Verdict::Fail,
        seen,
    };
    let mut node = host.start(true, false)?;
    let ready = node.wait_ready(host)?;
    if ready.verdict != Verdict::Pass {
        return Ok(Err(fail(format!("in lockstep: {}", ready.seen))));
    }
    let patience = Duration::from_secs(5);
    let mut answers = Answers::new();
    let mut others = Vec::new();
    let asked = base + 1..=base + opts.lockstep_samples;
    let stale = |seq: u64| Finding {
        rule: "S4",
        title: "no history",
        verdict: Verdict::Fail,
        seen: format!(
            "in lockstep it answered request seq {seq}, sent before it started: it asked for \
                 the publisher's history (subscribe with history 0)"
        ),
    };
    for k in 1..=opts.lockstep_samples {
        let sent_ns = k * host.ts_ns();
        host.requests.send(&host.request(base + k, k), sent_ns)?;
        let Some((_, stamp, p)) = node.proposal(host, base + k, patience, &mut others) else {
            if let Some((seq, _)) = others.iter().find(|(seq, _)| !asked.contains(seq)) {
                return Ok(Err(stale(*seq)));
            }
            let why = if node.alive(host) {
                format!(
                    "no answer to request k = {k} within {} s",
                    patience.as_secs()
                )
            } else {
                format!(
                    "the node {} at request k = {k}{}",
                    node.exit_text(),
                    node.tail(4)
                )
            };
            return Ok(Err(fail(why)));
        };
        if let Some((seq, _)) = others.iter().find(|(seq, _)| !asked.contains(seq)) {
            return Ok(Err(stale(*seq)));
        }
        if let Some((seq, _)) = others.first() {
            return Ok(Err(fail(format!(
                "a proposal for k = {} while k = {k} was asked (every request answered once, in \
                 order)",
                seq - base
            ))));
        }
        if stamp.sent_ns != sent_ns {
            return Ok(Err(fail(format!(
                "the proposal for k = {k} is stamped {} ns, not the request's graph time {sent_ns} ns",
                stamp.sent_ns
            ))));
        }
        if p.pid != 0 {
            return Ok(Err(fail(format!(
                "the proposal for k = {k} carries pid {} (0 in lockstep: a recording must not \
                 depend on the pid)",
                p.pid
            ))));
        }
        answers.push((
            k,
            p.u.to_bits(),
            p.pid,
            p.drone_id,
            p.node.as_str().to_string(),
            stamp.sent_ns,
        ));
    }
    // A second answer to the last request would come now.
    std::thread::sleep(Duration::from_millis(50));
    let _ = host.proposals.drain(|_, p| others.push((p.seq, p)));
    if let Some((seq, _)) = others.first() {
        return Ok(Err(fail(format!("a second proposal for seq {seq}"))));
    }
    let _ = node.terminate(host)?;
    Ok(Ok(answers))
}

fn determinism(a: &Answers, b: &Answers) -> Finding {
    let differ = a.iter().zip(b).find(|(x, y)| x != y);
    let (verdict, seen) = match differ {
        None => (
            Verdict::Pass,
            format!("two runs of {} requests, the same bytes", a.len()),
        ),
        Some((x, y)) => (
            Verdict::Fail,
            format!(
                "the runs differ from k = {}: u {} against {} (the proposals must depend on the \
                 requests only)",
                x.0,
                f64::from_bits(x.1),
                f64::from_bits(y.1)
            ),
        ),
    };
    Finding {
        rule: "T3",
        title: "lockstep determinism",
        verdict,
        seen,
    }
}
