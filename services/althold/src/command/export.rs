//! `althold export`: a recording as CSV, one file per channel.

use crate::cli::*;
use anyhow::Result;

pub fn run(a: ExportArgs) -> Result<i32> {
    let files = althold_analysis::export::csv(&a.run, &a.csv, a.force)?;
    for (path, rows) in files {
        println!("{} ({rows} rows)", path.display());
    }
    Ok(0)
}
