//! The binaries that run beside `althold`: the launcher starts the example observer from its
//! own folder (`up --with observer`). Cargo builds a package's
//! binaries for its own integration tests only, so this one is what makes `cargo test
//! --workspace` build them next to the others, where the process tests (`althold-tests`) find
//! them instead of running `cargo build` from inside the suite.

use std::process::Command;

#[test]
fn the_binaries_beside_althold_answer_help() {
    for bin in [
        env!("CARGO_BIN_EXE_althold"),
        env!("CARGO_BIN_EXE_althold-observer"),
    ] {
        let out = Command::new(bin).arg("--help").output().expect("run it");
        assert!(
            out.status.success() && !out.stdout.is_empty(),
            "{bin} --help: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
