// The wire is the API every node is written against: everything public is documented.
#![warn(missing_docs)]
//! What travels between althold's processes, and nothing else: the basement every process and
//! tool of a graph stands on, in Rust or (through `althold graph --json`) any other language.
//!
//! - [`sample`]: the `#[repr(C)]` zero-copy sample types and the per-hop [`sample::Stamp`] header,
//! - [`graph`]: the graph as data: every service (name, types, QoS, who publishes and subscribes)
//!   and every process role, in one table, and the wire spec built from it,
//! - [`control`]: the control plane's requests and responses (switch, tune, ref, link, drone,
//!   plant, supervisor),
//! - [`spec`]: a link direction's impairment, in netem's words (the text a link request carries),
//! - [`iceoryx`]: a graph's own iceoryx2 config (its file prefix, its name's rules),
//! - [`text`]: the fixed-size texts samples and requests carry (a node's name, a spec),
//! - [`wire_spec`]: the wire spec (`althold graph --json`), from the table.
//!
//! **API boundary.** [`graph`] says what exists; `althold-runtime` opens it. **Never**: a
//! service name, QoS number or payload layout outside [`graph`]; a port, a process, a clock or a
//! config file (those are `althold-runtime`'s and `althold-config`'s); a dependency on another
//! althold crate but `althold-controller-spec`, or on nalgebra, toml or a logger.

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

pub mod control;
pub mod graph;
pub mod iceoryx;
pub mod sample;
pub mod spec;
pub mod text;
pub mod wire_spec;

/// A number as a person reads it back: the shortest form that parses to the same f64, with an
/// exponent when it is very large or small (`10`, `0.5`, `1e308`, not 300 digits).
pub fn number(v: f64) -> String {
    let s = format!("{v:?}");
    match s.strip_suffix(".0") {
        Some(whole) => whole.to_string(),
        None => s,
    }
}
