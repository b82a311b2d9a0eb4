//! `althold replay`: a real-time flight against its lockstep twin (idle, and loaded with CPU
//! hogs and a controller stopped for 0.3 s), and the open-loop replay of a lockstep flight as
//! recorded (bit for bit) and with another tuning (labelled open loop).

use althold_tests::{Graph, processes_with};
use althold_tests::{Share, share};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// `replay --json`, and the replay in words for the messages: the JSON's differences as the
/// text lists them (replaying twice, once for each form, doubled the test's time).
fn replay(run: &Path, extra: &[&str]) -> (i32, serde_json::Value, String) {
    let mut args = vec!["replay", "--json"];
    args.extend_from_slice(extra);
    args.push(run.to_str().unwrap());
    let out = althold_tests::run(Path::new(BIN), &args);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
    let mut text = String::new();
    if let Some(diffs) = v["closed_loop"]["differences"].as_array() {
        for d in diffs {
            text += &format!(
                "k {} {} {} <- {}{}\n",
                d["k"],
                d["channel"].as_str().unwrap_or(""),
                d["what"].as_str().unwrap_or(""),
                d["cause"].as_str().unwrap_or(""),
                if d["explained"] == true {
                    ""
                } else {
                    " [UNEXPLAINED]"
                }
            );
        }
    }
    text += &format!("{}", v["open_loop"]);
    (out.status.code().unwrap_or(-1), v, text)
}

