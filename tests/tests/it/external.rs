//! External controllers (`[[node]]`, `up --node`): the Rust SDK example and the Python one in the
//! loop, switched in and out without a bump, supervised, and refused when they misbehave.

use althold_recorder::mcap_io::Recording;
use althold_tests::{Graph, shm_leftovers};
use althold_tests::{Share, share};
use std::path::{Path, PathBuf};
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn cli(args: &[&str]) -> (i32, String, String) {
    althold_tests::cli(Path::new(BIN), args)
}

fn rust_pd() -> PathBuf {
    althold_tests::build_example(Path::new(BIN), "althold-node", "pd_controller")
}

use crate::python_iceoryx2 as python;

fn python_pd(extra: &str) -> String {
    let script = althold_tests::repo_root().join("examples/python/pd_controller.py");
    format!("pd={} {} {extra}", python().display(), script.display())
}

/// Writes a Python node `name` whose controller class has `step` = `body` (indented for a
/// method) into a fresh folder; returns the script's path.
fn python_node_script(name: &str, body: &str) -> PathBuf {
    let dir = althold_tests::temp_dir(&althold_tests::unique_name(name));
    let script = dir.join(format!("{name}.py"));
    let module_dir = althold_tests::repo_root().join("examples/python");
    std::fs::write(
        &script,
        format!(
            "import os, sys\nsys.path.insert(0, {:?})\nimport althold_node\n\n\
             class Node:\n    def step(self, y, y_r):\n{body}\n\n\
             althold_node.run_controller({name:?}, Node())\n",
            module_dir.display().to_string()
        ),
    )
    .unwrap();
    script
}

fn std_dev(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// The commands in sample order, checking that every delivered measurement got exactly one.
fn one_command_per_measurement(rec: &Recording) -> Vec<althold_wire::sample::Command> {
    let mut cmds: Vec<_> = rec.gnc_commands.iter().map(|(_, c)| *c).collect();
    cmds.sort_by_key(|c| c.seq);
    let mut meas: Vec<u64> = rec.gnc_measurements.iter().map(|(_, m)| m.seq).collect();
    meas.sort_unstable();
    meas.dedup();
    let seqs: Vec<u64> = cmds.iter().map(|c| c.seq).collect();
    assert_eq!(seqs, meas, "exactly one command per delivered measurement");
    cmds
}

/// Lockstep, 3000 samples, `ext:pd` from 1500 to 2200: three segments, no bump at either
/// switch, and the same seed twice gives the same bytes.
fn lockstep_switches(tag: &str, node: &str) {
    let name = althold_tests::unique_name(tag);
    let args = [
        "--lockstep",
        "--steps",
        "3000",
        "--seed",
        "7",
        "--node",
        node,
        "--at",
        "1500:switch=ext:pd",
        "--at",
        "2200:switch=gmvss",
    ];
    let mut bytes = Vec::new();
    // Each run's recording, kept apart from its graph's folder (removed with the graph) so that
    // a difference can be shown.
    let kept = althold_tests::temp_dir(&althold_tests::unique_name("kept"));
    for run in 0..2 {
        let mut g = Graph::start_named(Path::new(BIN), &name, &args);
        let status = g.wait(Duration::from_secs(240)).expect("run timed out");
        assert!(status.success(), "{}", g.log());
        bytes.push(std::fs::read(g.run_dir().join("recording.mcap")).unwrap());
        let copy = kept.join(format!("run{run}"));
        std::fs::create_dir_all(&copy).unwrap();
        std::fs::write(copy.join("recording.mcap"), &bytes[run]).unwrap();
        if run == 1 {
            continue;
        }
        let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
        let cmds = one_command_per_measurement(&rec);
        assert!(cmds.iter().enumerate().all(|(i, c)| c.seq == i as u64));
        let u: Vec<f64> = cmds.iter().map(|c| c.u).collect();
        for k in [1500usize, 2200] {
            assert_ne!(cmds[k].controller, cmds[k - 1].controller, "switch at {k}");
            let du: Vec<f64> = (k - 300..k).map(|j| u[j] - u[j - 1]).collect();
            let (jump, bound) = ((u[k] - u[k - 1]).abs(), 3.0 * std_dev(&du));
            println!(
                "{tag}: switch at {k}: |du| = {jump:.5}, 3 sigma of the outgoing du = {bound:.5}"
            );
            assert!(jump <= bound, "bump at {k}: {jump} > {bound}");
        }
        let r = g.report_json(Path::new(BIN), &[]);
        let names: Vec<_> = r["segments"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["controller"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["gmvss", "ext:pd", "gmvss"], "{r}");
        let ext = &r["externals"][0];
        assert_eq!(ext["controller"], "ext:pd");
        assert_eq!(ext["active_samples"], 700, "{ext}");
        assert_eq!(ext["fallback_samples"], 0, "lockstep waits: {ext}");
        assert!(shm_leftovers(&g.name).is_empty());
    }
    let why = (bytes[0] != bytes[1])
        .then(|| althold_tests::first_difference(&kept.join("run0"), &kept.join("run1")));
    let _ = std::fs::remove_dir_all(&kept);
    assert!(
        why.is_none(),
        "{tag}: the same seed twice must give the same recording: {}",
        why.unwrap_or_default()
    );
}

#[test]
fn the_rust_example_switches_in_and_out_bumplessly_in_lockstep() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let node = format!("pd={}", rust_pd().display());
    lockstep_switches("extrs", &node);
}

#[cfg(feature = "realtime")]
#[test]
fn the_python_example_switches_in_and_out_bumplessly_in_lockstep() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    lockstep_switches("extpy", &python_pd(""));
}

