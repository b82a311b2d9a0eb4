//! Issue 13: a role added by its line in the graph table and its implementation — the example
//! observer (`up --with observer`) — is started, supervised and stopped like the others, sees
//! every sample, and, since it only reads, leaves the recording bit for bit the same.

use althold_tests::Graph;
use althold_tests::{Share, share};
use std::path::Path;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

#[test]
fn the_observer_node_joins_from_its_table_row_and_changes_nothing() {
    let _share = share(Share::Light);
    althold_tests::build_node_bin(Path::new(BIN), "althold-observer");
    let name = althold_tests::unique_name("obs");
    let args = ["--lockstep", "--steps", "500", "--seed", "3"];
    let plain = Graph::run_to_end(Path::new(BIN), &name, &args);
    let mut with = args.to_vec();
    with.extend(["--with", "observer"]);
    let observed = Graph::run_to_end(Path::new(BIN), &name, &with);
    let log = observed.log();
    assert!(
        log.contains("[observer"),
        "the observer did not run:\n{log}"
    );
    assert!(
        log.contains("observer: 500 samples"),
        "the observer did not see every sample:\n{log}"
    );
    let bytes = |g: &Graph| std::fs::read(g.run_dir().join("recording.mcap")).unwrap();
    assert!(
        bytes(&plain) == bytes(&observed),
        "the observer changed the recording"
    );

    // The wire spec names it where the table does.
    let spec = althold_tests::run(Path::new(BIN), &["graph", "--json", "--name", &name]);
    let spec: serde_json::Value = serde_json::from_slice(&spec.stdout).unwrap();
    let meas = spec["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["template"] == "drone/{id}/measurement")
        .unwrap();
    assert!(
        meas["subscribers"]
            .as_array()
            .unwrap()
            .contains(&"observer".into())
    );

    // Only optional nodes can be asked for.
    for bad in ["plant", "nope"] {
        let out = althold_tests::run(
            Path::new(BIN),
            &[
                "up",
                "--name",
                &name,
                "--lockstep",
                "--steps",
                "10",
                "--with",
                bad,
            ],
        );
        assert_eq!(out.status.code(), Some(2), "--with {bad}: {out:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("not an optional node"), "{err}");
    }
}
