//! The impairment link through the real processes: determinism and equality with the in-process
//! reference under impairments, loss-aware vs naive control, and live changes.

use althold_config::config::GraphConfig;
use althold_tests::{Graph, shm_leftovers, wait_until};
use althold_tests::{Share, share};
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
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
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
    let reference = althold_studies::sim::simulate(&cfg, 1500).unwrap();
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
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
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
#[cfg(feature = "realtime")]
#[test]
fn live_link_changes_show_and_are_recorded() {
    let _share = share(Share::Flight);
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

    g.signal(althold_runtime::sys::Signal::INT);
    assert!(
        g.wait(Duration::from_secs(15)).expect("stop").success(),
        "{}",
        g.log()
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let specs: Vec<String> = rec
        .link_events
        .iter()
        .filter(|(_, e)| e.direction == althold_wire::sample::direction::UPLINK)
        .map(|(_, e)| e.spec.as_str().to_string())
        .collect();
    assert_eq!(specs, ["delay 195ms", "loss random 30%", "", "delay 195ms"]);
    assert!(shm_leftovers(&g.name).is_empty());
}

/// Issue 29, defect 4: `link set --clear` 2 s after `delay 20s` releases what the long delay
/// held at once, counts it and records it (it used to hold every later measurement behind the
/// delayed ones for 18 s: the failsafe landed the drone, then 316 samples came in one burst); a
/// delay whose jitter passes the 60 s cap is refused; `--reset` empties a `rate` queue that would
/// take months.
#[cfg(feature = "realtime")]
#[test]
fn a_cleared_long_delay_releases_what_it_held_at_once() {
    let _share = share(Share::Flight);
    let mut g = Graph::start(Path::new(BIN), "ld", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let name = g.name.clone();
    let delivered = |name: &str| link_json(name)["downlink"]["delivered"].as_u64().unwrap();
    let set = |args: &[&str]| {
        let mut all = vec!["link", "set"];
        all.extend_from_slice(args);
        all.extend_from_slice(&["--name", &name]);
        cli(&all)
    };

    let (code, _, err) = set(&["--downlink", "delay 60s 60s"]);
    assert_eq!(
        code, 2,
        "delay plus jitter past the 60 s cap is refused: {err}"
    );
    assert!(err.contains("60 s"), "{err}");

    let (code, _, err) = set(&["--downlink", "delay 20s"]);
    assert_eq!(code, 0, "{err}");
    std::thread::sleep(Duration::from_secs(2));
    let before = delivered(&name);
    let v = link_json(&name);
    assert!(v["downlink"]["queued"].as_u64().unwrap() >= 20, "{v}");
    let (code, _, err) = set(&["--clear"]);
    assert_eq!(code, 0, "{err}");
    // What was held (2 s at 65 ms) leaves at once, and new samples follow it (within 3 s: the
    // old behaviour held them 18 s).
    assert!(
        wait_until(Duration::from_secs(3), || delivered(&name) >= before + 25),
        "{} delivered within 3 s of the clear (not 18 s), from {before}",
        delivered(&name)
    );
    let v = link_json(&name);
    assert!(
        v["downlink"]["released_early"].as_u64().unwrap() >= 25,
        "{v}"
    );

    let (code, _, err) = set(&["--downlink", "rate 0.0000001pps"]);
    assert_eq!(code, 0, "{err}");
    std::thread::sleep(Duration::from_secs(1));
    let before = delivered(&name);
    let (code, _, err) = set(&["--reset"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        wait_until(Duration::from_secs(3), || delivered(&name) >= before + 10),
        "the rate queue was not emptied by --reset: {}",
        link_json(&name)
    );
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(link_json(&name)["downlink"]["overdue"], 0);

    g.signal(althold_runtime::sys::Signal::INT);
    assert!(
        g.wait(Duration::from_secs(15)).expect("stop").success(),
        "{}",
        g.log()
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let released: Vec<u64> = rec
        .link_events
        .iter()
        .filter(|(_, e)| e.direction == althold_wire::sample::direction::DOWNLINK)
        .map(|(_, e)| e.released_early)
        .collect();
    assert!(
        released.iter().any(|&n| n >= 25),
        "the clear's release is recorded: {released:?}"
    );
    assert!(shm_leftovers(&g.name).is_empty());
}
