//! What althold proves about a design and a flight, above the nodes and below the CLI:
//!
//! - [`sim`]: the whole simulated graph stepped in one process, the reference the processes
//!   match bit for bit, and `althold design`'s closed-loop check,
//! - [`sweep`]: grids of lockstep runs (`althold sweep`),
//! - [`paper`]: the paper's tables and figures in one folder (`althold paper`),
//! - [`replay`]: a recorded flight run again and compared (`althold replay`).
//!
//! **Never**: a port of its own or a service name (they are the wire's); a study that depends on
//! the wall clock in lockstep.

pub mod paper;
pub mod replay;
pub mod sim;
pub mod sweep;
