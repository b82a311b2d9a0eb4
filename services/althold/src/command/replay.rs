//! `althold replay`: a recorded flight run again ([`althold_studies::replay`]). Exit 1 when a
//! difference has no cause: the flight is not what its config and seed say.

use crate::cli::*;
use althold_analysis::report;
use althold_studies::replay::{self, Changes};
use anyhow::Result;

pub fn run(a: ReplayArgs) -> Result<i32> {
    let changes = Changes {
        controller: a.controller,
        ny: a.ny,
        lambda: a.lambda,
    };
    let (r, as_replayed) = replay::replay(&a.run, &changes)?;
    let unexplained = r.closed_loop.as_ref().map_or(0, |c| c.unexplained)
        + if changes.any() {
            0
        } else {
            (r.open_loop.commands_compared - r.open_loop.bit_identical) as usize
        };
    let reports = match &as_replayed {
        Some(replayed) => {
            let rec = althold_recorder::mcap_io::read(&a.run)?;
            Some((
                report::build(&rec, a.skip)?,
                report::build(replayed, a.skip)?,
            ))
        }
        None => None,
    };
    if a.json {
        let mut v = serde_json::to_value(&r)?;
        if let Some((flown, open)) = &reports {
            v["flown"] = serde_json::to_value(flown)?;
            v["open_loop_report"] = serde_json::to_value(open)?;
        }
        println!("{v}");
    } else {
        print!("{}", replay::render(&r));
        if let Some((flown, open)) = &reports {
            println!();
            println!(
                "indexes: A = the flight as flown, B = OPEN LOOP: {} on the flight's recorded \
                 measurements (its commands were never flown; y is the flight's)",
                r.open_loop.controller
            );
            let names = ["flown".to_string(), "open loop".to_string()];
            print!("{}", report::render_side_by_side(&[flown, open], &names));
        }
    }
    Ok(if unexplained > 0 { 1 } else { 0 })
}
