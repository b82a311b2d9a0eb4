//! `up --drones N`: N independent loops in one graph, each drone its own processes, one recorder.

use althold_tests::{Graph, processes_with, shm_leftovers};
use althold_tests::{Share, share};
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

#[cfg(feature = "realtime")]
#[test]
fn three_drones_fly_their_own_loops_and_one_recorder_keeps_them_all() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let mut g = Graph::start(
        std::path::Path::new(BIN),
        "drones",
        &[
            "--drones",
            "3",
            "--duration",
            "3s",
            "--uplink",
            "delay 0ms",
            "--downlink",
            "delay 0ms",
        ],
    );
    let status = g.wait(Duration::from_secs(90)).expect("run timed out");
    let log = g.log();
    assert!(
        status.success(),
        "althold up --drones 3 failed ({status}):\n{log}"
    );
    for j in 0..3 {
        assert!(
            log.contains(&if j == 0 {
                "[plant     ]".to_string()
            } else {
                format!("[plant.{j}")
            }),
            "{log}"
        );
        let stats = std::fs::read_to_string(g.run_dir().join(format!("loop-{j}.json")))
            .unwrap_or_else(|e| panic!("no loop statistics of drone {j}: {e}\n{log}"));
        let v: serde_json::Value = serde_json::from_str(&stats).unwrap();
        assert!(v["commands"].as_u64().unwrap() > 10, "drone {j}: {stats}");
        assert_eq!(v["drone_id"].as_u64(), Some(j));
        let rt = &v["round_trip"];
        assert!(
            rt["min_us"].as_f64().unwrap() > 0.0 && rt["p50_us"].as_f64().unwrap() < 65_000.0,
            "{stats}"
        );
    }
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).expect("read the recording");
    for j in 0..3 {
        for topic in [
            format!("drone/{j}/measurement"),
            format!("drone/{j}/command"),
        ] {
            let n = rec.counts.get(&topic).copied().unwrap_or(0);
            let published = rec.published.get(&topic).copied().unwrap_or(0);
            assert!(n > 10, "{topic}: {n} recorded");
            assert_eq!(n, published, "{topic}: every published sample recorded");
        }
    }
    // The analysis is of the first drone: its samples only, not all three drones'.
    assert_eq!(
        rec.drone_measurements.len() as u64,
        rec.counts["drone/0/measurement"]
    );
    assert!(rec.drone_measurements.iter().all(|(_, m)| m.drone_id == 0));
    assert!(processes_with(&g.name).is_empty(), "processes left behind");
    assert!(
        shm_leftovers(&g.name).is_empty(),
        "shared memory left behind"
    );
}

#[test]
fn drones_refuses_lockstep_and_out_of_range_counts() {
    let _share = share(Share::Light);
    for args in [
        vec!["--drones", "2", "--lockstep", "--steps", "10"],
        vec!["--drones", "0"],
        vec!["--drones", "129"],
    ] {
        let (code, _, err) =
            althold_tests::cli(std::path::Path::new(BIN), &[&["up"], &args[..]].concat());
        assert_ne!(code, 0, "{args:?} was accepted");
        assert!(err.contains("--drones"), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
