// The contract is the API every node is written against: everything public is documented.
#![warn(missing_docs)]
//! The contract of an althold graph: everything two processes must agree on.
//!
//! - [`sample`]: the `#[repr(C)]` zero-copy sample types and the per-hop [`sample::Stamp`] header,
//! - [`graph`]: the graph as data: every service (name, types, QoS, who publishes and subscribes)
//!   and every process role, in one table,
//! - [`ports`]: the one helper that opens every service with fixed QoS, paired with its event service,
//! - [`config`]: the graph config (TOML, every field defaulted),
//! - [`clock`]: the graph clock and a precise absolute-deadline timer for WaitSets,
//! - [`node`]: node creation with the per-graph iceoryx2 prefix, and stale-resource cleanup,
//! - [`control`]: the control plane (request-response: switch, tune, ref, link, drone, status),
//! - [`runtime`]: what every process shares at run time: arguments, heartbeat, the `Task`
//!   lifecycle, waiting for the graph,
//! - [`lockstep`]: the lockstep protocol and the node interfaces it steps,
//! - [`doorbell`]: lockstep's wake-ups, sent only to a receiver that may be asleep,
//! - [`rt`]: real-time scheduling, CPU affinity, locked memory,
//! - [`spec`]: a link direction's impairment, in netem's words,
//! - [`stats`]: a fixed-size latency histogram,
//! - [`files`]: bounded reads of the files althold reads,
//! - [`error`]: the service API's error, iceoryx2's kept as its source,
//! - [`alloc_count`]: the counting allocator behind "no allocation per sample",
//! - [`sys`]: signalling a process, and the system calls `rustix` does not wrap (the only raw
//!   `libc` calls).
//!
//! **API boundary.** Every process and tool, in Rust or (through `althold graph --json`) any other
//! language, joins a graph through this crate: [`graph`] says what exists, [`ports`] and
//! [`control`] open it. **Never**: a service name, QoS number or payload layout outside
//! [`graph`]; process logic (it belongs to the role's crate); blocking or allocating on the
//! sample path in [`ports`].

/// A `#[repr(u32)]` enum that travels as a u32 field, with its one name table: `name`,
/// `from_u32` (None for a number no variant has), `parse` and `ALL`.
macro_rules! wire_enum {
    ($(#[$m:meta])* pub enum $name:ident {
        $($(#[$vm:meta])* $v:ident = $n:literal => $text:literal),* $(,)?
    }) => {
        $(#[$m])*
        #[repr(u32)]
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name {
            $($(#[$vm])* $v = $n),*
        }
        impl $name {
            /// Every variant.
            pub const ALL: &'static [$name] = &[$($name::$v),*];
            /// Its name.
            pub const fn name(self) -> &'static str {
                match self { $($name::$v => $text),* }
            }
            /// The variant with wire number `v`.
            pub const fn from_u32(v: u32) -> Option<Self> {
                match v { $($n => Some($name::$v),)* _ => None }
            }
            /// The variant called `s`.
            pub fn parse(s: &str) -> Option<Self> {
                Self::ALL.iter().copied().find(|x| x.name() == s)
            }
        }
    };
}

pub mod alloc_count;
pub mod clock;
pub mod config;
pub mod control;
pub mod doorbell;
pub mod error;
pub mod files;
pub mod graph;
pub mod lockstep;
pub mod node;
pub mod ports;
pub mod rt;
pub mod runtime;
pub mod sample;
pub mod spec;
pub mod stats;
pub mod sys;

pub use config::GraphConfig;

/// A number as a person reads it back: the shortest form that parses to the same f64, with an
/// exponent when it is very large or small (`10`, `0.5`, `1e308`, not 300 digits).
pub fn number(v: f64) -> String {
    let s = format!("{v:?}");
    match s.strip_suffix(".0") {
        Some(whole) => whole.to_string(),
        None => s,
    }
}
