// The runtime is the API every process is written against: everything public is documented.
#![warn(missing_docs)]
//! What every althold process runs on: it opens the services `althold-wire`'s table names and
//! steps the one task lifecycle.
//!
//! - [`runtime`]: what every process shares at run time: arguments, heartbeat, the `Task`
//!   lifecycle, waiting for the graph,
//! - [`ports`]: the one helper that opens every service with fixed QoS, paired with its event service,
//! - [`control`]: the control plane's servers and clients (its messages are the wire's),
//! - [`node`]: node creation with the per-graph iceoryx2 prefix, and stale-resource cleanup,
//! - [`lockstep`]: the lockstep protocol and the node interfaces it steps,
//! - [`doorbell`]: lockstep's wake-ups, sent only to a receiver that may be asleep,
//! - [`clock`]: the graph clock and a precise absolute-deadline timer for WaitSets,
//! - [`rt`]: real-time scheduling, CPU affinity, locked memory,
//! - [`stats`]: a fixed-size latency histogram,
//! - [`error`]: the service API's error, iceoryx2's kept as its source,
//! - [`alloc_count`]: the counting allocator behind "no allocation per sample",
//! - [`sys`]: signalling a process, and the system calls `rustix` does not wrap (the only raw
//!   `libc` calls).
//!
//! **API boundary.** Every process and tool joins a graph through this crate. **Never**: a
//! service name, QoS number or payload layout (they are the wire's); process logic (it belongs
//! to the role's crate); blocking or allocating on the sample path in [`ports`]; a dependency on
//! an althold crate but the wire, the config and `althold-controller-spec`.

pub mod alloc_count;
pub mod clock;
pub mod control;
pub mod doorbell;
pub mod error;
pub mod lockstep;
pub mod node;
pub mod ports;
pub mod rt;
pub mod runtime;
pub mod stats;
pub mod sys;
