//! The CLI as a user meets it: the default config, the design, and clear errors for bad input.

use althold_tests::{Share, share};
use std::path::Path;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn run(args: &[&str]) -> (i32, String, String) {
    althold_tests::cli(Path::new(BIN), args)
}

#[test]
fn design_json_matches_the_paper() {
    let _share = share(Share::Light);
    let (code, out, err) = run(&["design", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let l: Vec<f64> = serde_json::from_value(v["L"].clone()).unwrap();
    let f: Vec<f64> = serde_json::from_value(v["F"].clone()).unwrap();
    let r: Vec<f64> = serde_json::from_value(v["R"].clone()).unwrap();
    for (got, want) in l.iter().zip([0.6230, 0.0031, 0.0]) {
        assert!((got - want).abs() < 0.001, "L = {l:?}");
    }
    for (got, want) in f.iter().zip([0.6963, 0.0030, 0.0]) {
        assert!((got - want).abs() < 0.003, "F = {f:?}");
    }
    assert_eq!((l.len(), f.len(), r.len()), (3, 3, 25));
    assert_eq!(v["Ny"], 25);
    assert_eq!(v["lambda"], 5.0);
    assert_eq!(v["closed_loop"]["settled"], true);
}

#[test]
fn printed_default_config_is_a_valid_config() {
    let _share = share(Share::Light);
    let (code, out, _) = run(&["config"]);
    assert_eq!(code, 0);
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("cfg"));
    let path = dir.join("althold.toml");
    std::fs::write(&path, out).unwrap();
    let (code, out, err) = run(&["design", "--config", path.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("settled on the reference"), "{out}");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn bad_input_gives_a_clear_error_and_starts_nothing() {
    let _share = share(Share::Light);
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("bad"));
    let cases = [
        ("[graph]\nseed = 1\nsede = 2\n", "sede"),
        ("[controller.gmvss]\nny = 0\n", "ny"),
        ("[controller.gmvss]\nlambda = -1.0\n", "lambda"),
        ("[controller]\nkind = \"pid\"\n", "pid"),
        ("[model]\nb = [1.0]\n", "model.b"),
        ("[link]\nuplink = \"delay fast\"\n", "fast"),
        ("[link]\ndownlink = \"loss random 130%\"\n", "130%"),
        (
            "[controller.gmvss]\nriccati_max_iter = 2\n",
            "did not converge",
        ),
        ("[model]\nts_s = 0.0\n", "ts_s"),
        ("[model]\nsigma2_v = -1.0\n", "variances"),
        ("[model]\ngamma = [[0.1], [0.2]]\n", "gamma"),
        ("[supervision]\nrestart = \"sometimes\"\n", "sometimes"),
        (
            "[supervision]\nbackoff_ms = 5000\nmax_backoff_ms = 100\n",
            "backoff_ms",
        ),
        ("schedule = [{ at = 10, action = \"jump=1\" }]\n", "jump"),
        ("schedule = [{ at = 10, action = \"ref=99\" }]\n", "outside"),
        ("[graph]\nname = \"has space\"\n", "graph name"),
        ("[graph]\nconnect_timeout_s = 0.0\n", "connect_timeout_s"),
        (
            "[controller]\nreference_min_m = 2.0\nreference_max_m = 1.0\n",
            "reference_min_m",
        ),
        ("[controller.openloop]\nu1 = 5.0\n", "u1"),
        ("[controller.p]\nbumpless_tau_s = -1.0\n", "bumpless_tau_s"),
        ("[drone]\nat_port = 70000\n", "at_port"),
        ("[plant]\nnoise = \"yes\"\n", "noise"),
        (
            "[link]\ndownlink = \"delay 10ms reorder 10% gap 0\"\n",
            "gap",
        ),
        ("[graph\nseed = 1\n", "line 1"),
        ("[supervision]\npolicy = { pilot = \"always\" }\n", "pilot"),
    ];
    assert!(cases.len() >= 20, "{} malformed configs", cases.len());
    for (i, (text, needle)) in cases.iter().enumerate() {
        let path = dir.join(format!("bad{i}.toml"));
        std::fs::write(&path, text).unwrap();
        let run_dir = dir.join(format!("run{i}"));
        let (code, _, err) = run(&[
            "up",
            "--lockstep",
            "--steps",
            "10",
            "--config",
            path.to_str().unwrap(),
            "--record",
            run_dir.to_str().unwrap(),
        ]);
        assert_eq!(code, 2, "{text}: {err}");
        assert!(
            err.contains(needle),
            "{text}: error should name {needle:?}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        assert!(!run_dir.exists(), "nothing may start on a bad config");
    }
    // Errors name the file and the line.
    let (_, _, err) = run(&[
        "design",
        "--config",
        dir.join("bad0.toml").to_str().unwrap(),
    ]);
    assert!(err.contains("bad0.toml") && err.contains("line 3"), "{err}");

    for (args, needle) in [
        (vec!["up", "--steps", "0", "--lockstep"], "at least 1"),
        (vec!["up", "--lockstep"], "--steps"),
        (vec!["up", "--duration", "soon"], "duration"),
        (vec!["up", "--controller", "pid"], "pid"),
        (vec!["up", "--name", "bad/name"], "graph name"),
        (
            vec!["up", "--drone", "127.0.0.1", "--lockstep", "--steps", "5"],
            "real time",
        ),
        (vec!["up", "--at-port", "5556"], "--drone"),
        (
            vec!["drone", "takeoff", "--name", "nonexistentgraph"],
            "no graph named",
        ),
        (vec!["up", "--uplink", "delay -5ms"], "-5ms"),
        (vec!["up", "--downlink", "loss random 101%"], "101%"),
        (vec!["up", "--uplink", "jitter 5ms"], "jitter"),
        (vec!["up", "--uplink", "delay 61s"], "61s"),
        (
            vec!["link", "show", "--name", "nonexistentgraph"],
            "no graph named",
        ),
        (vec!["report", "/nonexistent/run"], "no run at"),
    ] {
        let (code, _, err) = run(&args);
        assert_ne!(code, 0, "{args:?}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn refuses_to_overwrite_a_recording() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("ow");
    let dir = althold_tests::temp_dir(&name);
    let run_dir = dir.join("run");
    let args = [
        "up",
        "--lockstep",
        "--steps",
        "5",
        "--name",
        &name,
        "--record",
        run_dir.to_str().unwrap(),
    ];
    let (code, _, err) = run(&args);
    assert_eq!(code, 0, "{err}");
    let before = std::fs::read(run_dir.join("recording.mcap")).unwrap();
    let (code, _, err) = run(&args);
    assert_eq!(code, 2);
    assert!(err.contains("already holds a run"), "{err}");
    assert_eq!(
        std::fs::read(run_dir.join("recording.mcap")).unwrap(),
        before
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn emulator_help_names_its_ports() {
    let _share = share(Share::Light);
    let (code, out, _) = run(&["emulate-drone", "--help"]);
    assert_eq!(code, 0);
    assert!(
        out.contains("--at-port") && out.contains("--navdata-port") && out.contains("--video-port"),
        "{out}"
    );
}

/// `bench link` runs both phases on the real graph and reports figures (values are not asserted:
/// timing belongs to benchmarks, not tests).
#[cfg(feature = "realtime")]
#[test]
fn bench_link_reports_both_phases() {
    // Heavy: a benchmark's load; its figures are not asserted, so it may share the machine.
    let _share = share(Share::Heavy);
    althold_tests::build_bench(std::path::Path::new(BIN));
    let name = althold_tests::unique_name("bench");
    let (code, out, err) = run(&[
        "bench",
        "link",
        "--duration",
        "1s",
        "--spec",
        "delay 100ms",
        "--name",
        &name,
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["delayed"]["spec_delay_ms"], 100.0);
    assert!(
        v["baseline"]["samples"].as_u64().unwrap() > 5
            && v["delayed"]["samples"].as_u64().unwrap() > 5,
        "{v}"
    );
    assert!(althold_tests::shm_leftovers(&name).is_empty());
}

/// `bench lockstep` measures the ring, the graph (default, event-driven, pinned on a machine of
/// two CPUs or more) and the models in one process, and leaves nothing behind (figures are not
/// asserted: timing belongs to benchmarks).
#[test]
fn bench_lockstep_reports_every_configuration() {
    // Heavy: a benchmark's load; its figures are not asserted, so it may share the machine.
    let _share = share(Share::Heavy);
    // `althold-bench` and its ring, the benchmark worker: binaries of their own next to althold.
    althold_tests::build_bench(std::path::Path::new(BIN));
    let name = althold_tests::unique_name("bls");
    let (code, out, err) = run(&[
        "bench", "lockstep", "--steps", "300", "--name", &name, "--json",
    ]);
    assert_eq!(code, 0, "{}", althold_tests::why_first(&err));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for key in [
        "ring_laps_per_s",
        "graph_steps_per_s",
        "event_driven_steps_per_s",
        "in_process_steps_per_s",
    ] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key}: {v}");
    }
    let cpus = althold_runtime::rt::allowed_cpus();
    if cpus.len() >= 2 {
        assert_eq!(v["pinned_cpus"], serde_json::json!([cpus[0]]), "{v}");
        assert!(
            v["pinned_steps_per_s"].as_f64().is_some_and(|x| x > 0.0),
            "{v}"
        );
    }
    for graph in [
        name.clone(),
        format!("{name}-ring"),
        format!("{name}-event"),
        format!("{name}-pinned"),
    ] {
        assert!(
            althold_tests::shm_leftovers(&graph).is_empty(),
            "{graph}: {:?}",
            althold_tests::shm_leftovers(&graph)
        );
    }
}

/// `bench recorder` runs the recorder process against a load generator and accounts for every
/// sample (drops are reported, not asserted: timing belongs to benchmarks).
#[cfg(feature = "realtime")]
#[test]
fn bench_recorder_accounts_for_every_sample() {
    // Heavy: a benchmark's load; its figures are not asserted, so it may share the machine.
    let _share = share(Share::Heavy);
    // `althold-bench` and its load generator, the benchmark worker: binaries of their own.
    althold_tests::build_bench(std::path::Path::new(BIN));
    let name = althold_tests::unique_name("brec");
    let (code, out, err) = run(&[
        "bench",
        "recorder",
        "--rate",
        "500",
        "--duration",
        "1s",
        "--name",
        &name,
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let (p, r, d) = (
        v["published"].as_u64().unwrap(),
        v["recorded"].as_u64().unwrap(),
        v["dropped"].as_u64().unwrap(),
    );
    assert_eq!(p, r + d);
    assert_eq!(p, 500 * 8, "500 samples on each of 8 channels");
    assert!(v["recorder_cpu_pct"].as_f64().unwrap() >= 0.0);
    assert!(
        althold_tests::shm_leftovers(&name).is_empty(),
        "{:?}",
        althold_tests::shm_leftovers(&name)
    );
}

/// Issue 29, defect 8: `--version`, a recording's metadata and `report` name the same commit,
/// the checkout's.
#[test]
fn every_product_names_the_commit_it_was_built_from() {
    let _share = share(Share::Light);
    let Some(head) = althold_tests::git_head() else {
        println!("skipped: not a git checkout");
        return;
    };
    let (code, out, _) = run(&["--version"]);
    assert_eq!(code, 0);
    assert!(out.contains(&head), "{out}");
    let g = althold_tests::Graph::run_to_end(
        std::path::Path::new(BIN),
        &althold_tests::unique_name("ver"),
        &["--lockstep", "--steps", "20"],
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    assert_eq!(rec.meta.get("git_commit"), Some(&head));
    let (code, out, _) = run(&["report", g.run_dir().to_str().unwrap()]);
    assert_eq!(code, 0);
    assert!(out.contains(&format!("commit {head}")), "{out}");
}

/// The README's picture of the graph is `althold graph --mermaid --loop`, as the binary prints it
/// now: a service renamed or rewired in the graph table fails here until the README follows.
#[test]
fn the_readme_picture_is_the_graph_command_output() {
    let _share = share(Share::Light);
    let (code, out, err) = run(&["graph", "--mermaid", "--loop"]);
    assert_eq!(code, 0, "{err}");
    althold_tests::assert_doc_block_is(
        "README.md",
        "mermaid",
        &out,
        "althold graph --mermaid --loop",
    );
    // The full pictures and their errors.
    for kind in ["--mermaid", "--dot"] {
        let (code, out, err) = run(&["graph", kind]);
        assert_eq!(code, 0, "{err}");
        assert!(out.contains("gnc/{id}/control"), "{kind}: {out}");
    }
    let (code, _, err) = run(&["graph", "--loop"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--mermaid or --dot"), "{err}");
    let (code, _, _) = run(&["graph", "--mermaid", "--json"]);
    assert_eq!(code, 2);
}
