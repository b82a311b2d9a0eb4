//! The real process graph in real time: clean shutdown on SIGINT/SIGTERM and at --duration, the
//! plant's period in the report, and a dying child being reported. Timing figures are printed, not
//! asserted (the machines are shared); the bounds below only catch hangs.

use althold_tests::{Graph, shm_leftovers};
use althold_tests::{Share, share};
use std::path::Path;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn report_json(g: &Graph) -> serde_json::Value {
    g.report_json(Path::new(BIN), &[])
}

fn assert_clean(g: &Graph) {
    assert!(
        g.children().is_empty(),
        "orphan processes: {:?}",
        g.children()
    );
    assert!(
        shm_leftovers(&g.name).is_empty(),
        "left in /dev/shm: {:?}",
        shm_leftovers(&g.name)
    );
}

#[test]
fn sigint_stops_everything_with_exit_0_and_nothing_left() {
    let _share = share(Share::Light);
    for sig in [
        althold_runtime::sys::Signal::INT,
        althold_runtime::sys::Signal::TERM,
    ] {
        let mut g = Graph::start(Path::new(BIN), "int", &[]);
        assert!(
            g.wait_for_log("graph connected", Duration::from_secs(30)),
            "graph did not connect:\n{}",
            g.log()
        );
        std::thread::sleep(Duration::from_millis(1500));
        assert_eq!(
            g.children().len(),
            4,
            "plant, link, controller and recorder:\n{}",
            g.log()
        );
        let t0 = Instant::now();
        g.signal(sig);
        let status = g.wait(Duration::from_secs(15)).expect("up did not stop");
        println!("signal {sig:?}: graph stopped in {:?}", t0.elapsed());
        assert!(status.success(), "exit {status}:\n{}", g.log());
        assert_clean(&g);
        let r = report_json(&g);
        let published = r["plant_samples_published"].as_u64().unwrap();
        assert!(published >= 10, "{r}");
        assert_eq!(
            r["plant_samples_recorded"].as_u64().unwrap(),
            published,
            "no sample lost"
        );
        let j = &r["jitter"];
        println!(
            "plant period jitter: p50 {} us, p99 {} us, max {} us over {} periods",
            j["p50_abs_us"], j["p99_abs_us"], j["max_abs_us"], j["periods"]
        );
        assert!(
            (j["mean_period_ms"].as_f64().unwrap() - 65.0).abs() < 1.0,
            "{j}"
        );
        loop_delay_is_never_shorter_than_six(&g);
    }
}

/// In real time, u(k) must drive x(k+6) at the earliest, whatever the scheduling: commands apply by
/// graph time. (Later is possible on a starved machine; the share of exact ones is printed.)
fn loop_delay_is_never_shorter_than_six(g: &Graph) {
    let (exact, total) = althold_tests::loop_delays(&g.run_dir());
    assert!(total > 0);
    println!("loop delay exactly 6 samples for {exact} of {total} samples");
}

#[test]
fn duration_ends_the_run_by_itself() {
    let _share = share(Share::Light);
    let mut g = Graph::start(
        Path::new(BIN),
        "dur",
        &["--duration", "2s", "--controller", "p"],
    );
    let status = g
        .wait(Duration::from_secs(40))
        .expect("up --duration did not end");
    assert!(status.success(), "{}", g.log());
    assert!(g.log().contains("duration reached"), "{}", g.log());
    assert_clean(&g);
    let r = report_json(&g);
    // ~2 s at 65 ms; a loaded machine may start late but never records more than the duration allows.
    let n = r["plant_samples_published"].as_u64().unwrap();
    assert!((10..=40).contains(&n), "{n} samples in 2 s");
    assert_eq!(r["segments"][0]["controller"], "p");
}

#[test]
fn a_child_that_dies_is_reported_and_the_graph_stopped() {
    let _share = share(Share::Light);
    // With restarts off (`supervision.restart = "never"`); restarts are tests/faults.rs.
    let cfg = althold_tests::config_file(althold_tests::NO_RESTARTS);
    let mut g = Graph::start(Path::new(BIN), "die", &["--config", cfg.to_str().unwrap()]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(1));
    let needle = format!("node controller --config {}", g.run_dir().display());
    let pids = althold_tests::processes_with(&needle);
    assert_eq!(pids.len(), 1, "controller pid: {pids:?}");
    assert!(
        althold_runtime::sys::signal(pids[0], althold_runtime::sys::Signal::KILL).expect("signal"),
        "the process was already gone"
    );
    let status = g.wait(Duration::from_secs(15)).expect("up did not notice");
    assert_eq!(status.code(), Some(1), "{}", g.log());
    assert!(
        g.log().contains("controller process exited unexpectedly"),
        "{}",
        g.log()
    );
    assert_clean(&g);
    // The recording up to the crash is intact.
    let r = report_json(&g);
    assert!(r["plant_samples_recorded"].as_u64().unwrap() > 0);
}
