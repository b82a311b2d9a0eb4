//! The AR.Drone 2.0 side of althold.
//!
//! - [`protocol`]: AT commands and navdata, encode and tolerant parse (pure, no I/O),
//! - [`gateway`]: the ground-side process that joins the bus as the drone side of the graph,
//! - [`emulator`]: a drone on UDP that flies the paper's identified model, for tests and demos.
//!
//! **Never**: panics on a datagram (property tests and `drone-gateway/fuzz`); takes a datagram from
//! anyone but the drone; lets the drone's 50 ms watchdog starve while it flies.

pub mod emulator;
pub mod gateway;
pub mod protocol;
