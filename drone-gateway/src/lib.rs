//! Bridge between the althold bus and a Parrot AR.Drone 2.0 over UDP (navdata → measurement,
//! command → `AT*PCMD`).
//!
//! **Placeholder.** This crate builds and is wired into the CLI, but the gateway itself is not
//! written yet: `althold gateway` and `althold up --drone HOST` say so and exit with an error
//! instead of pretending to fly.

/// What `althold gateway --help` prints about the state of this crate.
pub const STATUS: &str = "The AR.Drone 2.0 UDP gateway is not implemented yet (placeholder crate). \
Until it lands, run the simulated graph: `althold up`.";

/// The gateway process. Always fails with [`STATUS`] until the gateway is implemented.
pub fn run() -> Result<(), String> {
    Err(STATUS.to_string())
}

#[cfg(test)]
mod tests {
    #[test]
    fn placeholder_refuses_to_run() {
        assert!(super::run().unwrap_err().contains("not implemented"));
    }
}