fn status(name: &str) -> serde_json::Value {
    let (code, out, err) = cli(&["status", "--name", name, "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

/// A real-time graph with external controller `node`, settled at its 1 m hover (the first step
/// from 0 m settles in about 9 s).
fn settled_graph(tag: &str, node: &str) -> Graph {
    let g = Graph::start(Path::new(BIN), tag, &["--node", node]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(60)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(12));
    g
}

fn node_pid(s: &serde_json::Value, node: &str) -> Option<u64> {
    s["processes"]
        .as_array()?
        .iter()
        .find(|p| p["node"] == node)
        .and_then(|p| p["pid"].as_u64())
}

/// Real time: kill the active external controller with SIGKILL at a settled hover. Every sample
/// still gets one command, the fallback takes over within a period, the loop stays in band, the
/// supervisor restarts the node and it can be switched in again.
#[cfg(feature = "realtime")]
#[test]
fn sigkill_of_the_active_external_controller_falls_back_within_a_period() {
    let _share = share(Share::Flight);
    let mut g = settled_graph("extkill", &format!("pd={}", rust_pd().display()));
    let name = g.name.clone();

    let (code, _, err) = cli(&["switch", "ext:nosuch", "--name", &name]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("known are gmvss, p, ext:pd"), "{err}");
    let s = status(&name);
    assert_eq!(
        (s["controller"].as_str(), s["switches"].as_u64()),
        (Some("gmvss"), Some(0))
    );

    let (code, out, err) = cli(&["switch", "ext:pd", "--name", &name]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("switching to ext:pd"), "{out}");
    std::thread::sleep(Duration::from_secs(3));
    let s = status(&name);
    assert_eq!(s["controller"], "ext:pd", "{s}");
    let pid = node_pid(&s, "pd").expect("status lists the node");
    assert!(
        althold_runtime::sys::signal(pid as u32, althold_runtime::sys::Signal::KILL)
            .expect("signal"),
        "the process was already gone"
    );
    std::thread::sleep(Duration::from_secs(3));
    let s = status(&name);
    assert_eq!(s["controller"], "gmvss", "{s}");
    assert!(
        s["last_fallback"]
            .as_str()
            .is_some_and(|w| w.contains("ext:pd died")),
        "{s}"
    );
    let restarted = s["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["node"] == "pd")
        .expect("the restarted node is listed");
    assert_eq!(restarted["restarts"], 1, "{s}");
    assert_ne!(restarted["pid"].as_u64(), Some(pid));
    let (code, _, err) = cli(&["switch", "ext:pd", "--name", &name]);
    assert_eq!(code, 0, "the restarted node switches in again: {err}");
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(status(&name)["controller"], "ext:pd");

    g.signal(althold_runtime::sys::Signal::INT);
    assert!(
        g.wait(Duration::from_secs(20)).expect("stop").success(),
        "{}",
        g.log()
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    one_command_per_measurement(&rec);
    use althold_wire::graph::Role;
    use althold_wire::sample::{event_kind, supervision_kind};
    let first_k = |kind| {
        rec.events
            .iter()
            .find(|(_, e)| e.kind == kind)
            .map(|(_, e)| e.k)
    };
    let switch_in = first_k(event_kind::SWITCH).expect("the switch is recorded");
    let fallback = first_k(event_kind::FALLBACK).expect("the fallback is recorded");
    let died = rec
        .supervision
        .iter()
        .find(|(_, e)| e.kind == supervision_kind::DIED && e.role == Role::External as u32)
        .map(|(_, e)| e.time_ns)
        .expect("the death is recorded");
    assert!(
        rec.supervision
            .iter()
            .any(|(_, e)| e.kind == supervision_kind::RESTARTED && e.role == Role::External as u32)
    );
    // The first sample the fallback answered arrived within one period of the death (the
    // launcher notices a death within 10 ms, so `died` is at or after it).
    let arrived = rec
        .gnc_measurements
        .iter()
        .find(|(_, m)| m.seq == fallback)
        .map(|(t, _)| *t)
        .expect("the fallback's first sample");
    let ts_ns = 65_000_000;
    println!(
        "fallback at k = {fallback}: its measurement arrived {:.1} ms after the death was seen",
        (arrived as f64 - died as f64) / 1e6
    );
    assert!(arrived <= died + ts_ns, "the fallback took over late");
    // The band is the drone's (true altitude): the sensor's own noise (sigma 0.04 m) alone
    // passes 0.2 m in a 5-sigma sample, whoever controls.
    let worst = |f: fn(&althold_wire::sample::Measurement) -> f64| {
        rec.drone_measurements
            .iter()
            .filter(|(_, m)| m.seq >= switch_in)
            .map(|(_, m)| (m.seq, (f(m) - 1.0).abs()))
            .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a })
    };
    let (k_true, true_worst) = worst(|m| m.y_true_m);
    let (k_meas, meas_worst) = worst(|m| m.y_m);
    println!(
        "from the switch-in (k = {switch_in}, fallback at {fallback}) on: worst |x1 - y_r| {true_worst:.3} m at k = {k_true}, worst measured |y - y_r| {meas_worst:.3} m at k = {k_meas}"
    );
    assert!(
        true_worst <= 0.2,
        "the drone left the band: {true_worst} m at k = {k_true}"
    );
    assert!(shm_leftovers(&g.name).is_empty());
}

/// Real time: a Python controller that sleeps 100 ms per sample misses every deadline; the
/// fallback answers each miss and takes over after `max_misses`; the loop stays in band.
#[cfg(feature = "realtime")]
#[test]
fn a_slow_python_controller_is_answered_for_and_dropped() {
    let _share = share(Share::Flight);
    let mut g = settled_graph("extslow", &python_pd("--sleep-ms 100"));
    let name = g.name.clone();
    let (code, _, err) = cli(&["switch", "ext:pd", "--name", &name]);
    assert_eq!(code, 0, "{err}");
    std::thread::sleep(Duration::from_secs(2));
    let s = status(&name);
    assert_eq!(s["controller"], "gmvss", "{s}");
    assert!(s["external_fallbacks"].as_u64() >= Some(1), "{s}");
    assert!(s["external_misses"].as_u64() >= Some(3), "{s}");
    assert!(
        s["last_fallback"]
            .as_str()
            .is_some_and(|w| w.contains("missed 3 samples in a row")),
        "{s}"
    );
    g.signal(althold_runtime::sys::Signal::INT);
    assert!(
        g.wait(Duration::from_secs(20)).expect("stop").success(),
        "{}",
        g.log()
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let cmds = one_command_per_measurement(&rec);
    let missed = cmds
        .iter()
        .filter(|c| c.flags & althold_wire::sample::command_flags::FALLBACK != 0)
        .count();
    assert_eq!(
        missed, 3,
        "max_misses = 3 fallback answers, then the switch back"
    );
    let settled = rec
        .drone_measurements
        .iter()
        .filter(|(t, _)| *t > rec.drone_measurements[0].0 + 11_000_000_000);
    let worst = settled
        .map(|(_, m)| (m.y_true_m - 1.0).abs())
        .fold(0.0, f64::max);
    println!("worst |x1 - y_r| once settled: {worst:.3} m");
    assert!(worst <= 0.2, "the drone left the band: {worst}");
}

/// A node whose proposals are NaN or out of range: refused or clamped and counted, never
/// applied raw (lockstep, so exactly reproducible).
#[cfg(feature = "realtime")]
#[test]
fn bad_proposals_are_refused_or_clamped() {
    let _share = share(Share::Light);
    let script = python_node_script("bad", "        return float('nan') if y.seq % 2 else 5.0");
    let config = althold_tests::config_file(&format!(
        "[controller.external]\nmax_misses = 100000\n\n[[node]]\nname = \"bad\"\nrun = [{:?}, {:?}]\n",
        python().display().to_string(),
        script.display().to_string()
    ));
    let mut g = Graph::start(
        Path::new(BIN),
        "extbad",
        &[
            "--config",
            config.to_str().unwrap(),
            "--lockstep",
            "--steps",
            "600",
            "--at",
            "300:switch=ext:bad",
        ],
    );
    let status = g.wait(Duration::from_secs(240)).expect("run timed out");
    assert!(status.success(), "{}", g.log());
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let cmds = one_command_per_measurement(&rec);
    assert!(cmds.iter().all(|c| c.u.is_finite() && c.u.abs() <= 1.0));
    let r = g.report_json(Path::new(BIN), &[]);
    let ext = &r["externals"][0];
    let active = ext["active_samples"].as_u64().unwrap();
    assert!(active >= 290, "{ext}");
    assert_eq!(
        ext["fallback_samples"].as_u64().unwrap() + ext["clamped"].as_u64().unwrap(),
        active,
        "every sample refused (NaN) or clamped (5.0): {ext}"
    );
    assert!(ext["not_finite"].as_u64().unwrap() > 0);
    let (_, text, _) = cli(&["report", g.run_dir().to_str().unwrap()]);
    assert!(text.contains("ext:bad"), "{text}");
}

/// Lockstep: an external controller that dies stops the run, and the error names it.
#[cfg(feature = "realtime")]
#[test]
fn a_dead_external_controller_stops_a_lockstep_run_naming_it() {
    let _share = share(Share::Light);
    let script = python_node_script(
        "dies",
        "        if y.seq == 200:\n            os._exit(3)\n        return 0.0",
    );
    let node = format!("dies={} {}", python().display(), script.display());
    let mut g = Graph::start(
        Path::new(BIN),
        "extdies",
        &["--lockstep", "--steps", "1000", "--node", &node],
    );
    let status = g.wait(Duration::from_secs(120)).expect("the run must stop");
    assert!(!status.success(), "{}", g.log());
    assert!(
        g.log()
            .contains("the dies process exited unexpectedly (exit status: 3)"),
        "{}",
        g.log()
    );
    assert!(g.children().is_empty(), "orphan processes");
}

/// `bench external` measures the Rust example against the built-in controller (figures are
/// printed, not asserted: timing belongs to benchmarks).
#[cfg(feature = "realtime")]
#[test]
fn bench_external_measures_the_rust_example() {
    // Heavy: a benchmark's load; its figures are not asserted, so it may share the machine.
    let _share = share(Share::Heavy);
    rust_pd();
    althold_tests::build_bench(std::path::Path::new(BIN));
    let name = althold_tests::unique_name("bext");
    let (code, out, err) = cli(&[
        "bench",
        "external",
        "--steps",
        "300",
        "--duration",
        "2s",
        "--name",
        &name,
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["skipped"].as_array().map(Vec::len), Some(0), "{v}");
    let rust = &v["nodes"][0];
    assert_eq!(rust["node"], "rust", "{v}");
    assert!(rust["samples"].as_u64().unwrap() > 10, "{v}");
    assert!(rust["hop_p50_us"].as_f64().is_some_and(|h| h > 0.0), "{v}");
    assert!(v["builtin_steps_per_s"].as_f64().unwrap() > 0.0);
}

/// Issue 29, friction: a node started by hand is named in `status` like a launched one (it was
/// "external"): the controller knows it by its proposals.
#[cfg(feature = "realtime")]
#[test]
fn status_names_a_node_started_by_hand() {
    let _share = share(Share::Light);
    let node = rust_pd();
    let mut g = Graph::start(Path::new(BIN), "exthand", &["--node", "pd"]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(60)),
        "{}",
        g.log()
    );
    let mut child = std::process::Command::new(&node)
        .args(["--name", &g.name, "--node", "pd"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let named = (0..50).any(|_| {
        std::thread::sleep(Duration::from_millis(200));
        node_pid(&status(&g.name), "pd") == Some(u64::from(child.id()))
    });
    let s = status(&g.name);
    let _ = child.kill();
    let _ = child.wait();
    assert!(named, "{s}");
    g.signal(althold_runtime::sys::Signal::INT);
    let _ = g.wait(Duration::from_secs(20));
}
