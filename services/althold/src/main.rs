//! `althold`: run a networked altitude-hold autopilot (paper: "Predictive Minimum Variance Control:
//! a Case Study on Wireless Altitude Hold Autopilot") as a graph of processes over iceoryx2.
//!
//! A thin main (ripgrep's shape): [`cli`] is the schema of every command and flag, [`command`]
//! has one module per command, and the work is in the library crates.

mod cli;
mod command;

use clap::Parser;
use cli::{Cli, Cmd};

/// Counts allocations, for the test that the sample path of every process allocates nothing.
#[global_allocator]
static ALLOCATOR: althold_runtime::alloc_count::Counting = althold_runtime::alloc_count::Counting;

fn main() {
    let cli = Cli::parse();
    // `node ROLE` is a child of the launcher; `node check` a command like the others.
    let child = matches!(&cli.command, Cmd::Node(n) if n.check.is_none());
    if matches!(cli.command, Cmd::Up(_)) || child {
        // A signal during the start must stop the process cleanly, not kill it half made.
        althold_runtime::runtime::catch_termination_early();
    }
    // Commands that print and end (report, export, design, …) stop quietly when their reader
    // goes away (`| head`), like other Unix tools. Processes that fly or supervise the graph
    // (`up`, `node`, `emulate-drone`, `bench`) keep SIGPIPE ignored and never fail on a closed
    // output.
    if !matches!(
        cli.command,
        Cmd::Up(_) | Cmd::Node(_) | Cmd::EmulateDrone(_) | Cmd::Bench(_)
    ) {
        althold_runtime::sys::default_action(althold_runtime::sys::Signal::PIPE);
    }
    althold_runtime::runtime::init_logging(child);
    let joined = joined_graph(&cli.command);
    let result = match cli.command {
        Cmd::Up(a) => command::up::run(*a),
        Cmd::Design(a) => command::design::run(a),
        Cmd::Report(a) => command::report::run(a),
        Cmd::Replay(a) => command::replay::run(a),
        Cmd::Sweep(a) => command::sweep::run(a),
        Cmd::Paper(a) => command::paper::run(a),
        Cmd::Plot(a) => command::plot::run(a),
        Cmd::Export(a) => command::export::run(a),
        Cmd::Identify(a) => command::identify::run(a),
        Cmd::Secret(a) => command::secret::run(a),
        Cmd::Config => {
            print!("{}", althold_config::config::DEFAULT_TOML);
            Ok(0)
        }
        Cmd::Graph(a) => command::graph::run(a),
        Cmd::Switch(a) => command::switch::run(a),
        Cmd::Tune(a) => command::tune::run(a),
        Cmd::Ref(a) => command::reference::run(a),
        Cmd::Adapt(a) => command::adapt::run(a),
        Cmd::Status(a) => command::status::run(a),
        Cmd::Top(a) => command::top::run(a),
        Cmd::Link(c) => command::link::run(c),
        Cmd::Bench(a) => command::bench::run(a),
        Cmd::Drone(c) => command::drone::run(c),
        Cmd::Plant(c) => command::plant::run(c),
        Cmd::EmulateDrone(a) => command::emulate::run(a),
        Cmd::Node(a) => command::node::run(a),
    };
    // Its node is gone: if it was the last of its graph, nothing of the graph stays behind.
    if let Some(graph) = joined {
        althold_runtime::node::leave(&graph);
    }
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            std::process::exit(2);
        }
    }
}

/// The graph a command joins as a client (a node of its own, dropped when it returns).
fn joined_graph(cmd: &Cmd) -> Option<String> {
    use cli::{DroneCmd, LinkCmd};
    Some(match cmd {
        Cmd::Switch(a) => a.target.name.clone(),
        Cmd::Tune(a) => a.target.name.clone(),
        Cmd::Ref(a) => a.target.name.clone(),
        Cmd::Adapt(a) => a.target.name.clone(),
        Cmd::Status(a) => a.target.name.clone(),
        Cmd::Top(a) => a.target.name.clone(),
        Cmd::Link(LinkCmd::Set(a)) => a.target.name.clone(),
        Cmd::Link(LinkCmd::Show(a)) => a.target.name.clone(),
        Cmd::Drone(DroneCmd::Show(a)) => a.target.name.clone(),
        Cmd::Drone(DroneCmd::Takeoff(t) | DroneCmd::Land(t) | DroneCmd::Emergency(t)) => {
            t.name.clone()
        }
        Cmd::Node(a) => {
            althold_runtime::runtime::node_config(a.config.as_ref()?, a.drone_index)
                .ok()?
                .graph
                .name
        }
        _ => return None,
    })
}
