//! Harness for tests that start the real althold processes: unique graph names (iceoryx2 prefixes)
//! so tests run in parallel, and a guard that stops the launcher, reaps its children and removes the
//! graph's iceoryx2 resources whatever the test's outcome.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

static COUNTER: AtomicU32 = AtomicU32::new(0);

/// A graph name no other test (or test process) uses.
pub fn unique_name(tag: &str) -> String {
    format!(
        "t{}{}{}",
        tag,
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    )
}

/// A fresh directory under the system temp dir.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("althold-test-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create temp dir");
    d
}

/// Files of graph `name` in /dev/shm.
pub fn shm_leftovers(name: &str) -> Vec<String> {
    let prefix = althold_contract::node::prefix(name);
    std::fs::read_dir("/dev/shm")
        .map(|it| {
            it.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// Pids of live processes whose command line contains `needle` (e.g. a test's run directory).
pub fn processes_with(needle: &str) -> Vec<u32> {
    let mut out = Vec::new();
    let me = std::process::id();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if pid == me {
            continue;
        }
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        // External nodes learn their run from the environment (ALTHOLD_CONFIG).
        let env = std::fs::read(e.path().join("environ")).unwrap_or_default();
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ")
            + " "
            + &String::from_utf8_lossy(&env).replace('\0', " ");
        let zombie = std::fs::read_to_string(e.path().join("stat"))
            .map(|s| s.contains(") Z "))
            .unwrap_or(false);
        if cmd.contains(needle) && !zombie {
            out.push(pid);
        }
    }
    out
}

/// Builds binary `name` of the althold package next to `althold-under-test` (the launcher runs
/// nodes with `Program::Executable` from its own folder); cargo builds a package's binaries only
/// for that package's own tests. Returns its path.
pub fn build_node_bin(althold: &Path, name: &str) -> PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["build", "--quiet", "-p", "althold", "--bin", name])
        .output()
        .expect("run cargo build");
    assert!(
        out.status.success(),
        "cargo build --bin {name} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bin = althold.with_file_name(name);
    assert!(bin.exists(), "{} was not built", bin.display());
    bin
}

/// Builds example `name` of package `package` (the SDK's examples: an external node) and
/// returns its path (`target/<profile>/examples/<name>`, next to `althold`'s folder).
pub fn build_example(althold: &Path, package: &str, name: &str) -> PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["build", "--quiet", "-p", package, "--example", name])
        .output()
        .expect("run cargo build");
    assert!(
        out.status.success(),
        "cargo build --example {name} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bin = althold
        .parent()
        .expect("althold has a folder")
        .join("examples")
        .join(name);
    assert!(bin.exists(), "{} was not built", bin.display());
    bin
}

/// The repository's root (tests run in `tests/`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// Runs `althold ARGS` to completion.
pub fn run(bin: &Path, args: &[&str]) -> Output {
    Command::new(bin)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("run althold")
}

/// A running `althold up`, stopped and cleaned up on drop.
pub struct Graph {
    pub name: String,
    pub dir: PathBuf,
    pub child: Option<Child>,
}

impl Graph {
    /// Starts `althold up --name NAME --record DIR ARGS` with stderr captured to DIR/up.log.
    pub fn start(bin: &Path, tag: &str, args: &[&str]) -> Graph {
        Self::start_named(bin, &unique_name(tag), args)
    }

    /// Like [`Graph::start`] with a given graph name (for runs that must have the same config).
    pub fn start_named(bin: &Path, name: &str, args: &[&str]) -> Graph {
        Self::start_on(None, bin, name, args)
    }

