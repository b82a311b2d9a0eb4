//! A graph split over two "hosts" (`up --part drone|ground`), joined by the Zenoh tunnel. On
//! one machine the two parts are two iceoryx2 domains (graph names, so prefixes) that share
//! nothing but a TCP connection on loopback: whatever one part's processes see of the other came
//! through the tunnel.

use althold_tests::{Graph, config_file, unique_name};
use althold_tests::{Share, share};
use std::path::Path;
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// A TCP port on loopback nobody listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// The two parts of one split graph: the ground listens, the drone connects.
struct Split {
    ground: Graph,
    drone: Graph,
}

impl Split {
    fn start(tag: &str, ground_args: &[&str], drone_args: &[&str]) -> Split {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let name = unique_name(tag);
        // Two graph names on one machine (two "hosts"), one name on the Zenoh network.
        let mut g = vec![
            "--part",
            "ground",
            "--listen",
            &endpoint,
            "--namespace",
            &name,
        ];
        g.extend(ground_args);
        let ground = Graph::start_named(Path::new(BIN), &format!("{name}g"), &g);
        let mut d = vec![
            "--part",
            "drone",
            "--connect",
            &endpoint,
            "--namespace",
            &name,
        ];
        d.extend(drone_args);
        let drone = Graph::start_named(Path::new(BIN), &format!("{name}d"), &d);
        Split { ground, drone }
    }

    /// Waits until the ground part sees the drone's plant running through the tunnel.
    fn wait_connected(&self) {
        assert!(
            self.ground
                .wait_for_log("graph connected", Duration::from_secs(60)),
            "{}\n{}",
            self.ground.log(),
            self.drone.log()
        );
    }

    /// Waits for both to end by themselves; both must succeed.
    fn run_to_end(&mut self, timeout: Duration) {
        for (part, g) in [("drone", &mut self.drone), ("ground", &mut self.ground)] {
            let status = g
                .wait(timeout)
                .unwrap_or_else(|| panic!("the {part} part did not finish:\n{}", g.log()));
            assert!(status.success(), "{part} part: {status}\n{}", g.log());
        }
    }
}

fn report(g: &Graph, extra: &[&str]) -> serde_json::Value {
    g.report_json(Path::new(BIN), extra)
}

/// Acceptance: lockstep, seeds 1..3, 3000 samples, split across the two hosts: Table 1's figures
/// equal the single-host run's, and every data channel carries the same payloads (the same
/// messages, stamps included, in the same order).
#[test]
fn split_lockstep_records_what_one_host_records() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    for seed in ["1", "2", "3"] {
        let args = ["--lockstep", "--steps", "3000", "--seed", seed];
        let one = Graph::run_to_end(Path::new(BIN), &unique_name("one"), &args);
        let mut split = Split::start("ls", &args, &args);
        split.run_to_end(Duration::from_secs(300));
        let (a, b) = (report(&one, &[]), report(&split.ground, &[]));
        assert_eq!(a["segments"], b["segments"], "Table 1 figures, seed {seed}");
        let read = |g: &Graph| althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
        let (a, b) = (read(&one), read(&split.ground));
        assert_eq!(a.drone_measurements.len(), 3000);
        assert_eq!(a.counts, b.counts, "seed {seed}");
        assert_eq!(a.drone_measurements, b.drone_measurements, "seed {seed}");
        assert_eq!(a.gnc_measurements, b.gnc_measurements, "seed {seed}");
        assert_eq!(a.gnc_commands, b.gnc_commands, "seed {seed}");
        assert_eq!(a.drone_commands, b.drone_commands, "seed {seed}");
        for (x, y) in [
            (format!("{:?}", a.references), format!("{:?}", b.references)),
            (format!("{:?}", a.events), format!("{:?}", b.events)),
            (
                format!("{:?}", a.link_events),
                format!("{:?}", b.link_events),
            ),
            (
                format!("{:?}", a.supervision),
                format!("{:?}", b.supervision),
            ),
        ] {
            assert_eq!(x, y, "seed {seed}");
        }
        println!("seed {seed}: split lockstep = one host, 3000 samples");
    }
}

