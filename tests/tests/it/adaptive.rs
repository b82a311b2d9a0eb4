//! The self-tuning GMVSS (issue 32) through the real graph, in lockstep: a payload lowers the
//! drone's gain in flight, the in-flight estimator follows it, GMVSS is redesigned from the
//! estimate and swapped in without a bump; the flight is its own lockstep twin.

use althold_tests::{Graph, Share, cli, share, shm_leftovers, unique_name};
use althold_wire::sample::event_kind;
use std::path::Path;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// Adaptation on, with excitation on demand (the estimator cannot see a gain in a drone that
/// holds still: measured, its b21 wandered 0.6–3.0 in a quiet hover) and a redesign judged
/// every 5 s at most.
const ADAPTIVE: &str = "[controller.adaptive]\nenabled = true\nexcite = \"prbs:0.2:p=0.5\"\n\
                        period_s = 5.0\n";
/// The payload: from k = 1000 the thrust's effect is 0.7 of the paper's drone's.
const PAYLOAD: &str = "1000:plant=gain=0.7";
const B21: f64 = 0.5699;

fn fly(name: &str, seed: u64, adaptive: bool) -> Graph {
    let seed = seed.to_string();
    let cfg = althold_tests::config_file(if adaptive { ADAPTIVE } else { "" });
    let g = Graph::run_to_end(
        Path::new(BIN),
        name,
        &[
            "--lockstep",
            "--steps",
            "4000",
            "--seed",
            &seed,
            "--at",
            PAYLOAD,
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    assert!(shm_leftovers(&g.name).is_empty());
    g
}

/// Seeds 1..5: every flight redesigns after the payload from an estimate of its new gain (the
/// last estimate within 10 % of 0.7 × b21), every swap is bumpless (|Δu| at the swap below 3σ
/// of Δu over the 100 samples before it), and the indexes with and without adaptation are
/// printed (the claim that adaptation lowers σ²e here does not hold: see the closing
/// note of issue 32 — GMVSS designed on the true 0.7 drone has the same σ²e as the paper's
/// design flying it, 0.00159 against 0.00158 on seed 1).
#[test]
fn adaptation_follows_a_payload_and_swaps_in_without_a_bump() {
    let _share = share(Share::Heavy);
    for seed in 1..=5 {
        let g = fly(&althold_tests::unique_name("adapt"), seed, true);
        let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
        let adapted: Vec<u64> = rec
            .events
            .iter()
            .filter(|(_, e)| e.kind == event_kind::ADAPTED)
            .map(|(_, e)| e.k)
            .collect();
        assert!(
            adapted.iter().any(|&k| k > 1000),
            "seed {seed}: no redesign after the payload: {adapted:?}"
        );
        let last = rec
            .estimates
            .last()
            .map(|(_, e)| *e)
            .expect("estimates recorded");
        assert!(
            (last.b21 / (0.7 * B21) - 1.0).abs() < 0.10,
            "seed {seed}: the estimate's b21 {} for {}",
            last.b21,
            0.7 * B21
        );
        assert!(
            (last.flown_b21 / (0.7 * B21) - 1.0).abs() < 0.15,
            "seed {seed}: the design flying is from b21 {}",
            last.flown_b21
        );
        let du: std::collections::BTreeMap<u64, f64> = rec
            .gnc_commands
            .iter()
            .map(|(_, c)| (c.seq, c.du))
            .collect();
        for &k in &adapted {
            let before: Vec<f64> = (k.saturating_sub(100)..k)
                .filter_map(|j| du.get(&j).copied())
                .collect();
            let mean = before.iter().sum::<f64>() / before.len() as f64;
            let sd = (before.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / before.len() as f64)
                .sqrt();
            let at = du[&k].abs();
            assert!(
                at < 3.0 * sd,
                "seed {seed}: |du| {at} at the swap k = {k}, 3 sigma {}",
                3.0 * sd
            );
        }
        let plain = fly(&althold_tests::unique_name("adapt0"), seed, false);
        for (what, run) in [("adaptive", &g), ("plain", &plain)] {
            let r = run.report_json(Path::new(BIN), &["--skip", "2000"]);
            let total = |key: &str| -> f64 {
                r["segments"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|s| s[key].as_f64().unwrap_or(0.0))
                    .sum()
            };
            eprintln!(
                "seed {seed} {what}: out of band (k >= 2000) {}, segments {}",
                total("out_of_band"),
                r["segments"].as_array().unwrap().len()
            );
        }
    }
}

/// A payload that also slows the drone by a sample (`plant=gain=0.7,extra_delay=1`): the
/// estimator at the config's d sees its gain fall towards 0 and never supports a design (before
/// the bank of delays: every candidate refused as uncertain); the bank moves to d = 7, and a
/// redesign follows from the new gain.
#[test]
fn adaptation_follows_a_drone_that_slows_by_a_sample() {
    // 4000 lockstep steps: polling both cores for seconds.
    let _share = share(Share::Heavy);
    let cfg = althold_tests::config_file(ADAPTIVE);
    let g = Graph::run_to_end(
        Path::new(BIN),
        &unique_name("adelay"),
        &[
            "--lockstep",
            "--steps",
            "4000",
            "--seed",
            "2",
            "--at",
            "1000:plant=gain=0.7,extra_delay=1",
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    assert!(
        g.log()
            .contains("the estimator's delay is now d = 7 (was 6)"),
        "{}",
        g.log()
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let adapted: Vec<u64> = rec
        .events
        .iter()
        .filter(|(_, e)| e.kind == event_kind::ADAPTED && e.k > 1000)
        .map(|(_, e)| e.k)
        .collect();
    assert!(
        !adapted.is_empty(),
        "no redesign after the change: {}",
        g.log()
    );
    let flown = rec.estimates.last().map(|(_, e)| e.flown_b21).unwrap();
    assert!(
        (flown / (0.7 * B21) - 1.0).abs() < 0.15,
        "the design flying is from b21 {flown} for {}",
        0.7 * B21
    );
    assert!(shm_leftovers(&g.name).is_empty());
}

/// Same seed twice: the same bytes (every estimate and redesign decided at the same k); and
/// `replay` finds the flight its lockstep twin.
#[test]
fn an_adaptive_flight_is_deterministic_and_replays() {
    let _share = share(Share::Heavy);
    let name = althold_tests::unique_name("adet");
    let a = fly(&name, 2, true);
    let b = fly(&name, 2, true);
    let read = |g: &Graph| std::fs::read(g.run_dir().join("recording.mcap")).unwrap();
    assert!(
        read(&a) == read(&b),
        "same seed, adaptation on: byte-identical recordings"
    );
    let (code, out, err) = cli(Path::new(BIN), &["replay", a.run_dir().to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("0 differing samples"), "{out}");
}

/// `althold adapt` on a real-time graph: refused (with what to do) where no estimator runs;
/// where one does, `status` shows the estimate, `on` turns adaptation on at the next sample and
/// the event records it.
#[test]
#[cfg(feature = "realtime")]
fn adapt_turns_adaptation_on_in_flight_and_says_why_it_cannot() {
    use std::time::Duration;
    let _share = share(Share::Flight);
    let bin = Path::new(BIN);
    let connected = |g: &Graph| {
        assert!(
            g.wait_for_log("graph connected", Duration::from_secs(30)),
            "{}",
            g.log()
        )
    };
    let plain = Graph::start(bin, "adcli0", &["--duration", "30s"]);
    connected(&plain);
    let (code, _, err) = cli(bin, &["adapt", "on", "--name", &plain.name]);
    assert_ne!(code, 0, "{err}");
    assert!(err.contains("estimator = true"), "{err}");
    drop(plain);

    let cfg = althold_tests::config_file("[controller.adaptive]\nestimator = true\n");
    let mut g = Graph::start(
        bin,
        "adcli",
        &["--duration", "30s", "--config", cfg.to_str().unwrap()],
    );
    connected(&g);
    // Long enough for the first estimates (one every 8 samples).
    std::thread::sleep(Duration::from_secs(2));
    let (code, out, err) = cli(bin, &["adapt", "status", "--name", &g.name]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("adaptation off") && out.contains("b21"),
        "{out}"
    );
    let (code, out, err) = cli(bin, &["adapt", "on", "--name", &g.name]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("adaptation on from sample k ="), "{out}");
    std::thread::sleep(Duration::from_millis(500));
    g.signal(althold_runtime::sys::Signal::INT);
    let status = g.wait(Duration::from_secs(30)).expect("the graph stops");
    assert!(status.success(), "{}", g.log());
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    assert!(
        rec.events
            .iter()
            .any(|(_, e)| e.kind == event_kind::ADAPT_ON),
        "no adapt-on event"
    );
    assert!(!rec.estimates.is_empty(), "no estimates recorded");
}

/// A real-time adaptive flight: its design swaps land where the design thread finished, and
/// `replay` applies them there (from the recorded events and estimates): nothing unexplained.
#[test]
#[cfg(feature = "realtime")]
fn a_real_time_adaptive_flight_replays_with_nothing_unexplained() {
    let _share = share(Share::Flight);
    let bin = Path::new(BIN);
    let cfg = althold_tests::config_file(&format!("{ADAPTIVE}min_samples = 200\n"));
    let g = Graph::run_to_end(
        bin,
        &althold_tests::unique_name("adrt"),
        &[
            "--duration",
            "30s",
            "--at",
            "100:plant=gain=0.7",
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let adapted = rec
        .events
        .iter()
        .filter(|(_, e)| e.kind == event_kind::ADAPTED)
        .count();
    assert!(adapted >= 1, "no redesign in 30 s:\n{}", g.log());
    let (code, out, err) = cli(bin, &["replay", g.run_dir().to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("0 differing samples"), "{out}");
}

/// The recorded plant changes: (k, gain, mass, extra delay, who asked).
fn plant_changes(rec: &althold_recorder::mcap_io::Recording) -> Vec<(u64, f64, f64, u32, u32)> {
    rec.plant_events
        .iter()
        .map(|(_, e)| (e.k, e.gain, e.mass, e.extra_delay, e.origin))
        .collect()
}

/// `--at K:plant=…` changes the simulated drone at tick K exactly: the same seed with and
/// without it flies the same samples, bit for bit, before K and differs from K on; the change
/// is recorded (the plant's event, from the schedule) at the tick it took effect.
#[test]
fn a_scheduled_plant_change_acts_at_its_tick_and_is_recorded() {
    let _share = share(Share::Light);
    let bin = Path::new(BIN);
    let fly = |tag: &str, extra: &[&str]| {
        let mut args = vec!["--lockstep", "--steps", "1200", "--seed", "3"];
        args.extend_from_slice(extra);
        let g = Graph::run_to_end(bin, &unique_name(tag), &args);
        assert!(shm_leftovers(&g.name).is_empty());
        althold_recorder::mcap_io::read(&g.run_dir()).unwrap()
    };
    let plain = fly("plk0", &[]);
    let changed = fly("plk1", &["--at", "600:plant=mass=1.25,extra_delay=2"]);
    let first_difference = plain
        .drone_measurements
        .iter()
        .zip(&changed.drone_measurements)
        .find(|((_, a), (_, b))| a.y_true_m.to_bits() != b.y_true_m.to_bits())
        .map(|((_, a), _)| a.seq);
    assert_eq!(first_difference, Some(600));
    assert!(plain.plant_events.is_empty());
    let seen = plant_changes(&changed);
    assert_eq!(
        seen,
        [(600, 1.0, 1.25, 2, althold_wire::sample::origin::SCHEDULE)]
    );
}

/// `althold plant set` changes the flying simulated drone from the tick it names (the one its
/// recorded event has), refuses what is out of range with the reason, `plant show` tells what
/// is in force, `report` lists the changes, and `replay` finds the flight its lockstep twin
/// (the twin changes its drone at the recorded ticks).
#[test]
#[cfg(feature = "realtime")]
fn plant_set_changes_the_drone_in_flight_and_the_replay_follows() {
    use std::time::Duration;
    let _share = share(Share::Flight);
    let bin = Path::new(BIN);
    let mut g = Graph::start(bin, "plset", &["--duration", "12s"]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let name = g.name.clone();
    let show = || {
        let (code, out, err) = cli(bin, &["plant", "show", "--json", "--name", &name]);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str::<serde_json::Value>(&out).unwrap()
    };
    assert_eq!(show()["gain"], 1.0);
    let mut ticks = Vec::new();
    for change in [&["gain=0.7", "extra_delay=1"][..], &["mass=1.3"]] {
        let mut args = vec!["plant", "set"];
        args.extend_from_slice(change);
        args.extend(["--name", &name]);
        let (code, out, err) = cli(bin, &args);
        assert_eq!(code, 0, "{err}");
        let k: u64 = out
            .split("from tick ")
            .nth(1)
            .and_then(|t| t.split_whitespace().next())
            .and_then(|t| t.parse().ok())
            .unwrap_or_else(|| panic!("no tick in {out:?}"));
        ticks.push(k);
        std::thread::sleep(Duration::from_millis(1500));
    }
    let now = show();
    assert_eq!(
        (&now["gain"], &now["mass"], &now["extra_delay"]),
        (&0.7.into(), &1.3.into(), &1.into())
    );
    for (bad, why) in [
        (&["gain=9"][..], "must be in"),
        (&["weight=2"], "unknown plant key"),
        (&["extra_delay=50"], "at most 20"),
    ] {
        let mut args = vec!["plant", "set"];
        args.extend_from_slice(bad);
        args.extend(["--name", &name]);
        let (code, _, err) = cli(bin, &args);
        assert_ne!(code, 0, "{bad:?}");
        assert!(err.contains(why), "{bad:?}: {err}");
    }
    let status = g.wait(Duration::from_secs(30)).expect("the graph stops");
    assert!(status.success(), "{}", g.log());
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let seen = plant_changes(&rec);
    assert_eq!(
        seen,
        [(ticks[0], 0.7, 1.0, 1, 0), (ticks[1], 0.7, 1.3, 1, 0)],
        "the changes took effect at the ticks `plant set` named"
    );
    let run = g.run_dir();
    let (code, out, err) = cli(bin, &["report", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("the drone changed in flight") && out.contains("gain 0.7, mass 1.3"),
        "{out}"
    );
    let (code, out, err) = cli(bin, &["replay", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("0 differing samples"), "{out}");
}
