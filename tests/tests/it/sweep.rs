//! `althold sweep`: the in-process engine and the lockstep graphs give the same rows; an
//! interrupted sweep keeps its rows and a rerun finishes it; the loss sweep reproduces the
//! loss table (BENCHMARKS.md, "Loss-aware control"); the plots are real images.

use althold_tests::{Share, share};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// The data rows of `dir/sweep.csv`, sorted (runs finish in any order).
fn rows(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let mut lines: Vec<String> = text.lines().skip(1).map(str::to_string).collect();
    lines.sort();
    lines
}

fn sweep(args: &[&str]) -> std::process::Output {
    let out = althold_tests::run(Path::new(BIN), &[&["sweep"], args].concat());
    println!("{}", String::from_utf8_lossy(&out.stdout));
    out
}

const SMALL: [&str; 14] = [
    "--seeds",
    "1..2",
    "--controllers",
    "gmvss,gmvss-naive,p",
    "--ny",
    "25",
    "--lambda",
    "5,10",
    "--loss",
    "0,30",
    "--steps",
    "800",
    "--skip",
    "200",
];

#[test]
fn in_process_and_graph_rows_are_identical_and_an_interrupted_sweep_resumes() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let base = althold_tests::temp_dir(&althold_tests::unique_name("sweep"));
    let (a, b) = (base.join("in-process"), base.join("graph"));
    let out = sweep(&[&SMALL[..], &["--in-process", "--out", a.to_str().unwrap()]].concat());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reference = rows(&a);
    // 2 seeds × 2 losses × (2 GMVSS variants × 2 lambdas + P indexed at each lambda).
    assert_eq!(reference.len(), 2 * 2 * (2 * 2 + 2), "{reference:#?}");

    // The graph sweep, interrupted once its first runs are in.
    let mut child = Command::new(BIN)
        .args(["sweep", "--jobs", "2", "--out", b.to_str().unwrap()])
        .args(SMALL)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !b.join("sweep.csv").exists() || rows(&b).len() < 3 {
        assert!(start.elapsed() < Duration::from_secs(120), "no row");
        assert!(
            child.try_wait().unwrap().is_none(),
            "the sweep ended before it was interrupted"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        althold_runtime::sys::signal(child.id(), althold_runtime::sys::Signal::INT)
            .expect("signal"),
        "the process was already gone"
    );
    let status = child.wait().unwrap();
    let kept = rows(&b);
    println!(
        "interrupted: exit {:?}, {} rows kept",
        status.code(),
        kept.len()
    );
    assert_eq!(status.code(), Some(130));
    assert!(
        !kept.is_empty() && kept.len() < reference.len(),
        "{}",
        kept.len()
    );
    for r in &kept {
        assert!(
            reference.contains(r),
            "a kept row differs from the in-process one: {r}"
        );
    }
    // No graph of the sweep is left running, and none left its iceoryx2 resources.
    std::thread::sleep(Duration::from_millis(500));
    assert!(althold_tests::processes_with(b.to_str().unwrap()).is_empty());
    let prefix = format!("alth_sweep{}-", child.id());
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "{left:?}");

    // The rerun skips what is there and finishes: the same rows as the in-process engine, byte
    // for byte.
    let out = sweep(&[&SMALL[..], &["--jobs", "2", "--out", b.to_str().unwrap()]].concat());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("already in"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(rows(&b), reference);

    // A file cut in the middle of a line (a kill during a write) loses that row only.
    let csv = a.join("sweep.csv");
    let mut text = std::fs::read_to_string(&csv).unwrap();
    let cut = text.trim_end().rfind('\n').unwrap();
    text.truncate(cut + 10);
    std::fs::write(&csv, &text).unwrap();
    let out = sweep(&[&SMALL[..], &["--in-process", "--out", a.to_str().unwrap()]].concat());
    assert!(out.status.success());
    assert_eq!(rows(&a), reference);
    let _ = std::fs::remove_dir_all(&base);
}

