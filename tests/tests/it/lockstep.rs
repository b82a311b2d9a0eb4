//! The real process graph in lockstep: determinism, equality with the in-process reference, the
//! loop delay, and the paper's Table 1 through `althold report`.

use althold_config::config::GraphConfig;
use althold_tests::{Graph, shm_leftovers};
use althold_tests::{Share, share};
use std::path::Path;
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn lockstep(tag: &str, args: &[&str]) -> Graph {
    lockstep_named(&althold_tests::unique_name(tag), args)
}

fn lockstep_named(name: &str, args: &[&str]) -> Graph {
    let g = Graph::run_to_end(Path::new(BIN), name, args);
    assert!(
        shm_leftovers(&g.name).is_empty(),
        "leftovers: {:?}",
        shm_leftovers(&g.name)
    );
    assert!(g.children().is_empty(), "orphan processes");
    g
}

fn recording(g: &Graph) -> Vec<u8> {
    std::fs::read(g.run_dir().join("recording.mcap")).expect("recording")
}

#[test]
fn same_seed_gives_identical_recordings_and_another_seed_differs() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    // One graph name for all three: the name is part of the recorded config.
    let name = althold_tests::unique_name("det");
    let a = lockstep_named(&name, &["--lockstep", "--steps", "800", "--seed", "7"]);
    let b = lockstep_named(&name, &["--lockstep", "--steps", "800", "--seed", "7"]);
    let c = lockstep_named(&name, &["--lockstep", "--steps", "800", "--seed", "8"]);
    let (ra, rb, rc) = (recording(&a), recording(&b), recording(&c));
    assert!(ra.len() > 10_000);
    assert!(
        ra == rb,
        "same seed and config must give byte-identical recordings"
    );
    assert!(ra != rc, "a different seed must give a different recording");
}

/// How a lockstep process waits (`graph.lockstep_spin_us`: 0 = event-driven, every sample
/// notifies and every receiver blocks; > 0 = polling with doorbells, the recorder polling on its
/// own) and where it runs (`graph.lockstep_cpus`) change when processes sleep, never what they
/// exchange: the same seed gives the same messages on every channel, in the same order. Pinned,
/// the loop's processes run on the CPU asked and the recorder on the others.
#[test]
fn polling_event_driven_and_pinned_lockstep_record_the_same_messages() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let event_driven = althold_tests::config_file("[graph]\nlockstep_spin_us = 0\n");
    let polling = althold_tests::config_file("[graph]\nlockstep_spin_us = 300\n");
    let default = althold_tests::config_file("");
    let allowed = althold_runtime::rt::allowed_cpus();
    let loop_cpu = allowed[0];
    let pinned = althold_tests::config_file(&format!("[graph]\nlockstep_cpus = [{loop_cpu}]\n"));
    // Each run's recording and log: a difference names the mode and shows its log.
    let run = |mode: &str, config: &Path| {
        let mut g = Graph::start(
            Path::new(BIN),
            "spin",
            &[
                "--lockstep",
                "--steps",
                "500",
                "--seed",
                "5",
                "--config",
                config.to_str().unwrap(),
            ],
        );
        let status = g.wait(Duration::from_secs(120)).expect("run timed out");
        assert!(
            status.success(),
            "the {mode} lockstep run failed ({status}):\n{}",
            g.log()
        );
        assert!(
            shm_leftovers(&g.name).is_empty(),
            "{mode}: leftovers: {:?}",
            shm_leftovers(&g.name)
        );
        assert!(g.children().is_empty(), "{mode}: orphan processes");
        let recording = althold_recorder::mcap_io::read(&g.run_dir()).expect("read the recording");
        (recording, g.log())
    };
    let (a, a_log) = run("event-driven", &event_driven);
    let runs = [
        ("polling", run("polling", &polling)),
        ("default", run("default", &default)),
        ("pinned", run("pinned", &pinned)),
    ];
    assert_eq!(
        a.drone_measurements.len(),
        500,
        "event-driven: the drone's measurements\n{a_log}"
    );
    let pinned_log = &runs[2].1.1;
    for role in ["plant", "link", "controller"] {
        let line = format!("pinned (graph.lockstep_cpus) cpus=[{loop_cpu}]");
        assert!(
            pinned_log
                .lines()
                .any(|l| l.contains(&format!("[{role:<10}]")) && l.contains(&line)),
            "{role} not pinned to CPU {loop_cpu}:\n{pinned_log}"
        );
    }
    let others: Vec<usize> = allowed.iter().copied().filter(|&c| c != loop_cpu).collect();
    if !others.is_empty() {
        let line = format!("pinned (graph.lockstep_cpus) cpus={others:?}");
        assert!(
            pinned_log
                .lines()
                .any(|l| l.contains("[recorder  ]") && l.contains(&line)),
            "recorder not pinned to {others:?}:\n{pinned_log}"
        );
    }
    // Compared as their Debug text: a difference in any bit of a value shows.
    let channels = |r: &althold_recorder::mcap_io::Recording| {
        [
            ("counts", format!("{:?}", r.counts)),
            ("drone measurements", format!("{:?}", r.drone_measurements)),
            ("ground measurements", format!("{:?}", r.gnc_measurements)),
            ("commands", format!("{:?}", r.gnc_commands)),
            ("drone commands", format!("{:?}", r.drone_commands)),
            ("references", format!("{:?}", r.references)),
            ("events", format!("{:?}", r.events)),
            ("link events", format!("{:?}", r.link_events)),
            ("supervision events", format!("{:?}", r.supervision)),
        ]
    };
    let expected = channels(&a);
    for (mode, (other, log)) in &runs {
        for ((what, want), (_, got)) in expected.iter().zip(channels(other)) {
            assert_eq!(
                want, &got,
                "{mode} lockstep recorded other {what} than event-driven\n--- {mode}:\n{log}\n\
                 --- event-driven:\n{a_log}"
            );
        }
    }
}

