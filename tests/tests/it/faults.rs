//! Fault injection on the real graph in real time: SIGKILL and SIGSTOP of each process, a kill -9
//! of everything, and a flood of malformed control requests. Timing is printed, not asserted
//! tightly (the bounds only catch a supervisor that does not act).

use althold_runtime::control::{
    Answer, ControlClient, ControlOp, ControlRequest, LinkClient, LinkOp, LinkRequest,
};
use althold_tests::{Graph, processes_with, shm_leftovers};
use althold_tests::{Share, share};
use althold_wire::graph::Role;
use althold_wire::sample::supervision_kind;
use althold_wire::text::SpecText;
use std::path::Path;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn pid_of(g: &Graph, role: &str) -> u32 {
    let needle = format!("node {role} --config {}", g.run_dir().display());
    let pids = processes_with(&needle);
    assert_eq!(pids.len(), 1, "{role}: {pids:?}");
    pids[0]
}

fn kill(pid: u32, sig: althold_runtime::sys::Signal) {
    assert!(
        althold_runtime::sys::signal(pid, sig).expect("signal"),
        "the process was already gone"
    );
}

/// Seconds between the launcher's "died" and "restarted" lines for `role`.
fn restart_latency(log: &str, role: &str) -> Option<f64> {
    let time = |line: &str| -> Option<f64> {
        let ts = line.split_whitespace().next()?;
        let t = ts.split('T').nth(1)?.trim_end_matches('Z');
        let mut parts = t.split(':');
        let (h, m, s): (f64, f64, f64) = (
            parts.next()?.parse().ok()?,
            parts.next()?.parse().ok()?,
            parts.next()?.parse().ok()?,
        );
        Some(h * 3600.0 + m * 60.0 + s)
    };
    let died = log
        .lines()
        .find(|l| l.contains(&format!("the {role} process died")))?;
    let back = log
        .lines()
        .find(|l| l.contains(&format!("restarted the {role} process")))?;
    Some(time(back)? - time(died)?)
}

/// A graph already hovering at its 1 m reference: the faults are injected into a settled flight,
/// not into the take-off transient (which alone swings ±0.1 m for tens of seconds).
fn hovering(tag: &str) -> Graph {
    hovering_with(tag, "")
}

/// [`hovering`] with more config (TOML sections after `[plant]`).
fn hovering_with(tag: &str, more: &str) -> Graph {
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("cfg"));
    let cfg = dir.join("hover.toml");
    std::fs::write(&cfg, format!("[plant]\ny0_m = 1.0\n{more}")).unwrap();
    Graph::start(Path::new(BIN), tag, &["--config", cfg.to_str().unwrap()])
}

fn settle(g: &Graph) {
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(5));
}