/// The loss table of BENCHMARKS.md, "Loss-aware control" (lockstep, 3000 samples, 30 % random
/// loss both ways, samples k ≥ 500 outside ±0.2 m): loss-aware 0, 0, 0; naive 215, 620, 286 for seeds 1, 2, 3.
#[test]
fn the_loss_sweep_reproduces_the_readme_table() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("sweeploss"));
    let out = sweep(&[
        "--in-process",
        "--out",
        dir.to_str().unwrap(),
        "--seeds",
        "1..3",
        "--controllers",
        "gmvss,gmvss-naive,p",
        "--ny",
        "25",
        "--lambda",
        "5",
        "--loss",
        "0,10,30",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let oob = |seed: &str, controller: &str| -> u64 {
        rows(&dir)
            .iter()
            .map(|l| l.split(',').collect::<Vec<_>>())
            .find(|f| f[0] == seed && f[1] == controller && f[4] == "30")
            .unwrap()[12]
            .parse()
            .unwrap()
    };
    let naive: Vec<u64> = ["1", "2", "3"]
        .iter()
        .map(|s| oob(s, "gmvss-naive"))
        .collect();
    let aware: Vec<u64> = ["1", "2", "3"].iter().map(|s| oob(s, "gmvss")).collect();
    println!("30 % loss, out of band: loss-aware {aware:?}, naive {naive:?}");
    assert_eq!(naive, [215, 620, 286]);
    assert_eq!(aware, [0, 0, 0]);
    check_png(&dir.join("loss.png"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The default grid's trade-off: the summary says, per Ny, whether σ²Δu falls and σ²e rises
/// with λ within sampling error over the tunings that pass the closed-loop check.
#[test]
fn the_tradeoff_sweep_writes_its_verdict_and_plot() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("sweeptrade"));
    let out = sweep(&[
        "--in-process",
        "--out",
        dir.to_str().unwrap(),
        "--steps",
        "2000",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // 5 seeds × (3 Ny × 6 lambdas GMVSS + P indexed at each).
    assert_eq!(rows(&dir).len(), 5 * 2 * 18);
    let verdicts: Vec<&str> = err.lines().filter(|l| l.contains("GMVSS Ny")).collect();
    println!("{}", verdicts.join("\n"));
    assert_eq!(verdicts.len(), 3, "{err}");
    // The paper's horizon with its lambda and above is stable and monotone.
    assert!(
        verdicts
            .iter()
            .any(|v| v.contains("Ny 25") && v.contains(" monotone in lambda")),
        "{err}"
    );
    let summary = std::fs::read_to_string(dir.join("summary.csv")).unwrap();
    assert!(summary.lines().count() > 30);
    // Every tuning that fails the closed-loop check has the law's own poles outside the unit
    // circle; every step up in λ says whether both its tunings are stable.
    let header: Vec<&str> = summary.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (check, radius, stable_step) = (
        col("closed_loop_check"),
        col("controller_pole_radius"),
        col("step_between_stable_tunings"),
    );
    let gmvss: Vec<Vec<&str>> = summary
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[0] == "gmvss")
        .collect();
    assert_eq!(gmvss.len(), 18);
    assert!(gmvss.iter().any(|f| f[check] == "fail"), "{summary}");
    for f in &gmvss {
        if f[check] == "fail" {
            assert!(f[radius].parse::<f64>().unwrap() > 1.0, "{f:?}");
        }
    }
    assert_eq!(
        gmvss.iter().filter(|f| !f[stable_step].is_empty()).count(),
        15,
        "five steps up in λ per Ny"
    );
    check_png(&dir.join("tradeoff.png"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Under the "real-flight" drone (not its model: less thrust gain, a slower velocity loop, an
/// extra delay sample, a draining thrust offset, ground effect) P, without integral action,
/// keeps a steady-state error; GMVSS, incremental, does not: P's is more than twice GMVSS's.
#[test]
fn p_has_a_steady_state_error_on_a_drone_that_is_not_its_model_and_gmvss_not() {
    // Heavy: CPU-bound (lockstep polling, or many processes) for seconds.
    let _share = share(Share::Heavy);
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("sweepscn"));
    let out = sweep(&[
        "--in-process",
        "--out",
        dir.to_str().unwrap(),
        "--controllers",
        "gmvss,p",
        "--ny",
        "25",
        "--lambda",
        "5",
        "--scenarios",
        "model,real-flight",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mean_abs_e = |controller: &str, scenario: &str| -> f64 {
        let v: Vec<f64> = rows(&dir)
            .iter()
            .map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>())
            .filter(|f| f[1] == controller && f[5] == scenario)
            .map(|f| f[14].parse::<f64>().unwrap().abs())
            .collect();
        assert_eq!(v.len(), 5, "{controller} {scenario}");
        v.iter().sum::<f64>() / 5.0
    };
    let (p, g) = (
        mean_abs_e("p", "real-flight"),
        mean_abs_e("gmvss", "real-flight"),
    );
    println!(
        "steady-state error, real-flight: P {p:.4} m, GMVSS {g:.4} m; on the model: P {:.4} m, GMVSS {:.4} m",
        mean_abs_e("p", "model"),
        mean_abs_e("gmvss", "model")
    );
    assert!(p > 2.0 * g, "P {p} vs GMVSS {g}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn check_png(path: &Path) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (1000, 700));
    let px = info.color_type.samples();
    let colours: std::collections::HashSet<&[u8]> = buf[..info.buffer_size()].chunks(px).collect();
    assert!(
        colours.len() > 20,
        "{}: only {} colours",
        path.display(),
        colours.len()
    );
}
