//! `althold plot`: a recording drawn in the paper's layout.

use crate::cli::*;
use anyhow::Result;

pub fn run(a: PlotArgs) -> Result<i32> {
    let rec = althold_recorder::mcap_io::read(&a.run)?;
    let out = match a.output {
        Some(o) => o,
        None if a.run.is_dir() => a.run.join(if a.transient {
            "transient.png"
        } else {
            "plot.png"
        }),
        None => a.run.with_extension("png"),
    };
    let window = althold_analysis::plot::Window {
        from_s: a.from.unwrap_or(0.0),
        to_s: if a.transient { Some(20.0) } else { a.to },
    };
    let title = format!(
        "{} — {}, seed {}",
        a.run.display(),
        rec.meta.get("mode").map_or("", |s| s.as_str()),
        rec.meta.get("seed").map_or("", |s| s.as_str())
    );
    althold_analysis::plot::plot(&rec, &out, window, &title, (a.width, a.height))?;
    println!("wrote {}", out.display());
    Ok(0)
}
