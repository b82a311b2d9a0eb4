//! One module per command: each has `run(args) -> Result<exit code>`. The schema of every
//! command's flags is [`crate::cli`]; the work is in the library crates.

pub mod adapt;
pub mod bench;
pub mod design;
pub mod drone;
pub mod emulate;
pub mod export;
pub mod graph;
pub mod identify;
pub mod link;
pub mod node;
pub mod paper;
pub mod plant;
pub mod plot;
pub mod reference;
pub mod replay;
pub mod report;
pub mod secret;
pub mod status;
pub mod sweep;
pub mod switch;
pub mod top;
pub mod tune;
pub mod up;

use althold_config::config::GraphConfig;
use anyhow::{Result, bail};
use std::path::PathBuf;

pub fn load_config(path: Option<&PathBuf>) -> Result<GraphConfig> {
    match path {
        Some(p) => GraphConfig::from_file(p),
        None => Ok(GraphConfig::default()),
    }
}

pub fn answer(
    (r, info): (
        althold_runtime::control::ControlResponse,
        althold::ctl::GraphInfo,
    ),
) -> Result<i32> {
    use althold_runtime::control::Answer;
    if r.is_ok() {
        println!("ok: {} ({info})", r.message());
        Ok(0)
    } else {
        bail!("refused by {info}: {}", r.message())
    }
}

/// Prints a control-plane answer's state (`link`, `drone`): JSON, or what was done (unless the
/// request only asked to show) and then the state as `render` draws it.
pub fn print_state<V: serde::Serialize>(
    json: bool,
    show_only: bool,
    message: &str,
    info: &althold::ctl::GraphInfo,
    drone_id: u32,
    view: &V,
    render: impl FnOnce(&V) -> String,
) -> Result<i32> {
    if json {
        println!("{}", serde_json::to_string(view)?);
        return Ok(0);
    }
    if show_only {
        println!("{info}, drone {drone_id}");
    } else {
        println!("ok: {message} ({info})");
    }
    print!("{}", render(view));
    Ok(0)
}
