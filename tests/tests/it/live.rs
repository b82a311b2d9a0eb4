//! Issue 16: the live view. A real WebSocket client speaking the Foxglove protocol (Python
//! `websockets`, subprotocol `foxglove.websocket.v1`) watches a 20 s real-time flight served by
//! `up --live`, while a second client subscribes and never reads.

use althold_tests::{Graph, cli, python_env, repo_root};
use althold_tests::{Share, share};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// The Foxglove test client's venv, a free port for the live view, and its URL.
fn live_client_setup() -> (std::path::PathBuf, u16, String) {
    let python = python_env(
        &repo_root().join("target/test-venv-live"),
        &["websockets>=13,<18", "jsonschema>=4,<5"],
    );
    let (port, _, _) = althold_tests::free_ports();
    (python, port, format!("ws://127.0.0.1:{port}"))
}

fn client(python: &Path, url: &str, topics: &[&str], seconds: u32, extra: &[&str]) -> Command {
    let mut c = Command::new(python);
    c.arg(repo_root().join("tests/python/foxglove_client.py"))
        .arg(url)
        .args(["--seconds", &seconds.to_string()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for t in topics {
        c.args(["--topic", t]);
    }
    c
}

#[cfg(feature = "realtime")]
#[test]
fn a_foxglove_client_receives_the_flight_live_and_a_stalled_one_harms_nobody() {
    // One of the longest flights (about 40 s): ahead of the others, not last.
    let _share = althold_tests::share_first(Share::Flight);
    let (python, port, url) = live_client_setup();
    // Both clients start first and retry until the server answers, so that they see the
    // flight from its first sample.
    let topics = ["drone/0/measurement", "view/0/loop", "gnc/0/event"];
    let watcher = client(&python, &url, &topics, 120, &[])
        .spawn()
        .expect("start the client");
    let staller = client(&python, &url, &["drone/0/measurement"], 30, &["--stall"])
        .spawn()
        .expect("start the stalled client");
    let addr = format!("127.0.0.1:{port}");
    let mut g = Graph::start(
        Path::new(BIN),
        "live",
        &["--live", &addr, "--duration", "20s"],
    );
    assert!(
        g.wait_for_log("live view on", Duration::from_secs(30)),
        "no live view:\n{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(8));
    let (code, _, err) = cli(Path::new(BIN), &["switch", "p", "--name", &g.name]);
    assert_eq!(code, 0, "switch: {err}");
    let status = g.wait(Duration::from_secs(60)).expect("graph timed out");
    assert!(status.success(), "althold up failed:\n{}", g.log());

    // The viewer stopped with the graph: the client's connection closed, and it reports.
    let start = Instant::now();
    let out = watcher.wait_with_output().expect("client");
    assert!(start.elapsed() < Duration::from_secs(30));
    assert!(
        out.status.success(),
        "client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("client summary JSON");
    let _ = staller.wait_with_output();

    // Every recorded channel is advertised, with the views; no client may publish.
    let advertised: Vec<&str> = summary["topics"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|t| t.as_str())
        .collect();
    let mut expected: Vec<String> =
        althold_recorder::mcap_io::channels_of(0, 1, althold_wire::graph::Optional::default())
            .into_iter()
            .map(|(topic, _)| topic)
            .collect();
    expected.extend(["view/0/loop".into(), "view/0/link".into()]);
    for t in &expected {
        assert!(
            advertised.contains(&t.as_str()),
            "{t} not advertised: {advertised:?}"
        );
    }
    assert_eq!(summary["capabilities"], serde_json::json!([]));

    let report = g.report_json(Path::new(BIN), &[]);
    let published = report["plant_samples_published"].as_u64().unwrap();
    assert!(published > 250, "a 20 s run has ~307 samples: {published}");
    let meas = &summary["result"]["drone/0/measurement"];
    assert_eq!(meas["invalid"], 0, "{meas}");
    let mut seqs: Vec<u64> = meas["seqs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_u64().unwrap())
        .collect();
    seqs.sort_unstable();
    seqs.dedup();
    eprintln!(
        "the client received {} of {published} samples live",
        seqs.len()
    );
    assert!(
        seqs.len() as f64 >= 0.95 * published as f64,
        "the client received {} of {published} samples live",
        seqs.len()
    );
    let view = &summary["result"]["view/0/loop"];
    assert_eq!(view["invalid"], 0, "{view}");
    assert!(view["messages"].as_u64().unwrap() as f64 >= 0.9 * published as f64);
    // The switch appeared as it happened.
    let events = &summary["result"]["gnc/0/event"];
    assert_eq!(events["invalid"], 0);
    assert!(
        events["messages"].as_u64().unwrap() >= 1,
        "no event: {events}"
    );
    let log = g.log();
    assert!(log.contains("[viewer"), "{log}");
}

/// Issue 32: the self-tuning GMVSS's estimate is a channel of the live view like any other: a
/// Foxglove client sees it advertised with its schema and receives it as the controller
/// publishes it, every message valid, the last one an estimate that has been updated.
#[cfg(feature = "realtime")]
#[test]
fn a_foxglove_client_receives_the_in_flight_estimate_of_an_adaptive_flight() {
    let _share = share(Share::Flight);
    let (python, port, url) = live_client_setup();
    let watcher = client(&python, &url, &["gnc/0/estimate"], 120, &[])
        .spawn()
        .expect("start the client");
    let adaptive = althold_tests::config_file("[controller.adaptive]\nenabled = true\n");
    let addr = format!("127.0.0.1:{port}");
    let mut g = Graph::start(
        Path::new(BIN),
        "liveest",
        &[
            "--live",
            &addr,
            "--duration",
            "12s",
            "--config",
            adaptive.to_str().unwrap(),
        ],
    );
    let status = g.wait(Duration::from_secs(60)).expect("graph timed out");
    assert!(status.success(), "althold up failed:\n{}", g.log());
    let out = watcher.wait_with_output().expect("client");
    assert!(
        out.status.success(),
        "client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("client summary JSON");
    let estimate = &summary["result"]["gnc/0/estimate"];
    let recorded = althold_recorder::mcap_io::read(&g.run_dir())
        .expect("read the recording")
        .estimates
        .len() as u64;
    let received = estimate["messages"].as_u64().unwrap();
    eprintln!("the client received {received} of {recorded} recorded estimates live");
    assert_eq!(estimate["invalid"], 0, "{estimate}");
    // One per ESTIMATE_EVERY (8) samples: about 23 in 12 s, less the estimator's start.
    assert!(recorded >= 15, "12 s of estimates: {recorded}");
    // The client subscribes once the channel is advertised, just after the viewer starts.
    assert!(
        received as f64 >= 0.9 * recorded as f64,
        "the client received {received} of {recorded} estimates"
    );
    let last = &estimate["last"];
    assert!(last["updates"].as_u64().unwrap() > 0, "{last}");
    assert!(last["k"].as_u64().unwrap() > 100, "{last}");
    assert!(last["b21"].as_f64().is_some_and(f64::is_finite), "{last}");
}

#[test]
fn live_refuses_lockstep_and_a_bad_address() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("livebad");
    let (code, _, err) = cli(
        Path::new(BIN),
        &[
            "up",
            "--name",
            &name,
            "--lockstep",
            "--steps",
            "10",
            "--live",
        ],
    );
    assert_ne!(code, 0);
    assert!(err.contains("real time"), "{err}");
    let (code, _, err) = cli(
        Path::new(BIN),
        &[
            "up",
            "--name",
            &name,
            "--duration",
            "1s",
            "--live",
            "localhost",
        ],
    );
    assert_ne!(code, 0);
    assert!(err.contains("IP address and port"), "{err}");
}

/// A live view that cannot listen (the port is taken) stops the start with the reason, and the
/// graph that did not start leaves nothing in /dev/shm.
#[cfg(feature = "realtime")]
#[test]
fn a_port_in_use_fails_the_start_and_leaves_nothing() {
    let _share = share(Share::Light);
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
    let addr = taken.local_addr().unwrap().to_string();
    let name = althold_tests::unique_name("livebusy");
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("livebusy"));
    let run = dir.join("run");
    let (code, _, err) = cli(
        Path::new(BIN),
        &[
            "up",
            "--name",
            &name,
            "--duration",
            "5s",
            "--record",
            run.to_str().unwrap(),
            "--live",
            &addr,
        ],
    );
    assert_ne!(code, 0, "{err}");
    assert!(err.contains("cannot listen on"), "{err}");
    assert!(err.contains("viewer"), "{err}");
    let left = althold_tests::shm_leftovers(&name);
    assert!(left.is_empty(), "left behind: {left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
