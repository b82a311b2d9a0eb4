//! `althold plant set|show`: the simulated drone's dynamics in flight.

use crate::cli::*;
use althold_runtime::control::{Answer, PlantOp, PlantRequest, PlantResponse};
use althold_wire::control::PlantChange;
use anyhow::{Context, Result, bail};
use serde::Serialize;

/// What `plant show --json` prints.
#[derive(Serialize)]
struct PlantView {
    drone_id: u32,
    /// The tick a set takes effect at (show: the next tick).
    k: u64,
    gain: f64,
    mass: f64,
    extra_delay: u32,
}

pub fn run(cmd: PlantCmd) -> Result<i32> {
    let (request, target, json) = match cmd {
        PlantCmd::Set(a) => {
            // Checked here too, so a mistake is said before the graph is asked.
            let change = PlantChange::parse(&a.changes.join(","))
                .context("plant set takes gain=G, mass=M and/or extra_delay=N")?;
            (
                PlantRequest::set(&change, althold_wire::sample::origin::CLI),
                a.target,
                false,
            )
        }
        PlantCmd::Show(a) => (PlantRequest::default(), a.target, a.json),
    };
    let (r, info): (PlantResponse, _) =
        althold::ctl::plant_call(&target.name, target.drone_id, request)?;
    if !r.is_ok() {
        bail!("{info}: {}", r.message());
    }
    let view = PlantView {
        drone_id: target.drone_id,
        k: r.k,
        gain: r.gain,
        mass: r.mass,
        extra_delay: r.extra_delay,
    };
    super::print_state(
        json,
        request.op == PlantOp::Show as u32,
        r.message(),
        &info,
        target.drone_id,
        &view,
        |v| {
            format!(
                "  gain {}  mass {}  extra delay {} sample{} (relative to the drone as configured)\n",
                v.gain,
                v.mass,
                v.extra_delay,
                if v.extra_delay == 1 { "" } else { "s" }
            )
        },
    )
}
