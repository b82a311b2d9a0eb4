//! `althold tune`: retune the running graph's GMVSS.

use super::*;
use crate::cli::*;
use anyhow::{Result, bail};

pub fn run(a: TuneArgs) -> Result<i32> {
    use althold_contract::control::{ControlOp, ControlRequest};
    if a.ny.is_none() && a.lambda.is_none() {
        bail!("give --ny N and/or --lambda L");
    }
    let (current, _) = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: ControlOp::Status as u32,
            ..Default::default()
        },
    )?;
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: ControlOp::Tune as u32,
            ny: a.ny.unwrap_or(current.ny),
            lambda: a.lambda.unwrap_or(current.lambda),
            force: u32::from(a.force),
            ..Default::default()
        },
    )?;
    answer(r)
}
