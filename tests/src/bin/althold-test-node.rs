//! An external controller node that breaks the node protocol on purpose, for the tests: a PD
//! on altitude (as `examples/rust/pd_controller.rs`) until `ALTHOLD_TEST_MISBEHAVE` says:
//!
//! - `silent-at=K`: at request K it stops altogether (no answer, no heartbeat), as a node stuck
//!   in its own work;
//! - `mute-at=K`: from request K on it keeps beating but answers nothing.

use althold_runtime::clock::monotonic_ns;
use althold_runtime::ports::{Rx, Tx};
use althold_runtime::runtime::{Beat, Task};
use althold_wire::graph;
use althold_wire::sample::{Proposal, ProposalRequest, state};
use althold_wire::text::NodeName;
use anyhow::{Result, bail};

#[derive(Clone, Copy)]
enum Misbehave {
    None,
    SilentAt(u64),
    MuteAt(u64),
}

fn misbehave() -> Result<Misbehave> {
    let Ok(v) = std::env::var("ALTHOLD_TEST_MISBEHAVE") else {
        return Ok(Misbehave::None);
    };
    let k = |prefix: &str| v.strip_prefix(prefix).and_then(|k| k.parse().ok());
    Ok(match (k("silent-at="), k("mute-at=")) {
        (Some(k), _) => Misbehave::SilentAt(k),
        (_, Some(k)) => Misbehave::MuteAt(k),
        _ => bail!("ALTHOLD_TEST_MISBEHAVE={v:?}: silent-at=K or mute-at=K"),
    })
}

struct Node<'a> {
    how: Misbehave,
    name: NodeName,
    lockstep: bool,
    drone_id: u32,
    rx: &'a Rx<ProposalRequest>,
    tx: &'a Tx<Proposal>,
    answered: u64,
}

/// What wakes the node.
#[derive(Clone, Copy, PartialEq)]
enum Woke {
    Request,
    Beat,
}

impl Task for Node<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        let Woke::Request = woke else {
            return Ok(true); // a beat
        };
        let mut out = Vec::new();
        self.rx.drain(|stamp, r| out.push((stamp, r)))?;
        for (stamp, r) in out {
            match self.how {
                Misbehave::SilentAt(k) if r.seq >= k => loop {
                    std::thread::sleep(std::time::Duration::from_secs(3600));
                },
                Misbehave::MuteAt(k) if r.seq >= k => continue,
                _ => {}
            }
            let u = 0.8 * (r.y_r_m - r.y_m);
            let now = if self.lockstep {
                stamp.sent_ns
            } else {
                monotonic_ns()
            };
            let proposal = Proposal {
                seq: r.seq,
                u,
                pid: if self.lockstep { 0 } else { std::process::id() },
                drone_id: self.drone_id,
                node: self.name,
            };
            self.tx.send(&proposal, now)?;
            self.answered += 1;
        }
        Ok(true)
    }

    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.answered,
            rejected: 0,
            fault: 0,
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        Ok(Beat {
            state: state::STOPPING,
            ..self.beat()
        })
    }
}

fn main() -> Result<()> {
    althold_runtime::runtime::init_logging(true);
    let how = misbehave()?;
    let opts = althold_node::NodeOptions::from_env("bad")?;
    let p = althold_node::join(&opts)?;
    let rx = p.subscriber(graph::GNC_EXT_REQUEST)?;
    let tx = p.publisher(graph::GNC_EXT_PROPOSAL)?;
    let mut inputs = p.inputs();
    inputs.on(rx.listener()?, Woke::Request)?;
    inputs.every_beat(Woke::Beat)?;
    p.heartbeat.publish(state::READY, 0, 0)?;
    p.drive(
        Node {
            how,
            name: NodeName::cut(&opts.node),
            lockstep: opts.lockstep,
            drone_id: opts.config.graph.drone_id,
            rx: &rx,
            tx: &tx,
            answered: 0,
        },
        inputs,
    )
}
