//! Offline analysis of althold recordings: what `althold report`, `plot` and `export` compute
//! from an MCAP file. Apart from the recorder process, which only writes.
//!
//! - [`indexes`]: the paper's Table 1 performance indexes (pure, no I/O),
//! - [`report`]: `althold report`, Table 1 per controller segment plus band and timing statistics,
//! - [`plot`]: the paper's figure layout (plotters, an embedded font: no system fonts needed),
//! - [`export`]: CSV, one file per channel,
//! - [`identify`]: the drone's model from its own flight (paper sec. 3.1, eq. 18–24).
//!
//! **Never**: opens an iceoryx2 service or touches a running graph; writes next to a recording
//! without being asked (`export --force` to overwrite). The recording is read with
//! `althold_recorder::mcap_io`, the format's one reader.

pub mod export;
pub mod identify;
pub mod indexes;
pub mod plot;
pub mod report;