fn stop(mut g: Graph) -> (Graph, althold_recorder::mcap_io::Recording) {
    g.signal(althold_runtime::sys::Signal::INT);
    let status = g.wait(Duration::from_secs(20)).expect("up did not stop");
    assert!(status.success(), "{}", g.log());
    assert!(g.children().is_empty(), "orphans");
    assert!(
        shm_leftovers(&g.name).is_empty(),
        "{:?}",
        shm_leftovers(&g.name)
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    (g, rec)
}

fn kill_and_recover(role: &str, must_hold_band: bool) -> althold_recorder::mcap_io::Recording {
    let g = hovering(&format!("f{}", &role[..2]));
    settle(&g);
    let victim = pid_of(&g, role);
    kill(victim, althold_runtime::sys::Signal::KILL);
    std::thread::sleep(Duration::from_secs(4));
    let fresh = pid_of(&g, role);
    assert_ne!(fresh, victim, "a new {role} process");
    let log = g.log();
    let latency = restart_latency(&log, role).unwrap_or_else(|| panic!("no restart in:\n{log}"));
    println!("{role}: SIGKILL -> restarted in {:.0} ms", latency * 1e3);
    assert!(latency < 5.0, "{latency} s");
    let (_g, rec) = stop(g);
    let kinds: Vec<u32> = rec.supervision.iter().map(|(_, e)| e.kind).collect();
    assert!(kinds.contains(&supervision_kind::RESTARTED), "{kinds:?}");
    let mut meas: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
    meas.sort_by_key(|m| m.seq);
    let last = meas.last().unwrap().seq;
    assert!(meas.len() > 120, "the loop ran on after the kill");
    if must_hold_band {
        // Every plant sample from 1 s on (so across the kill and the restart) inside ±0.2 m.
        let worst = meas
            .iter()
            .filter(|m| m.seq >= 15)
            .map(|m| (m.y_m - 1.0).abs())
            .fold(0.0, f64::max);
        println!("{role}: worst |y - 1| across the restart: {worst:.3} m (last k {last})");
        assert!(worst <= 0.2, "{role} restart left the band: {worst}");
    }
    rec
}

#[test]
fn sigkill_of_the_controller_is_survived_inside_the_band() {
    let _share = share(Share::Flight);
    let rec = kill_and_recover("controller", true);
    // No thrust step (the hot-swap bound): the restarted controller's first command continues
    // from the thrust the plant holds, within 3 σ of Δu before the kill.
    let mut cmds: Vec<_> = rec.gnc_commands.iter().map(|(_, c)| *c).collect();
    cmds.sort_by_key(|c| c.seq);
    let first_noop = cmds
        .iter()
        .position(|c| c.flags != 0)
        .expect("the resync answers with NOOPs");
    let takeover = cmds[first_noop..]
        .iter()
        .find(|c| c.flags == 0)
        .expect("it took over");
    let held = rec
        .drone_measurements
        .iter()
        .filter(|(_, m)| m.seq <= takeover.seq)
        .max_by_key(|(_, m)| m.seq)
        .map(|(_, m)| m.applied_u)
        .unwrap();
    let before: Vec<f64> = cmds[..first_noop]
        .windows(2)
        .map(|w| w[1].u - w[0].u)
        .rev()
        .take(60)
        .collect();
    let n = before.len() as f64;
    let mean = before.iter().sum::<f64>() / n;
    let sd = (before.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n).sqrt();
    let jump = (takeover.u - held).abs();
    println!(
        "controller restart: first command {:.4}, plant held {:.4}: |step| {jump:.4} vs 3 sigma {:.4}",
        takeover.u,
        held,
        3.0 * sd
    );
    assert!(
        jump <= 3.0 * sd,
        "a thrust step at the takeover: {jump} > {}",
        3.0 * sd
    );
}

/// What the operator set survives a restart of the process that holds it: a switch, a
/// retune and a reference (the controller), a `link set` (the link); the restart is recorded,
/// `report` starts a segment there and `replay` reproduces the restarted controller.
#[test]
fn a_restarted_controller_and_link_keep_what_the_operator_set() {
    let _share = share(Share::Flight);
    let g = hovering("frs");
    settle(&g);
    let name = g.name.clone();
    for args in [
        vec!["switch", "p"],
        vec!["tune", "--ny", "30", "--lambda", "10"],
        vec!["ref", "1.1"],
        vec!["link", "set", "--uplink", "delay 130ms"],
    ] {
        let mut args = args.clone();
        args.extend(["--name", &name]);
        let (code, out, err) = althold_tests::cli(Path::new(BIN), &args);
        assert_eq!(code, 0, "{args:?}: {out}{err}");
    }
    std::thread::sleep(Duration::from_secs(1));
    let (controller, link) = (pid_of(&g, "controller"), pid_of(&g, "link"));
    kill(controller, althold_runtime::sys::Signal::KILL);
    kill(link, althold_runtime::sys::Signal::KILL);
    for line in [
        "restored the operator's settings",
        "restored the specs in force",
        "resynchronised after a restart",
    ] {
        assert!(
            g.wait_for_log(line, Duration::from_secs(15)),
            "{line}: {}",
            g.log()
        );
    }
    assert_ne!(pid_of(&g, "controller"), controller);
    assert_ne!(pid_of(&g, "link"), link);
    let (_, out, _) = althold_tests::cli(Path::new(BIN), &["status", "--json", "--name", &name]);
    let st: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(st["controller"], "p", "{st}");
    assert_eq!(
        (st["ny"].as_u64(), st["lambda"].as_f64()),
        (Some(30), Some(10.0)),
        "{st}"
    );
    assert_eq!(st["reference_m"].as_f64(), Some(1.1), "{st}");
    assert_eq!(
        (st["switches"].as_u64(), st["retunes"].as_u64()),
        (Some(1), Some(1)),
        "{st}"
    );
    let (_, out, _) =
        althold_tests::cli(Path::new(BIN), &["link", "show", "--json", "--name", &name]);
    let link: serde_json::Value =
        serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(link["uplink"]["spec"], "delay 130ms", "{link}");
    std::thread::sleep(Duration::from_secs(2));
    let (g, rec) = stop(g);
    let restored: Vec<_> = rec
        .events
        .iter()
        .filter(|(_, e)| e.kind == althold_wire::sample::event_kind::RESTORED)
        .collect();
    assert_eq!(restored.len(), 1, "{:?}", rec.events);
    let report = g.report_json(Path::new(BIN), &[]);
    let last = report["segments"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .clone();
    assert_eq!(
        (
            last["controller"].as_str(),
            last["ny"].as_u64(),
            last["from_k"].as_u64()
        ),
        (Some("p"), Some(30), Some(restored[0].1.k)),
        "{report}"
    );
    assert!(
        report["events"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e["kind"] == "restored"),
        "{report}"
    );
    let out = althold_tests::run(Path::new(BIN), &["replay", g.run_dir().to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "replay: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains(" 0 unexplained") || text.contains("0 differing"),
        "{text}"
    );
}

#[test]
fn sigkill_of_the_link_is_survived_inside_the_band() {
    let _share = share(Share::Flight);
    let _ = kill_and_recover("link", true);
}

/// The simulated drone's state survives its plant: the restarted plant continues the flight
/// from the state saved at its predecessor's last tick (the same schedule, the ticks it missed
/// flown unseen), so the loop stays in the band and the numbering goes on.
#[test]
fn sigkill_of_the_plant_is_survived_inside_the_band() {
    let _share = share(Share::Flight);
    let rec = kill_and_recover("plant", true);
    let resumed: Vec<_> = rec
        .supervision
        .iter()
        .filter(|(_, e)| e.kind == supervision_kind::RESUMED)
        .map(|(_, e)| *e)
        .collect();
    assert_eq!(resumed.len(), 1, "{:?}", rec.supervision);
    let r = resumed[0];
    let mut seqs: Vec<u64> = rec.drone_measurements.iter().map(|(_, m)| m.seq).collect();
    seqs.sort_unstable();
    let before = seqs.iter().filter(|&&k| k < r.k).count() as u64;
    let gap = r.k - before;
    println!(
        "plant restart: resumed at k {} after {} ticks flown unseen ({} samples missing)",
        r.k, r.count, gap
    );
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "numbering continues");
    assert!(seqs.contains(&r.k), "the first resumed sample is recorded");
    assert!(
        gap <= u64::from(r.count) + 1,
        "only the unseen ticks are missing"
    );
    // The flight went on: the first sample after the restart is near the last before it (a
    // reset would start at y0 = 1 m with the hover thrust lost).
    let y = |k: u64| {
        rec.drone_measurements
            .iter()
            .find(|(_, m)| m.seq == k)
            .map(|(_, m)| m.y_true_m)
            .unwrap()
    };
    let last_before = *seqs.iter().filter(|&&k| k < r.k).max().unwrap();
    println!(
        "true altitude {:.4} m at k {last_before}, {:.4} m at k {}",
        y(last_before),
        y(r.k),
        r.k
    );
}

#[test]
fn sigkill_of_the_recorder_continues_into_a_new_segment() {
    let _share = share(Share::Flight);
    recorder_killed_once(hovering("frec"));
}

/// Issue 35: the same in the formats that are not the default in real time (CDR + zstd): a
/// restarted recorder finds what its predecessor wrote by the bytes as recorded.
#[test]
fn sigkill_of_the_recorder_loses_nothing_in_json_and_in_lz4() {
    let _share = share(Share::Flight);
    recorder_killed_once(hovering_with(
        "frecj",
        "[recorder]\nencoding = \"json\"\ncompression = \"none\"\n",
    ));
    recorder_killed_once(hovering_with(
        "frecl",
        "[recorder]\ncompression = \"lz4\"\n",
    ));
}

fn recorder_killed_once(g: Graph) {
    settle(&g);
    kill(pid_of(&g, "recorder"), althold_runtime::sys::Signal::KILL);
    std::thread::sleep(Duration::from_secs(3));
    let (g, rec) = stop(g);
    assert_eq!(rec.segments.len(), 2, "{:?}", rec.segments);
    let (code, out, _) = {
        let o = althold_tests::run(Path::new(BIN), &["report", g.run_dir().to_str().unwrap()]);
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            (),
        )
    };
    assert_eq!(code, Some(0));
    assert!(
        out.contains("2 segments stitched") && out.contains("nothing missing"),
        "{out}"
    );
}

/// Five SIGKILLs of the recorder at random moments of a settled hover: the publishers' history
/// gives each restarted recorder what was published while it was down and what its predecessor
/// had not flushed, duplicates are dropped, and `report` counts every channel's published =
/// recorded across the six segments.
#[test]
fn five_recorder_kills_lose_nothing() {
    let _share = share(Share::Flight);
    let g = hovering("frec5");
    settle(&g);
    // A random moment, reproducible from the printed seed.
    let mut x = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos() as u64
        | 1;
    println!("kill moments from seed {x}");
    let mut random_ms = |lo: u64, hi: u64| {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        lo + x % (hi - lo)
    };
    let mut victim = 0;
    for n in 0..6 {
        // The recorder that replaced the last one (the supervisor's backoff doubles: 50 ms …).
        let start = Instant::now();
        let pid = loop {
            let pids = processes_with(&format!("node recorder --config {}", g.run_dir().display()));
            if let [p] = pids[..]
                && p != victim
            {
                break p;
            }
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "no new recorder\n{}",
                g.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        let wait = random_ms(300, 2500);
        std::thread::sleep(Duration::from_millis(wait));
        if n == 5 {
            break;
        }
        println!("kill {}: recorder {pid} after {wait} ms", n + 1);
        kill(pid, althold_runtime::sys::Signal::KILL);
        victim = pid;
    }
    std::thread::sleep(Duration::from_secs(1));
    let (g, rec) = stop(g);
    assert_eq!(rec.segments.len(), 6, "{:?}", rec.segments);
    // Every plant sample once: no gap, no duplicate.
    let mut seqs: Vec<u64> = rec.drone_measurements.iter().map(|(_, m)| m.seq).collect();
    let n = seqs.len();
    seqs.sort_unstable();
    seqs.dedup();
    assert_eq!(seqs.len(), n, "a plant sample recorded twice");
    let (first, last) = (seqs[0], *seqs.last().unwrap());
    assert_eq!(
        last - first + 1,
        n as u64,
        "plant samples missing between {first} and {last}"
    );
    let out = althold_tests::run(
        Path::new(BIN),
        &["report", "--json", g.run_dir().to_str().unwrap()],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let channels = report["channels"].as_object().unwrap();
    let mut lost = Vec::new();
    for (topic, c) in channels {
        let (p, r) = (
            c["published"].as_u64().unwrap(),
            c["recorded"].as_u64().unwrap(),
        );
        println!("  {topic:<24} published {p:>6} recorded {r:>6}");
        if p != r {
            lost.push(format!("{topic}: {p} published, {r} recorded"));
        }
    }
    assert!(lost.is_empty(), "{lost:?}");
    assert_eq!(report["plant_samples_lost"].as_u64(), Some(0));
    let text = althold_tests::run(Path::new(BIN), &["report", g.run_dir().to_str().unwrap()]);
    println!("{}", String::from_utf8_lossy(&text.stdout));
}

/// Acceptance 2: the controller stopped for 3 s: failsafe hold, then hover; the supervisor finds
/// it hung, kills and restarts it; the loop recovers. All of it is in the recording.
#[test]
fn sigstop_of_the_controller_gives_failsafe_hover_then_recovery() {
    let _share = share(Share::Flight);
    let g = hovering("fstop");
    settle(&g);
    let pid = pid_of(&g, "controller");
    kill(pid, althold_runtime::sys::Signal::STOP);
    std::thread::sleep(Duration::from_secs(3));
    // The supervisor may have killed the hung controller by now (and started another): a
    // stopped one is woken, one already gone needs nothing.
    althold_runtime::sys::signal(pid, althold_runtime::sys::Signal::CONT).expect("SIGCONT");
    std::thread::sleep(Duration::from_secs(4));
    let (_g, rec) = stop(g);
    let kinds: Vec<(u32, u32)> = rec
        .supervision
        .iter()
        .map(|(_, e)| (e.kind, e.role))
        .collect();
    println!("events: {kinds:?}");
    let has = |k: u32| kinds.iter().any(|(kind, _)| *kind == k);
    assert!(has(supervision_kind::FAILSAFE_HOLD), "{kinds:?}");
    assert!(has(supervision_kind::FAILSAFE_HOVER), "{kinds:?}");
    assert!(
        has(supervision_kind::HUNG) && has(supervision_kind::RESTARTED),
        "{kinds:?}"
    );
    assert!(has(supervision_kind::FAILSAFE_RESUME), "{kinds:?}");
    let resumed_at = rec
        .supervision
        .iter()
        .filter(|(_, e)| e.kind == supervision_kind::FAILSAFE_RESUME)
        .map(|(_, e)| e.k)
        .max()
        .unwrap();
    let after = rec
        .gnc_commands
        .iter()
        .filter(|(_, c)| c.seq > resumed_at && c.flags == 0)
        .count();
    assert!(
        after > 20,
        "commands flow again after the recovery: {after}"
    );
    let _ = Role::Controller;
}

/// Acceptance 3: kill -9 of the launcher and every child, then `up` again: no manual step.
#[test]
fn kill_9_of_everything_then_up_starts_cleanly() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("k9all");
    let g = Graph::start_named(Path::new(BIN), &name, &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(1));
    let mut all = g.children();
    all.push(g.child.as_ref().unwrap().id());
    for pid in &all {
        kill(*pid, althold_runtime::sys::Signal::KILL);
    }
    let start = Instant::now();
    while all.iter().any(|p| {
        Path::new(&format!("/proc/{p}")).exists()
            && !processes_with(&g.run_dir().display().to_string()).is_empty()
    }) {
        assert!(start.elapsed() < Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        !shm_leftovers(&name).is_empty(),
        "a kill -9 leaves iceoryx2 resources behind…"
    );
    drop(g);
    // … which the next `up` of the same graph cleans up by itself.
    let mut again = Graph::start_named(Path::new(BIN), &name, &["--duration", "2s"]);
    let status = again
        .wait(Duration::from_secs(40))
        .expect("second up did not finish");
    assert!(status.success(), "{}", again.log());
    assert!(again.children().is_empty());
    assert!(
        shm_leftovers(&name).is_empty(),
        "{:?}",
        shm_leftovers(&name)
    );
}

/// Acceptance 4 (control plane): 1000 malformed requests, each refused with a reason; the graph
/// keeps running.
#[test]
fn a_thousand_malformed_control_requests_are_refused_and_the_graph_runs_on() {
    let _share = share(Share::Flight);
    let g = Graph::start(Path::new(BIN), "fmal", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let node = althold_runtime::node::create(&g.name, Role::Tool, 0).unwrap();
    let ctl = ControlClient::new(&node, althold_wire::graph::GNC_CONTROL, 0).unwrap();
    let link = LinkClient::new(&node, althold_wire::graph::LINK_CONTROL, 0).unwrap();
    let mut x: u64 = 12345;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let t0 = Instant::now();
    for i in 0..1000 {
        let r = next();
        if i % 4 == 3 {
            // Link: garbage specs (random words and bytes) or unknown ops.
            let junk: Vec<u8> = (0..(r % 60) as usize)
                .map(|j| (r.rotate_left(j as u32) % 94 + 33) as u8)
                .collect();
            let text = format!("delay {}ms {}", r % 7, String::from_utf8_lossy(&junk));
            let mut req = LinkRequest {
                op: if r % 5 == 0 { 99 } else { LinkOp::Set as u32 },
                set_uplink: 1,
                ..Default::default()
            };
            req.uplink = SpecText::new(&text).unwrap_or_default();
            req.uplink.len = req.uplink.len.max(1);
            let resp = link.call(req, Duration::from_secs(3)).unwrap();
            if resp.is_ok() {
                // A random spec can be valid by chance: put the link back.
                let mut back = LinkRequest {
                    op: LinkOp::Reset as u32,
                    ..Default::default()
                };
                back.set_uplink = 0;
                assert!(link.call(back, Duration::from_secs(3)).unwrap().is_ok());
            } else {
                assert!(!resp.message().is_empty());
            }
            continue;
        }
        let bad = [f64::NAN, f64::INFINITY, -1.0, 1e300, -0.5, 99.0][(r % 6) as usize];
        let req = match r % 5 {
            0 => ControlRequest {
                op: 1000 + (r % 50) as u32,
                ..Default::default()
            },
            1 => ControlRequest {
                op: ControlOp::Switch as u32,
                controller: 7 + (r % 90) as u32,
                ..Default::default()
            },
            2 => ControlRequest {
                op: ControlOp::Tune as u32,
                ny: 0,
                lambda: 5.0,
                ..Default::default()
            },
            3 => ControlRequest {
                op: ControlOp::Tune as u32,
                ny: 25,
                lambda: if bad.is_finite() && bad >= 0.0 {
                    f64::NAN
                } else {
                    bad
                },
                ..Default::default()
            },
            _ => ControlRequest {
                op: ControlOp::Reference as u32,
                y_r_m: bad,
                ..Default::default()
            },
        };
        let resp = ctl.call(req, Duration::from_secs(3)).unwrap();
        assert!(
            !resp.is_ok(),
            "request {req:?} must be refused, got {}",
            resp.message()
        );
        assert!(!resp.message().is_empty());
    }
    println!("1000 malformed requests answered in {:?}", t0.elapsed());
    let status = || {
        ctl.call(
            ControlRequest {
                op: ControlOp::Status as u32,
                ..Default::default()
            },
            Duration::from_secs(3),
        )
        .unwrap()
    };
    let s = status();
    assert!(s.is_ok());
    assert_eq!(
        (s.ny, s.lambda, s.y_r_m, s.switches),
        (25, 5.0, 1.0, 0),
        "nothing changed"
    );
    let processed = s.processed;
    std::thread::sleep(Duration::from_millis(700));
    let s2 = status();
    assert!(s2.processed > processed, "the loop keeps running");
    drop((ctl, link, node));
    let _ = stop(g);
}
