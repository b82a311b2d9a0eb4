//! Cargo builds a package's binaries for its own integration tests only: this one makes `cargo
//! test --workspace` build `althold-bench` and its worker next to althold, where `althold bench`
//! and the process tests (`althold-tests`) find them.

use std::process::Command;

#[test]
fn the_benchmarks_answer_help() {
    for bin in [
        env!("CARGO_BIN_EXE_althold-bench"),
        env!("CARGO_BIN_EXE_althold-bench-worker"),
    ] {
        let out = Command::new(bin).arg("--help").output().expect("run it");
        assert!(
            out.status.success() && !out.stdout.is_empty(),
            "{bin} --help: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