    /// Like [`Graph::start_named`], on `host` (a network namespace) when given.
    pub fn start_on(host: Option<&Host>, bin: &Path, name: &str, args: &[&str]) -> Graph {
        let name = name.to_string();
        let dir = temp_dir(&unique_name("dir"));
        let log = std::fs::File::create(dir.join("up.log")).expect("log file");
        let mut command = match host {
            Some(h) => h.command(bin),
            None => Command::new(bin),
        };
        let child = command
            .args(["up", "--name", &name, "--record"])
            .arg(dir.join("run"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("log"))
            .stderr(log)
            .spawn()
            .expect("start althold up");
        Graph {
            name,
            dir,
            child: Some(child),
        }
    }

    pub fn run_dir(&self) -> PathBuf {
        self.dir.join("run")
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("up.log")).unwrap_or_default()
    }

    /// Runs `althold up --name NAME … ARGS` (a lockstep run, or one with --duration) to its end and
    /// checks that it succeeded.
    pub fn run_to_end(bin: &Path, name: &str, args: &[&str]) -> Graph {
        let mut g = Graph::start_named(bin, name, args);
        let status = g.wait(Duration::from_secs(120)).expect("run timed out");
        assert!(
            status.success(),
            "althold up failed ({status}):\n{}",
            g.log()
        );
        g
    }

    /// `althold report RUN --json EXTRA…`, parsed.
    pub fn report_json(&self, bin: &Path, extra: &[&str]) -> serde_json::Value {
        let run_dir = self.run_dir();
        let mut args = vec!["report", run_dir.to_str().unwrap_or_default(), "--json"];
        args.extend(extra);
        let (code, out, err) = cli(bin, &args);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str(&out).expect("report JSON")
    }

