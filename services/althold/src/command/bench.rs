//! `althold bench`: the real graph measured against a baseline in the same run ([`althold::bench`]).

use crate::cli::*;
use anyhow::{Result, bail};

pub fn run(a: BenchArgs) -> Result<i32> {
    match a {
        BenchArgs {
            which: None,
            json,
            quick,
            name,
        } => (|| {
            let s = althold::bench::all(quick, &name)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print!("{}", althold::bench::render_all(&s));
            }
            Ok(0)
        })(),
        BenchArgs {
            which: Some(BenchCmd::Hop(a)),
            ..
        } => (|| {
            if !(a.rate.is_finite() && a.rate > 0.0 && a.rate <= 100_000.0) || a.samples == 0 {
                bail!("--rate must be in (0, 100000] Hz and --samples >= 1");
            }
            let r = althold::bench::hop(&a.name, a.samples, a.rate)?;
            if a.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!("{}", althold::bench::render_hop(&r));
            }
            Ok(0)
        })(),
        BenchArgs {
            which: Some(BenchCmd::Lockstep(a)),
            ..
        } => (|| {
            if a.steps == 0 {
                bail!("--steps must be >= 1");
            }
            let b = althold::bench::lockstep(a.steps, &a.name)?;
            if a.json {
                println!("{}", serde_json::to_string(&b)?);
            } else {
                println!(
                    "lockstep, {} steps: graph (4 processes) {:.0} steps/s = {:.0}x real time; the same models in one process {:.0} steps/s ({:.1}x the graph)",
                    b.steps,
                    b.graph_steps_per_s,
                    b.graph_vs_real_time,
                    b.in_process_steps_per_s,
                    b.in_process_vs_graph
                );
            }
            Ok(0)
        })(),
        BenchArgs {
            which: Some(BenchCmd::Recorder(a)),
            ..
        } => (|| {
            if !(a.rate.is_finite() && a.rate > 0.0 && a.rate <= 100_000.0) {
                bail!("--rate must be between 0 and 100000 Hz");
            }
            let d = althold_contract::clock::parse_duration(&a.duration)?;
            let b = althold::bench::recorder(a.rate, d, &a.name)?;
            if a.json {
                println!("{}", serde_json::to_string(&b)?);
            } else {
                print!("{}", althold::bench::render_recorder(&b));
            }
            Ok(0)
        })(),
        BenchArgs {
            which: Some(BenchCmd::Scale(a)),
            ..
        } => (|| {
            let window = althold_contract::clock::parse_duration(&a.window)?;
            let mut runs = Vec::new();
            for &n in &a.drones {
                if n == 0 || n as usize > althold_contract::ports::MAX_DRONES {
                    bail!(
                        "--drones: each count must be 1 to {}",
                        althold_contract::ports::MAX_DRONES
                    );
                }
            }
            for &n in &a.drones {
                eprintln!(
                    "bench scale: {n} drone(s), {:.0} s window ...",
                    window.as_secs_f64()
                );
                runs.push(althold::bench::scale_run(
                    n,
                    window,
                    &format!("{}-{n}", a.name),
                )?);
            }
            if a.json {
                println!("{}", serde_json::to_string_pretty(&runs)?);
            } else {
                print!("{}", althold::bench::render_scale(&runs));
            }
            Ok(0)
        })(),
        BenchArgs {
            which: Some(BenchCmd::Link(a)),
            ..
        } => (|| {
            let d = althold_contract::clock::parse_duration(&a.duration)?;
            let b = althold::bench::link(&a.spec, d, &a.name)?;
            if a.json {
                println!("{}", serde_json::to_string(&b)?);
            } else {
                print!("{}", althold::bench::render(&b));
            }
            Ok(0)
        })(),
    }
}
