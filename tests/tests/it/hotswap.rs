//! Hot-swap, retune and reference changes through the real processes and the control plane.

use althold_tests::{Graph, shm_leftovers, std_dev};
use althold_tests::{Share, share};
use std::path::Path;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn cli(args: &[&str]) -> (i32, String, String) {
    althold_tests::cli(Path::new(BIN), args)
}

/// Acceptance 1: 3000 lockstep steps, switches at 1500 (to P) and 2200 (back to GMVSS).
#[test]
fn scheduled_switches_are_bumpless_and_split_the_report() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let mut g = Graph::start(
        Path::new(BIN),
        "hs",
        &[
            "--lockstep",
            "--steps",
            "3000",
            "--seed",
            "4",
            "--at",
            "1500:switch=p",
            "--at",
            "2200:switch=gmvss",
        ],
    );
    let status = g.wait(Duration::from_secs(120)).expect("run timed out");
    assert!(status.success(), "{}", g.log());
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    assert_eq!(rec.events.len(), 2, "both switches recorded as events");
    let mut cmds: Vec<_> = rec.gnc_commands.iter().map(|(_, c)| *c).collect();
    cmds.sort_by_key(|c| c.seq);
    let u: Vec<f64> = cmds.iter().map(|c| c.u).collect();
    for k in [1500usize, 2200] {
        assert_ne!(
            cmds[k].controller,
            cmds[k - 1].controller,
            "switch exactly at {k}"
        );
        let du: Vec<f64> = (k - 100..k).map(|j| u[j] - u[j - 1]).collect();
        let (jump, bound) = ((u[k] - u[k - 1]).abs(), 3.0 * std_dev(&du));
        println!("switch at {k}: |du| = {jump:.5}, 3 sigma of the outgoing du = {bound:.5}");
        assert!(jump <= bound, "bump at {k}: {jump} > {bound}");
    }
    // One command per sample, none twice, none missing.
    assert!(cmds.iter().enumerate().all(|(i, c)| c.seq == i as u64));

    let r = g.report_json(Path::new(BIN), &["--skip", "500"]);
    let segs = r["segments"].as_array().unwrap();
    let names: Vec<_> = segs
        .iter()
        .map(|s| s["controller"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["gmvss", "p", "gmvss"], "{r}");
    assert_eq!(
        (segs[1]["from_k"].as_u64(), segs[2]["from_k"].as_u64()),
        (Some(1500), Some(2200))
    );
    assert!(segs[1]["var_du"].as_f64().unwrap() > 10.0 * segs[0]["var_du"].as_f64().unwrap());
    let (_, text, _) = cli(&["report", g.run_dir().to_str().unwrap(), "--skip", "500"]);
    assert!(
        text.contains("switch gmvss -> p") && text.contains("switch p -> gmvss"),
        "{text}"
    );
}

fn status(name: &str) -> serde_json::Value {
    let (code, out, err) = cli(&["status", "--name", name, "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

/// Acceptance 2: the control plane on a running real-time graph, with answers.
#[cfg(feature = "realtime")]
#[test]
fn control_plane_switches_tunes_and_refuses_with_reasons() {
    let _share = share(Share::Flight);
    let g = Graph::start(Path::new(BIN), "cp", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_millis(500));
    let name = g.name.as_str();

    let s = status(name);
    assert_eq!(s["controller"], "gmvss");
    let roles: Vec<_> = s["processes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["role"].as_str().unwrap().to_string())
        .collect();
    for role in ["plant", "link", "controller", "recorder"] {
        assert!(roles.iter().any(|r| r == role), "{role} missing in {s}");
    }
    assert!(
        s["processes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["healthy"] == true && p["pid"].as_u64().unwrap() > 0),
        "{s}"
    );

    let t0 = Instant::now();
    let (code, out, err) = cli(&["switch", "p", "--name", name]);
    println!(
        "althold switch p answered in {:?} (sample period 65 ms, includes process start)",
        t0.elapsed()
    );
    assert_eq!(code, 0, "{err}");
    assert!(out.starts_with("ok: switching to p"), "{out}");
    std::thread::sleep(Duration::from_millis(200));
    let s = status(name);
    assert_eq!(
        (s["controller"].as_str(), s["switches"].as_u64()),
        (Some("p"), Some(1)),
        "{s}"
    );

    // Refusals: a clear reason, and nothing changes.
    for (args, reason) in [
        (vec!["tune", "--ny", "0"], "Ny must be >= 1"),
        (vec!["tune", "--lambda", "-1"], "must be >= 0"),
        (vec!["ref", "10"], "outside the limits"),
        (vec!["switch", "pid"], "unknown controller"),
        (vec!["switch", "openloop"], "unknown controller"),
    ] {
        let mut full = args.clone();
        full.extend(["--name", name]);
        let (code, _, err) = cli(&full);
        assert_ne!(code, 0, "{args:?} must be refused");
        assert!(err.contains(reason), "{args:?}: {err}");
    }
    std::thread::sleep(Duration::from_millis(200));
    let s = status(name);
    assert_eq!(s["controller"], "p");
    assert_eq!(
        (s["switches"].as_u64(), s["retunes"].as_u64()),
        (Some(1), Some(0))
    );
    assert_eq!(
        (
            s["ny"].as_u64(),
            s["lambda"].as_f64(),
            s["reference_m"].as_f64()
        ),
        (Some(25), Some(5.0), Some(1.0))
    );

    let (code, out, err) = cli(&["tune", "--ny", "30", "--lambda", "10", "--name", name]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("retuned to Ny = 30"), "{out}");
    let (code, _, err) = cli(&["ref", "1.5", "--name", name]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = cli(&["switch", "gmvss", "--name", name]);
    assert_eq!(code, 0, "{err}");
    std::thread::sleep(Duration::from_millis(300));
    let s = status(name);
    assert_eq!(s["controller"], "gmvss");
    assert_eq!(
        (
            s["ny"].as_u64(),
            s["lambda"].as_f64(),
            s["reference_m"].as_f64()
        ),
        (Some(30), Some(10.0), Some(1.5)),
        "{s}"
    );
    assert_eq!(
        (s["switches"].as_u64(), s["retunes"].as_u64()),
        (Some(2), Some(1))
    );

    let mut g = g;
    g.signal(althold_runtime::sys::Signal::INT);
    assert!(
        g.wait(Duration::from_secs(15)).expect("stop").success(),
        "{}",
        g.log()
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let kinds: Vec<u32> = rec.events.iter().map(|(_, e)| e.kind).collect();
    assert_eq!(
        kinds.len(),
        4,
        "switch, retune, reference, switch: {kinds:?}"
    );
    assert!(shm_leftovers(&g.name).is_empty());
}

#[test]
fn control_commands_without_a_graph_say_so() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("none");
    for args in [
        vec!["switch", "p"],
        vec!["status"],
        vec!["ref", "1.0"],
        vec!["tune", "--ny", "30"],
    ] {
        let mut full = args.clone();
        full.extend(["--name", name.as_str()]);
        let (code, _, err) = cli(&full);
        assert_ne!(code, 0);
        assert!(err.contains("no graph named"), "{args:?}: {err}");
    }
    assert!(
        shm_leftovers(&name).is_empty(),
        "a client must not create a graph's resources"
    );
}
