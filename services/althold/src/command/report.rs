//! `althold report`: the paper's Table 1 indexes of one recording, or two side by side.

use crate::cli::*;
use anyhow::Result;

pub fn run(a: ReportArgs) -> Result<i32> {
    let rec = althold_recorder::mcap_io::read(&a.run)?;
    let r = althold_analysis::report::build(&rec, a.skip)?;
    let Some(run_b) = a.run_b else {
        if a.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            print!("{}", althold_analysis::report::render(&r));
        }
        return Ok(0);
    };
    let rec_b = althold_recorder::mcap_io::read(&run_b)?;
    let rb = althold_analysis::report::build(&rec_b, a.skip)?;
    if a.json {
        println!("{}", serde_json::json!({ "runs": [r, rb] }));
    } else {
        let names = [a.run.display().to_string(), run_b.display().to_string()];
        print!(
            "{}",
            althold_analysis::report::render_side_by_side(&[&r, &rb], &names)
        );
    }
    Ok(0)
}