/// A polling lockstep graph whose step is paused (its plant stopped with SIGSTOP) stops polling:
/// within its spin time the link, controller and recorder block and use next to no CPU (a
/// polling process would use most of a core). The doorbell wakes them when the plant goes on
/// (SIGCONT): the run goes on, stops cleanly, and no process is left behind spinning.
#[test]
fn a_paused_lockstep_graph_blocks_and_wakes_again() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let mut g = Graph::start(Path::new(BIN), "idle", &["--lockstep", "--steps", "300000"]);
    assert!(
        g.wait_for_log("plant running", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let role = |name: &str| {
        g.children().into_iter().find(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .map(|c| String::from_utf8_lossy(&c).contains(&format!("node\0{name}\0")))
                .unwrap_or(false)
        })
    };
    let plant = role("plant").expect("the plant process");
    let others: Vec<u32> = ["link", "controller", "recorder"]
        .iter()
        .map(|r| role(r).unwrap_or_else(|| panic!("the {r} process")))
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        althold_runtime::sys::signal(plant, althold_runtime::sys::Signal::STOP).expect("signal"),
        "the process was already gone"
    );
    std::thread::sleep(Duration::from_millis(300));
    let cpu_ticks = |pid| {
        althold::procfs::stat(pid)
            .expect("the process is running")
            .cpu_ticks
    };
    let before: Vec<u64> = others.iter().map(|&p| cpu_ticks(p)).collect();
    std::thread::sleep(Duration::from_secs(1));
    let used: Vec<u64> = others
        .iter()
        .zip(&before)
        .map(|(&p, b)| cpu_ticks(p) - b)
        .collect();
    assert!(
        althold_runtime::sys::signal(plant, althold_runtime::sys::Signal::CONT).expect("signal"),
        "the process was already gone"
    );
    // A process polling for that second uses tens of ticks (100 a core); a blocked one ~0.
    assert!(
        used.iter().all(|&t| t <= 10),
        "link, controller, recorder used {used:?} CPU ticks in 1 s of a paused graph"
    );
    // It goes on: the recording grows (a chunk closes every MiB). Then stopped, not waited for
    // to its end (300 000 steps are a minute of a debug build; a release one runs 90 000 a
    // second, so a shorter run could end before the plant was stopped).
    let file = g.run_dir().join("recording.mcap");
    let size = || std::fs::metadata(&file).map_or(0, |m| m.len());
    let paused_at = size();
    let start = std::time::Instant::now();
    while size() < paused_at + (2 << 20) && start.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        size() >= paused_at + (2 << 20),
        "the run did not go on: {}",
        g.log()
    );
    g.signal(althold_runtime::sys::Signal::INT);
    let status = g.wait(Duration::from_secs(30)).expect("the run stopped");
    assert!(status.success(), "{}", g.log());
    assert!(g.children().is_empty(), "processes left after the run");
}

