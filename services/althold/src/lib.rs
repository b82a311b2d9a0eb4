//! The `althold` command: launches and supervises the graph (`up`), and the tools around it
//! (`design`, `report`, `config`). Each process of the graph is this same binary started as
//! `althold node <role>`, so one build gives every process the same iceoryx2 version.
//!
//! **Never**: a service name or QoS of its own (they are the contract's graph table); blocking the
//! supervisor on a child (the live line asks without waiting).

pub mod bench;
pub mod ctl;
pub mod launcher;
pub mod paper;
pub mod replay;
pub mod sim;
pub mod sweep;
pub mod top;
