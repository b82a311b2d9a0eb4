//! Issue 13: `althold graph --json` is the whole wire spec a foreign process needs. A Python
//! program that knows only that JSON and the PyPI iceoryx2 0.10 package (ctypes structs built
//! from it, no hand-copied sizes) subscribes to `drone/0/measurement` of a running graph and
//! receives every sample from the one it joined at, bit for bit as the recorder wrote them.

use althold_tests::Graph;
use althold_tests::{Share, share};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

#[test]
fn a_python_process_joins_the_graph_from_the_wire_spec_alone() {
    let _share = share(Share::Light);
    let python = crate::python_iceoryx2();
    let name = althold_tests::unique_name("py");
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("pyspec"));
    let spec = althold_tests::run(Path::new(BIN), &["graph", "--json", "--name", &name]);
    assert!(spec.status.success(), "{spec:?}");
    let spec_file = dir.join("spec.json");
    std::fs::write(&spec_file, &spec.stdout).unwrap();
    let out_file = dir.join("received.json");

    let mut g = Graph::start_named(Path::new(BIN), &name, &["--duration", "6s"]);
    assert!(
        g.wait_for_log("graph connected", Duration::from_secs(30)),
        "{}",
        g.log()
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/subscribe_measurement.py");
    let mut py = Command::new(python)
        .arg(script)
        .arg(&spec_file)
        .arg(&out_file)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(py.stdout.take().unwrap()).lines();
    assert_eq!(lines.next().unwrap().unwrap(), "ready");
    let status = g.wait(Duration::from_secs(40)).expect("up did not end");
    assert!(status.success(), "{}", g.log());
    for l in lines.map_while(Result::ok) {
        println!("python: {l}");
    }
    assert!(py.wait().unwrap().success(), "the Python subscriber failed");

    let got: Vec<(u64, String, u64)> =
        serde_json::from_slice(&std::fs::read(&out_file).unwrap()).unwrap();
    let rec = althold_recorder::mcap_io::read(&g.run_dir()).unwrap();
    let recorded: Vec<(u64, String)> = rec
        .drone_measurements
        .iter()
        .map(|(_, m)| (m.seq, hex(m.y_m)))
        .collect();
    assert!(got.len() > 20, "only {} samples reached Python", got.len());
    let first = recorded
        .iter()
        .position(|(seq, _)| *seq == got[0].0)
        .expect("Python's first sample is in the recording");
    // Every sample from the one Python joined at to the end, in order, bit for bit.
    let expected = &recorded[first..];
    let received: Vec<(u64, String)> = got.iter().map(|(s, y, _)| (*s, y.clone())).collect();
    assert_eq!(
        received.len(),
        expected.len(),
        "samples lost on the way to Python"
    );
    assert_eq!(received, expected);
    // And the publisher's own numbering shows no gap either.
    for w in got.windows(2) {
        assert_eq!(w[1].2, w[0].2 + 1, "gap in pub_seq");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn hex(y: f64) -> String {
    y.to_le_bytes().iter().map(|b| format!("{b:02x}")).collect()
}
