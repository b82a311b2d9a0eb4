//! The link: relays measurements (downlink, drone → ground) and commands (uplink, ground → drone),
//! each direction with its own netem-class impairment in graph time. The paper's transport delay and
//! packet loss live here.
//!
//! - [`impair`]: the pure per-direction engine (no I/O): loss, duplication, limit, reordering,
//!   delay with jitter, rate; the spec it runs is `althold_services::spec::Spec`.
//! - [`node`]: the link process and its control plane.

pub mod impair;
pub mod node;
