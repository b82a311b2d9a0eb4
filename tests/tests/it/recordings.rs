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
    // This reader is plain `mcap` and `json.loads`: the JSON format (CDR has its own test below).
    let cfg = althold_tests::config_file("[recorder]\nencoding = \"json\"\n");
    let g = lockstep(
        "py",
        &[
            "--config",
            cfg.to_str().unwrap(),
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
    let said = python_check(
        "pyenv-mcap",
        &["mcap==1.6.0"],
        "check_recording.py",
        &[&g.run_dir().join("recording.mcap"), &expected],
    );
    println!("{said}");
}

/// Runs `tests/python/SCRIPT ARGS` in venv `venv` with `packages`; asserts it succeeded and
/// returns what it printed.
fn python_check(venv: &str, packages: &[&str], script: &str, args: &[&Path]) -> String {
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join(venv);
    let python = althold_tests::python_env(&venv, packages);
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("python")
        .join(script);
    let out = std::process::Command::new(python)
        .arg(script)
        .args(args)
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    said
}

/// The flight every format records in the tests below: lockstep, seed 7, a switch and a lossy
/// uplink (so events and link events are recorded too).
const FORMAT_FLIGHT: [&str; 8] = [
    "--lockstep",
    "--steps",
    "800",
    "--at",
    "300:switch=p",
    "--uplink",
    "delay 195ms loss random 10%",
    "--seed=7",
];

/// A lockstep run of [`FORMAT_FLIGHT`] recorded as ENCODING+COMPRESSION, as graph `name` (the
/// name is in the recorded config: runs compared byte for byte share it).
fn recorded_as(name: &str, encoding: &str, compression: &str) -> Graph {
    let cfg = althold_tests::config_file(&format!(
        "[recorder]\nencoding = \"{encoding}\"\ncompression = \"{compression}\"\n"
    ));
    let mut args = FORMAT_FLIGHT.to_vec();
    args.extend(["--config", cfg.to_str().unwrap()]);
    Graph::run_to_end(Path::new(BIN), name, &args)
}

/// Every message as every reader of althold sees it: (topic, log time, JSON).
fn messages(g: &Graph) -> Vec<(String, u64, Vec<u8>)> {
    let mut out = Vec::new();
    althold_recorder::mcap_io::scan(&g.run_dir(), |m| {
        out.push((m.topic.to_string(), m.log_time, m.data.to_vec()));
        Ok(())
    })
    .unwrap();
    out
}

/// Issue 35: every `recorder.encoding` × `recorder.compression` records the same flight — every
/// message, read back, is byte for byte the JSON recording's — and is deterministic (two runs,
/// the same file); `report` reads each.
#[test]
fn every_format_records_the_same_flight_and_the_same_bytes_twice() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("fmt");
    let reference = recorded_as(&name, "json", "none");
    let want = messages(&reference);
    assert!(want.len() > 2000, "{}", want.len());
    let size = |g: &Graph| {
        std::fs::metadata(g.run_dir().join("recording.mcap"))
            .unwrap()
            .len()
    };
    let mut sizes = vec![("json+none".to_string(), size(&reference))];
    for (encoding, compression) in [
        ("json", "zstd"),
        ("json", "lz4"),
        ("cdr", "none"),
        ("cdr", "zstd"),
        ("cdr", "lz4"),
    ] {
        let g = recorded_as(&name, encoding, compression);
        let got = messages(&g);
        assert_eq!(got.len(), want.len(), "{encoding}+{compression}");
        for (a, b) in got.iter().zip(&want) {
            assert!(
                a == b,
                "{encoding}+{compression}: {} at {} differs:\n{}\n{}",
                a.0,
                a.1,
                String::from_utf8_lossy(&a.2),
                String::from_utf8_lossy(&b.2)
            );
        }
        let again = recorded_as(&name, encoding, compression);
        let bytes = |g: &Graph| std::fs::read(g.run_dir().join("recording.mcap")).unwrap();
        assert!(
            bytes(&g) == bytes(&again),
            "{encoding}+{compression}: two runs of one seed differ"
        );
        let r = g.report_json(Path::new(BIN), &[]);
        assert_eq!(
            r["plant_samples_recorded"], 800,
            "{encoding}+{compression}: {r}"
        );
        sizes.push((format!("{encoding}+{compression}"), size(&g)));
    }
    println!("{} messages; file sizes: {sizes:?}", want.len());
    // CDR is smaller than JSON, and compression makes each smaller.
    let of = |l: &str| sizes.iter().find(|(n, _)| n == l).unwrap().1;
    assert!(of("cdr+none") < of("json+none"), "{sizes:?}");
    assert!(of("cdr+zstd") < of("cdr+none"), "{sizes:?}");
    assert!(of("json+zstd") < of("json+none"), "{sizes:?}");
}

/// Issue 35: a Python script with PyPI packages only (`mcap`, `mcap-ros2-support`) reads every
/// channel of a CDR recording and finds every value of the JSON recording of the same seed.
#[cfg(feature = "realtime")]
#[test]
fn python_reads_a_cdr_recording_with_stock_packages() {
    let _share = share(Share::Light);
    let name = althold_tests::unique_name("fmtpy");
    let json = recorded_as(&name, "json", "none");
    let cdr = recorded_as(&name, "cdr", "zstd");
    let said = python_check(
        "pyenv-mcap-ros2",
        &["mcap==1.6.0", "mcap-ros2-support==0.6.0"],
        "check_cdr_recording.py",
        &[
            &cdr.run_dir().join("recording.mcap"),
            &json.run_dir().join("recording.mcap"),
        ],
    );
    println!("{said}");
    assert!(said.contains("values agree"), "{said}");
    // The example reads either format with the same packages.
    let python = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyenv-mcap-ros2/bin/python");
    let example = althold_tests::repo_root().join("examples/python/read_recording.py");
    for g in [&json, &cdr] {
        let out = std::process::Command::new(&python)
            .arg(&example)
            .arg(g.run_dir().join("recording.mcap"))
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            text.lines()
                .any(|l| l.starts_with("drone/0/measurement") && l.contains(" 800 messages")),
            "{text}"
        );
    }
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
    assert!(
        althold_runtime::sys::signal(pids[0], althold_runtime::sys::Signal::KILL).expect("signal"),
        "the process was already gone"
    );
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
