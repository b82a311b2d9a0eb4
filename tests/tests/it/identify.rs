//! `althold identify` on excited lockstep flights of the paper's own model through the real
//! graph: the delay, the parameters against the paper's (and the biased first pass), the
//! noise, the fit on another flight, GMVSS designed on what was found, and the refusals.

use althold_tests::{Graph, Share, cli, share, shm_leftovers};
use serde_json::Value;
use std::path::Path;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// The excitation and the reference moves of an identification flight: ±0.3 switching with
/// probability 0.5 keeps the paper's drone within 0.17 m of its reference under P (measured
/// on seeds 1..5); the reference steps give the altitude a spread (std ~0.6 m) that the 4 cm
/// measurement noise does not drown, so a free-run fit can be high.
const EXCITE: &str = "prbs:0.3:p=0.5";
const PROFILE: &str = "steps:1,2.5,0.6,2@30s";

fn fly(tag: &str, seed: u64, extra: &[&str]) -> Graph {
    let seed = seed.to_string();
    let mut args = vec![
        "--lockstep",
        "--steps",
        "3000",
        "--seed",
        &seed,
        "--controller",
        "p",
        "--excite",
        EXCITE,
        "--profile",
        PROFILE,
    ];
    args.extend(extra);
    let g = Graph::run_to_end(Path::new(BIN), &althold_tests::unique_name(tag), &args);
    assert!(shm_leftovers(&g.name).is_empty());
    g
}

fn identify(args: &[&str]) -> Value {
    let mut all = vec!["identify"];
    all.extend(args);
    all.push("--json");
    let (code, out, err) = cli(Path::new(BIN), &all);
    assert_eq!(code, 0, "identify {args:?}: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"))
}

fn f(v: &Value, key: &str, i: usize) -> f64 {
    v[key][i]
        .as_f64()
        .unwrap_or_else(|| panic!("{key}[{i}] in {v}"))
}

