//! `althold status`: the running graph, its controller and processes.

use crate::cli::*;
use anyhow::Result;

pub fn run(a: StatusArgs) -> Result<i32> {
    let s = althold::ctl::status(&a.target.name, a.target.drone_id)?;
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        print!("{}", althold::ctl::render_status(&s));
    }
    Ok(0)
}
