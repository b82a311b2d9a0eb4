//! `althold paper`: one folder with the report, every figure a real image, Table 1 next to the
//! paper's within ±30 % on σ²Δu and σ²φ, and P's steady-state error on the "real-flight" drone
//! more than twice GMVSS's, GMVSS lower than P on Table 2's three indexes (as powers), and a
//! rerun of the lockstep parts the same bytes. Short flights (30 s each) to keep the suite's
//! time; `paper`'s default is 100 s.

use althold_tests::{Share, share_first};
use std::path::Path;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

fn check_png(path: &Path) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    // The paper's layout (plot), or an x-y chart (Fig. 2 of the identification).
    let fig2 = path
        .file_name()
        .is_some_and(|n| n.to_string_lossy().starts_with("fig2"));
    assert_eq!(
        (info.width, info.height),
        if fig2 { (1000, 700) } else { (1400, 1000) },
        "{}",
        path.display()
    );
    let px = info.color_type.samples();
    let colours: std::collections::HashSet<&[u8]> = buf[..info.buffer_size()].chunks(px).collect();
    assert!(
        colours.len() > 50,
        "{}: only {} colours",
        path.display(),
        colours.len()
    );
}

/// `althold paper --out DIR ARGS`, its (stdout, stderr, exit code); `lighten` is called once,
/// with the pid of `paper`, when it says it starts the real-time flights.
fn paper(
    dir: &Path,
    args: &[&str],
    mut lighten: impl FnMut(u32),
) -> (Vec<u8>, String, Option<i32>) {
    use std::io::{BufRead, Read};
    use std::process::{Command, Stdio};
    let mut child = Command::new(BIN)
        .args(["paper", "--out", dir.to_str().unwrap()])
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run althold paper");
    let mut stdout = child.stdout.take().unwrap();
    let json = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = stdout.read_to_end(&mut v);
        v
    });
    let mut err = String::new();
    let mut lightened = false;
    for line in std::io::BufReader::new(child.stderr.take().unwrap()).lines() {
        let Ok(line) = line else { break };
        if !lightened && line.contains("Table 2: real-time flights") {
            lightened = true;
            lighten(child.id());
        }
        err.push_str(&line);
        err.push('\n');
    }
    let status = child.wait().unwrap();
    (json.join().unwrap(), err, status.code())
}

#[test]
fn paper_writes_the_report_and_its_figures() {
    // Heavy for the lockstep parts (Table 1's ten graphs poll both cores, about 7 s); the
    // real-time flights after them (about 155 s at --flight-s 30: 14 s of CPU in all) are a
    // flight's load, and holding Heavy through them kept every other heavy and tunnel test
    // waiting.
    // First of the heavy tests: the longest test of the suite, started late it ends it alone.
    let mut share = share_first(Share::Heavy);
    let base = althold_tests::temp_dir(&althold_tests::unique_name("paper"));
    let dir = base.join("out");
    // The lockstep parts twice give the same bytes: this run first, while Heavy is held.
    let again = base.join("again");
    let (_, err, code) = paper(&again, &["--no-flights"], |_| {});
    assert_eq!(code, Some(0), "{err}");
    // `paper` was started at a heavy test's priority (nice 19): its flights, the processes it
    // starts from here on, are flights like any other (at 2006ddc and cda1912 they were not, and
    // the identification flight had 17-18 late periods of up to 245 ms beside a tunnel test).
    let (stdout, err, code) = paper(&dir, &["--flight-s", "30", "--json"], |pid| {
        share.lighten(Share::Flight);
        althold_tests::normal_priority(pid);
    });
    println!("{err}");
    // Exit 1 says a result did not go the paper's way: the report says which; what it claims is
    // checked below.
    assert!(matches!(code, Some(0 | 1)), "{err}");
    let p: serde_json::Value = serde_json::from_slice(&stdout).unwrap();
    println!("{p}");
    let report = std::fs::read_to_string(dir.join("REPORT.md")).unwrap();
    for section in ["## Design", "## Table 1", "## Table 2 analogue", "Made in"] {
        assert!(report.contains(section), "{section}\n{report}");
    }
    // Issue 29, defect 8: the report names the commit it was built from (it said "git unknown").
    if let Some(head) = althold_tests::git_head() {
        assert!(report.contains(&format!("git {head}")), "{head}\n{report}");
    }
    assert_eq!(p["table_1_within_30pct"], true, "{report}");
    assert_eq!(p["p_error_over_2x_gmvss"], true, "{report}");
    assert_eq!(p["table_2_direction"], true, "{report}");
    assert_eq!(code, Some(0), "{report}");
    assert_eq!(p["r_degree"], 24);
    // Identify → design → fly (issue 31): the real-flight drone's extra sample of delay is
    // found, its velocity loop's gain within 10 %, and GMVSS designed on it flies (Fig. 2 and
    // its Figs. 5-6 are among the figures).
    let id = &p["identification"];
    assert_eq!(id["d"], 7, "{id}");
    let (b21, b21_true) = (
        id["b21"].as_f64().unwrap(),
        id["b21_true"].as_f64().unwrap(),
    );
    assert!((b21 / b21_true - 1.0).abs() <= 0.10, "{id}");
    assert!(id["refused"].is_null(), "{id}");
    assert!(report.contains("## Identify, design, fly"), "{report}");
    let figures = p["figures"].as_array().unwrap();
    assert_eq!(figures.len(), 11);
    for f in figures {
        check_png(Path::new(f.as_str().unwrap()));
    }
    // The paper's L and F (eq. 26) to the printed precision.
    let l: Vec<f64> = p["l"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(
        (l[0] - 0.6229).abs() < 0.001 && (l[1] - 0.0030).abs() < 0.0005,
        "{l:?}"
    );
    // Nothing left running.
    assert!(althold_tests::processes_with(dir.to_str().unwrap()).is_empty());

    // The lockstep parts of the two runs are the same bytes: recordings, rows, figures, Table 1.
    for f in [
        "table1/sweep.csv",
        "sim-p/recording.mcap",
        "sim-gmvss/recording.mcap",
        "sim-p/config.toml",
        "fig3-p.png",
        "fig3-gmvss.png",
        "fig4-p.png",
        "fig4-gmvss.png",
    ] {
        let (a, b) = (
            std::fs::read(dir.join(f)).unwrap(),
            std::fs::read(again.join(f)).unwrap(),
        );
        assert!(a == b, "{f} differs between the runs");
    }
    let table_1 = |r: &str| {
        let from = r.find("## Table 1").unwrap();
        r[from..from + r[from..].find("## Table 2").unwrap()].to_string()
    };
    let report_again = std::fs::read_to_string(again.join("REPORT.md")).unwrap();
    assert_eq!(table_1(&report), table_1(&report_again));
    let _ = std::fs::remove_dir_all(&base);
}