    /// Waits for the launcher to exit; None on timeout.
    pub fn wait(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let child = self.child.as_mut()?;
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Ok(Some(s)) = child.try_wait() {
                self.child = None;
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    /// Waits until the launcher's log contains `text`.
    pub fn wait_for_log(&self, text: &str, timeout: Duration) -> bool {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if self.log().contains(text) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }

    pub fn signal(&self, sig: i32) {
        if let Some(c) = &self.child {
            // SAFETY: kill(2) on our own unreaped child.
            unsafe { libc::kill(c.id() as i32, sig) };
        }
    }

    /// Pids of the graph's child processes (their command lines name the run directory).
    pub fn children(&self) -> Vec<u32> {
        let needle = self.run_dir().to_string_lossy().into_owned();
        processes_with(&needle)
            .into_iter()
            .filter(|p| Some(*p) != self.child.as_ref().map(|c| c.id()))
            .collect()
    }
}

impl Drop for Graph {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SAFETY: kill(2) on our own unreaped child.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(5) {
                if let Ok(Some(_)) = c.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        for pid in self.children() {
            // SAFETY: these processes belong to this test's graph.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        }
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(5) {
            if matches!(
                althold_contract::node::remove_graph_resources(&self.name),
                Ok(true)
            ) {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A Python virtualenv with `packages` installed (pip from PyPI), made once under `dir` by the test
/// setup itself. Returns its python interpreter.
pub fn python_env(dir: &Path, packages: &[&str]) -> PathBuf {
    let python = dir.join("bin/python");
    let marker = dir.join(format!(
        "installed-{}",
        packages.join("-").replace(['=', '/'], "_")
    ));
    if marker.exists() {
        return python;
    }
    let status = Command::new("python3")
        .args(["-m", "venv"])
        .arg(dir)
        .status()
        .expect("python3 -m venv");
    assert!(
        status.success(),
        "could not make a virtualenv in {}",
        dir.display()
    );
    let out = Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .args(packages)
        .output()
        .expect("pip install");
    assert!(
        out.status.success(),
        "pip install {packages:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::write(&marker, b"").expect("marker");
    python
}

/// Writes a graph config file with `toml` into a fresh directory and returns its path.
pub fn config_file(toml: &str) -> PathBuf {
    let dir = temp_dir(&unique_name("conf"));
    let path = dir.join("althold.toml");
    std::fs::write(&path, toml).expect("write config");
    path
}

/// A config in which no process is restarted: a child that dies stops the graph.
pub const NO_RESTARTS: &str = "[supervision]\nrestart = \"never\"\n";

/// Runs `althold ARGS`: (exit code, stdout, stderr).
pub fn cli(bin: &Path, args: &[&str]) -> (i32, String, String) {
    let out = run(bin, args);
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Three free UDP ports and one TCP port on 127.0.0.1 (released before use: a small race).
pub fn free_ports() -> (u16, u16, u16) {
    althold_drone_gateway::emulator::free_local_ports().expect("free ports on 127.0.0.1")
}

/// `althold emulate-drone` on 127.0.0.1 (AT, navdata, video ports), killed on drop.
pub struct Emulator {
    pub child: Child,
    pub at: u16,
    pub nav: u16,
}

impl Emulator {
    pub fn start(bin: &Path, at: u16, nav: u16, video: u16) -> Emulator {
        let child = Command::new(bin)
            .args(["emulate-drone", "--bind", "127.0.0.1"])
            .args([
                "--at-port",
                &at.to_string(),
                "--navdata-port",
                &nav.to_string(),
                "--video-port",
                &video.to_string(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start the emulator");
        // Wait until it listens on the video port.
        let start = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", video)).is_err() {
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "emulator did not start"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Emulator { child, at, nav }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Where two recordings (run directories) first differ: the metadata or the first message that
/// is not the same (index, topic, log time, JSON), for a failing byte comparison to say why.
pub fn first_difference(a: &Path, b: &Path) -> String {
    type Message = (String, u64, String);
    let read = |run: &Path| {
        let mut messages: Vec<Message> = Vec::new();
        let scan = althold_recorder::mcap_io::scan(run, |m| {
            messages.push((
                m.topic.to_string(),
                m.log_time,
                String::from_utf8_lossy(m.data).into_owned(),
            ));
            Ok(())
        });
        (scan, messages)
    };
    let ((sa, ma), (sb, mb)) = (read(a), read(b));
    let (sa, sb) = match (sa, sb) {
        (Ok(sa), Ok(sb)) => (sa, sb),
        (ra, rb) => return format!("cannot read both: {:?} / {:?}", ra.err(), rb.err()),
    };
    if sa.meta != sb.meta {
        return format!("metadata differs:\n{:?}\n{:?}", sa.meta, sb.meta);
    }
    if sa.recorder_meta != sb.recorder_meta {
        return format!(
            "recorder metadata differs:\n{:?}\n{:?}",
            sa.recorder_meta, sb.recorder_meta
        );
    }
    match ma.iter().zip(&mb).position(|(x, y)| x != y) {
        Some(i) => format!(
            "message {i} of {}/{} differs:\n{:?}\n{:?}",
            ma.len(),
            mb.len(),
            ma[i],
            mb[i]
        ),
        None if ma.len() != mb.len() => {
            format!(
                "{} against {} messages, the same up to there",
                ma.len(),
                mb.len()
            )
        }
        None => "the same messages and metadata (the files differ elsewhere)".into(),
    }
}

/// Population standard deviation (the hot-swap bump bound is 3 of them).
pub fn std_dev(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// The loop delay of a real-time recording: asserts that no command drove the plant sooner
/// than 6 samples after the measurement it answers (commands apply by time, whatever the
/// scheduling), and returns (samples driven exactly 6 later, samples driven by a command).
pub fn loop_delays(run: &Path) -> (usize, usize) {
    let rec = althold_recorder::mcap_io::read(run).expect("read the recording");
    let (mut exact, mut total) = (0, 0);
    for (_, m) in &rec.drone_measurements {
        if m.applied_cmd_seq == u64::MAX {
            continue;
        }
        assert!(
            m.seq >= m.applied_cmd_seq + 6,
            "y({}) driven by u({}): shorter than the loop delay of 6 samples",
            m.seq,
            m.applied_cmd_seq
        );
        total += 1;
        exact += usize::from(m.seq == m.applied_cmd_seq + 6);
    }
    (exact, total)
}

/// Where a network-namespace host keeps what is private to it: iceoryx2's shared memory and
/// files, and althold's graph locks (the recording and logs stay on the shared file system).
pub const HOST_PRIVATE: [&str; 3] = ["/dev/shm", "/tmp/iceoryx2", "/tmp/althold-graphs"];

/// Two "hosts" on this machine: network namespaces joined by a veth pair (`address(0)` and
/// `address(1)`), each process started in one with its own empty tmpfs on [`HOST_PRIVATE`], so
/// the two share nothing but the network and the file system. Needs root and iproute2
/// ([`HostPair::available`]); removed on drop (the tmpfs mounts go with their last process).
pub struct HostPair {
    pub hosts: [Host; 2],
}

/// One namespace of a [`HostPair`].
pub struct Host {
    pub netns: String,
    pub veth: String,
    pub address: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl HostPair {
    /// Whether this process may make network namespaces (it runs as root).
    pub fn available() -> bool {
        // SAFETY: geteuid(2) has no preconditions.
        unsafe { libc::geteuid() == 0 }
    }

    /// Makes the two namespaces and the veth pair between them (10.231.0.1 and .2, /30: each
    /// namespace has its own routes, so pairs of parallel runs do not collide).
    pub fn new(tag: &str) -> Result<HostPair, String> {
        // Interface names have at most 15 characters.
        let id = format!(
            "{}{}",
            std::process::id() % 100_000,
            COUNTER.fetch_add(1, Ordering::Relaxed)
        );
        let pair = HostPair {
            hosts: [0, 1].map(|i| Host {
                netns: format!("althold-{tag}-{id}-{i}"),
                veth: format!("ah{id}v{i}"),
                address: format!("10.231.0.{}", i + 1),
            }),
        };
        for h in &pair.hosts {
            ip(&["netns", "add", &h.netns])?;
        }
        let [a, b] = &pair.hosts;
        ip(&[
            "link", "add", &a.veth, "type", "veth", "peer", "name", &b.veth,
        ])?;
        for h in &pair.hosts {
            ip(&["link", "set", &h.veth, "netns", &h.netns])?;
            ip(&[
                "-n",
                &h.netns,
                "addr",
                "add",
                &format!("{}/30", h.address),
                "dev",
                &h.veth,
            ])?;
            ip(&["-n", &h.netns, "link", "set", "lo", "up"])?;
            ip(&["-n", &h.netns, "link", "set", &h.veth, "up"])?;
        }
        for d in HOST_PRIVATE {
            std::fs::create_dir_all(d).map_err(|e| format!("{d}: {e}"))?;
        }
        Ok(pair)
    }
}

impl Host {
    /// `bin`, to run in this namespace with its private mounts.
    pub fn command(&self, bin: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.netns, "sh", "-c"]);
        // `ip netns exec` gives the command a mount namespace of its own (its mounts do not
        // reach the machine's); the shell mounts the private folders and becomes `bin`.
        c.arg(format!(
            "for d in {}; do mount -t tmpfs althold-host \"$d\" || exit 1; done; exec \"$0\" \"$@\"",
            HOST_PRIVATE.join(" ")
        ));
        c.arg(bin);
        c
    }

    /// Cuts this host off the network (its end of the veth down), or joins it again.
    pub fn set_link(&self, up: bool) -> Result<(), String> {
        ip(&[
            "-n",
            &self.netns,
            "link",
            "set",
            &self.veth,
            if up { "up" } else { "down" },
        ])
    }
}

impl Drop for HostPair {
    fn drop(&mut self) {
        // Deleting a namespace deletes its end of the veth pair, and so the pair.
        for h in &self.hosts {
            let _ = ip(&["netns", "del", &h.netns]);
        }
    }
}
