//! The contract of an althold graph: everything two processes must agree on.
//!
//! - [`sample`]: the `#[repr(C)]` zero-copy sample types and the per-hop [`sample::Stamp`] header,
//! - [`names`]: service names, namespaced by drone id,
//! - [`ports`]: the one helper that opens every service with fixed QoS, paired with its event service,
//! - [`config`]: the graph config (TOML, every field defaulted),
//! - [`clock`]: the graph clock and a precise absolute-deadline timer for WaitSets,
//! - [`node`]: node creation with the per-graph iceoryx2 prefix, and stale-resource cleanup.

pub mod alloc_count;
pub mod clock;
pub mod config;
pub mod control;
pub mod names;
pub mod node;
pub mod ports;
pub mod runtime;
pub mod sample;
pub mod spec;
pub mod stats;

pub use config::GraphConfig;
