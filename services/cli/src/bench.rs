//! `althold bench`: figures measured on the real graph, each against a baseline in the same run.
//!
//! `bench link`: the real-time precision of a link delay. The graph runs twice in real time with an
//! open-loop controller (so the loop's dynamics cannot matter): first with `delay 0ms` both ways (the
//! baseline: what relaying alone costs), then with the delay asked for. From the recordings, each
//! sample's delay is its stamp on leaving the link minus its stamp on entering it.

use crate::launcher::{UpOptions, up};
use althold_services::config::GraphConfig;
use anyhow::{Result, bail};
use core::time::Duration;
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct DelayFigures {
    pub spec_delay_ms: f64,
    pub samples: usize,
    /// Delay seen minus the spec's delay, in µs.
    pub extra_min_us: f64,
    pub extra_p50_us: f64,
    pub extra_p99_us: f64,
    pub extra_p999_us: f64,
    pub extra_max_us: f64,
}

#[derive(Debug, Serialize)]
pub struct LinkBench {
    pub duration_s: f64,
    pub baseline: DelayFigures,
    pub delayed: DelayFigures,
}

fn figures(run: &std::path::Path, spec_delay_ns: u64) -> Result<DelayFigures> {
    let rec = althold_recorder::mcap_io::read(run)?;
    let entered: std::collections::HashMap<u64, u64> = rec
        .drone_measurements
        .iter()
        .map(|(t, m)| (m.seq, *t))
        .collect();
    let mut extra: Vec<f64> = Vec::new();
    for (left, m) in &rec.gnc_measurements {
        if let Some(t) = entered.get(&m.seq) {
            extra.push((*left as f64 - *t as f64 - spec_delay_ns as f64) / 1e3);
        }
    }
    let sent: std::collections::HashMap<u64, u64> =
        rec.gnc_commands.iter().map(|(t, c)| (c.seq, *t)).collect();
    for (left, c) in &rec.drone_commands {
        if let Some(t) = sent.get(&c.seq) {
            extra.push((*left as f64 - *t as f64 - spec_delay_ns as f64) / 1e3);
        }
    }
    if extra.is_empty() {
        bail!("no delayed sample in {}", run.display());
    }
    extra.sort_by(f64::total_cmp);
    let q = |p: f64| extra[((extra.len() - 1) as f64 * p).round() as usize];
    Ok(DelayFigures {
        spec_delay_ms: spec_delay_ns as f64 / 1e6,
        samples: extra.len(),
        extra_min_us: extra[0],
        extra_p50_us: q(0.5),
        extra_p99_us: q(0.99),
        extra_p999_us: q(0.999),
        extra_max_us: extra[extra.len() - 1],
    })
}

pub fn link(delay: &str, duration: Duration, name: &str) -> Result<LinkBench> {
    let spec = althold_services::spec::Spec::parse(delay)?;
    let dir = std::env::temp_dir().join(format!("althold-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut results = Vec::new();
    for (phase, text) in [
        ("baseline", "delay 0ms".to_string()),
        ("delayed", spec.to_string()),
    ] {
        let mut config = GraphConfig::default();
        config.graph.name = name.to_string();
        config.controller.kind = "openloop".into();
        config.link.uplink = text.clone();
        config.link.downlink = text.clone();
        let run = dir.join(phase);
        eprintln!(
            "bench link: {phase} phase, \"{text}\" both ways, {:.0} s in real time",
            duration.as_secs_f64()
        );
        let code = up(&UpOptions {
            config,
            lockstep: false,
            steps: None,
            duration: Some(duration),
            record_dir: run.clone(),
        })?;
        if code != 0 {
            bail!("the {phase} run failed");
        }
        let delay_ns = if phase == "baseline" {
            0
        } else {
            spec.delay_ns
        };
        results.push(figures(&run, delay_ns)?);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let delayed = results.pop().unwrap_or_else(|| unreachable!());
    let baseline = results.pop().unwrap_or_else(|| unreachable!());
    Ok(LinkBench {
        duration_s: duration.as_secs_f64(),
        baseline,
        delayed,
    })
}

pub fn render(b: &LinkBench) -> String {
    let row = |name: &str, f: &DelayFigures| {
        format!(
            "{name:<10} {:>8.1} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}\n",
            f.spec_delay_ms,
            f.samples,
            f.extra_min_us,
            f.extra_p50_us,
            f.extra_p99_us,
            f.extra_p999_us,
            f.extra_max_us
        )
    };
    let mut s = format!(
        "link delay precision, real time, {:.0} s per phase (extra = delay seen - delay asked, us)\n",
        b.duration_s
    );
    s += &format!(
        "{:<10} {:>8} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "phase", "ask ms", "samples", "min", "p50", "p99", "p99.9", "max"
    );
    s += &row("baseline", &b.baseline);
    s += &row("delayed", &b.delayed);
    s += &format!(
        "p99 extra delay over the baseline: {:.1} us\n",
        b.delayed.extra_p99_us - b.baseline.extra_p99_us
    );
    s
}
