//! The link as a node of the graph, in graph time: both directions' impairments. The link
//! process drives it from its WaitSet; `althold_studies::sim` steps the same implementation in one
//! process ([`Relay`]).

use crate::impair::{Impairment, derive_seed};
use althold_config::GraphConfig;
use althold_runtime::lockstep::Relay;
use althold_wire::sample::{Command, Measurement, command_flags};
use anyhow::Result;

/// Downlink (measurements, drone → ground) and uplink (commands, ground → drone).
pub struct LinkTask {
    /// Measurements on their way to the ground.
    pub down: Impairment<Measurement>,
    /// Commands on their way to the drone.
    pub up: Impairment<Command>,
}

impl LinkTask {
    /// The link of `cfg`, each direction with its own random stream seeded from `graph.seed`.
    pub fn new(cfg: &GraphConfig) -> Result<Self> {
        Ok(LinkTask {
            down: Impairment::new(cfg.link.downlink_spec()?, derive_seed(cfg.graph.seed, 2)),
            up: Impairment::new(cfg.link.uplink_spec()?, derive_seed(cfg.graph.seed, 1)),
        })
    }

    /// The earliest release time of anything queued in either direction.
    pub fn next_due(&self) -> Option<u64> {
        match (self.down.next_due(), self.up.next_due()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }
}

impl Relay for LinkTask {
    fn on_measurement(&mut self, t_ns: u64, m: Measurement) {
        self.down.push(t_ns, m);
    }

    fn on_command(&mut self, t_ns: u64, c: Command) {
        // A NOOP is the lockstep answer to a stale measurement: nothing to deliver.
        if c.flags & command_flags::NOOP == 0 {
            self.up.push(t_ns, c);
        }
    }

    fn due_measurement(&mut self, t_ns: u64) -> Option<Measurement> {
        self.down.pop_due(t_ns).map(|(_, m)| m)
    }

    fn due_command(&mut self, t_ns: u64) -> Option<Command> {
        self.up.pop_due(t_ns).map(|(_, c)| c)
    }
}