/// Every sample the processes exchanged equals the one-process reference, bit for bit: the graph
/// adds no numerical effect of its own, and the link relays payloads unchanged.
#[test]
fn graph_matches_the_in_process_simulation_sample_for_sample() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    for kind in ["gmvss", "p"] {
        let g = lockstep(
            "sim",
            &[
                "--lockstep",
                "--steps",
                "600",
                "--seed",
                "3",
                "--controller",
                kind,
            ],
        );
        let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
        let mut cfg = GraphConfig::default();
        cfg.graph.seed = 3;
        cfg.controller.kind = kind.into();
        let reference = althold_studies::sim::simulate(&cfg, 600).unwrap();
        let drone: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
        assert_eq!(drone.len(), 600);
        for (got, want) in drone.iter().zip(&reference.measurements) {
            assert_eq!(got.y_m.to_bits(), want.y_m.to_bits(), "y({})", want.seq);
            assert_eq!(
                got.applied_u.to_bits(),
                want.applied_u.to_bits(),
                "u at {}",
                want.seq
            );
            assert_eq!(got.applied_cmd_seq, want.applied_cmd_seq);
        }
        let cmds: Vec<_> = rec.gnc_commands.iter().map(|(_, c)| *c).collect();
        assert_eq!(cmds, reference.commands, "{kind}: commands differ");
        // The link delivers what it was given: ground-side measurements are drone-side ones.
        for (_, m) in &rec.gnc_measurements {
            assert_eq!(m, &drone[m.seq as usize]);
        }
        for (_, c) in &rec.drone_commands {
            assert_eq!(c, &cmds[c.seq as usize]);
        }
        // Delays in graph time: downlink 130 ms, uplink 195 ms.
        for (sent, m) in &rec.gnc_measurements {
            assert_eq!(*sent, m.time_ns + 130_000_000);
        }
        for (sent, c) in &rec.drone_commands {
            assert_eq!(*sent, c.meas_time_ns + 130_000_000 + 195_000_000);
        }
    }
}

/// A step in the command shows in the plant's y exactly d = 6 samples later.
#[test]
fn command_step_reaches_y_after_six_samples_through_the_processes() {
    let _share = share(Share::Light);
    let cfg = "[plant]\nnoise = false\n[controller]\nkind = \"openloop\"\n\
               [controller.openloop]\nu0 = 0.0\nu1 = 0.4\nstep_at = 40\n";
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("stepcfg"));
    let path = dir.join("step.toml");
    std::fs::write(&path, cfg).unwrap();
    let g = lockstep(
        "step",
        &[
            "--lockstep",
            "--steps",
            "80",
            "--config",
            path.to_str().unwrap(),
        ],
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let first_moved = rec
        .drone_measurements
        .iter()
        .find(|(_, m)| m.y_true_m != 0.0)
        .map(|(_, m)| m.seq)
        .unwrap();
    assert_eq!(first_moved, 46, "u(40) must first show in y(46): d = 6");
    // The plant reports applying command 40 from sample 46 on (it drove x(46)).
    let m46 = rec
        .drone_measurements
        .iter()
        .find(|(_, m)| m.seq == 46)
        .unwrap()
        .1;
    assert_eq!((m46.applied_cmd_seq, m46.applied_u), (40, 0.4));
    let _ = std::fs::remove_dir_all(dir);
}

fn report(g: &Graph, skip: &str) -> serde_json::Value {
    g.report_json(Path::new(BIN), &["--skip", skip])
}