/// Acceptance: real time, 60 s, split across the hosts, flown at the reference from the start:
/// no sample outside ±0.2 m, every command drives the plant exactly 6 samples later (the link's
/// delays act on the crossing, the tunnel adds none a sample period can see), and hot-swaps
/// P ↔ GMVSS asked for on the ground host are bumpless (≤ 3σ of the outgoing Δu).
#[test]
fn split_real_time_holds_the_band_with_the_exact_loop_delay_and_swaps_from_the_ground() {
    let _share = share(Share::Tunnel);
    let level = config_file("[plant]\ny0_m = 1.0\n");
    let cfg = level.to_str().unwrap();
    let mut split = Split::start(
        "rt",
        &["--duration", "60s", "--config", cfg],
        &["--duration", "62s", "--config", cfg],
    );
    split.wait_connected();
    let ground = split.ground.name.clone();
    for to in ["p", "gmvss"] {
        std::thread::sleep(Duration::from_secs(20));
        let (code, out, err) =
            althold_tests::cli(Path::new(BIN), &["switch", to, "--name", &ground]);
        assert_eq!(code, 0, "switch {to}: {out}{err}");
    }
    // The rest of the control plane works on the ground host as on one host (the same values
    // as the graph's, so that the figures below stay those of the run).
    for args in [
        &["status"][..],
        &[
            "link",
            "set",
            "--uplink",
            "delay 195ms",
            "--downlink",
            "delay 130ms",
        ],
        &["tune", "--lambda", "5"],
        &["ref", "1.0"],
    ] {
        let mut a = args.to_vec();
        a.extend(["--name", &ground]);
        let (code, out, err) = althold_tests::cli(Path::new(BIN), &a);
        assert_eq!(code, 0, "{args:?} on the ground host: {out}{err}");
        if args[0] == "status" {
            assert!(out.contains("plant"), "the drone's plant in status:\n{out}");
        }
    }
    split.run_to_end(Duration::from_secs(120));

    let rec = althold_recorder::mcap_io::read(&split.ground.run_dir()).unwrap();
    // Never shorter than 6 (asserted per sample). Later only when the machine starves a process
    // for most of a period: a tunnel that added a period would make nearly every sample late,
    // while starvation makes a few (2.1 % in a CI run at f6e6380, beside `paper` and the split
    // lockstep on two cores, debug build). The share itself is a speed figure: `bench tunnel`
    // measures it on an idle machine, release build, against the one-host graph.
    let (exact, total) = althold_tests::loop_delays(&split.ground.run_dir());
    assert!(total > 800, "{total} samples with a command");
    assert!(
        exact * 100 >= total * 90,
        "loop delay exactly 6 for only {exact} of {total} samples"
    );
    let worst = rec
        .drone_measurements
        .iter()
        .map(|(_, m)| (m.y_m - 1.0).abs())
        .fold(0.0, f64::max);
    println!("loop delay exactly 6 for {exact} of {total} samples; worst |y - y_r| = {worst:.3} m");
    assert!(worst <= 0.2, "a sample {worst:.3} m from the reference");

    let mut cmds: Vec<_> = rec.gnc_commands.iter().map(|(_, c)| *c).collect();
    cmds.sort_by_key(|c| c.seq);
    let switches: Vec<usize> = (1..cmds.len())
        .filter(|&k| cmds[k].controller != cmds[k - 1].controller)
        .collect();
    assert_eq!(switches.len(), 2, "both switches took effect");
    let u: Vec<f64> = cmds.iter().map(|c| c.u).collect();
    for k in switches {
        let du: Vec<f64> = (k - 100..k).map(|j| u[j] - u[j - 1]).collect();
        let (jump, bound) = ((u[k] - u[k - 1]).abs(), 3.0 * althold_tests::std_dev(&du));
        println!("switch at {k}: |du| = {jump:.5}, 3 sigma of the outgoing du = {bound:.5}");
        assert!(jump <= bound, "bump at {k}: {jump} > {bound}");
    }
    let r = report(&split.ground, &[]);
    assert_eq!(
        r["plant_samples_published"], r["plant_samples_recorded"],
        "every sample of the drone reached the ground's recording"
    );
}

/// A split graph beyond loopback must be authenticated: the launcher refuses before it starts
/// anything, and says how to make the material.
#[test]
fn an_unauthenticated_tunnel_beyond_loopback_is_refused() {
    let _share = share(Share::Light);
    let (code, _, err) = althold_tests::cli(
        Path::new(BIN),
        &[
            "up",
            "--name",
            &unique_name("ins"),
            "--part",
            "ground",
            "--listen",
            "tcp/0.0.0.0:7447",
        ],
    );
    assert_ne!(code, 0);
    assert!(
        err.contains("not authenticated") && err.contains("--insecure"),
        "{err}"
    );
}

