//! Harness for tests that start the real althold processes: unique graph names (iceoryx2 prefixes)
//! so tests run in parallel, a guard that stops the launcher, reaps its children and removes the
//! graph's iceoryx2 resources whatever the test's outcome, and [`share`]: what each test asks of
//! the machine, so that many run at once (most of a real-time test is waiting) and those that
//! would disturb each other do not.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

static COUNTER: AtomicU32 = AtomicU32::new(0);

/// A graph name no other test (or test process) uses.
pub fn unique_name(tag: &str) -> String {
    let name = format!(
        "t{}{}{}",
        tag,
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    );
    MADE.with_borrow_mut(|m| m.names.push(name.clone()));
    name
}

/// What a test made, cleaned up when it gives its share back ([`Held`]'s drop, the test's last:
/// `share` is the first thing it calls). Per thread: libtest runs each test on its own.
#[derive(Default)]
struct Made {
    /// [`unique_name`]'s names: graphs, maybe.
    names: Vec<String>,
    /// [`temp_dir`]'s directories.
    dirs: Vec<PathBuf>,
}

thread_local! {
    static MADE: std::cell::RefCell<Made> = std::cell::RefCell::new(Made::default());
}

/// Cleans up after the test that ran on this thread. Passed: its directories are removed, and
/// so are its graphs' iceoryx2 resources (a graph still alive keeps them: it is its own to
/// clean). Failed: whatever process of its graphs it left running is killed and their
/// resources removed, so a failure does not leave shared memory behind for the next run; its
/// directories stay, to be looked at.
fn clean_up_after_test(failed: bool) {
    let made = MADE.take();
    if failed {
        // A graph's launcher is named on its command line, its children by their run folder.
        let by_name = made.names.iter().flat_map(|name| processes_naming(name));
        let by_dir = made
            .dirs
            .iter()
            .flat_map(|dir| processes_with(&format!("{}/", dir.display())));
        for pid in by_name
            .chain(by_dir)
            .collect::<std::collections::BTreeSet<_>>()
        {
            let _ = althold_runtime::sys::signal(pid, althold_runtime::sys::Signal::KILL);
        }
    }
    for name in &made.names {
        if althold_wire::iceoryx::validate_graph_name(name).is_err() {
            continue;
        }
        let removed = || {
            matches!(
                althold_runtime::node::remove_graph_resources(name),
                Ok(true)
            )
        };
        let gone = removed() || (failed && wait_until(Duration::from_secs(3), removed));
        if !gone && failed {
            eprintln!("graph {name:?}: a process is still alive after the failed test");
        }
        // No process of the graph is alive, yet iceoryx2's cleanup can leave a file behind: a
        // service's `.dynamic` of a graph killed under load (once in CI, at 2006ddc). Whatever is
        // left with the graph's prefix is nobody's.
        if gone && failed {
            for file in shm_leftovers(name) {
                let _ = std::fs::remove_file(Path::new("/dev/shm").join(file));
            }
            // And its static side (the `.service` file beside the `.dynamic` one, seen with it),
            // in the service folder of the graph's own iceoryx2 config.
            let Ok(services) = althold_wire::iceoryx::service_dir(name) else {
                continue;
            };
            let prefix = althold_wire::iceoryx::prefix(name);
            for entry in std::fs::read_dir(services).into_iter().flatten().flatten() {
                if entry.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
    }
    if !failed {
        for dir in &made.dirs {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
}

/// Processes whose command line or environment names `name` as a whole word (`tx1` is not in
/// `tx12`'s command line).
fn processes_naming(name: &str) -> Vec<u32> {
    let part_of_a_name = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
    processes_with(name)
        .into_iter()
        .filter(|pid| {
            let text = |f: &str| std::fs::read(format!("/proc/{pid}/{f}")).unwrap_or_default();
            let all = String::from_utf8_lossy(&[text("cmdline"), text("environ")].concat())
                .replace('\0', " ");
            all.match_indices(name).any(|(i, _)| {
                let before = all[..i].chars().next_back();
                let after = all[i + name.len()..].chars().next();
                !before.is_some_and(part_of_a_name) && !after.is_some_and(part_of_a_name)
            })
        })
        .collect()
}

/// What a test asks of the machine while it runs (CONTRIBUTING.md, "Tests"). The suite runs
/// many tests at once: a real-time test mostly waits for its flight, and 2 cores have room for
/// several. These keep apart the ones that would disturb each other; every process test says
/// which it is, first thing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Share {
    /// Processes whose timing nothing asserts, or short lockstep runs.
    Light,
    /// A real-time flight whose band, loop delay or timing is asserted: up to four at once (see
    /// `MACHINE`).
    Flight,
    /// CPU-bound for seconds (long lockstep runs, sweeps, many-drone graphs, benchmarks whose
    /// figures are not asserted): one at a time (two thrash), at the lowest CPU priority (nice
    /// 19, which every process it starts inherits), so its polling takes only the CPU that the
    /// real-time tests beside it leave.
    Heavy,
    /// A real-time graph split over two hosts (two graphs and two Zenoh tunnels, some in
    /// network namespaces): one at a time. Four at once missed their loop delays and the
    /// tunnels' stop deadlines, and the network cuts took 125-147 s instead of 26-47 s; one
    /// beside a heavy test at the same priority lost a sample outside its cut.
    Tunnel,
    /// Takes the machine on purpose (CPU hogs): alone.
    Alone,
}

/// The shares of which one test at a time runs: two heavy tests thrash, two tunnel tests miss
/// their loop delays. A heavy one runs beside a tunnel one: it yields the CPU ([`Share::Heavy`]).
fn one_at_a_time(s: Share) -> bool {
    matches!(s, Share::Heavy | Share::Tunnel)
}

/// The nice value of a heavy test's thread, and so of every process it starts: the lowest
/// priority, so that a real-time test's process that wakes takes the CPU from it at once.
const HEAVY_NICE: i32 = 19;

/// Sets the calling thread's nice value (on Linux a thread's own, inherited by the threads and
/// processes it starts).
fn set_thread_nice(nice: i32) {
    if let Err(e) = rustix::process::setpriority_process(None, nice) {
        eprintln!("could not set this test thread's nice value to {nice}: {e}");
    }
}

/// Puts the calling test thread at a heavy test's priority (`HEAVY_NICE`) or back at the normal
/// one, where heavy tests yield the CPU at all (`heavy_yields`).
fn heavy_priority(heavy: bool) {
    if heavy_yields() {
        set_thread_nice(if heavy { HEAVY_NICE } else { 0 });
    }
}

/// Whether a heavy test yields the CPU (`HEAVY_NICE`), and so may run beside a tunnel test: only
/// when this process may give a thread its normal priority back (CAP_SYS_NICE; CI runs as root),
/// since a heavy test that becomes a flight (`Held::lighten`) needs it back. Asked once, of a
/// thread of its own.
fn heavy_yields() -> bool {
    static YIELDS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *YIELDS.get_or_init(|| {
        std::thread::spawn(|| {
            use rustix::process::setpriority_process;
            setpriority_process(None, 1).is_ok() && setpriority_process(None, 0).is_ok()
        })
        .join()
        .unwrap_or(false)
    })
}

/// Gives process `pid`, every thread of it and every process it started, the normal priority:
/// for a process a heavy test started that goes on as a flight (the paper's real-time flights;
/// they inherit its nice value). Without CAP_SYS_NICE heavy tests are not niced: nothing to do.
pub fn normal_priority(pid: u32) {
    if !heavy_yields() {
        return;
    }
    let mut tree = vec![pid];
    let mut i = 0;
    while i < tree.len() {
        let parent = tree[i];
        let tasks = std::fs::read_dir(format!("/proc/{parent}/task"))
            .into_iter()
            .flatten();
        for tid in tasks
            .flatten()
            .filter_map(|t| t.file_name().to_str()?.parse::<i32>().ok())
        {
            if let Some(tid) = rustix::process::Pid::from_raw(tid) {
                let _ = rustix::process::setpriority_process(Some(tid), 0);
            }
            let children = std::fs::read_to_string(format!("/proc/{parent}/task/{tid}/children"));
            tree.extend(
                children
                    .unwrap_or_default()
                    .split_whitespace()
                    .filter_map(|c| c.parse::<u32>().ok()),
            );
        }
        i += 1;
    }
}

/// Whether tests of this share start `STARTS_APART` after one another: a real-time graph takes a
/// core for a second or two while it starts (a debug build's processes open their services), and
/// several starting at once beside flights made those miss their periods.
fn starts_apart(s: Share) -> bool {
    matches!(s, Share::Flight | Share::Tunnel)
}

/// The time between two real-time tests' starts (`starts_apart`).
const STARTS_APART: Duration = Duration::from_secs(2);

/// Units of the machine each share takes, of `MACHINE`.
fn units(s: Share) -> u32 {
    match s {
        Share::Light => 1,
        Share::Flight => 2,
        Share::Heavy => 2,
        Share::Tunnel => 3,
        Share::Alone => MACHINE,
    }
}

/// Which waiting test goes first when several fit: the heavy ones, then the tunnels (each kind a
/// chain of tests run one at a time), then flights (mostly waiting, they fill the gaps), and the
/// machine-wide ones last. An empty machine is easiest to have at the start, but waiting for it there held
/// the chain back: at 4be3dd1 the machine-wide test waited 31 s for a flight that slipped in
/// first, then ran 26 s, and no heavy test started before 56 s. At the end it waits only for the
/// chain's last test.
fn priority(s: Share) -> u8 {
    match s {
        Share::Heavy => 0,
        Share::Tunnel => 1,
        Share::Flight => 2,
        Share::Light => 3,
        Share::Alone => 4,
    }
}

/// The machine, in units: 8 light tests or 4 flights, or a heavy test and a tunnel beside a
/// flight. A real-time flight of a debug build takes 9 % of a core once it flies; starting its
/// graph takes a core for a second or two, so flights start `STARTS_APART` (six started at once
/// beside a tunnel missed their bands). Four flights at once kept the CPU 12-20 % busy (at
/// 8bab039), but more did not hold: with 10 units (five flights), the navdata flood test left
/// its band by 7 mm beside four other flights, two of them emulator flights (at 821866f; 12
/// units passed three runs of four, the fourth failing for another cause, since mended:
/// `normal_priority`). Never two heavy ones: their polling processes, more than the cores,
/// thrash (two lockstep benchmarks at once took 100 and 130 s, one after the other 10 and 15 s).
const MACHINE: u32 = 8;

struct Machine {
    used: u32,
    /// The one-at-a-time shares (`one_at_a_time`) of the tests running.
    alone_of_their_kind: Vec<Share>,
    /// When the last real-time test started (`starts_apart`).
    last_real_time_start: Option<Instant>,
    /// The tests waiting, by their `Place`, and the units each needs. The first reserves its
    /// units: a test behind it starts first only if it leaves them free, so that a heavy test is
    /// not starved by a stream of small ones, nor are they held back behind it.
    waiting: std::collections::BTreeMap<Place, (Share, u32)>,
    next_ticket: u64,
}

static MACHINE_STATE: std::sync::Mutex<Machine> = std::sync::Mutex::new(Machine {
    used: 0,
    alone_of_their_kind: Vec::new(),
    last_real_time_start: None,
    waiting: std::collections::BTreeMap::new(),
    next_ticket: 0,
});
static MACHINE_FREED: std::sync::Condvar = std::sync::Condvar::new();
/// When the first test asked for its share: test times are noted from it.
static EPOCH: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();

/// A test's hold on the machine ([`share`]); given back, and the test's time noted, on drop.
#[derive(Debug)]
pub struct Held {
    share: Share,
    /// The share it started with, if [`Held::lighten`] changed it.
    lightened_from: Option<Share>,
    test: String,
    since: Instant,
    waited: Duration,
}

/// A waiting test's place in the queue: its share's priority, whether it asked to go after those
/// that asked to go first (`share_first`), and its ticket (the order the tests asked).
type Place = (u8, bool, u64);

/// Waits until the machine has room for a test of `share`, and holds it. Every process test
/// calls it first thing: `let _share = share(Share::Flight);`.
pub fn share(share: Share) -> Held {
    wait_for(share, false)
}

/// Like [`share`], ahead of the other tests of its share that wait: for a test so much longer than
/// the others that, started after them, it would end the suite alone (the paper test, 180 s: at
/// 127b995 it started 123 s into the tests, and ran alone for its last 44 s).
pub fn share_first(share: Share) -> Held {
    wait_for(share, true)
}

fn wait_for(share: Share, ahead: bool) -> Held {
    let asked = Instant::now();
    EPOCH.get_or_init(Instant::now);
    let need = units(share);
    let mut m = MACHINE_STATE.lock().unwrap_or_else(|e| e.into_inner());
    let ticket = (priority(share), !ahead, m.next_ticket);
    m.next_ticket += 1;
    m.waiting.insert(ticket, (share, need));
    loop {
        // The first waiter that could start once units are free reserves them. A heavy test
        // that waits for the running heavy one reserves nothing: it cannot start before that
        // one ends (which frees its units anyway), and its reservation would stop every light
        // test and flight meanwhile (it did: the suite ran one heavy test at a time, alone).
        // A heavy test that does not yield the CPU keeps the tunnels waiting, and they it.
        let kind_free = |m: &Machine, s: Share| {
            let apart = |other: Share| {
                !heavy_yields()
                    && matches!(
                        (s, other),
                        (Share::Heavy, Share::Tunnel) | (Share::Tunnel, Share::Heavy)
                    )
            };
            !one_at_a_time(s)
                || !m
                    .alone_of_their_kind
                    .iter()
                    .any(|&other| other == s || apart(other))
        };
        let (&first, &(_, first_needs)) = m
            .waiting
            .iter()
            .find(|(_, (s, _))| kind_free(&m, *s))
            .unwrap_or((&ticket, &(share, 0)));
        let reserved = if first == ticket { 0 } else { first_needs };
        let too_soon = starts_apart(share)
            .then_some(m.last_real_time_start)
            .flatten()
            .map(|t| STARTS_APART.saturating_sub(t.elapsed()))
            .filter(|left| !left.is_zero());
        if kind_free(&m, share) && m.used + need + reserved <= MACHINE {
            match too_soon {
                None => break,
                Some(left) => {
                    m = MACHINE_FREED
                        .wait_timeout(m, left)
                        .unwrap_or_else(|e| e.into_inner())
                        .0;
                    continue;
                }
            }
        }
        m = MACHINE_FREED.wait(m).unwrap_or_else(|e| e.into_inner());
    }
    m.waiting.remove(&ticket);
    m.used += need;
    if one_at_a_time(share) {
        m.alone_of_their_kind.push(share);
    }
    if starts_apart(share) {
        m.last_real_time_start = Some(Instant::now());
    }
    drop(m);
    MACHINE_FREED.notify_all();
    if share == Share::Heavy {
        heavy_priority(true);
    }
    Held {
        share,
        lightened_from: None,
        test: std::thread::current()
            .name()
            .unwrap_or("unnamed")
            .to_string(),
        since: Instant::now(),
        waited: asked.elapsed(),
    }
}

impl Held {
    /// The test's load fell to `to`'s (a heavy start, then a flight that mostly waits): gives
    /// the difference back at once. Never waits: `to` takes no more units than the share held,
    /// and is not one-at-a-time unless it is the share held. A heavy test's thread gets its
    /// normal priority back (when it may: root, or CAP_SYS_NICE).
    pub fn lighten(&mut self, to: Share) {
        assert!(
            units(to) <= units(self.share) && (!one_at_a_time(to) || to == self.share),
            "{:?} is not lighter than {:?}",
            to,
            self.share
        );
        let mut m = MACHINE_STATE.lock().unwrap_or_else(|e| e.into_inner());
        m.used -= units(self.share) - units(to);
        if to != self.share {
            m.alone_of_their_kind.retain(|s| *s != self.share);
        }
        drop(m);
        MACHINE_FREED.notify_all();
        if self.share == Share::Heavy && to != Share::Heavy {
            heavy_priority(false);
        }
        self.lightened_from.get_or_insert(self.share);
        self.share = to;
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        clean_up_after_test(std::thread::panicking());
        let mut m = MACHINE_STATE.lock().unwrap_or_else(|e| e.into_inner());
        m.used -= units(self.share);
        m.alone_of_their_kind.retain(|s| *s != self.share);
        drop(m);
        MACHINE_FREED.notify_all();
        // libtest runs each test on a thread of its own, but on its main thread with
        // `--test-threads 1`: the next test there starts at the normal priority.
        if self.share == Share::Heavy {
            heavy_priority(false);
        }
        // One line per test, for .ci/run's slowest tests (appended in one write: tests finish
        // at once in many threads).
        use std::io::Write;
        let started = EPOCH
            .get()
            .map_or(0.0, |e| self.since.duration_since(*e).as_secs_f64());
        let share = match self.lightened_from {
            Some(from) => format!("{from:?}>{:?}", self.share),
            None => format!("{:?}", self.share),
        };
        let line = format!(
            "{:.3}\t{:.3}\t{started:.3}\t{share}\t{}\n",
            self.since.elapsed().as_secs_f64(),
            self.waited.as_secs_f64(),
            self.test
        );
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(test_times_file())
        {
            let _ = f.write_all(line.as_bytes());
        }
    }
}

/// Where every test's time goes (seconds run, seconds waited for its share, seconds from the
/// first test's start to its own, share, name):
/// `target/test-times.tsv` (the test binary is `target/<profile>/deps/<name>`).
pub fn test_times_file() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    exe.ancestors()
        .nth(3)
        .map_or_else(std::env::temp_dir, Path::to_path_buf)
        .join("test-times.tsv")
}

/// A fresh directory under the system temp dir.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("althold-test-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("create temp dir");
    MADE.with_borrow_mut(|m| m.dirs.push(d.clone()));
    d
}

/// Whether `ok` holds within `timeout` (asked every 100 ms): a wait on a condition, not a sleep.
pub fn wait_until(timeout: Duration, mut ok: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if ok() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    ok()
}

/// Files of graph `name` in /dev/shm.
pub fn shm_leftovers(name: &str) -> Vec<String> {
    let prefix = althold_wire::iceoryx::prefix(name);
    std::fs::read_dir("/dev/shm")
        .map(|it| {
            it.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// A failed command's stderr for an assertion message: its last lines (where the error is)
/// first, then the whole of it. A long message may be read cut short in the middle.
pub fn why_first(stderr: &str) -> String {
    format!(
        "it ended with:\n{}\n\nall of it:\n{stderr}",
        last_lines(stderr, 6)
    )
}

/// The last `n` lines of `text`.
pub fn last_lines(text: &str, n: usize) -> String {
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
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

/// Binary `name` of the althold package, next to `althold-under-test` (the launcher runs nodes
/// with `Program::Executable` from its own folder). `cargo test --workspace` builds it there
/// (the althold package's integration test asks for it); a run of this package alone may not,
/// and then it is built here with the features and profile of this build, so that nothing is
/// compiled twice.
pub fn build_node_bin(althold: &Path, name: &str) -> PathBuf {
    let bin = althold.with_file_name(name);
    if !fresh(&bin, althold) {
        cargo_build(&["-p", "althold", "--bin", name], true);
    }
    assert!(bin.exists(), "{} was not built", bin.display());
    bin
}

/// The benchmarks (`althold-bench` and its worker, package `althold-bench`), next to
/// `althold-under-test`, where `althold bench` finds them. `cargo test --workspace` builds them
/// (the bench package's integration test asks for them); otherwise they are built here, as
/// [`build_node_bin`] builds a node.
pub fn build_bench(althold: &Path) {
    let (bench, worker) = (
        althold.with_file_name("althold-bench"),
        althold.with_file_name("althold-bench-worker"),
    );
    if !fresh(&bench, althold) || !fresh(&worker, althold) {
        cargo_build(&["-p", "althold-bench", "--bins"], true);
    }
    assert!(
        bench.exists() && worker.exists(),
        "the benchmarks were not built"
    );
}

/// Example `name` of package `package` (an SDK example: an external node), which `cargo test
/// --workspace` builds (`target/<profile>/examples/<name>`); built here when it is missing or
/// older than this build's `althold`, with the same features and profile.
pub fn build_example(althold: &Path, package: &str, name: &str) -> PathBuf {
    let bin = althold
        .parent()
        .expect("althold has a folder")
        .join("examples")
        .join(name);
    if !fresh(&bin, althold) {
        cargo_build(&["-p", package, "--example", name], false);
    }
    assert!(bin.exists(), "{} was not built", bin.display());
    bin
}

/// Whether `bin` exists and was built with (or after) `althold` (one cargo run links them within
/// seconds of each other; a minute's slack).
fn fresh(bin: &Path, althold: &Path) -> bool {
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    match (modified(bin), modified(althold)) {
        (Some(b), Some(a)) => b + Duration::from_secs(60) >= a,
        _ => false,
    }
}

/// `cargo build ARGS` with this build's profile and features (the suite's are the workspace's
/// dev profile, and for the althold package `zenoh` when `realtime` is on), so that it compiles
/// nothing twice.
fn cargo_build(args: &[&str], althold_features: bool) {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut command = Command::new(cargo);
    command.arg("build").arg("--quiet").args(args);
    if althold_features && cfg!(feature = "zenoh") {
        command.args(["--features", "zenoh"]);
    }
    let out = command.output().expect("run cargo build");
    assert!(
        out.status.success(),
        "cargo build {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The commit the checkout is at (`git rev-parse HEAD`), if it is a git checkout.
pub fn git_head() -> Option<String> {
    let out = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(repo_root())
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// The repository's root (tests run in `tests/`).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// Asserts that the first ```` ```LANG ```` block of the repository's file `doc` is `output` as
/// a command prints it now (a picture or a reference pasted into the docs), saying what to paste.
pub fn assert_doc_block_is(doc: &str, lang: &str, output: &str, command: &str) {
    let text =
        std::fs::read_to_string(repo_root().join(doc)).unwrap_or_else(|e| panic!("{doc}: {e}"));
    let block = text
        .split_once(&format!("```{lang}\n"))
        .and_then(|(_, rest)| rest.split_once("```"))
        .map(|(block, _)| block)
        .unwrap_or_else(|| panic!("{doc} has no ```{lang} block"));
    assert_eq!(
        block, output,
        "{doc}'s ```{lang} block differs from `{command}`: paste its output"
    );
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

    pub fn signal(&self, sig: althold_runtime::sys::Signal) {
        if let Some(c) = &self.child {
            let _ = althold_runtime::sys::signal(c.id(), sig);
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
            let _ = althold_runtime::sys::signal(c.id(), althold_runtime::sys::Signal::TERM);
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
            let _ = althold_runtime::sys::signal(pid, althold_runtime::sys::Signal::KILL);
        }
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(5) {
            if matches!(
                althold_runtime::node::remove_graph_resources(&self.name),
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
    // One maker at a time: tests that use the same venv run at once.
    static MAKING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = MAKING.lock().unwrap_or_else(|e| e.into_inner());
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
        rustix::process::geteuid().is_root()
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
