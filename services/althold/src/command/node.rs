//! `althold node ROLE`: one process of the graph, as the launcher starts it.

use crate::cli::*;
use althold::sim;
use althold_contract::runtime::NodeArgs;
use althold_contract::sample::Role;
use anyhow::{Context, Result, bail};

pub fn run(a: NodeCmd) -> Result<i32> {
    let Some(role) = Role::parse(&a.role) else {
        bail!("unknown role {:?}: {}", a.role, Role::process_names());
    };
    let mut wait_for = Vec::new();
    for r in &a.wait_for {
        wait_for.push(Role::parse(r).with_context(|| format!("unknown role {r:?} in --wait-for"))?);
    }
    let config = althold_contract::runtime::node_config(&a.config, a.drone_index, a.lockstep)?;
    let args = NodeArgs {
        config,
        drones: a.drones,
        lockstep: a.lockstep,
        steps: a.steps,
        wait_for,
        output: a.output,
        restarted: a.restarted,
        start_seq: a.start_seq,
        start_at: a.start_at,
        state: a.state,
    };
    match role {
        Role::Plant => althold_plant_sim::node::run(&args)?,
        Role::Link => althold_link::node::run(&args)?,
        Role::Controller => althold_controller_node::run(&args, sim::tuning_check)?,
        Role::Recorder => althold_recorder::node::run(&args)?,
        Role::Viewer => althold_recorder::viewer::run(&args)?,
        Role::Gateway => althold_drone_gateway::gateway::run(&args)?,
        Role::Tunnel => althold::tunnel::run(&args)?,
        // Roles the launcher runs as their own executable, or not at all.
        other => bail!(
            "{} is not a role of `althold node` (the launcher runs it as {:?})",
            other.name(),
            other.spec().program
        ),
    }
    Ok(0)
}