/// The acceptance of the identification (issue 31) on seeds 1..5, validated on seed 11's
/// flight; then GMVSS designed on each identified model flies the paper's drone and its
/// Table 1 indexes are within ±30 % of the paper's simulated values.
#[test]
fn identify_finds_the_papers_model_from_excited_flights() {
    let _share = share(Share::Heavy);
    let validation = fly("idv", 11, &[]);
    let val = validation.run_dir();
    let paper1 = [0.9995, 0.0119, 0.0370];
    let paper2 = [-0.0080, 0.1823, 0.5699];
    let (mut within_3se, mut naive_further) = (0, 0);
    let mut nrmse = Vec::new();
    let mut models = Vec::new();
    for seed in 1..=5 {
        let g = fly("id", seed, &[]);
        let run = g.run_dir();
        // Beside the validation run, which lives as long as the test.
        let out = val.with_file_name(format!("model-{seed}.toml"));
        let j = identify(&[
            run.to_str().unwrap(),
            "--validate",
            val.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(j["d"], 6, "seed {seed}: d curve {}", j["d_curve"]);
        assert!(
            (f(&j, "theta1", 0) - paper1[0]).abs() <= 0.002,
            "seed {seed}: {j}"
        );
        assert!(
            (f(&j, "theta2", 0) - paper2[0]).abs() <= 0.002,
            "seed {seed}: {j}"
        );
        for i in [1, 2] {
            let (got, want) = (f(&j, "theta2", i), paper2[i]);
            assert!(
                (got / want - 1.0).abs() <= 0.10,
                "seed {seed}: theta2[{i}] {got} vs {want}"
            );
        }
        if (1..=2).all(|i| (f(&j, "theta1", i) - paper1[i]).abs() <= 3.0 * f(&j, "se1", i)) {
            within_3se += 1;
        }
        // The first pass, on the same regressors, is biased by the measurement noise: its a22
        // is further from the paper's than the second pass's.
        if (f(&j, "naive_theta2", 1) - paper2[1]).abs() > (f(&j, "theta2", 1) - paper2[1]).abs() {
            naive_further += 1;
        }
        let s2v = j["sigma2_v"].as_f64().unwrap();
        assert!(
            (s2v / 0.0016 - 1.0).abs() <= 0.30,
            "seed {seed}: sigma2_v {s2v}"
        );
        // The paper's process noise is 3 orders of magnitude below what the measurement noise
        // puts in the residual: not identifiable from 3000 samples, and said so.
        assert_eq!(j["process_noise"], "prior", "seed {seed}: {j}");
        nrmse.push(j["nrmse_pct"].as_f64().unwrap());
        models.push(out);
    }
    assert!(
        within_3se >= 4,
        "a12, b11 within 3 SE in {within_3se} of 5 seeds"
    );
    assert!(
        naive_further >= 4,
        "the first pass is worse in {naive_further} of 5 seeds only"
    );
    nrmse.sort_by(f64::total_cmp);
    eprintln!("free-run NRMSE on the validation flight: {nrmse:?} %");
    // The third pass (maximum likelihood) made every seed's free run fit: 92.4–92.8 % measured
    // 2026-12-21, where the IV alone gave 82.6 % on seed 5 (b11 1.6 standard errors high).
    assert!(nrmse[0] >= 85.0, "NRMSE {nrmse:?}");

    // GMVSS designed on each identified model, flying the paper's drone ([plant.model]).
    let paper_model = "[plant.model]\nts_s = 0.065\na = [[0.9995, 0.0119], [-0.0080, 0.1823]]\n\
                       b = [0.0370, 0.5699]\ngamma = [[0.0014, 0.0012], [0.0214, 0.0182]]\n\
                       c = [1.0, 0.0]\nsigma2_w = [0.0016, 0.0210]\nsigma2_v = 0.0016\n";
    let want = [1.0e-4, 1.8e-3, 4.3e-3];
    let mut reproduced = 0;
    for (i, m) in models.iter().enumerate() {
        let mut text = std::fs::read_to_string(m).unwrap();
        text.push_str(paper_model);
        let cfg = althold_tests::config_file(&text);
        let mut mean = [0.0; 3];
        for seed in 1..=5 {
            let seed = seed.to_string();
            let g = Graph::run_to_end(
                Path::new(BIN),
                &althold_tests::unique_name("idt1"),
                &[
                    "--lockstep",
                    "--steps",
                    "3000",
                    "--seed",
                    &seed,
                    "--controller",
                    "gmvss",
                    "--config",
                    cfg.to_str().unwrap(),
                ],
            );
            let r = g.report_json(Path::new(BIN), &["--skip", "500"]);
            let s = &r["segments"][0];
            for (j, key) in ["var_du", "var_e", "var_phi"].iter().enumerate() {
                mean[j] += s[key].as_f64().unwrap() / 5.0;
            }
        }
        let ratios = [mean[0] / want[0], mean[2] / want[2]];
        eprintln!(
            "GMVSS on model {}: var_du {:.3e}, var_phi {:.3e} ({:.2}, {:.2} of the paper's)",
            i + 1,
            mean[0],
            mean[2],
            ratios[0],
            ratios[1]
        );
        if ratios.iter().all(|r| (0.7..=1.3).contains(r)) {
            reproduced += 1;
        }
    }
    assert_eq!(
        reproduced, 5,
        "Table 1 reproduced by {reproduced} of 5 models"
    );
}

#[test]
fn identify_refuses_what_it_cannot_identify_and_says_why() {
    let _share = share(Share::Light);
    let short = Graph::run_to_end(
        Path::new(BIN),
        &althold_tests::unique_name("idshort"),
        &["--lockstep", "--steps", "150", "--excite", EXCITE],
    );
    let run = short.run_dir();
    let run = run.to_str().unwrap();
    let refused = |args: &[&str], why: &str| {
        let mut all = vec!["identify", run];
        all.extend(args);
        let (code, out, err) = cli(Path::new(BIN), &all);
        assert_ne!(code, 0, "identify {args:?} succeeded: {out}");
        assert!(err.contains(why), "identify {args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    };
    refused(&[], "too few samples");
    refused(&["--from-k", "100000"], "the recording ends at k =");
    refused(&["--d", "x"], "expected auto or a number");
    refused(&["--d", "40"], "must be within");
    refused(&["--drone-id", "9"], "no measurements of drone 9");
    // An existing output is not overwritten.
    let taken = short.run_dir().join("config.toml");
    refused(&["--out", taken.to_str().unwrap()], "not overwritten");
}

/// The estimator against numpy on the same regressors: the flight's CSV export, the rows and
/// regressors the docs describe, numpy's lstsq for the first pass and two-stage least squares
/// for the second (`tests/python/check_identify.py`) give what `identify --json` gives.
#[test]
fn identify_agrees_with_numpys_lstsq_on_the_same_regressors() {
    let _share = share(Share::Light);
    let g = fly("idnp", 3, &[]);
    let run = g.run_dir();
    let csv = g.dir.join("csv");
    let (code, _, err) = cli(
        Path::new(BIN),
        &[
            "export",
            run.to_str().unwrap(),
            "--csv",
            csv.to_str().unwrap(),
        ],
    );
    assert_eq!(code, 0, "{err}");
    let ours = identify(&[run.to_str().unwrap(), "--d", "6", "--method", "iv"]);
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyenv-numpy");
    let python = althold_tests::python_env(&venv, &["numpy==2.4.6"]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_identify.py");
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(&csv)
        .arg("6")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let numpy: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(ours["samples"], numpy["samples"]);
    for key in ["naive_theta1", "naive_theta2", "iv_theta1", "iv_theta2"] {
        for i in 0..3 {
            let (a, b) = (f(&ours, key, i), f(&numpy, key, i));
            assert!(
                (a - b).abs() <= 1e-9 * b.abs().max(1e-3),
                "{key}[{i}]: althold {a}, numpy {b}"
            );
        }
    }
}

/// An excited flight is still its lockstep twin: the excitation is a function of the seed and
/// the sample, so `replay` reproduces every command (its `excitation` included) bit for bit.
#[test]
fn an_excited_flight_replays_bit_for_bit() {
    let _share = share(Share::Light);
    let g = Graph::run_to_end(
        Path::new(BIN),
        &althold_tests::unique_name("idrp"),
        &[
            "--lockstep",
            "--steps",
            "800",
            "--excite",
            "steps:0.2@1s",
            "--at",
            "300:excite=prbs:0.1",
            "--at",
            "600:excite=off",
        ],
    );
    let run = g.run_dir();
    let (code, out, err) = cli(Path::new(BIN), &["replay", run.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("0 differing samples"), "{out}");
}
