//! `althold bench`: the benchmarks are not in the product; they are `althold-bench`
//! (services/bench), built next to althold. This becomes that executable, with the arguments
//! given and this althold in `ALTHOLD_BIN` (the graphs it measures run this althold).

use crate::cli::BenchArgs;
use anyhow::{Context, Result, bail};
use std::os::unix::process::CommandExt;

pub fn run(a: BenchArgs) -> Result<i32> {
    let althold = std::env::current_exe().context("cannot find the althold executable")?;
    let bench = althold.with_file_name("althold-bench");
    if !bench.exists() {
        bail!(
            "{} is missing: the benchmarks are built on their own, next to althold \
             (`cargo build --release -p althold-bench`, without --release for a debug althold)",
            bench.display()
        );
    }
    // Only returns if the exec failed.
    let e = std::process::Command::new(&bench)
        .args(&a.args)
        .env("ALTHOLD_BIN", &althold)
        .exec();
    Err(e).with_context(|| format!("cannot run {}", bench.display()))
}
