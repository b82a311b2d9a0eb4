//! No heap allocation per sample on the data path of any process: the `althold` binary counts
//! allocations (a counting global allocator) and each process reports how many its event loop made.
//! A run five times longer must not allocate more, beyond a small allowance for buffers that grow
//! to their working size a few times (amortised growth, not one allocation per sample).
//! Allocations inside iceoryx2 and the MCAP writer are counted apart and printed: those
//! dependencies allocate on their own data path (see `althold_runtime::alloc_count`).

use althold_tests::{Share, share};
use althold_tests::{shm_leftovers, temp_dir, unique_name};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// Allocations per role (summed over processes) in a lockstep run of `steps` samples.
/// Per role: (althold's own, inside iceoryx2 calls).
fn allocations(steps: u64, extra: &[&str]) -> BTreeMap<String, (u64, u64)> {
    let name = unique_name("alloc");
    let dir = temp_dir(&unique_name("alloc-dir"));
    let reports = dir.join("alloc");
    std::fs::create_dir_all(&reports).unwrap();
    let out = Command::new(BIN)
        .args([
            "up",
            "--lockstep",
            "--steps",
            &steps.to_string(),
            "--name",
            &name,
        ])
        .arg("--record")
        .arg(dir.join("run"))
        .args(extra)
        .env(althold_runtime::alloc_count::REPORT_ENV, &reports)
        .stdin(Stdio::null())
        .output()
        .expect("run althold up");
    assert!(
        out.status.success(),
        "althold up failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(shm_leftovers(&name).is_empty());
    let mut per_role = BTreeMap::new();
    for entry in std::fs::read_dir(&reports).unwrap() {
        let path = entry.unwrap().path();
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        let role = file.split('-').next().unwrap().to_string();
        let text = std::fs::read_to_string(&path).unwrap();
        let mut counts = text.split_whitespace().map(|n| n.parse::<u64>().unwrap());
        let (ours, iceoryx) = (counts.next().unwrap(), counts.next().unwrap());
        let e = per_role.entry(role).or_insert((0, 0));
        e.0 += ours;
        e.1 += iceoryx;
    }
    let _ = std::fs::remove_dir_all(Path::new(&dir));
    per_role
}

fn check(extra: &[&str]) {
    let (short, long) = (400, 2000);
    let a = allocations(short, extra);
    let b = allocations(long, extra);
    for role in ["plant", "link", "controller", "recorder"] {
        assert!(
            a.contains_key(role) && b.contains_key(role),
            "no allocation report from the {role}: {a:?} {b:?}"
        );
    }
    let extra_samples = (long - short) as f64;
    let mut failures = Vec::new();
    for (role, &(n_long, ice_long)) in &b {
        let (n_short, ice_short) = a[role];
        let per_sample = n_long.saturating_sub(n_short) as f64 / extra_samples;
        eprintln!(
            "{role}: {n_short} allocations in {short} samples, {n_long} in {long}; inside \
             dependencies' calls (iceoryx2, mcap) {:.2} per sample",
            ice_long.saturating_sub(ice_short) as f64 / extra_samples
        );
        // Buffers that grow to their working size a few times are fine; once per sample is not.
        let allowed = 0.01;
        if per_sample > allowed {
            failures.push(format!(
                "the {role} allocates {per_sample:.3} times per sample ({n_short} in {short} \
                 samples, {n_long} in {long}); allowed {allowed}"
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn no_allocation_per_sample_in_any_process() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    check(&[]);
}

#[test]
fn no_allocation_per_sample_under_loss_and_jitter() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    check(&[
        "--downlink",
        "loss random 20% delay 100ms 30ms",
        "--uplink",
        "loss random 10% duplicate 5%",
    ]);
}
