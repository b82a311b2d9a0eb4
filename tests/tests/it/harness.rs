//! The harness itself: a test that fails leaves no process and no shared memory behind for the
//! next run (its folders stay, to be looked at); one that passes leaves no folder. A heavy
//! test's processes yield the CPU to the real-time tests beside it.

use althold_tests::{Share, processes_with, share, shm_leftovers, temp_dir, unique_name};
use std::process::{Command, Stdio};
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

#[test]
fn a_failed_test_leaves_no_process_and_no_shared_memory_and_a_passed_one_no_folder() {
    // The failing test, on a thread of its own as libtest runs each: it starts a graph by hand
    // (no guard stops it) and panics while the graph flies.
    let (tx, rx) = std::sync::mpsc::channel();
    let failing = std::thread::spawn(move || {
        let _share = share(Share::Flight);
        let name = unique_name("leak");
        let dir = temp_dir(&unique_name("leakdir"));
        let log = std::fs::File::create(dir.join("up.log")).expect("log");
        let child = Command::new(BIN)
            .args(["up", "--name", &name, "--duration", "120s", "--record"])
            .arg(dir.join("run"))
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("log"))
            .stderr(log)
            .spawn()
            .expect("start althold up");
        std::mem::forget(child);
        let run = format!("{}/", dir.join("run").display());
        let started = althold_tests::wait_until(Duration::from_secs(60), || {
            let log = std::fs::read_to_string(dir.join("up.log")).unwrap_or_default();
            log.contains("graph connected") && !processes_with(&run).is_empty()
        });
        tx.send((name, dir, started)).expect("send");
        panic!("on purpose: the harness's cleanup after a failed test is under test");
    });
    let (name, dir, started) = rx.recv().expect("the failing test's graph");
    assert!(failing.join().is_err());
    assert!(
        started,
        "the graph did not start: {:?}",
        std::fs::read_to_string(dir.join("up.log"))
    );
    let run = format!("{}/", dir.join("run").display());
    for needle in [&name, &run] {
        assert!(
            processes_with(needle).is_empty(),
            "left running: {:?}",
            processes_with(needle)
        );
    }
    assert!(
        shm_leftovers(&name).is_empty(),
        "left in /dev/shm: {:?}",
        shm_leftovers(&name)
    );
    assert!(
        dir.is_dir(),
        "a failed test's folder is kept, to be looked at"
    );
    std::fs::remove_dir_all(&dir).expect("remove");

    let passing = std::thread::spawn(|| {
        let _share = share(Share::Light);
        temp_dir(&unique_name("kept"))
    });
    let dir = passing.join().expect("the passing test");
    assert!(
        !dir.exists(),
        "a passed test's folder is left: {}",
        dir.display()
    );
}

/// What `nice` (no arguments: the nice value it runs at) prints when the calling thread starts it.
fn nice_of_a_process_started_here() -> i32 {
    let out = Command::new("nice").output().expect("run nice");
    String::from_utf8_lossy(&out.stdout)
        .trim()
        .parse()
        .expect("nice prints a number")
}

/// The nice value of process `pid` (/proc/PID/stat's 19th field).
fn nice_of(pid: u32) -> i32 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("stat");
    let after_name = &stat[stat.rfind(')').expect("stat's name") + 2..];
    after_name
        .split(' ')
        .nth(16)
        .expect("nice")
        .parse()
        .expect("a number")
}

#[test]
fn a_heavy_test_starts_its_processes_at_the_lowest_priority_and_a_lightened_one_does_not() {
    // Only where the priority can be given back (CAP_SYS_NICE: as root, as in CI).
    let yields = rustix::process::geteuid().is_root();
    let mut share = share(Share::Heavy);
    assert_eq!(
        nice_of_a_process_started_here(),
        if yields { 19 } else { 0 }
    );
    // A process tree started while heavy (`paper`, whose flights come later) is given the
    // normal priority, every process of it.
    let mut shell = Command::new("sh")
        .args(["-c", "sleep 30 & wait"])
        .spawn()
        .expect("sh");
    let sleep = || {
        std::fs::read_to_string(format!("/proc/{0}/task/{0}/children", shell.id()))
            .unwrap_or_default()
            .split_whitespace()
            .find_map(|c| c.parse::<u32>().ok())
    };
    assert!(althold_tests::wait_until(Duration::from_secs(5), || sleep(
    )
    .is_some()));
    let sleep = sleep().unwrap();
    assert_eq!(nice_of(sleep), if yields { 19 } else { 0 });
    althold_tests::normal_priority(shell.id());
    assert_eq!((nice_of(shell.id()), nice_of(sleep)), (0, 0));
    let _ = althold_runtime::sys::signal(sleep, althold_runtime::sys::Signal::KILL);
    let _ = shell.kill();
    let _ = shell.wait();
    share.lighten(Share::Flight);
    assert_eq!(nice_of_a_process_started_here(), 0);
}
