//! Recording for althold: the recorder process and the MCAP format it writes.
//!
//! - [`mcap_io`]: the MCAP layout (one channel per recorded service of the graph table, JSON or
//!   CDR) and reading a recording back (the one reader, of every encoding; `althold-analysis`
//!   builds on it),
//! - [`cdr`]: CDR messages and their `ros2msg` schemas, generated from the graph table's layouts,
//! - [`node`]: the recorder process, which writes every sample of the graph to MCAP,
//! - [`mcap_write`]: its MCAP writer (records written directly: the mcap crate's writer was
//!   the recorder's cost),
//! - [`progress`]: progress on long reads,
//! - `flat_json`: the JSON of a flat sample, byte for byte serde_json's, written faster.
//!
//! **Never**: stops the graph because of the disk (a write error stops the recording only); makes
//! a lockstep file depend on the wall clock. The channel list is the graph table's
//! (`graph::recorded_services`), not the recorder's. Analysis (report, plot, export) is in
//! `recorder/analysis`, the live view in `recorder/viewer`: neither the analysis nor the
//! recorder compiles the live view's WebSocket stack.

pub mod cdr;
pub mod flat_json;

/// The git commit this build was made from (`build.rs`: HEAD when it was built; "unknown"
/// outside a git checkout): what every product that names its build says — `--version`, a
/// recording's metadata, `althold paper`'s report.
pub const GIT_COMMIT: &str = env!("ALTHOLD_GIT_COMMIT");

/// The version and commit, as `althold --version` prints them.
pub const VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (commit ",
    env!("ALTHOLD_GIT_COMMIT"),
    ")"
);

pub mod mcap_io;
pub mod mcap_write;
pub mod node;
pub mod progress;
