//! The althold node SDK: put your own controller in the loop of a graph.
//!
//! Implement [`Controller`] — one method, u(k) from y(k) and y_r(k) — and hand it to
//! [`run_controller`]. The SDK joins the graph named on the command line (or by the launcher),
//! answers every [`ProposalRequest`] of `gnc/<id>/ext/request` with a [`Proposal`] on
//! `gnc/<id>/ext/proposal`, and does the rest: the graph's iceoryx2 prefix and QoS (from the
//! graph table), the `Stamp` header, the event notifications, the heartbeat the launcher
//! supervises, lockstep (every request answered in order, stamped with graph time) and real
//! time (only the newest request is answered: an answer to an older one would be too late).
//!
//! What it does is the node protocol, docs/node-protocol.md (every rule numbered; `althold
//! node check -- COMMAND` checks a node against it).
//!
//! The controller process stays the single writer of `gnc/<id>/command`: a proposal counts
//! only while the node is the active controller (`althold switch ext:NAME`), and only after
//! the bank's saturation and bumpless transfer; a late, missing or non-finite one is answered by
//! the fallback controller.
//!
//! **Never**: write a graph service the table does not give an external node, or block the
//! answer on I/O (the controller's deadline counts from the measurement).
//!
//! ```no_run
//! use althold_node::{Controller, Measurement};
//!
//! struct Hover;
//! impl Controller for Hover {
//!     fn step(&mut self, y: &Measurement, y_r: f64) -> f64 {
//!         0.8 * (y_r - y.y_m)
//!     }
//! }
//!
//! fn main() -> anyhow::Result<()> {
//!     althold_node::run_controller("hover", Hover)
//! }
//! ```

use althold_runtime::clock::monotonic_ns;
use althold_runtime::ports::{Rx, Tx};
use althold_runtime::runtime::{Beat, NodeArgs};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{Stamp, state};
use althold_wire::text::NodeName;
use anyhow::{Context, Result, bail};

pub use althold_config::config::GraphConfig;
pub use althold_runtime::runtime::{Process, Task};
pub use althold_wire::sample::{Measurement, Proposal, ProposalRequest};

/// Your controller: stepped once for every sample of the drone, whether it is the active
/// controller or not (so that it is warm when switched in).
pub trait Controller {
    /// The thrust u(k) in [-1, 1] for measurement y(k) and reference y_r(k) (m). A value
    /// outside [-1, 1] is clamped, a non-finite one refused (the fallback answers that sample).
    fn step(&mut self, y: &Measurement, y_r: f64) -> f64;

    /// Before [`Self::step`] of sample k: the thrust the graph commanded at k − 1, whoever
    /// computed it (an integrator keeps itself from winding up with it). Default: ignored.
    fn applied(&mut self, _u_prev: f64) {}
}

/// Where the node runs: from the command line (`--name`, `--node`, `--drone-id`,
/// `--lockstep`, `--config`) or the environment the launcher sets (`ALTHOLD_CONFIG`,
/// `ALTHOLD_NODE`, `ALTHOLD_DRONE_INDEX`, `ALTHOLD_LOCKSTEP`).
#[derive(Debug, Clone)]
pub struct NodeOptions {
    /// Its `[[node]]` name.
    pub node: String,
    /// The graph config (its name, drone id and the rest).
    pub config: GraphConfig,
    /// A lockstep graph.
    pub lockstep: bool,
}

const USAGE: &str =
    "usage: NODE [--name GRAPH] [--node NAME] [--drone-id ID] [--lockstep] [--config FILE]

