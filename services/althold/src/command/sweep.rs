//! `althold sweep`: a grid of lockstep runs into a CSV and plots ([`althold_studies::sweep`]).

use super::*;
use crate::cli::*;
use althold_studies::sweep::{self, Grid, Variant};
use anyhow::{Context, Result, bail};

/// `1,2,3` or `1..5` (inclusive).
fn seeds(text: &str) -> Result<Vec<u64>> {
    if let Some((a, b)) = text.split_once("..") {
        let (a, b): (u64, u64) = (
            a.trim().parse().context("--seeds: the range's start")?,
            b.trim().parse().context("--seeds: the range's end")?,
        );
        if b < a || b - a >= 100_000 {
            bail!("--seeds {text}: a range from low to high, at most 100000 seeds");
        }
        return Ok((a..=b).collect());
    }
    text.split(',')
        .map(|s| {
            s.trim()
                .parse()
                .with_context(|| format!("--seeds: {s:?} is not a seed"))
        })
        .collect()
}

pub fn run(a: SweepArgs) -> Result<i32> {
    let variants = a
        .controllers
        .iter()
        .map(|c| {
            Variant::parse(c).with_context(|| {
                format!(
                    "--controllers: {c:?} is not one of {}",
                    Variant::NAMES.join(", ")
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    if let Some(l) = a.lambda.iter().find(|l| !(l.is_finite() && **l > 0.0)) {
        bail!("--lambda {l}: lambda must be > 0");
    }
    let mut base = load_config(a.config.as_ref())?;
    base.expand_profile()?;
    let grid = Grid {
        base,
        seeds: seeds(&a.seeds)?,
        variants,
        ny: a.ny,
        lambda: a.lambda,
        loss_pct: a.loss,
        scenarios: a
            .scenarios
            .iter()
            .map(|s| {
                if s == "model" {
                    String::new()
                } else {
                    s.clone()
                }
            })
            .collect(),
        steps: a.steps,
        skip: a.skip,
    };
    let jobs = match a.jobs {
        Some(0) => bail!("--jobs must be at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let outcome = sweep::sweep(&grid, &a.out, jobs, a.in_process)?;
    if a.json {
        println!("{}", serde_json::to_string(&outcome)?);
    } else {
        println!(
            "{} rows written to {} ({} run(s) skipped as done) in {:.1} s{}",
            outcome.rows,
            outcome.csv.display(),
            outcome.runs_skipped,
            outcome.seconds,
            if outcome.interrupted {
                "; interrupted: rerun the same command to finish"
            } else {
                "; summary.csv and the plots beside it"
            }
        );
    }
    Ok(if outcome.interrupted { 130 } else { 0 })
}
