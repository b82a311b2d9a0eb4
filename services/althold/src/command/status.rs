//! `althold status`: the running graph, its controller and processes.

use crate::cli::*;
use anyhow::{Context, Result};
use std::time::{Duration, Instant};

pub fn run(a: StatusArgs) -> Result<i32> {
    let wait = a
        .wait
        .as_deref()
        .map(althold_config::duration::parse_duration)
        .transpose()
        .context("--wait")?
        .unwrap_or(Duration::ZERO);
    let deadline = Instant::now() + wait;
    let s = loop {
        match althold::ctl::status(&a.target.name, a.target.drone_id) {
            Ok(s) => break s,
            // Not up yet (or still starting): ask again until the deadline, then say why not.
            Err(e) if Instant::now() < deadline => {
                tracing::debug!("graph not answering yet: {e:#}");
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) if wait > Duration::ZERO => {
                return Err(e.context(format!("waited {wait:?} for the graph")));
            }
            Err(e) => return Err(e),
        }
    };
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        print!("{}", althold::ctl::render_status(&s));
    }
    Ok(0)
}
