//! `althold node ROLE`: one process of the graph, as the launcher starts it.

use crate::cli::*;
use althold_runtime::runtime::NodeArgs;
use althold_studies::sim;
use althold_wire::graph::Role;
use anyhow::{Context, Result, bail};

pub fn run(a: NodeCmd) -> Result<i32> {
    if let Some(NodeSub::Check(c)) = a.check {
        return check(c);
    }
    let (Some(role_name), Some(config)) = (&a.role, &a.config) else {
        bail!("usage: althold node ROLE --config FILE, or althold node check -- COMMAND");
    };
    let Some(role) = Role::parse(role_name) else {
        bail!("unknown role {role_name:?}: {}", Role::process_names());
    };
    let mut wait_for = Vec::new();
    for r in &a.wait_for {
        wait_for.push(Role::parse(r).with_context(|| format!("unknown role {r:?} in --wait-for"))?);
    }
    let config = althold_runtime::runtime::node_config(config, a.drone_index)?;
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
        Role::Viewer => althold_viewer::run(&args)?,
        Role::Gateway => althold_drone_gateway::gateway::run(&args)?,
        Role::Tunnel => althold::tunnel::run(&args)?,
        Role::Web => althold::web::run(&args)?,
        // Roles the launcher runs as their own executable, or not at all.
        other => bail!(
            "{} is not a role of `althold node` (the launcher runs it as {:?})",
            other.name(),
            other.spec().program
        ),
    }
    Ok(0)
}

/// `althold node check`: prints each rule's finding as it is made, then the tally.
fn check(c: NodeCheckArgs) -> Result<i32> {
    use althold::node_check::{self, CheckOptions, Kind, Verdict};
    let config = match &c.config {
        Some(p) => althold_config::config::GraphConfig::from_file(p)?,
        None => althold_config::config::GraphConfig::default(),
    };
    let kind = match c.kind {
        NodeKindArg::Controller => Kind::Controller,
        NodeKindArg::Observer => Kind::Observer,
    };
    let opts = CheckOptions {
        command: c.command,
        kind,
        node: c.node_name,
        config,
        lockstep_samples: c.lockstep_samples.max(1),
        realtime_samples: c.realtime_samples.max(1),
    };
    let started = std::time::Instant::now();
    println!(
        "althold node check: {:?} as {} node {:?}, node protocol {} (docs/node-protocol.md)",
        opts.command.join(" "),
        match kind {
            Kind::Controller => "controller",
            Kind::Observer => "observer",
        },
        opts.node,
        althold_wire::graph::NODE_PROTOCOL_VERSION
    );
    let findings = node_check::run(&opts, |f| println!("{}", f.line()))?;
    let count = |v| findings.iter().filter(|f| f.verdict == v).count();
    let (pass, fail, skip) = (
        count(Verdict::Pass),
        count(Verdict::Fail),
        count(Verdict::Skip),
    );
    println!(
        "{} rules: {pass} PASS, {fail} FAIL, {skip} SKIP ({:.1} s)",
        findings.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(if fail + skip == 0 { 0 } else { 1 })
}
