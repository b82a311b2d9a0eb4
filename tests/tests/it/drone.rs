//! The AR.Drone 2.0 gateway and the emulator, over real UDP on 127.0.0.1.

use althold_tests::{Emulator, Graph, free_ports};
use althold_tests::{Share, share};
use std::net::UdpSocket;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn cli(args: &[&str]) -> (i32, String, String) {
    althold_tests::cli(Path::new(BIN), args)
}

/// Issue 5, acceptance 1: the PyPI client pyardrone flies the emulator.
#[test]
fn pyardrone_flies_the_emulator_and_every_packet_passes_its_checksum() {
    let _share = share(Share::Flight);
    let (at, nav, video) = free_ports();
    let _emu = Emulator::start(Path::new(BIN), at, nav, video);
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyenv-pyardrone");
    let python = althold_tests::python_env(&venv, &["pyardrone==0.6.1"]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/fly_pyardrone.py");
    let out = Command::new(python)
        .arg(script)
        .args([
            "127.0.0.1",
            &at.to_string(),
            &nav.to_string(),
            &video.to_string(),
        ])
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{text}");
    assert!(out.status.success(), "{text}");
}

fn drone_show(name: &str) -> serde_json::Value {
    let (code, out, err) = cli(&["drone", "show", "--name", name, "--json"]);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

/// Issue 5, acceptances 2 and 3: the graph holds 1 m with GMVSS through the gateway and the
/// emulator in real time, hot-swaps to P and back over the UDP path, and shrugs off a flood of
/// 100 000 junk datagrams from another local port.
#[test]
fn the_graph_flies_the_emulator_through_the_gateway_and_survives_a_flood() {
    // One of the longest flights (about 40 s): ahead of the others, not last.
    let _share = althold_tests::share_first(Share::Flight);
    let (at, nav, video) = free_ports();
    let _emu = Emulator::start(Path::new(BIN), at, nav, video);
    let mut g = Graph::start(
        Path::new(BIN),
        "gw",
        &[
            "--drone",
            "127.0.0.1",
            "--at-port",
            &at.to_string(),
            "--navdata-port",
            &nav.to_string(),
        ],
    );
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let name = g.name.clone();
    let (code, _, err) = cli(&["drone", "takeoff", "--name", &name]);
    assert_eq!(code, 0, "{err}");
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(drone_show(&name)["flying"], true);
    // A drone flown through the gateway is not the simulated plant: `plant set` refuses it.
    let (code, _, err) = cli(&["plant", "set", "gain=0.7", "--name", &name]);
    assert_ne!(code, 0);
    assert!(err.contains("not althold's to change"), "{err}");
    // Settle (the step to 1 m peaks near 7 s), then 20 s: GMVSS, P, GMVSS, and a flood meanwhile.
    std::thread::sleep(Duration::from_secs(12));
    std::thread::sleep(Duration::from_secs(5));
    let (code, _, err) = cli(&["switch", "p", "--name", &name]);
    assert_eq!(code, 0, "{err}");
    let port = drone_show(&name)["navdata_port_local"].as_u64().unwrap() as u16;
    let junk = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let t0 = Instant::now();
    for i in 0..100_000u64 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let len = 1 + (x % 600) as usize;
        let mut datagram = x.to_le_bytes().repeat(len / 8 + 1);
        datagram.truncate(len);
        if i % 10 == 0 {
            // Junk that looks like navdata (right header, random rest).
            datagram[..4.min(len)].copy_from_slice(&0x5566_7788u32.to_le_bytes()[..4.min(len)]);
        }
        let _ = junk.send_to(&datagram, ("127.0.0.1", port));
        let _ = junk.send_to(&datagram, ("127.0.0.1", at)); // and at the drone's AT port
        if i % 25 == 0 {
            // A bounded rate (~25 000 per second per target): the flood is to test the gateway's
            // accounting, not the size of the kernel's socket buffer.
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    println!("flood of 2 x 100000 datagrams sent in {:?}", t0.elapsed());
    std::thread::sleep(Duration::from_secs(4));
    let (code, _, err) = cli(&["switch", "gmvss", "--name", &name]);
    assert_eq!(code, 0, "{err}");
    std::thread::sleep(Duration::from_secs(8));
    let show = drone_show(&name);
    println!("gateway after the flood: {show}");
    assert!(
        show["dropped_foreign"].as_u64().unwrap() >= 99_000,
        "{show}"
    );
    assert_eq!(show["flying"], true, "{show}");
    let (code, _, _) = cli(&["drone", "land", "--name", &name]);
    assert_eq!(code, 0);
    std::thread::sleep(Duration::from_millis(500));
    g.signal(althold_runtime::sys::Signal::INT);
    assert!(
        g.wait(Duration::from_secs(15)).expect("stop").success(),
        "{}",
        g.log()
    );

    let r = g.report_json(Path::new(BIN), &["--skip", "185"]);
    let segs = r["segments"].as_array().unwrap();
    let names: Vec<&str> = segs
        .iter()
        .map(|s| s["controller"].as_str().unwrap())
        .collect();
    println!("segments after settling: {names:?}; {}", r["segments"]);
    assert!(
        names.contains(&"p") && names.contains(&"gmvss"),
        "{names:?}"
    );
    let samples: u64 = segs.iter().map(|s| s["samples"].as_u64().unwrap()).sum();
    assert!(
        samples > 250,
        "about 20 s of samples after settling: {samples}"
    );
    for s in segs {
        assert_eq!(
            s["out_of_band"], 0,
            "every sample after settling inside ±0.2 m: {s}"
        );
    }
    assert!(althold_tests::shm_leftovers(&g.name).is_empty());

    // The gateway's loop statistics (what `bench tunnel` compares with the tunnel): every
    // command it sent after the warm-up, its round trip over the link's 325 ms.
    let stats: althold_runtime::stats::LoopStats = serde_json::from_str(
        &std::fs::read_to_string(g.run_dir().join("loop-0.json")).expect("loop-0.json"),
    )
    .unwrap();
    println!("gateway loop: {stats:?}");
    assert!(stats.commands > 250, "{stats:?}");
    assert!(
        stats.round_trip.p50_us > 325_000.0 && stats.round_trip.p50_us < 400_000.0,
        "{stats:?}"
    );

    // `replay` of an emulator flight: no twin (the drone side was the emulator), but the
    // controller re-fed the recorded measurements gives every command bit for bit, the two
    // switches made over the control plane included.
    let out = althold_tests::run(
        Path::new(BIN),
        &["replay", "--json", g.run_dir().to_str().unwrap()],
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("replay: {}", r["open_loop"]);
    assert_eq!(out.status.code(), Some(0), "{r}");
    assert!(r["closed_loop"].is_null(), "{r}");
    let o = &r["open_loop"];
    assert!(o["commands_compared"].as_u64().unwrap() > 250, "{o}");
    assert_eq!(o["bit_identical"], o["commands_compared"], "{o}");
}
