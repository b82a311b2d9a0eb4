//! The `althold` command: launches and supervises the graph (`up`), and the tools around it
//! (`design`, `report`, `config`). Each process of the graph is this same binary started as
//! `althold node <role>`, so one build gives every process the same iceoryx2 version.
//!
//! **Never**: a service name or QoS of its own (they are the contract's graph table); blocking the
//! supervisor on a child (the live line asks without waiting).

pub mod ctl;
pub mod launcher;
pub mod node_check;
pub mod procfs;
pub mod top;
pub mod web;

/// The tunnel of a split graph (`up --part`), when this build has it (`--features zenoh`).
pub mod tunnel {
    use althold_runtime::runtime::NodeArgs;

    /// Whether this build can run a split graph.
    pub const AVAILABLE: bool = cfg!(feature = "zenoh");

    /// What to say when it cannot.
    pub const MISSING: &str = "this althold was built without the Zenoh tunnel: build it with \
                               `cargo build --release -p althold --features zenoh`";

    /// `althold node tunnel`.
    pub fn run(args: &NodeArgs) -> anyhow::Result<()> {
        #[cfg(feature = "zenoh")]
        return althold_tunnel::run(args);
        #[cfg(not(feature = "zenoh"))]
        {
            let _ = args;
            anyhow::bail!("{MISSING}")
        }
    }
}