/// Every difference of the closed-loop replay has a cause; returns how many there were.
fn all_explained(run: &Path) -> usize {
    let (code, r, text) = replay(run, &[]);
    println!("{text}");
    let c = &r["closed_loop"];
    let diffs = c["differences"].as_array().unwrap();
    // The unexplained first: a failure's message may be read cut short.
    let unexplained: String = text
        .lines()
        .filter(|l| l.ends_with("[UNEXPLAINED]"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert_eq!(c["unexplained"], 0, "{unexplained}\nall of it:\n{text}");
    assert_eq!(code, 0, "{text}");
    for ch in [
        "drone/measurement",
        "gnc/measurement",
        "gnc/command",
        "drone/command",
    ] {
        assert!(
            c["channels"][ch]["compared"].as_u64().unwrap() > 100,
            "{ch}: {}",
            c["channels"]
        );
    }
    let o = &r["open_loop"];
    assert_eq!(o["bit_identical"], o["commands_compared"], "{o}");
    diffs.len()
}

struct Hogs(Vec<Child>);

impl Hogs {
    fn start(n: usize) -> Hogs {
        Hogs(
            (0..n)
                .map(|_| {
                    Command::new("sh")
                        .args(["-c", "while :; do :; done"])
                        .stdout(Stdio::null())
                        .spawn()
                        .unwrap()
                })
                .collect(),
        )
    }
}

impl Drop for Hogs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn flight(tag: &str, seconds: u32, during: impl FnOnce(&Graph)) -> Graph {
    let mut g = Graph::start(
        Path::new(BIN),
        tag,
        &[
            "--duration",
            &format!("{seconds}s"),
            "--downlink",
            "delay 130ms",
            "--uplink",
            "delay 195ms",
        ],
    );
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    during(&g);
    let status = g
        .wait(Duration::from_secs(u64::from(seconds) + 30))
        .expect("up ends");
    assert!(status.success(), "{}", g.log());
    g
}

#[cfg(feature = "realtime")]
#[test]
fn a_real_time_flight_is_its_lockstep_twin() {
    let _share = share(Share::Flight);
    // 20 s: over 300 samples on every channel (`all_explained` wants 100).
    let g = flight("rpidle", 20, |_| {});
    let n = all_explained(&g.run_dir());
    println!("idle machine: {n} differing samples, every one explained");
}

/// Stops graph `g`'s `role` process (SIGSTOP) for `ms`, then lets it go on (SIGCONT).
fn pause(g: &Graph, role: &str, ms: u64) {
    let pids = processes_with(&format!("node {role} --config {}", g.run_dir().display()));
    assert_eq!(pids.len(), 1, "{role}");
    for (signal, wait) in [
        (althold_runtime::sys::Signal::STOP, ms),
        (althold_runtime::sys::Signal::CONT, 0),
    ] {
        assert!(
            althold_runtime::sys::signal(pids[0], signal).expect("signal"),
            "the {role} process was already gone"
        );
        std::thread::sleep(Duration::from_millis(wait));
    }
}

/// Loaded: two CPU hogs for the whole flight, the controller stopped for 0.3 s (SIGSTOP,
/// SIGCONT), which makes commands late for certain, and then the plant for 0.4 s, which makes
/// its ticks late. The controller must also survive it: a stopped-and-continued process gets
/// EINTR from its wait, which is not a stop.
#[cfg(feature = "realtime")]
#[test]
fn a_loaded_real_time_flight_differs_only_where_the_recording_says_why() {
    // Alone: its two CPU hogs would make every other test's flight late (this was the one-flight
    // mutex of the replay tests; the idle twin needs no more than a Flight's share).
    let _share = share(Share::Alone);
    let _hogs = Hogs::start(2);
    // 15 s (230 samples, `all_explained` wants 100 per channel), the controller stopped after
    // 6 s (past the start's warm-up): the test holds the whole machine, so it flies no longer.
    let g = flight("rpload", 15, |g| {
        std::thread::sleep(Duration::from_secs(6));
        pause(g, "controller", 300);
        // Then the plant, for 0.4 s (six periods): it takes the ticks it missed back to back,
        // each with the newest command that had arrived, which the twin applies in their own
        // periods (unexplained until 2026-12-24: the explanation compared arrivals with when
        // the late tick ran, not with when it was due).
        std::thread::sleep(Duration::from_secs(2));
        pause(g, "plant", 400);
    });
    assert!(!g.log().contains("died"), "{}", g.log());
    let n = all_explained(&g.run_dir());
    assert!(n > 0, "the stopped controller made commands late");
    println!("loaded machine: {n} differing samples, every one explained");
}

/// A jittered uplink and a `link set` while flying: real time and lockstep then release some
/// commands at different ticks, and every such sample is explained as link timing; the link
/// change is replayed at its tick, so the controller's commands stay bit for bit.
#[cfg(feature = "realtime")]
#[test]
fn jitter_and_a_link_change_are_explained_not_flagged() {
    let _share = share(Share::Flight);
    let mut g = Graph::start(
        Path::new(BIN),
        "rpjit",
        &["--duration", "15s", "--uplink", "delay 195ms 20ms"],
    );
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(6));
    let (code, _, err) = althold_tests::cli(
        Path::new(BIN),
        &["link", "set", "--name", &g.name, "--downlink", "delay 65ms"],
    );
    assert_eq!(code, 0, "{err}");
    let status = g.wait(Duration::from_secs(45)).expect("up ends");
    assert!(status.success(), "{}", g.log());
    let n = all_explained(&g.run_dir());
    assert!(n > 0, "a 20 ms jitter moves some commands by a tick");
    println!("jittered uplink and a link change: {n} differing samples, every one explained");
}

#[test]
fn replay_of_a_lockstep_flight_as_recorded_and_open_loop() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("rplock");
    let g = Graph::run_to_end(
        Path::new(BIN),
        &name,
        &[
            "--lockstep",
            "--steps",
            "1500",
            "--at",
            "700:switch=p",
            "--at",
            "1000:ref=1.5",
        ],
    );
    let run = g.run_dir();
    let (code, r, text) = replay(&run, &[]);
    println!("{text}");
    assert_eq!(code, 0);
    let c = &r["closed_loop"];
    assert_eq!(c["differences"].as_array().unwrap().len(), 0, "{text}");
    assert_eq!(c["changes"], 2);
    for (ch, m) in c["channels"].as_object().unwrap() {
        assert_eq!(m["identical"], m["compared"], "{ch}");
    }
    let o = &r["open_loop"];
    assert!(o["commands_compared"].as_u64().unwrap() >= 1490, "{o}");
    assert_eq!(o["bit_identical"], o["commands_compared"], "{o}");

    // Another tuning, open loop: its indexes next to the flight's, said to be open loop.
    let (code, r, _) = replay(&run, &["--ny", "30", "--lambda", "10", "--skip", "200"]);
    assert_eq!(code, 0);
    let out = althold_tests::run(
        Path::new(BIN),
        &[
            "replay",
            "--ny",
            "30",
            "--lambda",
            "10",
            "--skip",
            "200",
            run.to_str().unwrap(),
        ],
    );
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    println!("{text}");
    assert!(r["closed_loop"].is_null());
    assert!(
        text.contains("OPEN LOOP") && text.contains("open loop"),
        "{text}"
    );
    let flown = r["flown"]["segments"].as_array().unwrap();
    let open = r["open_loop_report"]["segments"].as_array().unwrap();
    assert!(!flown.is_empty() && !open.is_empty());
    assert_eq!(open[0]["ny"], 30, "{}", open[0]);
    assert_eq!(open[0]["lambda"], 10.0);
    // A heavier lambda moves less: the open-loop commands chatter less than the flown ones.
    let var_du = |s: &serde_json::Value| s["var_du"].as_f64().unwrap();
    assert!(
        var_du(&open[0]) < var_du(&flown[0]),
        "{} vs {}",
        open[0],
        flown[0]
    );
    assert!(o["bit_identical"].as_u64().unwrap() > 0);
}
