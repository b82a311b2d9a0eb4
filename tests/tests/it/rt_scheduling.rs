//! `up --realtime`: the loop's processes run SCHED_FIFO with their memory locked, the others
//! do not; without the privilege `up` refuses before it starts anything.

use althold_tests::{Graph, processes_with};
use althold_tests::{Share, share};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// (scheduling policy, priority) of `pid` from /proc/PID/stat (fields 41 and 40).
fn policy(pid: u32) -> (u32, u32) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let after = stat.rsplit_once(") ").unwrap().1;
    let fields: Vec<&str> = after.split_whitespace().collect();
    // Fields counted from 3 (state) after the command name.
    (
        fields[41 - 3].parse().unwrap(),
        fields[40 - 3].parse().unwrap(),
    )
}

fn locked_kb(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("VmLck:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn permitted() -> bool {
    althold_runtime::rt::check(&althold_config::config::RealtimeConfig {
        priority: 50,
        lock_memory: true,
        ..Default::default()
    })
    .is_ok()
}

#[cfg(feature = "realtime")]
#[test]
fn realtime_schedules_the_loop_processes_only() {
    let _share = share(Share::Flight);
    if !permitted() {
        // The other test checks the refusal; here there is nothing to schedule.
        println!("real-time scheduling is not permitted to this user: checked by the refusal test");
        return;
    }
    let g = Graph::start(Path::new(BIN), "rt", &["--realtime=40", "--duration", "6s"]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let run = g.run_dir();
    for (role, fifo) in [
        ("plant", true),
        ("link", true),
        ("controller", true),
        ("recorder", false),
    ] {
        let pids = processes_with(&format!("node {role} --config {}", run.display()));
        assert_eq!(pids.len(), 1, "{role}");
        let (pol, prio) = policy(pids[0]);
        let kb = locked_kb(pids[0]);
        println!("{role}: policy {pol} priority {prio}, {kb} kB locked");
        if fifo {
            assert_eq!((pol, prio), (libc::SCHED_FIFO as u32, 40), "{role}");
            assert!(kb > 0, "{role}: memory locked");
        } else {
            assert_eq!(pol, libc::SCHED_OTHER as u32, "{role}");
        }
    }
    let mut g = g;
    let status = g.wait(Duration::from_secs(30)).expect("up ends");
    assert!(status.success(), "{}", g.log());
}

/// Without CAP_SYS_NICE (root drops it with capsh; another user has RLIMIT_RTPRIO 0 here),
/// `up --realtime` is an error before anything starts, saying what would permit it.
#[cfg(feature = "realtime")]
#[test]
fn realtime_without_the_privilege_is_refused_before_anything_starts() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("rtno");
    let run = althold_tests::temp_dir(&name).join("run");
    let args = [
        "up",
        "--realtime",
        "--name",
        &name,
        "--duration",
        "2s",
        "--record",
        run.to_str().unwrap(),
    ];
    let root = rustix::process::getuid().is_root();
    let out = if root {
        let capsh = ["/usr/sbin/capsh", "/sbin/capsh", "/usr/bin/capsh"]
            .into_iter()
            .find(|p| Path::new(p).exists())
            .expect("root runs this test through capsh (package libcap2-bin) to drop CAP_SYS_NICE");
        let line = std::iter::once(BIN)
            .chain(args)
            .map(|a| format!("'{a}'"))
            .collect::<Vec<_>>()
            .join(" ");
        Command::new(capsh)
            .args(["--drop=cap_sys_nice", "--", "-c", &line])
            .output()
            .unwrap()
    } else if permitted() {
        println!("this user may use SCHED_FIFO: nothing to refuse");
        return;
    } else {
        Command::new(BIN).args(args).output().unwrap()
    };
    let err = String::from_utf8_lossy(&out.stderr);
    println!("{err}");
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("not permitted") && err.contains("CAP_SYS_NICE"),
        "{err}"
    );
    assert!(!run.exists(), "nothing was started or written");
    assert!(althold_tests::shm_leftovers(&name).is_empty());
}
