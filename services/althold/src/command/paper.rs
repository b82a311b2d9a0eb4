//! `althold paper`: the paper's tables and figures in one folder ([`althold_studies::paper`]). Exit 1
//! when a result does not go the paper's way (the report says which).

use crate::cli::*;
use anyhow::{Result, bail};

pub fn run(a: PaperArgs) -> Result<i32> {
    if a.flight_s < 30 || a.flight_s > 3600 {
        bail!("--flight-s must be between 30 and 3600 s");
    }
    let p = althold_studies::paper::paper(&a.out, (!a.no_flights).then_some(a.flight_s))?;
    if a.json {
        println!("{}", serde_json::to_string(&p)?);
    } else {
        println!(
            "{}: Table 1 within ±30 %: {}; {}; {:.0} s",
            p.out.join("REPORT.md").display(),
            p.table_1_within_30pct,
            if a.no_flights {
                "no real flights (--no-flights)".to_string()
            } else {
                format!(
                    "Table 2 direction (powers): {} (variances: {}); P's steady-state error > 2× GMVSS's: {}",
                    p.table_2_direction, p.table_2_direction_variance, p.p_error_over_2x_gmvss
                )
            },
            p.seconds
        );
    }
    let flights_hold = a.no_flights || (p.table_2_direction && p.p_error_over_2x_gmvss);
    Ok(if p.table_1_within_30pct && flights_hold {
        0
    } else {
        1
    })
}
