//! Recording and reporting for althold.
//!
//! - [`indexes`]: the paper's Table 1 performance indexes (pure, no I/O),
//! - [`mcap_io`]: the MCAP layout (one JSON channel per service) and reading a recording back,
//! - [`node`]: the recorder process, which writes every sample of the graph to MCAP,
//! - [`report`]: `althold report`, Table 1 per controller segment plus band and timing statistics.
//!
//! **Never**: stops the graph because of the disk (a write error stops the recording only); makes
//! a lockstep file depend on the wall clock. The channel list is the graph table's
//! (`graph::recorded_services`), not the recorder's.

pub mod export;
pub mod indexes;
pub mod mcap_io;
pub mod node;
pub mod plot;
pub mod progress;
pub mod report;
