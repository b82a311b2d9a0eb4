//! Every integration test of althold in one binary (one link, shared helpers, tests running at
//! once in many threads): each module is an area, each test starts the real processes and says
//! first what it asks of the machine (`althold_tests::share`). CONTRIBUTING.md, "Tests", has the
//! tiers and the commands that run each: without the `realtime` feature (on by default) only the
//! lockstep process tests are built, and no Zenoh.

// Without `realtime`, helpers only its tests use are unused.
#![cfg_attr(not(feature = "realtime"), allow(dead_code, unused_imports))]

mod adaptive;
mod alloc;
mod cli;
mod docs;
#[cfg(feature = "realtime")]
mod drone;
mod drones;
mod external;
#[cfg(feature = "realtime")]
mod faults;
mod hardening;
#[cfg(feature = "realtime")]
mod harness;
mod hotswap;
mod identify;
mod link;
mod live;
mod lockstep;
#[cfg(feature = "realtime")]
mod node_check;
mod observer;
#[cfg(feature = "realtime")]
mod paper;
#[cfg(feature = "realtime")]
mod realtime;
mod recordings;
mod replay;
mod rt_scheduling;
mod sweep;
#[cfg(feature = "realtime")]
mod top;
#[cfg(feature = "realtime")]
mod tunnel;
#[cfg(feature = "realtime")]
mod web;
#[cfg(feature = "realtime")]
mod wire_spec;

/// The venv with PyPI iceoryx2 0.10.0 that every Python node of the suite runs in (the SDK
/// examples, node check's nodes, the wire-spec client): made once, by the first test to ask.
fn python_iceoryx2() -> std::path::PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("pyenv-iceoryx2");
    althold_tests::python_env(&dir, &["iceoryx2==0.10.0"])
}
