//! `althold ref`: move the running graph's altitude reference.

use super::*;
use crate::cli::*;
use anyhow::Result;

pub fn run(a: RefArgs) -> Result<i32> {
    use althold_runtime::control::{ControlOp, ControlRequest};
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: ControlOp::Reference as u32,
            y_r_m: a.metres,
            ..Default::default()
        },
    )?;
    answer(r)
}
