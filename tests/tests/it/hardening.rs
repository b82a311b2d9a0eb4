//! Regression tests of the hardening issue: what a new user and an adversary broke. Each test
//! names the item of the issue it checks.

use althold_drone_gateway::protocol::{self, AtCommand, state};
use althold_tests::{Emulator, Graph, cli as run_cli, free_ports, shm_leftovers, unique_name};
use althold_tests::{Share, share};
use std::io::Read;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn bin() -> &'static Path {
    Path::new(BIN)
}

fn cli(args: &[&str]) -> (i32, String, String) {
    run_cli(bin(), args)
}

/// A finished lockstep recording to feed the offline commands.
fn lockstep_run(steps: u64) -> Graph {
    let steps = steps.to_string();
    Graph::run_to_end(
        bin(),
        &unique_name("hrec"),
        &["--lockstep", "--steps", &steps],
    )
}

fn status_json(name: &str) -> serde_json::Value {
    let (code, out, err) = cli(&["status", "--name", name, "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).expect("status JSON")
}

use althold_tests::wait_until;

/// 1: two `up` with the same name started at the same instant: exactly one runs (its recording
/// is its own and whole), the other is refused at once with exit 2, nothing is left behind.
#[test]
fn same_name_graphs_started_together_exactly_one_runs() {
    let _share = share(Share::Light);
    let name = unique_name("race");
    let base = althold_tests::temp_dir(&unique_name("race"));
    for attempt in 0..20 {
        let dirs: Vec<PathBuf> = (0..2)
            .map(|i| base.join(format!("{attempt}-{i}")))
            .collect();
        let children: Vec<_> = dirs
            .iter()
            .map(|d| {
                Command::new(BIN)
                    // The race is in the start; a short run is enough to check the winner's.
                    .args(["up", "--name", &name, "--lockstep", "--steps", "200"])
                    .arg("--record")
                    .arg(d)
                    .stdin(Stdio::null())
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .expect("start up")
            })
            .collect();
        let outs: Vec<_> = children
            .into_iter()
            .map(|c| c.wait_with_output().expect("wait"))
            .collect();
        let codes: Vec<i32> = outs.iter().map(|o| o.status.code().unwrap_or(-1)).collect();
        let winner = codes.iter().position(|&c| c == 0);
        let loser = codes.iter().position(|&c| c == 2);
        let (Some(w), Some(l)) = (winner, loser) else {
            panic!(
                "attempt {attempt}: exit codes {codes:?}\n{}\n{}",
                String::from_utf8_lossy(&outs[0].stderr),
                String::from_utf8_lossy(&outs[1].stderr)
            );
        };
        let err = String::from_utf8_lossy(&outs[l].stderr);
        assert!(err.contains("already running"), "attempt {attempt}: {err}");
        assert!(
            !dirs[l].exists(),
            "the refused run created nothing: {}",
            dirs[l].display()
        );
        let (code, out, err) = cli(&["report", dirs[w].to_str().unwrap(), "--json"]);
        assert_eq!(code, 0, "{err}");
        let r: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(r["plant_samples_recorded"], 200, "attempt {attempt}");
        assert_eq!(
            r["channels"]["drone/0/measurement"]["recorded"], 200,
            "attempt {attempt}: only its own samples"
        );
        assert!(shm_leftovers(&name).is_empty(), "attempt {attempt}");
    }
    assert!(!althold_runtime::node::lock_path(&name).exists());
    let _ = std::fs::remove_dir_all(&base);
}

/// 2: a tuning that fails the closed-loop check of `althold design` is refused (exit 2, nothing
/// changed) on a running graph, in `--at` and in a config file, unless `--force`.
#[cfg(feature = "realtime")]
#[test]
fn unsettled_tunings_are_refused_unless_forced() {
    let _share = share(Share::Light);
    // Recorded into a folder of the test's own (the default, runs/ in the working directory,
    // is the user's).
    let dir = althold_tests::temp_dir(&unique_name("tunerec"));
    let lockstep_with = |extra: &[&str]| {
        let name = unique_name("tune");
        let run = dir.join(&name);
        let mut args = vec!["up", "--name", &name, "--lockstep", "--steps", "100"];
        args.extend(["--record", run.to_str().unwrap()]);
        args.extend_from_slice(extra);
        cli(&args)
    };
    let (code, _, err) = lockstep_with(&["--at", "50:tune=ny=1,lambda=0"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("k = 50") && err.contains("closed-loop check"),
        "{err}"
    );
    let config = althold_tests::config_file("[controller.gmvss]\nny = 2\nlambda = 0.0\n");
    let (code, _, err) = lockstep_with(&["--config", config.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--force"), "{err}");
    let (code, _, err) = lockstep_with(&["--config", config.to_str().unwrap(), "--force"]);
    assert_eq!(code, 0, "--force flies it: {err}");

    let g = Graph::start(bin(), "tune", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let name = g.name.clone();
    let (code, _, err) = cli(&["tune", "--ny", "2", "--lambda", "0", "--name", &name]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("does not settle"), "{err}");
    // Issue 29, defect 7: the reason is whole (it was cut at 200 bytes).
    assert!(err.contains("(--force applies it anyway)"), "{err}");
    let s = status_json(&name);
    assert_eq!(
        (s["ny"].as_u64(), s["lambda"].as_f64()),
        (Some(25), Some(5.0))
    );
    assert_eq!(s["retunes"], 0);
    let (code, out, err) = cli(&[
        "tune", "--ny", "2", "--lambda", "0", "--force", "--name", &name,
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains(&format!("graph \"{name}\"")), "{out}");
    assert!(wait_until(
        Duration::from_secs(3),
        || status_json(&name)["ny"] == 2
    ));
    let _ = std::fs::remove_dir_all(&dir);
}

/// 3: the recorder's file stops growing (RLIMIT_FSIZE lowered on the running recorder: its
/// writes fail with EFBIG, as on a full disk): recording stops with the reason in plain words,
/// the recorder is not restarted, the loop flies in band for 20 s more, `status` and the log say
/// so, and `report` reads what was written.
#[cfg(feature = "realtime")]
#[test]
fn a_full_disk_stops_the_recording_not_the_flight() {
    // One of the longest flights (about 40 s): ahead of the others, not last.
    let _share = althold_tests::share_first(Share::Flight);
    let mut g = Graph::start(bin(), "disk", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let name = g.name.clone();
    // Past the first step's transient (it peaks near 7 s).
    std::thread::sleep(Duration::from_secs(12));
    let s = status_json(&name);
    let recorder = s["processes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["role"] == "recorder")
        .expect("recorder in status")["pid"]
        .as_u64()
        .unwrap() as i32;
    let file = g.run_dir().join("recording.mcap");
    let size = std::fs::metadata(&file).unwrap().len();
    use rustix::process::{Pid, Resource, Rlimit, prlimit};
    prlimit(
        // A pid of 0 would be this process: refused here.
        Some(Pid::from_raw(recorder).expect("the recorder's pid")),
        Resource::Fsize,
        Rlimit {
            current: Some(size),
            maximum: Some(size),
        },
    )
    .expect("prlimit on the recorder");
    let recorder_fault = |s: &serde_json::Value| {
        s["processes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["role"] == "recorder")
            .and_then(|p| p["fault"].as_str().map(str::to_string))
    };
    assert!(
        wait_until(Duration::from_secs(5), || recorder_fault(&status_json(
            &name
        ))
        .is_some()),
        "{}",
        g.log()
    );
    // 20 s of flight after the disk filled: every second, a newer sample, inside the band.
    let mut last_k = 0;
    for _ in 0..20 {
        std::thread::sleep(Duration::from_secs(1));
        let s = status_json(&name);
        let k = s["last_k"].as_u64().unwrap();
        let y = s["last_y_m"].as_f64().unwrap();
        assert!(k > last_k, "the loop goes on: k {k} after {last_k}");
        assert!((y - 1.0).abs() <= 0.2, "y = {y} at k = {k}");
        assert!(
            recorder_fault(&s).is_some_and(|f| f.contains("file size limit")),
            "{s}\n{}",
            g.log()
        );
        for p in s["processes"].as_array().unwrap() {
            assert_eq!(p["restarts"], 0, "nothing restarted: {p}");
        }
        last_k = k;
    }
    g.signal(althold_runtime::sys::Signal::INT);
    let code = g.wait(Duration::from_secs(15)).expect("stop").code();
    let log = g.log();
    assert_eq!(
        code,
        Some(1),
        "an incomplete recording is a failed run: {log}"
    );
    assert!(
        log.contains("recording stopped: file size limit reached"),
        "{log}"
    );
    assert!(log.contains("the recording is incomplete"), "{log}");
    assert!(!log.contains("restarting"), "{log}");
    assert!(!g.run_dir().join("recording.1.mcap").exists());
    let r = g.report_json(bin(), &[]);
    assert_eq!(r["truncated"], true);
    assert!(r["plant_samples_recorded"].as_u64().unwrap() > 100, "{r}");
}

/// A navdata client of the emulator: starts navdata in demo mode, keeps the latest packet.
struct KitClient {
    at: UdpSocket,
    nav: UdpSocket,
    emulator_at: (String, u16),
    seq: u32,
    latest: Option<protocol::Navdata>,
}

impl KitClient {
    fn new(emu: &Emulator) -> KitClient {
        let at = UdpSocket::bind("127.0.0.1:0").unwrap();
        let nav = UdpSocket::bind("127.0.0.1:0").unwrap();
        nav.set_read_timeout(Some(Duration::from_millis(5)))
            .unwrap();
        nav.send_to(&[1, 0, 0, 0], ("127.0.0.1", emu.nav)).unwrap();
        KitClient {
            at,
            nav,
            emulator_at: ("127.0.0.1".into(), emu.at),
            seq: 0,
            latest: None,
        }
    }

    /// One datagram as the AR Drone Simulink Development-Kit sends it: the commands, NUL-padded
    /// to 150 bytes.
    fn send(&mut self, cmds: Vec<AtCommand>) {
        let mut datagram: Vec<u8> = cmds.iter().flat_map(|c| c.encode().into_bytes()).collect();
        assert!(datagram.len() <= 150);
        datagram.resize(150, 0);
        self.at
            .send_to(&datagram, (self.emulator_at.0.as_str(), self.emulator_at.1))
            .unwrap();
    }

    fn next_seq(&mut self) -> u32 {
        self.seq += 1;
        self.seq
    }

    fn drain(&mut self) {
        let mut buf = [0u8; 4096];
        while let Ok(n) = self.nav.recv(&mut buf) {
            if let Ok(nd) = protocol::parse_navdata(&buf[..n]) {
                self.latest = Some(nd);
            }
        }
    }
}

/// 5: a ground station that sends exactly one datagram per 65 ms step (AT*COMWDG + AT*PCMD,
/// 150-byte NUL-padded, like the Simulink kit the paper used) and a plain P controller flies
/// the emulator and settles near the reference (P's steady error allowed). With the old 50 ms
/// watchdog checked per tick every PCMD was zeroed and the drone sat near 0.3 m.
#[cfg(feature = "realtime")]
#[test]
fn a_65_ms_ground_station_flies_the_emulator() {
    let _share = share(Share::Flight);
    let (at, nav, video) = free_ports();
    let emu = Emulator::start(bin(), at, nav, video);
    let mut c = KitClient::new(&emu);
    let config = |c: &mut KitClient| {
        let s = c.next_seq();
        c.send(vec![AtCommand::Config {
            seq: s,
            key: "general:navdata_demo".into(),
            value: "TRUE".into(),
        }]);
    };
    config(&mut c);
    std::thread::sleep(Duration::from_millis(200));
    let s = c.next_seq();
    c.send(vec![AtCommand::Ctrl {
        seq: s,
        mode: 5,
        arg: 0,
    }]);
    let s = c.next_seq();
    c.send(vec![AtCommand::Ref {
        seq: s,
        input: protocol::REF_TAKEOFF,
    }]);
    let (reference, kp) = (1.0_f64, 1.0_f64);
    let period = Duration::from_millis(65);
    let start = Instant::now();
    let mut altitudes = Vec::new();
    for k in 1..=460u32 {
        let deadline = start + period * k;
        std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
        c.drain();
        let y = c
            .latest
            .as_ref()
            .and_then(|n| n.demo.as_ref())
            .map_or(0.0, |d| f64::from(d.altitude_mm) / 1000.0);
        altitudes.push(y);
        let gaz = (kp * (reference - y)).clamp(-1.0, 1.0) as f32;
        let (s1, s2) = (c.next_seq(), c.next_seq());
        c.send(vec![
            AtCommand::Comwdg { seq: s1 },
            AtCommand::Pcmd {
                seq: s2,
                flag: 1,
                roll: 0.0,
                pitch: 0.0,
                gaz,
                yaw: 0.0,
            },
        ]);
    }
    let last = c.latest.as_ref().expect("navdata");
    assert!(last.state & state::FLYING != 0);
    // The last 10 s (about 150 samples).
    let tail = &altitudes[altitudes.len() - 150..];
    let mean = tail.iter().sum::<f64>() / tail.len() as f64;
    println!("65 ms client, P kp = {kp}: mean altitude over the last 10 s {mean:.3} m");
    assert!(
        (mean - reference).abs() < 0.25,
        "settles near the reference: {mean:.3} m"
    );
    assert!(
        tail.iter().all(|y| (y - mean).abs() < 0.2),
        "settled: {tail:?}"
    );
}

fn drone_show(name: &str) -> serde_json::Value {
    let (code, out, err) = cli(&["drone", "show", "--name", name, "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

fn start_gateway_graph(emu: &Emulator, tag: &str, extra: &[&str]) -> Graph {
    let (at, nav) = (emu.at.to_string(), emu.nav.to_string());
    let mut args = vec![
        "--drone",
        "127.0.0.1",
        "--at-port",
        &at,
        "--navdata-port",
        &nav,
    ];
    args.extend(extra);
    let g = Graph::start(bin(), tag, &args);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    g
}

/// 4 and 18: one spoofed `AT*PCMD=4000000000,…` makes the drone ignore the gateway's sequence;
/// the gateway notices (the watchdog bit while it is sending, or a takeoff without effect),
/// resynchronises with seq 1, warns and counts it; `drone takeoff`/`land` report what the drone
/// did, and fail when it does nothing. The report tells commanded landings from failsafe ones
/// and counts samples on the ground apart from lost ones.
#[cfg(feature = "realtime")]
#[test]
fn a_spoofed_sequence_number_cannot_take_the_drone_away() {
    let _share = share(Share::Flight);
    let (at, nav, video) = free_ports();
    let emu = Emulator::start(bin(), at, nav, video);
    let mut g = start_gateway_graph(&emu, "spoof", &[]);
    let name = g.name.clone();
    let spoof = UdpSocket::bind("127.0.0.1:0").unwrap();
    let spoofed = b"AT*PCMD=4000000000,1,0,0,0,0\r";
    // On the ground, once the gateway's own sequence is under way (a spoof before its first
    // command, seq 1, would be undone by that reset): the drone stops taking its commands.
    std::thread::sleep(Duration::from_secs(1));
    spoof.send_to(spoofed, ("127.0.0.1", at)).unwrap();
    let (code, out, err) = cli(&["drone", "takeoff", "--name", &name]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("took off") && out.contains(&name), "{out}");
    assert!(drone_show(&name)["at_resyncs"].as_u64().unwrap() >= 1);
    // In the air, settled: a spoof while flying is noticed from the watchdog bit.
    std::thread::sleep(Duration::from_secs(10));
    let before = drone_show(&name)["at_resyncs"].as_u64().unwrap();
    spoof.send_to(spoofed, ("127.0.0.1", at)).unwrap();
    assert!(
        wait_until(Duration::from_secs(5), || drone_show(&name)["at_resyncs"]
            .as_u64()
            .unwrap()
            > before),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(3));
    let show = drone_show(&name);
    assert_eq!(show["flying"], true, "{show}");
    assert_eq!(show["com_watchdog"], false, "following again: {show}");
    // A commanded land, a pause on the ground, a second flight.
    let (code, out, err) = cli(&["drone", "land", "--name", &name]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("landed"), "{out}");
    std::thread::sleep(Duration::from_secs(3));
    let (code, out, err) = cli(&["drone", "takeoff", "--name", &name]);
    assert_eq!(code, 0, "{out}{err}");
    std::thread::sleep(Duration::from_secs(3));
    // Motors cut: a takeoff cannot take effect, and says so.
    let (code, _, err) = cli(&["drone", "emergency", "--name", &name]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = cli(&["drone", "takeoff", "--name", &name]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("did not take off"), "{err}");
    g.signal(althold_runtime::sys::Signal::INT);
    g.wait(Duration::from_secs(20)).expect("stop");
    let log = g.log();
    assert!(log.contains("reset the AT sequence to 1"), "{log}");

    let r = g.report_json(bin(), &[]);
    let faults = r["faults"].as_array().unwrap();
    assert!(
        faults
            .iter()
            .all(|f| !f["kind"].as_str().unwrap().starts_with("failsafe")),
        "a commanded land is no failsafe: {faults:?}"
    );
    let commands: Vec<&str> = r["drone_commands"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["kind"].as_str().unwrap())
        .collect();
    assert!(commands.contains(&"land (commanded)"), "{commands:?}");
    let on_ground = r["plant_samples_on_ground"].as_u64().unwrap();
    assert!(on_ground >= 30, "3 s on the ground: {on_ground}");
    assert!(r["plant_samples_lost"].as_u64().unwrap() <= 2, "{r}");
    let (_, text, _) = cli(&["report", g.run_dir().to_str().unwrap()]);
    assert!(text.contains("on the ground"), "{text}");
}

/// 6: a clean stop with the drone flying hovers it and lands it, and says so; the emulator then
/// reports it on the ground.
#[cfg(feature = "realtime")]
#[test]
fn a_clean_stop_lands_a_flying_drone() {
    let _share = share(Share::Light);
    let (at, nav, video) = free_ports();
    let emu = Emulator::start(bin(), at, nav, video);
    let mut g = start_gateway_graph(&emu, "land", &["--duration", "6s"]);
    let (code, _, err) = cli(&["drone", "takeoff", "--name", &g.name]);
    assert_eq!(code, 0, "{err}");
    let status = g.wait(Duration::from_secs(40)).expect("stop");
    let log = g.log();
    assert!(status.success(), "{log}");
    assert!(log.contains("hovering, then landing"), "{log}");
    assert!(log.contains("the drone landed"), "{log}");
    let mut c = KitClient::new(&emu);
    assert!(wait_until(Duration::from_secs(3), || {
        c.drain();
        c.latest.is_some()
    }));
    let flying = c.latest.as_ref().unwrap().state & state::FLYING != 0;
    assert!(!flying, "on the ground after the stop");
}

/// 7: an empty later segment (a recorder restarted on a full disk) does not wrap the gap
/// arithmetic; a garbage segment is refused naming the file.
#[test]
fn report_survives_empty_and_garbage_segments() {
    let _share = share(Share::Light);
    let g = lockstep_run(300);
    let run = g.run_dir();
    std::fs::write(run.join("recording.1.mcap"), b"").unwrap();
    let (code, out, err) = cli(&["report", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(!out.contains("18446"), "{out}");
    std::fs::write(run.join("recording.2.mcap"), [7u8; 300]).unwrap();
    let (code, _, err) = cli(&["report", run.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(
        err.contains("recording.2.mcap is not an MCAP file"),
        "{err}"
    );
}

/// 8 and 19: `export` refuses what is not a recording (naming the file, creating nothing),
/// refuses to overwrite CSVs unless `--force`, and writes controller names, no padding
/// columns, and the log time from the start of the run.
#[test]
fn export_checks_its_input_and_its_output() {
    let _share = share(Share::Light);
    let dir = althold_tests::temp_dir(&unique_name("exp"));
    let random: Vec<u8> = (0..5000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    std::fs::write(dir.join("random.mcap"), &random).unwrap();
    std::fs::write(dir.join("empty.mcap"), b"").unwrap();
    let g = lockstep_run(300);
    let real = std::fs::read(g.run_dir().join("recording.mcap")).unwrap();
    std::fs::write(dir.join("cut.mcap"), &real[..100]).unwrap();
    for (file, says) in [
        (dir.join("random.mcap"), "not an MCAP file"),
        (dir.join("empty.mcap"), "is empty"),
        (dir.join("cut.mcap"), "no althold recording"),
        (PathBuf::from("/dev/null"), "is a character device"),
    ] {
        let out_dir = dir.join("csv-bad");
        let (code, _, err) = cli(&[
            "export",
            file.to_str().unwrap(),
            "--csv",
            out_dir.to_str().unwrap(),
        ]);
        assert_eq!(code, 2, "{}: {err}", file.display());
        assert!(
            err.contains(says) && err.contains(file.to_str().unwrap()),
            "{}: {err}",
            file.display()
        );
        assert!(!out_dir.exists());
    }
    let csv = dir.join("csv");
    let (run_s, csv_s) = (
        g.run_dir().to_string_lossy().into_owned(),
        csv.to_string_lossy().into_owned(),
    );
    let export = |extra: &[&str]| {
        let mut args = vec!["export", run_s.as_str(), "--csv", csv_s.as_str()];
        args.extend_from_slice(extra);
        cli(&args)
    };
    let (code, _, err) = export(&[]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = export(&[]);
    assert_eq!(code, 2, "no silent overwrite");
    assert!(err.contains("--force"), "{err}");
    let (code, _, err) = export(&["--force"]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(csv.join("gnc_0_command.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&header[..2], &["log_time_s", "log_time_ns"]);
    assert!(header.iter().all(|h| !h.starts_with('_')), "{header:?}");
    let col = header.iter().position(|h| *h == "controller").unwrap();
    let first: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(first[col], "gmvss");
    let t: f64 = first[0].parse().unwrap();
    assert!(
        (0.0..1.0).contains(&t),
        "seconds since the run started: {t}"
    );
    for f in std::fs::read_dir(&csv).unwrap().flatten() {
        let text = std::fs::read_to_string(f.path()).unwrap();
        assert!(
            !text.lines().next().unwrap().contains("_reserved"),
            "{}",
            f.path().display()
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// 9 and 13: `plot` bounds its size and says plainly what is wrong with the output or window.
#[test]
fn plot_refuses_bad_sizes_folders_and_windows() {
    let _share = share(Share::Light);
    let g = lockstep_run(300);
    let run = g.run_dir();
    let run = run.to_str().unwrap();
    let (code, _, err) = cli(&["plot", run, "--width", "100000", "--height", "100000"]);
    assert_eq!(code, 2);
    assert!(err.contains("pixels"), "{err}");
    let (code, _, err) = cli(&["plot", run, "-o", "/nonexistent-folder/x.png"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("the folder /nonexistent-folder does not exist"),
        "{err}"
    );
    let (code, _, err) = cli(&["plot", run, "--from", "1000"]);
    assert_eq!(code, 2);
    assert!(err.contains("1000.0 s .. the end"), "{err}");
    assert!(!err.contains("Some("), "{err}");
}

/// 10: a closed stdout/stderr never stops a flying graph (the recording is whole), and the
/// printing commands end quietly (SIGPIPE or 0, never a panic).
#[test]
fn a_closed_pipe_does_not_stop_the_graph_or_panic() {
    let _share = share(Share::Light);
    let name = unique_name("pipe");
    let dir = althold_tests::temp_dir(&unique_name("pipe"));
    let run = dir.join("run");
    let mut child = Command::new(BIN)
        .args(["up", "--name", &name, "--lockstep", "--steps", "2000"])
        .arg("--record")
        .arg(&run)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Read one byte of the log, then close both pipes: `up 2>&1 | head -c1`.
    let mut err = child.stderr.take().unwrap();
    let mut one = [0u8; 1];
    let _ = err.read(&mut one);
    drop(err);
    drop(child.stdout.take());
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "{status}");
    let (code, out, e) = cli(&["report", run.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{e}");
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(r["plant_samples_recorded"], 2000);
    assert!(shm_leftovers(&name).is_empty());
    use std::os::unix::process::ExitStatusExt;
    for args in [
        vec!["design"],
        vec!["config"],
        vec![
            "export",
            run.to_str().unwrap(),
            "--csv",
            dir.join("csv").to_str().unwrap(),
            "--force",
        ],
        vec!["report", run.to_str().unwrap()],
    ] {
        let mut c = Command::new(BIN)
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        drop(c.stdout.take());
        let out = c.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(
            out.status.success() || out.status.signal() == Some(libc::SIGPIPE),
            "{args:?}: {:?} {stderr}",
            out.status
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// 11: `--duration 0s` is refused, and orphaned node files of a graph (a process killed while it
/// created its node) are removed by the next `up` of that name.
#[test]
fn zero_duration_is_refused_and_orphaned_node_files_are_cleaned() {
    let _share = share(Share::Light);
    let name = unique_name("zero");
    let (code, _, err) = cli(&["up", "--name", &name, "--duration", "0s"]);
    assert_eq!(code, 2);
    assert!(err.contains("--duration must be longer than 0"), "{err}");
    let orphan = PathBuf::from("/tmp/iceoryx2/nodes/4242424242424242");
    std::fs::create_dir_all(&orphan).unwrap();
    let details = orphan.join(format!(
        "{}node.details",
        althold_wire::iceoryx::prefix(&name)
    ));
    std::fs::write(&details, b"orphan").unwrap();
    let _g = Graph::run_to_end(bin(), &name, &["--lockstep", "--steps", "50"]);
    assert!(!details.exists(), "orphaned node file removed");
    assert!(!orphan.exists());
}

/// 12: drone addresses and ports are checked before anything starts.
#[test]
fn bad_drone_addresses_are_refused_up_front() {
    let _share = share(Share::Light);
    for (args, says) in [
        (vec!["--drone", "300.1.1.1"], "not an IPv4 address"),
        (
            vec!["--drone", "127.0.0.1", "--at-port", "0"],
            "at_port = 0",
        ),
        (
            vec!["--drone", "no such host!"],
            "neither an IPv4 address nor a host name",
        ),
    ] {
        let name = unique_name("addr");
        let mut all = vec!["up", "--name", &name, "--duration", "5s"];
        all.extend(&args);
        let start = Instant::now();
        let (code, _, err) = cli(&all);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(start.elapsed() < Duration::from_secs(5), "refused at once");
        assert!(shm_leftovers(&name).is_empty());
    }
}

/// 13: clear messages for bad times, huge references, long and repeated specs, and one length
/// limit for `up` and `link set`.
#[cfg(feature = "realtime")]
#[test]
fn messages_say_what_is_wrong() {
    let _share = share(Share::Light);
    let name = unique_name("msg");
    let (code, _, err) = cli(&["up", "--name", &name, "--uplink", "delay nanms"]);
    assert_eq!(code, 2);
    assert!(err.contains("not a finite time"), "{err}");
    let (code, _, err) = cli(&[
        "up",
        "--name",
        &name,
        "--uplink",
        "delay 10ms loss 1% delay 20ms",
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("\"delay\" is given twice"), "{err}");
    let long = "loss 1% ".repeat(100);
    let (code, _, err) = cli(&["up", "--name", &name, "--uplink", &long]);
    assert_eq!(code, 2);
    assert!(err.contains("longer than the 240"), "{err}");
    assert!(err.len() < 400, "the long spec is not echoed whole: {err}");
    let g = lockstep_run(50);
    let garbage = althold_tests::temp_dir(&unique_name("garb"));
    std::fs::write(garbage.join("recording.mcap"), [0x5au8; 1000]).unwrap();
    let (code, _, err) = cli(&["report", garbage.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("not an MCAP file"), "{err}");
    drop(g);

    let g = Graph::start(bin(), "msg", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let huge = "x".repeat(100_000);
    let (code, _, err) = cli(&["link", "set", "--uplink", &huge, "--name", &g.name]);
    assert_eq!(code, 2);
    assert!(err.len() < 400, "{} bytes", err.len());
    let (code, _, err) = cli(&["link", "set", "--uplink", &long, "--name", &g.name]);
    assert_eq!(code, 2);
    assert!(err.contains("longer than the 240"), "{err}");
    let (code, _, err) = cli(&["ref", "1e308", "--name", &g.name]);
    assert_eq!(code, 2);
    assert!(err.contains("1e308") && err.len() < 400, "{err}");
    let (code, out, _) = cli(&["status", "--name", &g.name]);
    assert_eq!(code, 0);
    assert!(out.lines().all(|l| l.len() < 200), "{out}");
    // 17: a client says which graph it reached, and a wrong drone id or a missing gateway fail
    // at once.
    assert!(out.contains("launcher pid"), "{out}");
    let start = Instant::now();
    let (code, _, err) = cli(&["switch", "p", "--drone-id", "5", "--name", &g.name]);
    assert_eq!(code, 2);
    assert!(err.contains("there is no drone 5"), "{err}");
    let (code, _, err) = cli(&["drone", "takeoff", "--name", &g.name]);
    assert_eq!(code, 2);
    assert!(err.contains("no drone gateway"), "{err}");
    assert!(
        start.elapsed() < Duration::from_secs(2),
        "{:?}",
        start.elapsed()
    );
    let (code, out, err) = cli(&["switch", "p", "--name", &g.name]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains(&format!("graph \"{}\"", g.name)) && out.contains("launcher pid"),
        "{out}"
    );
}

/// 20: `emulate-drone` started with SIGINT ignored (`&` in a script) still stops on SIGINT, and
/// on SIGTERM.
#[cfg(feature = "realtime")]
#[test]
fn the_emulator_stops_on_sigint_and_sigterm() {
    let _share = share(Share::Light);
    for sig in [
        althold_runtime::sys::Signal::INT,
        althold_runtime::sys::Signal::TERM,
    ] {
        let (at, nav, video) = free_ports();
        let mut child = Command::new("sh")
            .args([
                "-c",
                &format!(
                    "trap '' INT; exec {BIN} emulate-drone --at-port {at} --navdata-port {nav} --video-port {video}"
                ),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        assert!(wait_until(Duration::from_secs(10), || {
            std::net::TcpStream::connect(("127.0.0.1", video)).is_ok()
        }));
        assert!(
            althold_runtime::sys::signal(child.id(), sig).expect("signal"),
            "the process was already gone"
        );
        let stopped = wait_until(Duration::from_secs(3), || {
            child.try_wait().ok().flatten().is_some()
        });
        if !stopped {
            let _ = child.kill();
        }
        let status = child.wait().unwrap();
        assert!(stopped && status.success(), "signal {sig:?}: {status}");
    }
}

/// Files of graph `name` anywhere under iceoryx2's /tmp directory.
fn iceoryx2_tmp_leftovers(name: &str) -> Vec<PathBuf> {
    let prefix = althold_wire::iceoryx::prefix(name);
    let mut found = Vec::new();
    let mut dirs = vec![PathBuf::from("/tmp/iceoryx2")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else if e.file_name().to_string_lossy().starts_with(&prefix) {
                found.push(p);
            }
        }
    }
    found
}

/// A SIGTERM in the first milliseconds of `up` (while the launcher makes its node and starts
/// its children) stops it cleanly, leaving no process and no shared-memory file. Before the fix,
/// a release `up` SIGTERM'd 5 ms in died by the signal (143) with its node made, and left 20
/// files.
#[cfg(feature = "realtime")]
#[test]
fn a_signal_during_the_start_leaves_nothing_behind() {
    let _share = share(Share::Light);
    for ms in [0u64, 2, 5, 10, 20, 40, 80, 160] {
        let name = unique_name("sigstart");
        let dir = althold_tests::temp_dir(&unique_name("sigstartdir"));
        let run = dir.join("run");
        let mut child = Command::new(bin())
            .args(["up", "--name", &name, "--record", run.to_str().unwrap()])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(ms));
        assert!(
            althold_runtime::sys::signal(child.id(), althold_runtime::sys::Signal::TERM)
                .expect("signal"),
            "the process was already gone"
        );
        // Before main() takes signals (the first instant) the default action ends it, which is
        // harmless only if it had made nothing yet: the checks below are what matters.
        let status = child.wait().unwrap();
        // The children's SIGTERM'd ends are reaped by the launcher before it exits.
        let deadline = Instant::now() + Duration::from_secs(5);
        while !althold_tests::processes_with(run.to_str().unwrap()).is_empty()
            && Instant::now() < deadline
        {
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(
            althold_tests::processes_with(run.to_str().unwrap()).is_empty(),
            "{ms} ms: processes left"
        );
        assert!(
            shm_leftovers(&name).is_empty(),
            "{ms} ms ({status}): {:?}",
            shm_leftovers(&name)
        );
        let tmp = iceoryx2_tmp_leftovers(&name);
        assert!(tmp.is_empty(), "{ms} ms ({status}): {tmp:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Issue 29, defect 2: every file althold reads has a bound suited to it, and a device is
/// refused: `/dev/zero` as a config, a profile, a recording. Run under a 4 GiB address-space
/// limit, so that a read without a bound fails in the process instead of filling the machine.
#[test]
fn files_are_read_within_a_bound_and_devices_are_refused() {
    let _share = share(Share::Light);
    use std::os::unix::process::CommandExt;
    let limited = |args: &[&str]| {
        let mut c = Command::new(bin());
        c.args(args).stdin(Stdio::null());
        // SAFETY: between fork and exec only async-signal-safe calls: rustix's setrlimit is
        // one system call, allocating nothing.
        unsafe {
            c.pre_exec(|| {
                let lim = rustix::process::Rlimit {
                    current: Some(4 << 30),
                    maximum: Some(4 << 30),
                };
                rustix::process::setrlimit(rustix::process::Resource::As, lim)?;
                Ok(())
            });
        }
        let out = c.output().expect("run althold");
        (
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let name = unique_name("bound");
    let csv = althold_tests::temp_dir(&unique_name("bcsv"));
    let csv = csv.join("out");
    let cases: Vec<Vec<&str>> = vec![
        vec![
            "up",
            "--name",
            &name,
            "--lockstep",
            "--steps",
            "200",
            "--profile",
            "file:/dev/zero",
        ],
        vec!["up", "--name", &name, "--config", "/dev/zero"],
        vec!["design", "--config", "/dev/zero"],
        vec!["report", "/dev/zero"],
        vec!["plot", "/dev/zero"],
        vec!["export", "/dev/zero", "--csv", csv.to_str().unwrap()],
        vec!["replay", "/dev/zero"],
        vec!["emulate-drone", "--config", "/dev/zero"],
    ];
    for args in &cases {
        let (code, err) = limited(args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(
            err.contains("/dev/zero is a character device"),
            "{args:?}: {err}"
        );
    }
    // A regular file over the bound: named, with the bound.
    let dir = althold_tests::temp_dir(&unique_name("bbig"));
    let big = dir.join("big.toml");
    std::fs::write(&big, vec![b'#'; 2 << 20]).unwrap();
    let (code, err) = limited(&["design", "--config", big.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("more than the 1 MiB a config file may have"),
        "{err}"
    );
    assert!(shm_leftovers(&name).is_empty());
}

/// Issue 29, defect 3: a lockstep run whose external node stops at sample 31 — silent (no
/// heartbeat), or beating but answering nothing — stops with exit 1 naming the node, instead of
/// hanging until a signal; nothing is left behind.
#[test]
fn a_lockstep_run_with_a_stuck_node_stops_and_names_it() {
    let _share = share(Share::Light);
    let node = env!("CARGO_BIN_EXE_althold-test-node");
    let config = althold_tests::config_file("[supervision]\nlockstep_stall_s = 2.0\n");
    for (how, says) in [
        ("silent-at=31", "sent no heartbeat"),
        ("mute-at=31", "sent no proposal for sample k = 31"),
    ] {
        let name = unique_name("stall");
        let run = althold_tests::temp_dir(&unique_name("stallrun")).join("run");
        let out = Command::new(bin())
            .args(["up", "--lockstep", "--steps", "300", "--name", &name])
            .args(["--config", config.to_str().unwrap()])
            .args(["--record", run.to_str().unwrap()])
            .arg("--node")
            .arg(format!("bad={node}"))
            .env("ALTHOLD_TEST_MISBEHAVE", how)
            .stdin(Stdio::null())
            .output()
            .expect("run althold");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{how}: {err}");
        assert!(err.contains("bad") && err.contains(says), "{how}: {err}");
        assert!(
            shm_leftovers(&name).is_empty(),
            "{how}: {:?}",
            shm_leftovers(&name)
        );
        assert!(
            althold_tests::processes_with(run.to_str().unwrap()).is_empty(),
            "{how}: processes left"
        );
    }
}

/// Issue 29, defect 5: two lockstep runs with different names started into one record
/// directory at the same instant: exactly one runs and its recording is its own (one file, its
/// graph's name in its config); the other is refused at once (exit 2).
#[test]
fn two_runs_into_one_record_dir_only_one_gets_it() {
    let _share = share(Share::Light);
    for round in 0..3 {
        let dir = althold_tests::temp_dir(&unique_name("samedir")).join("run");
        let names = [unique_name("rd1"), unique_name("rd2")];
        let children: Vec<_> = names
            .iter()
            .map(|n| {
                Command::new(bin())
                    .args(["up", "--lockstep", "--steps", "200", "--name", n])
                    .args(["--record", dir.to_str().unwrap()])
                    .stdin(Stdio::null())
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .expect("spawn up")
            })
            .collect();
        let outs: Vec<_> = children
            .into_iter()
            .map(|c| c.wait_with_output().unwrap())
            .collect();
        let codes: Vec<_> = outs.iter().map(|o| o.status.code()).collect();
        let winner = codes
            .iter()
            .position(|c| *c == Some(0))
            .unwrap_or_else(|| panic!("round {round}: {codes:?}"));
        let loser = 1 - winner;
        let err = String::from_utf8_lossy(&outs[loser].stderr);
        assert_eq!(codes[loser], Some(2), "round {round}: {err}");
        assert!(err.contains("already holds a run"), "round {round}: {err}");
        assert!(!dir.join("recording.1.mcap").exists(), "round {round}");
        let rec = althold_recorder::mcap_io::read(&dir).unwrap();
        assert_eq!(rec.config().unwrap().graph.name, names[winner]);
        assert_eq!(rec.drone_measurements.len(), 200, "round {round}");
        for n in &names {
            assert!(shm_leftovers(n).is_empty(), "{n}");
        }
    }
}

/// Issue 29, defects 6 and 10: while the gateway flies the emulator, a datagram asking for
/// navdata from another socket, then a flood of 20 000 from 200 sockets, take nothing away
/// (the other sockets get navdata too, the gateway never has to ask again, no sample leaves the
/// band); 300 video connections opened and closed leave no socket behind; and navdata that stops
/// in flight (the emulator stopped for 0.6 s) is noticed, asked for again and recorded.
#[cfg(feature = "realtime")]
#[test]
fn navdata_cannot_be_taken_over_and_video_connections_are_let_go() {
    let _share = share(Share::Flight);
    let (at, nav, video) = free_ports();
    let emu = Emulator::start(bin(), at, nav, video);
    let emu_pid = emu.child.id();
    let mut g = start_gateway_graph(&emu, "navtk", &[]);
    let name = g.name.clone();
    let (code, out, err) = cli(&["drone", "takeoff", "--name", &name]);
    assert_eq!(code, 0, "{out}{err}");
    std::thread::sleep(Duration::from_secs(8));
    let restarts = |n: &str| drone_show(n)["navdata_restarts"].as_u64().unwrap();
    let before = restarts(&name);
    let other = UdpSocket::bind("127.0.0.1:0").unwrap();
    other.send_to(&[1, 0, 0, 0], ("127.0.0.1", nav)).unwrap();
    let flood: Vec<UdpSocket> = (0..200)
        .map(|_| UdpSocket::bind("127.0.0.1:0").unwrap())
        .collect();
    for _ in 0..100 {
        for s in &flood {
            let _ = s.send_to(&[1, 0, 0, 0], ("127.0.0.1", nav));
        }
    }
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(
        restarts(&name),
        before,
        "the gateway kept its navdata: {}",
        g.log()
    );
    let show = drone_show(&name);
    assert!(show["navdata_rate_hz"].as_f64().unwrap() > 10.0, "{show}");
    assert_eq!(show["flying"], true, "{show}");
    // Video: connections the client closes are let go.
    for _ in 0..300 {
        drop(std::net::TcpStream::connect(("127.0.0.1", video)).unwrap());
    }
    std::thread::sleep(Duration::from_millis(500));
    let fds = std::fs::read_dir(format!("/proc/{emu_pid}/fd"))
        .unwrap()
        .count();
    assert!(
        fds < 40,
        "the emulator holds {fds} fds after 300 closed video connections"
    );
    // Navdata that stops in flight: asked for again, recorded.
    assert!(
        althold_runtime::sys::signal(emu_pid, althold_runtime::sys::Signal::STOP).expect("signal"),
        "the process was already gone"
    );
    std::thread::sleep(Duration::from_millis(600));
    assert!(
        althold_runtime::sys::signal(emu_pid, althold_runtime::sys::Signal::CONT).expect("signal"),
        "the process was already gone"
    );
    assert!(
        wait_until(Duration::from_secs(3), || restarts(&name) > before),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(2));
    g.signal(althold_runtime::sys::Signal::INT);
    g.wait(Duration::from_secs(20)).expect("stop");
    assert!(g.log().contains("while flying"), "{}", g.log());
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    assert!(
        rec.supervision
            .iter()
            .any(|(_, e)| e.kind == althold_wire::sample::supervision_kind::NAVDATA_LOST),
        "recorded"
    );
    // In the band from 8 s after the takeoff on, through the flood, up to the blackout. The
    // blackout itself is not a flight a real drone flies: the stopped emulator catches up its
    // 0.6 s in one burst of open-loop steps on the last thrust (measured once at 0.206 m), so
    // after it only the return to the band is asserted.
    let mut t: Vec<(u64, f64)> = rec
        .drone_measurements
        .iter()
        .map(|(t, m)| (*t, (m.y_m - 1.0).abs()))
        .collect();
    t.sort_by_key(|(t, _)| *t);
    let first = t[0].0;
    let blackout = t
        .windows(2)
        .max_by_key(|w| w[1].0 - w[0].0)
        .map(|w| w[0].0)
        .unwrap();
    let gap = t.iter().find(|(x, _)| *x > blackout).unwrap().0 - blackout;
    assert!(
        gap > 400_000_000,
        "the blackout is in the recording: {gap} ns"
    );
    let worst = |from: u64, to: u64| {
        t.iter()
            .filter(|(x, _)| *x > from && *x <= to)
            .map(|(_, e)| *e)
            .fold(0.0, f64::max)
    };
    let flood = worst(first + 8_000_000_000, blackout);
    assert!(flood <= 0.2, "left the band through the flood: {flood}");
    let last = t.last().unwrap().0;
    let after = worst(last - 1_000_000_000, last);
    assert!(
        after <= 0.2,
        "not back in the band after the blackout: {after}"
    );
    drop(other);
}

/// Issue 29, defect 9: the last process of a graph leaves nothing of it in /dev/shm — the
/// children of a SIGKILLed launcher (they stop on its death), and `top` left open while its
/// graph ended (before, both left iceoryx2's node counter `…global_mgmt`).
#[cfg(feature = "realtime")]
#[test]
fn the_last_process_out_leaves_nothing_behind() {
    let _share = share(Share::Light);
    let g = Graph::start(bin(), "lastout", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let run = g.run_dir();
    g.signal(althold_runtime::sys::Signal::KILL);
    assert!(
        wait_until(Duration::from_secs(20), || althold_tests::processes_with(
            run.to_str().unwrap()
        )
        .is_empty()),
        "the children stop with their launcher"
    );
    assert!(
        wait_until(Duration::from_secs(5), || shm_leftovers(&g.name).is_empty()),
        "{:?}",
        shm_leftovers(&g.name)
    );
    drop(g);

    let mut g = Graph::start(bin(), "topout", &[]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let name = g.name.clone();
    let top_cmd = format!("{BIN} top --name {name}");
    let mut top = Command::new("script")
        .args(["-q", "-e", "-c", &top_cmd, "/dev/null"])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("script(1) runs top on a pseudo-terminal");
    let needle = format!("top --name {name}");
    assert!(
        wait_until(Duration::from_secs(10), || althold_tests::processes_with(
            &needle
        )
        .iter()
        .any(|p| std::fs::read(format!("/proc/{p}/cmdline"))
            .is_ok_and(|c| c.starts_with(BIN.as_bytes())))),
        "top runs"
    );
    std::thread::sleep(Duration::from_secs(2));
    g.signal(althold_runtime::sys::Signal::INT);
    assert!(
        g.wait(Duration::from_secs(20)).is_some_and(|s| s.success()),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(1));
    for pid in althold_tests::processes_with(&needle) {
        if std::fs::read(format!("/proc/{pid}/cmdline"))
            .is_ok_and(|c| c.starts_with(BIN.as_bytes()))
        {
            let _ = althold_runtime::sys::signal(pid, althold_runtime::sys::Signal::TERM);
        }
    }
    let _ = top.wait();
    assert!(
        wait_until(Duration::from_secs(5), || shm_leftovers(&name).is_empty()),
        "{:?}",
        shm_leftovers(&name)
    );
}

/// Issue 29, defect 11: a lockstep run whose launcher is SIGKILLed in the middle is reported as
/// stopped before its end (it said "0 lost", as a whole run).
#[test]
fn an_aborted_lockstep_run_is_reported_as_aborted() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let name = unique_name("abort");
    let dir = althold_tests::temp_dir(&unique_name("abortrun"));
    let run = dir.join("run");
    // The children's lines too: they outlive the launcher, and say why if they leave files.
    let log = dir.join("up.log");
    let mut up = Command::new(bin())
        .args(["up", "--lockstep", "--steps", "2000000", "--name", &name])
        .args(["--record", run.to_str().unwrap()])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    // A wait, not a time: a starved machine (nice 19 beside busy tests) writes slowly.
    assert!(
        wait_until(Duration::from_secs(120), || {
            std::fs::metadata(run.join("recording.mcap")).is_ok_and(|m| m.len() > 2 << 20)
        }),
        "no 2 MiB recorded; the graph said:\n{}",
        althold_tests::why_first(&std::fs::read_to_string(&log).unwrap_or_default())
    );
    up.kill().unwrap();
    up.wait().unwrap();
    assert!(wait_until(Duration::from_secs(20), || {
        althold_tests::processes_with(run.to_str().unwrap()).is_empty()
    }));
    let (code, out, err) = cli(&["report", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("stopped before its end"), "{out}");
    assert!(out.contains("of 2000000 steps"), "{out}");
    let (code, out, _) = cli(&["report", run.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0);
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(r["aborted"].is_string(), "{r}");
    // A whole run is not.
    let g = lockstep_run(50);
    let r = g.report_json(bin(), &[]);
    assert!(r["aborted"].is_null(), "{r}");
    assert!(
        wait_until(Duration::from_secs(5), || shm_leftovers(&name).is_empty()),
        "left by the killed launcher's graph: {:?}; its processes said last:\n{}",
        shm_leftovers(&name),
        althold_tests::why_first(&std::fs::read_to_string(&log).unwrap_or_default())
    );
}

/// Issue 29, frictions: flags and values that were taken silently, or refused in clap's words,
/// are refused with what is wrong; a switch to a declared node that does not run is refused at
/// once; the `--json` flags say what they print.
#[cfg(feature = "realtime")]
#[test]
fn frictions_of_the_command_line_are_answered() {
    let _share = share(Share::Light);
    let name = unique_name("fric");
    let y0 = althold_tests::config_file("[plant]\ny0_m = 1e308\n");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["up", "--name", &name, "--realtime=0"],
            "a SCHED_FIFO priority is 1 to 99",
        ),
        (
            vec!["up", "--name", &name, "--drone", ""],
            "--drone needs the drone's address",
        ),
        (
            vec![
                "up",
                "--name",
                &name,
                "--lockstep",
                "--steps",
                "100",
                "--at",
                "5000:ref=1.2",
            ],
            "the run has only 100 samples",
        ),
        (
            vec![
                "up",
                "--name",
                &name,
                "--lockstep",
                "--steps",
                "100",
                "--at",
                "5:tune=ny=5,ny=6",
            ],
            "ny is given twice",
        ),
        (
            vec!["tune", "--ny", "-1", "--name", &name],
            "Ny must be >= 1",
        ),
        (
            vec!["up", "--name", &name, "--at", "-5:ref=1"],
            "\"-5\" is not a sample number",
        ),
        (
            vec!["emulate-drone", "--at", "5:switch=p"],
            "the emulator takes only plant changes",
        ),
        (
            vec!["emulate-drone", "--at", "5:plant=gain=9"],
            "must be in",
        ),
        (
            vec!["up", "--name", &name, "--duration", "-1s"],
            "--duration",
        ),
        (
            vec!["up", "--name", &name, "--config", y0.to_str().unwrap()],
            "plant.y0_m = 1e308",
        ),
        (
            vec!["up", "--name", &name, "--uplink", "delay 60s 60s"],
            "more than the 60 s",
        ),
        (
            vec!["up", "--name", &name, "--uplink", "rate 1e308pps"],
            "faster than",
        ),
    ];
    for (args, says) in &cases {
        let (code, _, err) = cli(args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!err.contains("unexpected argument"), "{args:?}: {err}");
        assert!(err.len() < 600, "{args:?}: {} bytes", err.len());
    }
    for cmd in ["status", "report", "replay"] {
        let (_, out, _) = cli(&[cmd, "--help"]);
        let line = out
            .lines()
            .find(|l| l.trim_start().starts_with("--json"))
            .unwrap();
        assert!(line.trim().len() > "--json".len() + 4, "{cmd}: {line:?}");
    }
    // A declared node that nobody started: the switch is refused at once, nothing changes.
    let g = Graph::start(bin(), "fricnode", &["--node", "pd"]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_secs(1));
    let (code, _, err) = cli(&["switch", "ext:pd", "--name", &g.name]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("ext:pd is not running"), "{err}");
    let s = status_json(&g.name);
    assert_eq!(
        (s["controller"].as_str(), s["switches"].as_u64()),
        (Some("gmvss"), Some(0))
    );
    assert!(
        s["processes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["role"] != "external"),
        "{s}"
    );
}

/// Stops graph `g` whole (its launcher and every process it started) for `secs`, as a machine
/// that freezes (a VM the host stops) or starves it; the launcher goes on first, its processes
/// 0.1 s later, so that it looks before any of them can beat.
fn freeze(g: &Graph, secs: u64) {
    use althold_runtime::sys::{Signal, signal};
    let launcher = g.child.as_ref().expect("the graph runs").id();
    let children = g.children();
    assert!(children.len() >= 4, "{children:?}");
    for &pid in std::iter::once(&launcher).chain(&children) {
        assert!(signal(pid, Signal::STOP).expect("signal"), "{pid} is gone");
    }
    std::thread::sleep(Duration::from_secs(secs));
    let _ = signal(launcher, Signal::CONT);
    std::thread::sleep(Duration::from_millis(100));
    for &pid in &children {
        let _ = signal(pid, Signal::CONT);
    }
}

/// Starts graph `tag` with `args`, freezes it whole for 3 s once connected ([`freeze`]), lets
/// it run 3 s more (past the 2 s a silent process is given, counted from when the launcher went
/// on), stops it with SIGINT and checks that it exited 0; returns it and its log.
fn frozen_run(tag: &str, args: &[&str]) -> (Graph, String) {
    let mut g = Graph::start(bin(), tag, args);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    freeze(&g, 3);
    std::thread::sleep(Duration::from_secs(3));
    g.signal(althold_runtime::sys::Signal::INT);
    let status = g.wait(Duration::from_secs(20)).expect("up ends");
    let log = g.log();
    assert!(status.success(), "{log}");
    (g, log)
}

/// A machine frozen for 3 s (longer than the 2 s of silence that makes a process hung) is not a
/// hung process: the supervisor counts only the silence it was awake to see. It counted the
/// freeze, killed a real-time flight's processes as hung, and stopped a lockstep run (a lockstep
/// benchmark failed so in CI, at fd38779).
#[test]
fn a_frozen_machine_is_not_a_hung_process() {
    let _share = share(Share::Light);
    let (g, log) = frozen_run("frozen", &[]);
    assert!(!log.contains("sent no heartbeat"), "{log}");
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    assert!(
        rec.supervision.iter().all(
            |(_, e)| e.kind != althold_wire::sample::supervision_kind::HUNG
                && e.kind != althold_wire::sample::supervision_kind::RESTARTED
        ),
        "{:?}",
        rec.supervision
    );
}

/// The same in lockstep, where a hung process stops the run (it restarts nothing).
#[test]
fn a_frozen_machine_does_not_stop_a_lockstep_run() {
    // Heavy: it steps as fast as it can for seconds.
    let _share = share(Share::Heavy);
    let (_g, log) = frozen_run("frozenls", &["--lockstep", "--steps", "100000000"]);
    assert!(
        !log.contains("sent no heartbeat") && !log.contains("stalled"),
        "{log}"
    );
}