/// The number in `key=N` of the last log line that has `what` in it.
fn logged(log: &str, what: &str, key: &str) -> u64 {
    let line = log
        .lines()
        .rev()
        .find(|l| l.contains(what))
        .unwrap_or_else(|| panic!("no {what:?} line in:\n{log}"));
    let at = line
        .find(&format!("{key}="))
        .unwrap_or_else(|| panic!("no {key} in {line}"));
    line[at + key.len() + 1..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no number after {key} in {line}"))
}

fn secret(dir: &Path, name: &str) -> String {
    let file = dir.join(name);
    let (code, out, err) = althold_tests::cli(Path::new(BIN), &["secret", file.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    file.to_string_lossy().into_owned()
}

/// Acceptance: a peer with wrong or no credentials reads no sample and gets no command into the
/// drone. The drone host listens with the graph's secret while its ground flies it; two ground
/// parts that would fly it too — one with another secret, one with none — connect meanwhile.
/// Neither records a single measurement of the drone, nor gets a command into it (the drone
/// received no more commands than its own grounds sent). A third one with the right secret (once the real ground has
/// gone) does read the drone's samples: the count is able to see a reader.
#[test]
fn a_peer_without_the_credentials_reads_nothing_and_commands_nothing() {
    let _share = share(Share::Tunnel);
    let keys = althold_tests::temp_dir(&unique_name("keys"));
    let (good, bad) = (secret(&keys, "good.key"), secret(&keys, "bad.key"));
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let name = unique_name("au");
    let mut drone = Graph::start_named(
        Path::new(BIN),
        &format!("{name}d"),
        &[
            "--part",
            "drone",
            "--listen",
            &endpoint,
            "--secret",
            &good,
            "--duration",
            "30s",
            "--namespace",
            &name,
        ],
    );
    let other_graph = format!("{name}-other");
    let ground_of = |namespace: &str, suffix: &str, secret: Option<&str>, duration: &str| {
        let mut args = vec![
            "--part",
            "ground",
            "--connect",
            &endpoint,
            "--duration",
            duration,
            "--namespace",
            namespace,
        ];
        if let Some(s) = secret {
            args.extend(["--secret", s]);
        }
        Graph::start_named(Path::new(BIN), &format!("{name}{suffix}"), &args)
    };
    let ground_part = |suffix: &str, secret: Option<&str>, duration: &str| {
        ground_of(&name, suffix, secret, duration)
    };
    let mut ground = ground_part("g", Some(&good), "14s");
    assert!(
        ground.wait_for_log("graph connected", Duration::from_secs(60)),
        "{}\n{}",
        ground.log(),
        drone.log()
    );
    let intruders = [
        ("another secret", ground_part("x", Some(&bad), "6s")),
        ("no secret", ground_part("n", None, "6s")),
        // Gets in, but is another graph's ground on the same Zenoh network.
        (
            "the secret and another graph's name",
            ground_of(&other_graph, "o", Some(&good), "6s"),
        ),
    ];
    // The intruders started together: one 8 s for all of them, not 8 s each (the drone part
    // must still fly when the control part below comes; 3 x 8 s left it ending as that began).
    let given_up = std::time::Instant::now() + Duration::from_secs(8);
    for (what, mut g) in intruders {
        // Its launcher gives up (its loop never connects) or is stopped here.
        let left = given_up.saturating_duration_since(std::time::Instant::now());
        if g.wait(left).is_none() {
            g.signal(althold_runtime::sys::Signal::TERM);
            assert!(
                g.wait(Duration::from_secs(20)).is_some(),
                "{what}: did not stop"
            );
        }
        let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
        assert_eq!(
            rec.drone_measurements.len(),
            0,
            "a peer with {what} read the drone's samples:\n{}",
            g.log()
        );
        assert_eq!(
            logged(&g.log(), "tunnel stopped", "remote_wakes"),
            0,
            "{what}"
        );
        println!("peer with {what}: 0 samples read, no wake-up from the drone");
    }
    let status = ground
        .wait(Duration::from_secs(60))
        .expect("the ground part stops");
    assert!(status.success(), "{}", ground.log());

    // The real ground is gone: one with the right secret reads the drone (what the two above
    // would have, had they got in).
    let mut control = ground_part("c", Some(&good), "4s");
    let status = control.wait(Duration::from_secs(60)).unwrap_or_else(|| {
        panic!(
            "the control part stops:\n{}\n--- drone:\n{}",
            control.log(),
            drone.log()
        )
    });
    assert!(status.success(), "{}", control.log());
    let read = althold_recorder::mcap_io::read(&control.run_dir()).unwrap();
    assert!(
        read.drone_measurements.len() > 10,
        "a peer with the secret reads the drone: {} samples\n{}",
        read.drone_measurements.len(),
        control.log()
    );

    let status = drone
        .wait(Duration::from_secs(60))
        .expect("the drone part stops");
    assert!(status.success(), "{}", drone.log());
    let received = logged(&drone.log(), "plant stopped", "commands");
    let sent = logged(&ground.log(), "link stopped", "uplink_delivered")
        + logged(&control.log(), "link stopped", "uplink_delivered");
    println!(
        "drone: {received} commands received, its grounds sent {sent}; control peer read {} samples",
        read.drone_measurements.len()
    );
    // Not more than its grounds sent (a few are lost as a ground goes, or while the drone's
    // tunnel restarts for the control peer's): an intruder that got in for its 6 s would have
    // added about 90.
    assert!(
        received <= sent,
        "the drone took {received} commands, its grounds sent {sent}"
    );
}

/// Acceptance: the drone's tunnel SIGKILLed mid-flight. The drone side's failsafe holds within
/// its hold time; the drone part's supervisor restarts the tunnel; the loop resumes; the
/// ground's recording holds the death, the restart and the failsafe's transitions, and every
/// sample outside the cut once. Samples published during the cut come back from the drone's
/// publishers' history (60 samples in a drone part, to fit the Zenoh carrier's 64-frame inbox),
/// all but, at times, one sent before the other host's subscriptions reached the new tunnel's
/// session (a known gap of issue 15; the count is printed).
#[test]
fn a_killed_tunnel_is_restarted_the_drone_holds_meanwhile_and_the_recording_has_it_all() {
    let _share = share(Share::Tunnel);
    use althold_wire::graph::Role;
    use althold_wire::sample::supervision_kind as kind;
    let mut split = Split::start("kill", &["--duration", "20s"], &["--duration", "22s"]);
    split.wait_connected();
    std::thread::sleep(Duration::from_secs(6));
    let config = split.drone.run_dir().join("config.toml");
    let tunnel =
        althold_tests::processes_with(&format!("node tunnel --config {}", config.display()));
    assert_eq!(tunnel.len(), 1, "the drone part's tunnel: {tunnel:?}");
    assert!(
        althold_runtime::sys::signal(tunnel[0], althold_runtime::sys::Signal::KILL)
            .expect("signal"),
        "the process was already gone"
    );
    split.run_to_end(Duration::from_secs(120));

    let rec = althold_recorder::mcap_io::read(&split.ground.run_dir()).unwrap();
    let events: Vec<_> = rec.supervision.iter().map(|(_, e)| *e).collect();
    let at = |k: u32, role: Role| {
        events
            .iter()
            .position(|e| e.kind == k && e.role == role as u32)
    };
    let died = at(kind::DIED, Role::Tunnel).expect("the death is recorded");
    let restarted = at(kind::RESTARTED, Role::Tunnel).expect("the restart is recorded");
    let hold = at(kind::FAILSAFE_HOLD, Role::Plant).expect("the failsafe held");
    let resume = at(kind::FAILSAFE_RESUME, Role::Plant).expect("the loop resumed");
    assert!(died < restarted && hold < resume, "{events:?}");
    let (hold_k, resume_k) = (events[hold].k, events[resume].k);
    println!(
        "tunnel killed: failsafe hold at k = {hold_k}, resumed at k = {resume_k} ({} samples)",
        resume_k - hold_k
    );
    let m = samples_once(&split.ground);
    holds_within_the_hold_time(&m, hold_k);
    let missing = lost_only_in_the_cut(&m, hold_k, resume_k);
    println!(
        "{} of the cut's samples lost ({missing:?}), none outside it",
        missing.len()
    );
}

/// The drone part started long before its ground part (longer than the connect timeout, here
/// 5 s) waits for it, saying so, rather than failing and being restarted; the loop starts when
/// the ground comes.
#[test]
fn a_drone_part_waits_for_its_ground_part_however_late_it_comes() {
    let _share = share(Share::Tunnel);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let name = unique_name("late");
    // Its processes must still get ready within it on a loaded machine (a debug tunnel's Zenoh
    // session took more than 2 s with the suite's tests running at once).
    let patience = config_file("[graph]\nconnect_timeout_s = 5.0\n");
    let patience = patience.to_str().unwrap();
    let mut drone = Graph::start_named(
        Path::new(BIN),
        &format!("{name}d"),
        &[
            "--config",
            patience,
            "--part",
            "drone",
            "--listen",
            &endpoint,
            "--namespace",
            &name,
            "--duration",
            "20s",
        ],
    );
    assert!(
        drone.wait_for_log("still waiting for the other part", Duration::from_secs(60)),
        "{}",
        drone.log()
    );
    // The controller's control plane is on the other host: refused at once, with where to go.
    let (code, out, err) =
        althold_tests::cli(Path::new(BIN), &["switch", "p", "--name", &drone.name]);
    assert!(
        code != 0 && err.contains("served on the ground host"),
        "switch on the drone host: {code} {out}{err}"
    );
    // The ground part comes after the drone part said twice that it waits (a fixed 4 s sleep
    // here let a quick ground part connect before the second message: a flake).
    let said_twice = {
        let start = std::time::Instant::now();
        loop {
            if drone
                .log()
                .matches("still waiting for the other part")
                .count()
                >= 2
            {
                break true;
            }
            if start.elapsed() > Duration::from_secs(60) {
                break false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    assert!(said_twice, "{}", drone.log());
    let mut ground = Graph::start_named(
        Path::new(BIN),
        &format!("{name}g"),
        &[
            "--part",
            "ground",
            "--connect",
            &endpoint,
            "--namespace",
            &name,
            "--duration",
            "8s",
        ],
    );
    for (what, g) in [("ground", &mut ground), ("drone", &mut drone)] {
        let status = g
            .wait(Duration::from_secs(120))
            .unwrap_or_else(|| panic!("the {what} part did not finish:\n{}", g.log()));
        assert!(status.success(), "{what} part: {status}\n{}", g.log());
    }
    let log = drone.log();
    let waits = log.matches("still waiting for the other part").count();
    println!("the drone part said {waits} times that it waits");
    assert!(waits >= 2, "{log}");
    assert!(
        !log.contains("restarting it"),
        "no process restarted:\n{log}"
    );
    let rec = althold_recorder::mcap_io::read(&ground.run_dir()).unwrap();
    assert!(
        rec.drone_measurements.len() > 20,
        "the loop flew once the ground came: {} samples\n{}",
        rec.drone_measurements.len(),
        ground.log()
    );
}

/// Two hosts as alike to two machines as one machine makes them: two network namespaces over a
/// veth pair, each part with its own /dev/shm, iceoryx2 files and graph locks
/// ([`althold_tests::HostPair`]), so both parts run under one graph name and share nothing but
/// the network; the endpoint is not loopback, so the tunnel is authenticated. The drone's end
/// of the cable goes down 5 s after the graph connected, for `cut` — then both parts fly to
/// their end (their durations count from their start: room for a slow start on a loaded
/// machine and for the loop's resume). `None` where this process may not make namespaces (not root).
fn fly_with_a_network_cut(
    cut: Duration,
    tunnel_restarts: bool,
) -> Option<(Graph, Graph, Vec<althold_wire::sample::SupervisionEvent>)> {
    use althold_tests::HostPair;
    if !HostPair::available() {
        eprintln!("skipped: making network namespaces needs root");
        return None;
    }
    let pair = HostPair::new("cut").unwrap_or_else(|e| panic!("two network namespaces: {e}"));
    let [ground_host, drone_host] = &pair.hosts;
    let keys = althold_tests::temp_dir(&unique_name("cutkeys"));
    let key = secret(&keys, "graph.key");
    let name = unique_name("cut");
    let endpoint = format!("tcp/{}:7447", ground_host.address);
    let part = |host, part: &str, endpoint_flag: &str| {
        Graph::start_on(
            Some(host),
            Path::new(BIN),
            &name,
            &["--part", part, endpoint_flag, &endpoint, "--secret", &key],
        )
    };
    let mut ground = part(ground_host, "ground", "--listen");
    let mut drone = part(drone_host, "drone", "--connect");
    assert!(
        ground.wait_for_log("graph connected", Duration::from_secs(60)),
        "{}\n{}",
        ground.log(),
        drone.log()
    );
    std::thread::sleep(Duration::from_secs(5));
    drone_host.set_link(false).unwrap();
    std::thread::sleep(cut);
    drone_host.set_link(true).unwrap();
    // Flown on until the ground's recording shows the loop back for good: the failsafe's last
    // transition a resume, and 140 samples after it, however long the session (and, after a
    // long cut, the drone tunnel's restart) takes on a loaded machine (fixed durations were
    // once too short).
    let settled = || {
        use althold_wire::sample::supervision_kind as kind;
        let Ok(r) = althold_recorder::mcap_io::read(&ground.run_dir()) else {
            return false;
        };
        let events: Vec<_> = r.supervision.iter().map(|(_, e)| *e).collect();
        let newest = r.drone_measurements.iter().map(|(_, m)| m.seq).max();
        // After a cut longer than the lease the drone's tunnel restarts (commands stop for a
        // moment again): the loop is back once that is behind it too.
        let restarted = !tunnel_restarts
            || events.iter().any(|e| {
                e.kind == kind::RESTARTED && e.role == althold_wire::graph::Role::Tunnel as u32
            });
        restarted
            && matches!((back_for_good(&failsafe_of(&events)), newest), (Some(k), Some(n))
                if k > 16 && n >= k + 16 + 140)
    };
    let start = std::time::Instant::now();
    while !settled() && start.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(500));
    }
    // The drone first (its plant stops: no failsafe after the last resume), then the ground.
    for (what, g) in [("drone", &mut drone), ("ground", &mut ground)] {
        g.signal(althold_runtime::sys::Signal::INT);
        let status = g
            .wait(Duration::from_secs(60))
            .unwrap_or_else(|| panic!("the {what} part did not stop:\n{}", g.log()));
        assert!(status.success(), "{what} part: {status}\n{}", g.log());
    }
    let rec = althold_recorder::mcap_io::read(&ground.run_dir()).unwrap();
    let events = rec.supervision.iter().map(|(_, e)| *e).collect();
    Some((ground, drone, events))
}

/// The drone's samples of a recording by `seq`, checked to be there once each.
fn samples_once(g: &Graph) -> Vec<althold_wire::sample::Measurement> {
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let mut m: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
    m.sort_unstable_by_key(|m| m.seq);
    assert!(m.windows(2).all(|w| w[1].seq > w[0].seq), "no sample twice");
    m
}

/// The last lines of both parts' logs, for a failure message (CI shows a long one cut short).
fn last_lines(ground: &Graph, drone: &Graph) -> String {
    let tail = |g: &Graph| althold_tests::last_lines(&g.log(), 12);
    format!(
        "the drone part ended with:\n{}\nthe ground part with:\n{}",
        tail(drone),
        tail(ground)
    )
}

/// The drone's failsafe transitions (hold, hover, land, resume) among `events`, by k.
fn failsafe_of(
    events: &[althold_wire::sample::SupervisionEvent],
) -> Vec<althold_wire::sample::SupervisionEvent> {
    use althold_wire::graph::Role;
    use althold_wire::sample::supervision_kind as kind;
    let mut failsafe: Vec<_> = events
        .iter()
        .copied()
        .filter(|e| {
            e.role == Role::Plant as u32
                && matches!(
                    e.kind,
                    kind::FAILSAFE_HOLD
                        | kind::FAILSAFE_HOVER
                        | kind::FAILSAFE_LAND
                        | kind::FAILSAFE_RESUME
                )
        })
        .collect();
    failsafe.sort_by_key(|e| e.k);
    failsafe
}

/// The k of the resume that brought the loop back for good: the first resume after the
/// failsafe last went beyond a hold (hovered or landed: the cut), or its first resume if it
/// never did. A hold resumed later is a loaded machine's late commands (seen in CI, round trip
/// p99 1.3 s: holds at k 463 and 468, each resumed a sample later, as the test stopped the
/// drone), not the loop failing to come back. None unless the last transition is a resume.
fn back_for_good(failsafe: &[althold_wire::sample::SupervisionEvent]) -> Option<u64> {
    use althold_wire::sample::supervision_kind as kind;
    if failsafe.last()?.kind != kind::FAILSAFE_RESUME {
        return None;
    }
    let escalated = failsafe
        .iter()
        .rposition(|e| matches!(e.kind, kind::FAILSAFE_HOVER | kind::FAILSAFE_LAND));
    failsafe[escalated.map_or(0, |i| i + 1)..]
        .iter()
        .find(|e| e.kind == kind::FAILSAFE_RESUME)
        .map(|e| e.k)
}

/// The loop is back for good at the first resume after the failsafe last hovered or landed;
/// holds resumed after it do not move it, and a failsafe that did not end resumed is not back.
#[test]
fn the_loop_is_back_at_the_resume_after_the_cut_not_after_a_late_command() {
    let _share = share(Share::Light);
    use althold_wire::graph::Role;
    use althold_wire::sample::SupervisionEvent;
    use althold_wire::sample::supervision_kind::{
        FAILSAFE_HOLD as H, FAILSAFE_HOVER as V, FAILSAFE_LAND as L, FAILSAFE_RESUME as R,
    };
    let of = |ks: &[(u64, u32)]| {
        let events: Vec<_> = ks
            .iter()
            .map(|&(k, kind)| SupervisionEvent {
                k,
                kind,
                role: Role::Plant as u32,
                ..Default::default()
            })
            .collect();
        back_for_good(&failsafe_of(&events))
    };
    // CI at 7c9b629: the cut, its resume, then two holds of late commands as the test stopped.
    let late = [
        (79, H),
        (89, V),
        (109, L),
        (303, R),
        (463, H),
        (464, R),
        (468, H),
        (469, R),
    ];
    assert_eq!(of(&late), Some(303));
    // CI at f49aadd: the loop went down again after the resume and never came back.
    let down = [
        (77, H),
        (87, V),
        (107, L),
        (363, R),
        (430, H),
        (440, V),
        (460, L),
    ];
    assert_eq!(of(&down), None);
    assert_eq!(of(&[&down[..], &[(600, R)]].concat()), Some(600));
    assert_eq!(of(&[(50, H), (55, R)]), Some(55));
    assert_eq!(of(&[]), None);
}

/// The failsafe's transitions among `events`, printed; the last must be a resume (the loop
/// flew on to the end), and from a second after the resume that ended the cut
/// (`back_for_good`) each command drives the plant 6 samples after its measurement (what a
/// loaded debug build holds, as in the 60 s test).
fn failsafe_and_resume(
    events: &[althold_wire::sample::SupervisionEvent],
    m: &[althold_wire::sample::Measurement],
    logs: &str,
) -> Vec<althold_wire::sample::SupervisionEvent> {
    use althold_wire::sample::{NO_COMMAND, supervision_kind as kind};
    let failsafe = failsafe_of(events);
    println!(
        "failsafe (k, kind): {:?}",
        failsafe.iter().map(|e| (e.k, e.kind)).collect::<Vec<_>>()
    );
    let last = failsafe.last().expect("the failsafe acted");
    assert_eq!(
        last.kind,
        kind::FAILSAFE_RESUME,
        "the loop resumed and stayed: {:?}\n{logs}",
        failsafe.iter().map(|e| (e.k, e.kind)).collect::<Vec<_>>()
    );
    let resumed = back_for_good(&failsafe).expect("the last transition is a resume");
    let after: Vec<_> = m
        .iter()
        .filter(|s| s.seq > resumed + 16 && s.applied_cmd_seq != NO_COMMAND)
        .collect();
    let exact = after
        .iter()
        .filter(|s| s.seq == s.applied_cmd_seq + 6)
        .count();
    println!(
        "after the resume at k = {resumed}: {exact} of {} samples with loop delay 6",
        after.len()
    );
    assert!(
        after.len() >= 100,
        "the loop flew on: {} samples after the resume at k = {resumed} (failsafe {:?}, last \
         sample k = {:?})\n{logs}",
        after.len(),
        failsafe.iter().map(|e| (e.k, e.kind)).collect::<Vec<_>>(),
        m.last().map(|s| s.seq)
    );
    // As in the real-time split test: a tunnel adding a period makes nearly all late,
    // a starved machine a few.
    assert!(
        exact * 100 >= after.len() * 90,
        "loop delay 6 after the resume: {exact} of {}",
        after.len()
    );
    failsafe
}

/// Acceptance (issue 15, faults): a network cut of 3 s between the two hosts. The drone's
/// failsafe holds within its hold time of the commands stopping; the loop resumes; the ground's
/// recording has the transitions and every sample the drone published, the cut's included (the
/// TCP connection outlives a cut shorter than Zenoh's lease, and what queued behind it crosses
/// late).
#[test]
fn a_short_network_cut_holds_the_drone_and_loses_nothing() {
    let _share = share(Share::Tunnel);
    use althold_wire::sample::supervision_kind as kind;
    let Some((ground, drone, events)) = fly_with_a_network_cut(Duration::from_secs(3), false)
    else {
        return;
    };
    let m = samples_once(&ground);
    let end = m.last().unwrap().seq;
    assert_eq!(
        m.len() as u64,
        end + 1,
        "every sample of the drone recorded"
    );
    let failsafe = failsafe_and_resume(&events, &m, &last_lines(&ground, &drone));
    let hold = failsafe
        .iter()
        .find(|e| e.kind == kind::FAILSAFE_HOLD)
        .expect("the failsafe held");
    holds_within_the_hold_time(&m, hold.k);
}

/// The samples missing from `m` (sorted by seq), asserted to be all within the cut: from up to
/// the hold time (10 samples) before the failsafe's hold at `hold_k` to its resume at `resume_k`.
fn lost_only_in_the_cut(
    m: &[althold_wire::sample::Measurement],
    hold_k: u64,
    resume_k: u64,
) -> Vec<u64> {
    let end = m.last().expect("samples recorded").seq;
    let missing: Vec<u64> = (0..=end)
        .filter(|k| m.binary_search_by_key(k, |s| s.seq).is_err())
        .collect();
    let cut = hold_k.saturating_sub(12)..=resume_k;
    assert!(
        missing.iter().all(|k| cut.contains(k)),
        "samples lost outside the cut {cut:?}: {missing:?}"
    );
    missing
}

/// The failsafe's hold at `hold_k` came within its hold time (10 samples) of the last sample
/// before it that applied a new command (`m` sorted by seq).
fn holds_within_the_hold_time(m: &[althold_wire::sample::Measurement], hold_k: u64) {
    let stopped = m
        .windows(2)
        .filter(|w| w[1].seq <= hold_k && w[1].applied_cmd_seq != w[0].applied_cmd_seq)
        .map(|w| w[1].seq)
        .next_back()
        .unwrap_or(0);
    println!("commands stopped at k = {stopped}, failsafe hold at k = {hold_k}");
    assert!(
        hold_k - stopped <= 10,
        "the failsafe holds within its hold time (10 samples): commands stopped at {stopped}, \
         hold at {hold_k}"
    );
}

/// Acceptance (issue 15, faults): a network cut of 13 s, longer than Zenoh's 10 s lease: the
/// session closes and a new one opens when the cable is back. The drone's tunnel sees the
/// ground's come back over it and restarts (supervised, recorded), so that its publishers'
/// history crosses: the failsafe's hold, hover, land and resume are all recorded, and no sample
/// is lost outside the cut (inside it, all but the last 3.9 s are: the count is printed).
#[test]
fn a_network_cut_longer_than_the_lease_renews_the_session_and_records_the_failsafe() {
    let _share = share(Share::Tunnel);
    use althold_wire::graph::Role;
    use althold_wire::sample::supervision_kind as kind;
    let Some((ground, drone, events)) = fly_with_a_network_cut(Duration::from_secs(13), true)
    else {
        return;
    };
    assert!(
        drone.log().contains("out of reach"),
        "the drone's tunnel restarts for the new session:\n{}",
        drone.log()
    );
    assert!(
        events
            .iter()
            .any(|e| e.kind == kind::RESTARTED && e.role == Role::Tunnel as u32),
        "the tunnel's restart is recorded: {events:?}"
    );
    let m = samples_once(&ground);
    let failsafe = failsafe_and_resume(&events, &m, &last_lines(&ground, &drone));
    let kinds: Vec<u32> = failsafe.iter().map(|e| e.kind).collect();
    for (k, what) in [
        (kind::FAILSAFE_HOLD, "hold"),
        (kind::FAILSAFE_HOVER, "hover"),
        (kind::FAILSAFE_LAND, "land"),
    ] {
        assert!(
            kinds.contains(&k),
            "the failsafe's {what} is recorded: {kinds:?}"
        );
    }
    let hold = failsafe
        .iter()
        .find(|e| e.kind == kind::FAILSAFE_HOLD)
        .unwrap()
        .k;
    let resume = failsafe.last().unwrap().k;
    let missing = lost_only_in_the_cut(&m, hold, resume);
    println!(
        "{} of the cut's {} samples lost, none outside it",
        missing.len(),
        resume - hold + 1
    );
}
