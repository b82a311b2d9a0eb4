//! Recordings people can open: the Python `mcap` reader, crash safety, plots, CSV, A/B reports.

use althold_tests::Graph;
use althold_tests::{Share, share};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn cli(args: &[&str]) -> (i32, String, String) {
    althold_tests::cli(Path::new(BIN), args)
}

fn lockstep(tag: &str, args: &[&str]) -> Graph {
    Graph::run_to_end(Path::new(BIN), &althold_tests::unique_name(tag), args)
}

/// Issue 6, acceptance 1: the PyPI `mcap` package reads every channel, schema, count and value.
#[cfg(feature = "realtime")]
#[test]
fn python_mcap_reader_agrees_with_what_was_published() {
    let _share = share(Share::Light);
    let g = lockstep(
        "py",
        &[
            "--lockstep",
            "--steps",
            "600",
            "--at",
            "300:switch=p",
            "--uplink",
            "delay 195ms loss random 10%",
        ],
    );
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let mut first: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    let mut last: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    althold_recorder::mcap_io::scan(&g.run_dir(), |m| {
        let v: serde_json::Value = serde_json::from_slice(m.data)?;
        first
            .entry(m.topic.to_string())
            .or_insert_with(|| v.clone());
        last.insert(m.topic.to_string(), v);
        Ok(())
    })
    .unwrap();
    let mut channels = serde_json::Map::new();
    for (topic, published) in &rec.published {
        assert_eq!(
            rec.counts[topic], *published,
            "{topic}: every published sample recorded"
        );
        channels.insert(
            topic.clone(),
            serde_json::json!({
                "published": published,
                "first": first.get(topic).cloned().unwrap_or_default(),
                "last": last.get(topic).cloned().unwrap_or_default(),
            }),
        );
    }
    assert_eq!(rec.published["drone/0/measurement"], 600);
    let expected = g.dir.join("expected.json");
    std::fs::write(
        &expected,
        serde_json::json!({ "channels": channels }).to_string(),
    )
    .unwrap();
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyenv-mcap");
    let python = althold_tests::python_env(&venv, &["mcap==1.6.0"]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_recording.py");
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(g.run_dir().join("recording.mcap"))
        .arg(&expected)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{}", String::from_utf8_lossy(&out.stdout));
}

/// Issue 6, acceptance 2: `kill -9` of the recorder leaves a file `report` reads, ≤ 1 s lost.
#[cfg(feature = "realtime")]
#[test]
fn a_killed_recorder_leaves_a_readable_file_losing_at_most_a_second() {
    let _share = share(Share::Flight);
    // Restarts off, so the file the killed recorder left is the whole recording.
    let cfg = althold_tests::config_file(althold_tests::NO_RESTARTS);
    let mut g = Graph::start(Path::new(BIN), "k9", &["--config", cfg.to_str().unwrap()]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    std::thread::sleep(Duration::from_millis(3500));
    let needle = format!("node recorder --config {}", g.run_dir().display());
    let pids = althold_tests::processes_with(&needle);
    assert_eq!(pids.len(), 1);
    // SAFETY: the recorder of this test's own graph.
    unsafe { libc::kill(pids[0] as i32, libc::SIGKILL) };
    let status = g.wait(Duration::from_secs(15)).expect("up did not notice");
    assert_eq!(status.code(), Some(1), "{}", g.log());
    let log = g.log();
    let plant_samples: u64 = log
        .lines()
        .find_map(|l| l.split("samples=").nth(1))
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no plant summary in:\n{log}"));
    let r = g.report_json(Path::new(BIN), &[]);
    assert_eq!(r["truncated"], true);
    let recorded = r["plant_samples_recorded"].as_u64().unwrap();
    let lost = plant_samples - recorded;
    println!(
        "plant published {plant_samples}, the killed recorder's file holds {recorded}: {lost} lost"
    );
    // 1 s of samples at 65 ms is 15.4; the plant may take one more step before it is stopped.
    assert!(lost <= 17, "lost {lost} samples (> 1 s)");
    let (_, text, _) = cli(&["report", g.run_dir().to_str().unwrap()]);
    assert!(text.contains("cut short"), "{text}");
}

/// Issue 6, acceptance 3: a readable PNG (checked by eye during development) that is a valid,
/// non-trivial image: the right size and many colours (band, reference, two controllers, text).
#[test]
fn plot_writes_a_valid_non_trivial_png_and_svg() {
    let _share = share(Share::Light);
    let g = lockstep(
        "plot",
        &[
            "--lockstep",
            "--steps",
            "1200",
            "--at",
            "600:switch=p",
            "--at",
            "900:switch=gmvss",
        ],
    );
    let png = g.dir.join("fig.png");
    let (code, _, err) = cli(&[
        "plot",
        g.run_dir().to_str().unwrap(),
        "-o",
        png.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let decoder = png::Decoder::new(std::fs::File::open(&png).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (1400, 1000));
    let px = info.color_type.samples();
    let colours: std::collections::HashSet<&[u8]> = buf[..info.buffer_size()].chunks(px).collect();
    assert!(
        colours.len() > 50,
        "only {} colours: an empty plot?",
        colours.len()
    );
    let blue = buf.chunks(px).filter(|c| c[0] < 80 && c[2] > 150).count();
    let red = buf
        .chunks(px)
        .filter(|c| c[0] > 180 && c[1] < 80 && c[2] < 80)
        .count();
    assert!(
        blue > 2000 && red > 2000,
        "both controllers drawn: blue {blue}, red {red}"
    );
    let svg = g.dir.join("fig.svg");
    let (code, _, err) = cli(&[
        "plot",
        g.run_dir().to_str().unwrap(),
        "--transient",
        "-o",
        svg.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("<svg") && text.contains("time [s]") && text.contains("altitude [m]"));
    let (code, _, err) = cli(&["plot", g.run_dir().to_str().unwrap(), "-o", "x.jpg"]);
    assert_ne!(code, 0);
    assert!(err.contains(".png or .svg"), "{err}");
}

#[test]
fn csv_export_has_a_file_per_channel_with_si_columns() {
    let _share = share(Share::Light);
    let g = lockstep("csv", &["--lockstep", "--steps", "300"]);
    let dir = g.dir.join("csv");
    let (code, _, err) = cli(&[
        "export",
        g.run_dir().to_str().unwrap(),
        "--csv",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(dir.join("drone_0_measurement.csv")).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert!(
        header.starts_with("log_time_s,log_time_ns,seq,time_s,y_m,y_true_m,vz_m_s,applied_u"),
        "{header}"
    );
    assert_eq!(lines.clone().count(), 300);
    let row: Vec<&str> = lines.nth(10).unwrap().split(',').collect();
    assert_eq!(row[2], "10");
    assert!(
        (row[3].parse::<f64>().unwrap() - 0.65).abs() < 1e-9,
        "time in seconds"
    );
    assert!(
        (row[0].parse::<f64>().unwrap() - 0.65).abs() < 1e-9,
        "log time in seconds since the first message"
    );
    assert_eq!(row[1], "650000000", "the graph clock in ns");
    let cmds = std::fs::read_to_string(dir.join("gnc_0_command.csv")).unwrap();
    assert!(
        cmds.lines()
            .next()
            .unwrap()
            .contains("meas_time_s,u,du,y_r_m"),
        "{cmds}"
    );
}

#[test]
fn report_puts_two_runs_side_by_side() {
    let _share = share(Share::Light);
    let a = lockstep(
        "ab",
        &["--lockstep", "--steps", "1500", "--controller", "gmvss"],
    );
    let b = lockstep(
        "ab",
        &["--lockstep", "--steps", "1500", "--controller", "p"],
    );
    let (ra, rb) = (a.run_dir(), b.run_dir());
    let (code, out, err) = cli(&[
        "report",
        ra.to_str().unwrap(),
        rb.to_str().unwrap(),
        "--skip",
        "500",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("A:gmvss") && out.contains("B:p") && out.contains("var(phi)"),
        "{out}"
    );
    assert!(out.contains("overshoot"), "{out}");
    let (_, json, _) = cli(&[
        "report",
        ra.to_str().unwrap(),
        rb.to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["runs"].as_array().unwrap().len(), 2);
    let t = &v["runs"][0]["transient"];
    assert!((t["peak_m"].as_f64().unwrap() - 1.14).abs() < 0.05, "{t}");
}
