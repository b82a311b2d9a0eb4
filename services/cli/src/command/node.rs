//! `althold node ROLE`: one process of the graph, as the launcher starts it.

use crate::cli::*;
use althold::sim;
use althold_contract::config::GraphConfig;
use althold_contract::runtime::NodeArgs;
use althold_contract::sample::Role;
use anyhow::{Context, Result, bail};

pub fn run(a: NodeCmd) -> Result<i32> {
    if a.role == "hopper" {
        althold::bench::hop_receiver(
            a.hop_graph.as_deref().unwrap_or("althold-bench-hop"),
            a.hop_mode.as_deref().unwrap_or("event"),
            a.steps.unwrap_or(1000),
            a.hop_port.unwrap_or(0),
        )?;
        return Ok(0);
    }
    if a.role == "loadgen" {
        let args = NodeArgs {
            config: GraphConfig::from_file(&a.config)?,
            lockstep: false,
            steps: a.steps,
            wait_for: Vec::new(),
            drones: 1,
            output: None,
            restarted: false,
            start_seq: None,
            start_at: None,
        };
        althold::bench::loadgen(&args, a.rate.unwrap_or(10_000.0))?;
        return Ok(0);
    }
    let Some(role) = Role::parse(&a.role) else {
        bail!(
            "unknown role {:?}: plant, link, controller, recorder or gateway",
            a.role
        );
    };
    let mut wait_for = Vec::new();
    for r in &a.wait_for {
        wait_for.push(Role::parse(r).with_context(|| format!("unknown role {r:?} in --wait-for"))?);
    }
    let mut config = GraphConfig::from_file(&a.config)?;
    if a.drone_index > 0 {
        // Drone j of `up --drones N`: its own services and its own noise.
        config.graph.drone_id = config
            .graph
            .drone_id
            .checked_add(a.drone_index)
            .context("--drone-index: drone id out of range")?;
        config.graph.seed = config.graph.seed.wrapping_add(u64::from(a.drone_index));
    }
    althold_contract::runtime::set_spin(std::time::Duration::from_micros(if a.lockstep {
        config.graph.lockstep_spin_us
    } else {
        config.graph.spin_us
    }));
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
    };
    match role {
        Role::Plant => althold_plant_sim::node::run(&args)?,
        Role::Link => althold_link::node::run(&args)?,
        Role::Controller => althold_controller_node::run(&args, sim::tuning_check)?,
        Role::Recorder => althold_recorder::node::run(&args)?,
        Role::Gateway => althold_drone_gateway::gateway::run(&args)?,
        Role::Launcher | Role::Tool => bail!("{} is not a graph process", role.name()),
    }
    Ok(0)
}
