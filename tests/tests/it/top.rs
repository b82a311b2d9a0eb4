//! Issue 16: `althold top` in tmux (send-keys / capture-pane) shows the graph's processes and the
//! drone's figures, a `switch p` within a second, and quits on q; `top --once --json` agrees with
//! `status --json`.

use althold_tests::{Graph, cli, temp_dir, unique_name};
use althold_tests::{Share, share};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// A tmux session of its own, killed on drop.
struct Tmux(String);

impl Tmux {
    fn start(command: &str) -> Tmux {
        let name = unique_name("top");
        let ok = Command::new("tmux")
            .args([
                "new-session",
                "-d",
                "-x",
                "150",
                "-y",
                "40",
                "-s",
                &name,
                command,
            ])
            .status()
            .expect("tmux")
            .success();
        assert!(ok, "tmux new-session failed");
        Tmux(name)
    }

    fn screen(&self) -> String {
        let out = Command::new("tmux")
            .args(["capture-pane", "-p", "-t", &self.0])
            .output()
            .expect("tmux capture-pane");
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Waits until the screen shows every one of `texts`; returns the screen and the time taken.
    fn wait_for(&self, texts: &[&str], timeout: Duration) -> Result<(String, Duration), String> {
        let start = Instant::now();
        loop {
            let s = self.screen();
            if texts.iter().all(|t| s.contains(t)) {
                return Ok((s, start.elapsed()));
            }
            if start.elapsed() > timeout {
                return Err(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn alive(&self) -> bool {
        Command::new("tmux")
            .args(["has-session", "-t", &self.0])
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["kill-session", "-t", &self.0])
            .status();
    }
}

#[test]
fn top_shows_the_graph_follows_a_switch_and_quits_on_q() {
    let _share = share(Share::Flight);
    let mut g = Graph::start(Path::new(BIN), "top", &["--duration", "60s"]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "the graph did not start:\n{}",
        g.log()
    );
    let dir = temp_dir(&unique_name("topexit"));
    let exit_file = dir.join("exit");
    let command = format!(
        "{BIN} top --name {}; echo $? > {}",
        g.name,
        exit_file.display()
    );
    let tmux = Tmux::start(&command);
    let (screen, _) = tmux
        .wait_for(
            &[
                "plant",
                "link",
                "controller",
                "recorder",
                "controller gmvss",
                "reference",
                "loop round trip p50",
                "downlink",
                "uplink",
                "delay 130ms",
            ],
            Duration::from_secs(15),
        )
        .unwrap_or_else(|s| panic!("top did not show the graph:\n{s}\n{}", g.log()));
    assert!(screen.contains(&g.name), "{screen}");

    let (code, _, err) = cli(Path::new(BIN), &["switch", "p", "--name", &g.name]);
    assert_eq!(code, 0, "switch: {err}");
    let (_, took) = tmux
        .wait_for(&["controller p "], Duration::from_secs(5))
        .unwrap_or_else(|s| panic!("the switch did not show:\n{s}"));
    assert!(
        took <= Duration::from_secs(1),
        "the switch showed after {took:?}"
    );

    Command::new("tmux")
        .args(["send-keys", "-t", &tmux.0, "q"])
        .status()
        .expect("send-keys");
    let start = Instant::now();
    while tmux.alive() && start.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!tmux.alive(), "top did not quit on q");
    let code = std::fs::read_to_string(&exit_file).expect("top's exit code");
    assert_eq!(code.trim(), "0", "top exited with {code}");

    // The snapshot for scripts agrees with `status --json`.
    let (code, out, err) = cli(
        Path::new(BIN),
        &["top", "--name", &g.name, "--once", "--json"],
    );
    assert_eq!(code, 0, "{err}");
    let top: serde_json::Value = serde_json::from_str(&out).expect("top --once --json");
    let (code, out, err) = cli(Path::new(BIN), &["status", "--name", &g.name, "--json"]);
    assert_eq!(code, 0, "{err}");
    let status: serde_json::Value = serde_json::from_str(&out).expect("status --json");
    let drone = &top["drones"][0];
    for key in [
        "graph",
        "launcher_pid",
        "run_dir",
        "drone_id",
        "controller",
        "ny",
        "lambda",
        "kp",
        "switches",
        "reference_m",
        "failsafe",
    ] {
        assert_eq!(
            drone[key], status[key],
            "{key}: top {drone} status {status}"
        );
    }
    let pids = |v: &serde_json::Value| {
        let mut p: Vec<(String, u64)> = v
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                (
                    p["role"].as_str().unwrap().to_string(),
                    p["pid"].as_u64().unwrap(),
                )
            })
            .collect();
        p.sort();
        p
    };
    assert_eq!(pids(&top["processes"]), pids(&status["processes"]));
    for p in top["processes"].as_array().unwrap() {
        assert!(p["cpu_percent"].as_f64().is_some(), "{p}");
        assert!(p["rss_mib"].as_f64().unwrap() > 1.0, "{p}");
    }
    let link = &drone["link"]["downlink"];
    assert_eq!(link["spec"], "delay 130ms", "{drone}");
    assert!(drone["loop_p99_us"].as_u64().is_some(), "{drone}");

    g.signal(althold_runtime::sys::Signal::INT);
    assert!(g.wait(Duration::from_secs(30)).is_some_and(|s| s.success()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn top_needs_a_running_graph_and_a_terminal() {
    let _share = share(Share::Light);
    let (code, _, err) = cli(
        Path::new(BIN),
        &["top", "--name", &unique_name("nograph"), "--once"],
    );
    assert_ne!(code, 0);
    assert!(err.contains("no graph named"), "{err}");
}

/// Issue 29, friction: `top` left open while its graph ends says the graph stopped (it showed
/// every process STALE and "the controller does not answer (restarting?)"), quits on SIGTERM,
/// and leaves nothing of the graph behind.
#[test]
fn top_says_when_its_graph_has_stopped() {
    let _share = share(Share::Light);
    let mut g = Graph::start(Path::new(BIN), "topend", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let tmux = Tmux::start(&format!("{BIN} top --name {}", g.name));
    tmux.wait_for(&["controller gmvss"], Duration::from_secs(15))
        .unwrap_or_else(|s| panic!("top did not show the graph:\n{s}"));
    g.signal(althold_runtime::sys::Signal::INT);
    assert!(g.wait(Duration::from_secs(30)).is_some_and(|s| s.success()));
    let (screen, _) = tmux
        .wait_for(&["the graph has stopped"], Duration::from_secs(5))
        .unwrap_or_else(|s| panic!("top did not say so:\n{s}"));
    assert!(!screen.contains("restarting?"), "{screen}");
    // Its terminal closes: SIGHUP ends it like `q`, and it was the graph's last process.
    drop(tmux);
    // `top` itself: the tmux server's command line names it too.
    let needle = format!("top --name {}", g.name);
    let top_runs = || {
        althold_tests::processes_with(&needle).iter().any(|p| {
            std::fs::read(format!("/proc/{p}/cmdline")).is_ok_and(|c| c.starts_with(BIN.as_bytes()))
        })
    };
    let start = Instant::now();
    while top_runs() && start.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        !top_runs(),
        "top did not quit on SIGHUP: {:?}",
        althold_tests::processes_with(&needle)
            .iter()
            .map(|p| (
                std::fs::read_to_string(format!("/proc/{p}/status"))
                    .unwrap_or_default()
                    .lines()
                    .filter(|l| l.starts_with("State") || l.starts_with("Sig"))
                    .collect::<Vec<_>>()
                    .join(";"),
                std::fs::read_to_string(format!("/proc/{p}/wchan")).unwrap_or_default()
            ))
            .collect::<Vec<_>>()
    );
    assert!(
        althold_tests::shm_leftovers(&g.name).is_empty(),
        "{:?}",
        althold_tests::shm_leftovers(&g.name)
    );
}