/// DESIGN.md's simulated Table 1 (mean of seeds 1..5, 3000 samples, k ≥ 500) within ±30 %, and
/// GMVSS's σ²Δu at least 20× below P's — through the real processes and `althold report`.
#[test]
fn table_1_reproduced_by_the_real_graph() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let expected = [
        ("gmvss", [1.0e-4, 1.8e-3, 4.3e-3]),
        ("p", [3.4e-3, 1.7e-3, 8.5e-2]),
    ];
    let mut var_du = Vec::new();
    for (kind, want) in expected {
        let mut mean = [0.0; 3];
        for seed in 1..=5 {
            let seed = seed.to_string();
            let g = lockstep(
                "t1",
                &[
                    "--lockstep",
                    "--steps",
                    "3000",
                    "--seed",
                    &seed,
                    "--controller",
                    kind,
                ],
            );
            let r = report(&g, "500");
            let segs = r["segments"].as_array().unwrap();
            assert_eq!(segs.len(), 1, "{r}");
            let s = &segs[0];
            assert_eq!(s["controller"], kind);
            assert_eq!(s["from_k"], 500);
            for (i, key) in ["var_du", "var_e", "var_phi"].iter().enumerate() {
                mean[i] += s[key].as_f64().unwrap() / 5.0;
            }
            assert_eq!(r["plant_samples_published"], 3000);
            assert_eq!(r["plant_samples_recorded"], 3000);
        }
        for i in 0..3 {
            let ratio = mean[i] / want[i];
            assert!(
                (0.7..=1.3).contains(&ratio),
                "{kind} index {i}: {:.3e} vs {:.3e}",
                mean[i],
                want[i]
            );
        }
        var_du.push(mean[0]);
    }
    assert!(
        var_du[1] >= 20.0 * var_du[0],
        "P {:.3e} vs GMVSS {:.3e}",
        var_du[1],
        var_du[0]
    );
}

/// Two graphs with different names on one machine at the same time never see each other's
/// samples: each recording is exactly its own seed's reference.
#[test]
fn two_graphs_at_once_stay_apart() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let mut a = Graph::start(
        Path::new(BIN),
        "iso",
        &["--lockstep", "--steps", "1500", "--seed", "21"],
    );
    let mut b = Graph::start(
        Path::new(BIN),
        "iso",
        &["--lockstep", "--steps", "1500", "--seed", "22"],
    );
    for g in [&mut a, &mut b] {
        let status = g.wait(Duration::from_secs(120)).expect("run timed out");
        assert!(status.success(), "{}", g.log());
    }
    for (g, seed) in [(&a, 21), (&b, 22)] {
        let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
        let mut cfg = GraphConfig::default();
        cfg.graph.seed = seed;
        let reference = althold_studies::sim::simulate(&cfg, 1500).unwrap();
        let got: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
        assert_eq!(
            got, reference.measurements,
            "seed {seed}: samples of the other graph?"
        );
        assert_eq!(rec.counts["drone/0/measurement"], 1500);
    }
}

/// A ramp profile is flown one reference per sample and reported as one change and one
/// segment; with a fifth of the measurements lost, a change due on a lost sample comes with the
/// next one (every one of the 154 is applied, the last on 1.4 m), never dropped.
#[test]
fn a_ramp_profile_is_flown_whole_under_loss_and_reported_as_one_change() {
    let _share = share(Share::Light);
    let cfg = althold_tests::config_file(
        "[link]\ndownlink = \"delay 130ms loss random 20%\"\n[controller]\nprofile = \"ramp:1,1.4@10s\"\n",
    );
    let g = lockstep(
        "ramp",
        &[
            "--lockstep",
            "--steps",
            "800",
            "--config",
            cfg.to_str().unwrap(),
        ],
    );
    let r = g.report_json(Path::new(BIN), &[]);
    let events = r["events"].as_array().unwrap();
    assert_eq!(events.len(), 1, "{events:?}");
    assert_eq!(events[0]["kind"], "ramp");
    let what = events[0]["what"].as_str().unwrap();
    assert!(
        what.contains("-> 1.400 m") && what.ends_with("(154 changes)"),
        "{what}"
    );
    let segments = r["segments"].as_array().unwrap();
    assert_eq!(segments.len(), 2, "the ramp, then the hold: {segments:?}");
    let _ = std::fs::remove_dir_all(cfg.parent().unwrap());
}
