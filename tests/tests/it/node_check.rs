//! Issue 34: `althold node check` against the node protocol (docs/node-protocol.md): the two
//! SDK examples and a node written from the document and `graph --json` alone pass every rule;
//! a node that breaks one rule on purpose is failed on that rule, by its number.

use althold_tests::{Share, share};
use std::path::Path;
use std::time::Instant;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

use crate::python_iceoryx2 as python;

fn minimal_node() -> String {
    althold_tests::repo_root()
        .join("tests/nodes/minimal_node.py")
        .display()
        .to_string()
}

/// `althold node check [ARGS] -- COMMAND`: exit code and output.
fn check(args: &[&str], command: &[&str]) -> (i32, String) {
    let mut all: Vec<&str> = vec!["node", "check"];
    all.extend(args);
    all.push("--");
    all.extend(command);
    let started = Instant::now();
    let (code, out, err) = althold_tests::cli(Path::new(BIN), &all);
    eprintln!(
        "node check {command:?}: exit {code} in {:.1} s\n{out}{err}",
        started.elapsed().as_secs_f64()
    );
    (code, format!("{out}{err}"))
}

fn passes_every_rule(command: &[&str]) {
    let (code, out) = check(&[], command);
    assert_eq!(code, 0, "{out}");
    let rules: Vec<&str> = out
        .lines()
        .filter(|l| l.starts_with("PASS") || l.starts_with("FAIL") || l.starts_with("SKIP"))
        .collect();
    // Every rule of the document a controller is checked on, each passed.
    for rule in [
        "S3", "A3", "A1", "A2", "T1", "X2", "H1", "H2", "H3", "X1", "S4", "S5", "T2", "T3",
    ] {
        assert!(
            rules
                .iter()
                .any(|l| l.starts_with(&format!("PASS  {rule} "))),
            "{rule} did not pass:\n{out}"
        );
    }
    assert!(rules.iter().all(|l| l.starts_with("PASS")), "{out}");
    assert!(out.contains("14 rules: 14 PASS, 0 FAIL, 0 SKIP"), "{out}");
}

#[test]
fn the_rust_example_passes_node_check() {
    let _share = share(Share::Flight);
    let pd = althold_tests::build_example(Path::new(BIN), "althold-node", "pd_controller");
    passes_every_rule(&[pd.to_str().unwrap()]);
}

#[test]
fn the_python_example_passes_node_check() {
    let _share = share(Share::Flight);
    let script = althold_tests::repo_root().join("examples/python/pd_controller.py");
    passes_every_rule(&[python().to_str().unwrap(), script.to_str().unwrap()]);
}

/// The acceptance's node: Python, from docs/node-protocol.md and `graph --json` only.
#[test]
fn a_node_written_from_the_protocol_document_passes_node_check() {
    let _share = share(Share::Flight);
    let node = minimal_node();
    assert!(
        !std::fs::read_to_string(&node)
            .unwrap()
            .contains("import althold_node"),
        "the minimal node must not use the SDK"
    );
    passes_every_rule(&[python().to_str().unwrap(), &node]);
}

/// Each deliberately broken node is failed on the rule it breaks, and `node check` exits 1.
fn broken(mode: &str, rule: &str, kind: &str) {
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("nc"));
    // A node that never becomes ready is given 3 s instead of 20.
    let config = dir.join("config.toml");
    std::fs::write(&config, "[graph]\nconnect_timeout_s = 3.0\n").unwrap();
    let (code, out) = check(
        &["--kind", kind, "--config", config.to_str().unwrap()],
        &[python().to_str().unwrap(), &minimal_node(), "--break", mode],
    );
    assert_eq!(code, 1, "{out}");
    assert!(
        out.lines()
            .any(|l| l.starts_with(&format!("FAIL  {rule} "))),
        "--break {mode}: no FAIL of {rule}:\n{out}"
    );
}

#[test]
fn a_node_that_never_says_ready_fails_s3() {
    let _share = share(Share::Light);
    broken("never-ready", "S3", "controller");
}

#[test]
fn a_node_that_takes_the_history_fails_s4() {
    let _share = share(Share::Light);
    broken("history", "S4", "controller");
}

#[test]
fn a_node_that_holds_samples_fails_a3() {
    let _share = share(Share::Light);
    broken("hold", "A3", "controller");
}

#[test]
fn a_node_that_proposes_nan_fails_a2() {
    let _share = share(Share::Light);
    broken("nan", "A2", "controller");
}

#[test]
fn a_node_that_answers_late_fails_t1() {
    let _share = share(Share::Light);
    broken("late", "T1", "controller");
}

#[test]
fn a_node_with_its_pid_in_lockstep_fails_t2() {
    let _share = share(Share::Light);
    broken("pid", "T2", "controller");
}

#[test]
fn a_node_that_exits_on_eintr_fails_x2_as_controller_and_as_observer() {
    let _share = share(Share::Light);
    broken("eintr", "X2", "controller");
    broken("eintr", "X2", "observer");
}

/// `graph --json` carries what a node needs: the protocol's version, Ts and d from the
/// config given, the environment and the states.
#[test]
fn graph_json_carries_the_node_protocol() {
    let _share = share(Share::Light);
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("ncj"));
    let config = dir.join("config.toml");
    std::fs::write(
        &config,
        "[model]\nts_s = 0.05\n[controller.external]\ndeadline_ms = 12.0\n",
    )
    .unwrap();
    let out = althold_tests::run(
        Path::new(BIN),
        &[
            "graph",
            "--json",
            "--name",
            "ncj",
            "--config",
            config.to_str().unwrap(),
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let spec: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let p = &spec["node_protocol"];
    assert_eq!(p["version"], 1, "{p}");
    assert_eq!(p["ts_s"], 0.05, "{p}");
    assert_eq!(p["deadline_ms"], 12.0, "{p}");
    // The default link's 130 + 195 ms at Ts = 50 ms, plus the plant's hold.
    assert_eq!(p["loop_delay_samples"], 1 + 325_u64.div_ceil(50), "{p}");
    assert_eq!(p["states"]["ready"], 1, "{p}");
    assert_eq!(p["heartbeat_period_ms"], 200, "{p}");
    for var in [
        "ALTHOLD_GRAPH",
        "ALTHOLD_NODE",
        "ALTHOLD_DRONE_ID",
        "ALTHOLD_DRONE_INDEX",
        "ALTHOLD_LOCKSTEP",
        "ALTHOLD_CONFIG",
        "ALTHOLD_BIN",
        "ALTHOLD_RESTARTED",
    ] {
        assert!(p["environment"][var].is_string(), "{var}: {p}");
    }
    assert!(
        spec["type_names"]
            .as_str()
            .unwrap()
            .contains("iceoryx2 type names"),
        "{spec}"
    );
    // The document it names exists and numbers every rule node check cites.
    let doc =
        std::fs::read_to_string(althold_tests::repo_root().join(p["document"].as_str().unwrap()))
            .unwrap();
    for rule in [
        "W1", "W2", "S1", "S2", "S3", "S4", "S5", "H1", "H2", "H3", "A1", "A2", "A3", "T1", "T2",
        "T3", "X1", "X2", "X3",
    ] {
        assert!(
            doc.contains(&format!("**{rule}")),
            "{rule} not in the document"
        );
    }
}
