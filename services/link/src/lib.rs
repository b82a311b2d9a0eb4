//! The link: relays measurements (downlink, drone → ground) and commands (uplink, ground → drone),
//! each direction with its own netem-class impairment in graph time. The paper's transport delay and
//! packet loss live here.
//!
//! - [`impair`]: the pure per-direction engine (no I/O): loss, duplication, limit, reordering,
//!   delay with jitter, rate; the spec it runs is `althold_wire::spec::Spec`.
//! - [`node`]: the link process and its control plane.
//!
//! **Never**: writes a payload (samples are relayed bit for bit, only the `Stamp` is new); reads a
//! clock in [`impair`] (time is an argument, so the engine runs in graph time and in `sim`).

pub mod impair;
pub mod node;
pub mod task;
