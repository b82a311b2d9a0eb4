//! The AR.Drone 2.0 side of althold.
//!
//! - [`protocol`]: AT commands and navdata, encode and tolerant parse (pure, no I/O),
//! - [`gateway`]: the ground-side process that joins the bus as the drone side of the graph,
//! - [`emulator`]: a drone on UDP that flies the paper's identified model, for tests and demos.

pub mod emulator;
pub mod gateway;
pub mod protocol;
