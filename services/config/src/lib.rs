#![warn(missing_docs)]
//! The graph config: one TOML file, every field defaulted, unknown keys rejected, validated
//! before any process starts.
//!
//! - [`config`]: the sections ([`GraphConfig`]), their defaults (`althold config`) and their
//!   checks,
//! - [`duration`]: a human duration (`5s`, `250ms`),
//! - [`files`]: bounded reads of the files althold reads (a config, a profile, `/proc`).
//!
//! **Never**: a port, a process or a system call but reading a file; a dependency on an althold
//! crate above the wire (`althold-wire`, `althold-controller-spec`).

pub mod config;
pub mod duration;
pub mod files;

pub use config::GraphConfig;
