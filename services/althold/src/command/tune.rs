//! `althold tune`: retune the running graph's GMVSS.

use super::*;
use crate::cli::*;
use anyhow::{Result, bail};

pub fn run(a: TuneArgs) -> Result<i32> {
    use althold_runtime::control::{ControlOp, ControlRequest};
    if a.ny.is_none() && a.lambda.is_none() {
        bail!("give --ny N and/or --lambda L");
    }
    let ny = match a.ny {
        Some(n) if n < 1 => bail!("--ny {n}: the horizon Ny must be >= 1"),
        Some(n) => Some(n as u64),
        None => None,
    };
    if let Some(l) = a.lambda
        && !(l.is_finite() && l >= 0.0)
    {
        bail!("--lambda {l:?}: lambda must be >= 0");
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
            ny: ny.unwrap_or(current.ny),
            lambda: a.lambda.unwrap_or(current.lambda),
            force: u32::from(a.force),
            ..Default::default()
        },
    )?;
    answer(r)
}
