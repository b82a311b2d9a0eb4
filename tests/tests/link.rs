//! The impairment link through the real processes: determinism and equality with the in-process
//! reference under impairments, loss-aware vs naive control, and live changes.

use althold_contract::config::GraphConfig;
use althold_tests::{Graph, shm_leftovers};
use std::path::Path;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn cli(args: &[&str]) -> (i32, String, String) {
    althold_tests::cli(Path::new(BIN), args)
}

fn lockstep_named(name: &str, args: &[&str]) -> Graph {
    Graph::run_to_end(Path::new(BIN), name, args)
}

const RICH_UP: &str = "delay 195ms 20ms 30% distribution normal loss gemodel 2% 30% 90% duplicate 2% reorder 5% gap 3";
const RICH_DOWN: &str = "delay 130ms 10ms loss random 10% 25% duplicate 3% limit 50";

/// Same seed → identical recording under impairments; and every exchanged sample equals the
/// one-process reference (so the link neither invents nor corrupts data).
#[test]
fn impaired_lockstep_is_reproducible_and_matches_the_reference() {
    let name = althold_tests::unique_name("ri");
    let args = [
        "--lockstep",
        "--steps",
        "1500",
        "--seed",
        "11",
        "--uplink",
        RICH_UP,
        "--downlink",
        RICH_DOWN,
    ];
    let a = lockstep_named(&name, &args);
    let b = lockstep_named(&name, &args);
    let ra = std::fs::read(a.run_dir().join("recording.mcap")).unwrap();
    let rb = std::fs::read(b.run_dir().join("recording.mcap")).unwrap();
    assert!(
        ra == rb,
        "same seed, same impairments: byte-identical recordings"
    );

    let rec = althold_recorder::mcap_io::read(&a.run_dir()).unwrap();
    let mut cfg = GraphConfig::default();
    cfg.graph.seed = 11;
    cfg.link.uplink = RICH_UP.into();
    cfg.link.downlink = RICH_DOWN.into();
    let reference = althold::sim::simulate(&cfg, 1500).unwrap();
    let drone: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
    assert_eq!(drone, reference.measurements);
    let sent: Vec<_> = rec
        .gnc_commands
        .iter()
        .map(|(_, c)| *c)
        .filter(|c| c.flags == 0)
        .collect();
    assert_eq!(sent, reference.commands);
    // Delivered samples are sent ones, bit for bit; some were lost, duplicated, reordered.
    for (_, m) in &rec.gnc_measurements {
        assert_eq!(m, &drone[m.seq as usize]);
    }
    let by_seq: std::collections::HashMap<u64, _> = sent.iter().map(|c| (c.seq, *c)).collect();
    for (_, c) in &rec.drone_commands {
        assert_eq!(Some(c), by_seq.get(&c.seq));
    }
    assert!(rec.gnc_measurements.len() < 1500, "downlink losses");
    let seqs: Vec<u64> = rec.drone_commands.iter().map(|(_, c)| c.seq).collect();
    assert!(
        seqs.windows(2).any(|w| w[1] <= w[0]),
        "uplink duplicates or reordering"
    );
    assert_eq!(rec.link_events.len(), 2, "the specs in force are recorded");
}

/// Issue 3, acceptance 4 through the processes: 30 % loss both ways, seeds 1..3.
#[test]
fn loss_aware_holds_the_band_and_naive_does_not() {
    let loss = [
        "--uplink",
        "delay 195ms loss random 30%",
        "--downlink",
        "delay 130ms loss random 30%",
    ];
    for seed in ["1", "2", "3"] {
        for naive in [false, true] {
            let mut args = vec!["--lockstep", "--steps", "3000", "--seed", seed];
            args.extend(loss);
            if naive {
                args.push("--naive-loss");
            }
            let g = lockstep_named(&althold_tests::unique_name("la"), &args);
            let r = g.report_json(Path::new(BIN), &["--skip", "500"]);
            let oob: u64 = r["segments"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s["out_of_band"].as_u64().unwrap())
                .sum();
            let (down, up) = (
                r["downlink"]["lost"].as_u64().unwrap(),
                r["uplink"]["lost"].as_u64().unwrap(),
            );
            println!(
                "seed {seed} {}: {oob} samples out of band; lost {down} down, {up} up",
                if naive { "naive" } else { "loss-aware" }
            );
            assert!(
                (800..1000).contains(&down),
                "30 % of 3000 lost on the downlink: {down}"
            );
            assert!(up > 500, "{up}");
            if naive {
                assert!(
                    oob > 50,
                    "seed {seed}: naive should leave the band, left it {oob} times"
                );
            } else {
                assert_eq!(oob, 0, "seed {seed}: loss-aware GMVSS left the band");
            }
        }
    }
}

fn link_json(name: &str) -> serde_json::Value {
    let (code, out, err) = cli(&["link", "show", "--name", name, "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

/// Issue 3, acceptance 3: a live change shows in `link show` and in the recording; --clear cleans.
#[test]
fn live_link_changes_show_and_are_recorded() {
    let mut g = Graph::start(Path::new(BIN), "ll", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_millis(600));
    let name = g.name.clone();
    let v = link_json(&name);
    assert_eq!(
        (v["uplink"]["spec"].as_str(), v["downlink"]["spec"].as_str()),
        (Some("delay 195ms"), Some("delay 130ms"))
    );

    let t0 = Instant::now();
    let (code, out, err) = cli(&[
        "link",
        "set",
        "--uplink",
        "loss random 30%",
        "--name",
        &name,
    ]);
    println!("link set answered in {:?}", t0.elapsed());
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("ok: set uplink"), "{out}");
    let v = link_json(&name);
    assert_eq!(v["uplink"]["spec"], "loss random 30%");
    assert_eq!(
        v["downlink"]["spec"], "delay 130ms",
        "the other direction is untouched"
    );

    // A bad spec is refused, names the token, and leaves the previous spec in force.
    let (code, _, err) = cli(&[
        "link",
        "set",
        "--uplink",
        "loss random 30% dleay 5ms",
        "--name",
        &name,
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("dleay"), "{err}");
    assert_eq!(link_json(&name)["uplink"]["spec"], "loss random 30%");

    std::thread::sleep(Duration::from_millis(1500));
    let v = link_json(&name);
    assert!(v["uplink"]["dropped_by_model"].as_u64().unwrap() > 0, "{v}");

    let (code, _, err) = cli(&["link", "set", "--clear", "--name", &name]);
    assert_eq!(code, 0, "{err}");
    let v = link_json(&name);
    assert_eq!(
        (v["uplink"]["spec"].as_str(), v["downlink"]["spec"].as_str()),
        (Some(""), Some(""))
    );
    let (code, _, _) = cli(&["link", "set", "--reset", "--name", &name]);
    assert_eq!(code, 0);
    assert_eq!(link_json(&name)["uplink"]["spec"], "delay 195ms");

    g.signal(libc::SIGINT);
    assert!(
        g.wait(Duration::from_secs(15)).expect("stop").success(),
        "{}",
        g.log()
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let specs: Vec<String> = rec
        .link_events
        .iter()
        .filter(|(_, e)| e.direction == althold_contract::sample::direction::UPLINK)
        .map(|(_, e)| e.spec.as_str().to_string())
        .collect();
    assert_eq!(specs, ["delay 195ms", "loss random 30%", "", "delay 195ms"]);
    assert!(shm_leftovers(&g.name).is_empty());
}