Joins graph GRAPH (default \"althold\") as the external node NAME of drone ID (default 0).
Started by `althold up` (a [[node]] entry or --node NAME=COMMAND) it needs no arguments:
the launcher passes ALTHOLD_CONFIG, ALTHOLD_NODE, ALTHOLD_DRONE_INDEX and ALTHOLD_LOCKSTEP.";

impl NodeOptions {
    /// Reads the environment, then the command line (which wins); `default_node` names the
    /// node when neither does.
    pub fn from_env(default_node: &str) -> Result<NodeOptions> {
        let env = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let mut node = env("ALTHOLD_NODE").unwrap_or_else(|| default_node.to_string());
        let mut config_path = env("ALTHOLD_CONFIG");
        let mut lockstep = env("ALTHOLD_LOCKSTEP").is_some_and(|v| v == "1");
        let mut drone_index: u32 = match env("ALTHOLD_DRONE_INDEX") {
            Some(v) => v.parse().context("ALTHOLD_DRONE_INDEX")?,
            None => 0,
        };
        let mut graph_name = None;
        let mut drone_id = None;
        let mut args = std::env::args().skip(1);
        while let Some(a) = args.next() {
            let mut value = |what: &str| {
                args.next()
                    .with_context(|| format!("{a} needs {what}\n\n{USAGE}"))
            };
            match a.as_str() {
                "--name" => graph_name = Some(value("a graph name")?),
                "--node" => node = value("a node name")?,
                "--drone-id" => {
                    drone_id = Some(value("a drone id")?.parse().context("--drone-id")?)
                }
                "--drone-index" => {
                    drone_index = value("a drone index")?.parse().context("--drone-index")?
                }
                "--config" => config_path = Some(value("a config file")?),
                "--lockstep" => lockstep = true,
                "-h" | "--help" => {
                    println!("{USAGE}");
                    std::process::exit(0);
                }
                other => bail!("unknown argument {other:?}\n\n{USAGE}"),
            }
        }
        althold_config::config::validate_node_name(&node)?;
        let mut config = match config_path {
            Some(p) => althold_runtime::runtime::node_config(p.as_ref(), drone_index)?,
            None => GraphConfig::default(),
        };
        if let Some(name) = graph_name {
            config.graph.name = name;
        }
        if let Some(id) = drone_id {
            config.graph.drone_id = id;
        }
        althold_wire::iceoryx::validate_graph_name(&config.graph.name)?;
        Ok(NodeOptions {
            node,
            config,
            lockstep,
        })
    }
}

/// Runs `controller` as external controller node `default_node` (unless the command line or
/// the launcher names it otherwise) until the graph stops it (SIGINT, SIGTERM).
pub fn run_controller<C: Controller>(default_node: &str, controller: C) -> Result<()> {
    // A child of the launcher or not, its lines are plain: the launcher prefixes them.
    althold_runtime::runtime::init_logging(true);
    let opts = NodeOptions::from_env(default_node)?;
    let done = run_controller_with(&opts, controller)
        .with_context(|| format!("external controller {:?}", opts.node));
    // The last process of a graph whose launcher is gone leaves nothing behind.
    althold_runtime::node::leave(&opts.config.graph.name);
    done
}

/// Joins the graph as external node `opts.node` without the controller loop: for an observer
/// (`kind = "observer"` in its `[[node]]`), which opens the services it reads with
/// [`Process::subscriber`] (`althold_wire::graph` has them all), names them in its `p.inputs()` and runs
/// a [`Task`] with [`Process::drive`]. Publish READY on its heartbeat once subscribed.
pub fn join(opts: &NodeOptions) -> Result<Process> {
    let args = NodeArgs::new(opts.config.clone(), opts.lockstep);
    Process::new(&args, Role::External)
}

/// [`run_controller`] with options made by the caller.
pub fn run_controller_with<C: Controller>(opts: &NodeOptions, controller: C) -> Result<()> {
    let p = join(opts)?;
    let request_rx = p.subscriber(graph::GNC_EXT_REQUEST)?;
    let proposal_tx = p.publisher(graph::GNC_EXT_PROPOSAL)?;
    let mut inputs = p.inputs();
    inputs.on(request_rx.listener()?, Woke::Request)?;
    inputs.every_beat(Woke::Beat)?;
    p.heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(
        node = %opts.node,
        graph = %opts.config.graph.name,
        drone = opts.config.graph.drone_id,
        lockstep = opts.lockstep,
        "external controller ready on {}",
        graph::GNC_EXT_REQUEST.name(opts.config.graph.drone_id)
    );
    p.drive(
        ControllerNode {
            controller,
            name: NodeName::cut(&opts.node),
            drone_id: opts.config.graph.drone_id,
            // A lockstep recording must not depend on the pid; only real time uses it (to tell a
            // dead node's silence from a slow one's).
            pid: if opts.lockstep { 0 } else { std::process::id() },
            lockstep: opts.lockstep,
            request_rx: &request_rx,
            proposal_tx: &proposal_tx,
            answered: 0,
            skipped: 0,
        },
        inputs,
    )
}

/// What wakes an external controller.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    /// The bank asks for a proposal.
    Request,
    /// Time to beat.
    Beat,
}

struct ControllerNode<'a, C: Controller> {
    controller: C,
    name: NodeName,
    drone_id: u32,
    pid: u32,
    lockstep: bool,
    request_rx: &'a Rx<ProposalRequest>,
    proposal_tx: &'a Tx<Proposal>,
    answered: u64,
    /// Real time: requests passed over because a newer one had come.
    skipped: u64,
}

impl<C: Controller> ControllerNode<'_, C> {
    fn answer(&mut self, stamp: Stamp, r: &ProposalRequest) -> Result<()> {
        self.controller.applied(r.u_prev);
        let u = self.controller.step(&r.measurement(), r.y_r_m);
        let now = if self.lockstep {
            stamp.sent_ns
        } else {
            monotonic_ns()
        };
        let proposal = Proposal {
            seq: r.seq,
            u,
            pid: self.pid,
            drone_id: self.drone_id,
            node: self.name,
        };
        self.proposal_tx.send(&proposal, now)?;
        self.answered += 1;
        Ok(())
    }
}

impl<C: Controller> Task for ControllerNode<'_, C> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        let Woke::Request = woke else {
            return Ok(true); // a beat
        };
        let rx = self.request_rx;
        if self.lockstep {
            rx.try_drain(|stamp, r| self.answer(stamp, &r))?;
        } else {
            let mut newest = None;
            rx.drain(|stamp, r| {
                if newest.is_some() {
                    self.skipped += 1;
                }
                newest = Some((stamp, r));
            })?;
            if let Some((stamp, r)) = newest {
                self.answer(stamp, &r)?;
            }
        }
        Ok(true)
    }

    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.answered,
            rejected: self.skipped,
            fault: 0,
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        tracing::info!(
            answered = self.answered,
            skipped = self.skipped,
            "external controller stopped"
        );
        Ok(Beat {
            state: state::STOPPING,
            ..self.beat()
        })
    }
}
