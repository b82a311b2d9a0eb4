//! `althold adapt on|off|status`: the running graph's self-tuning GMVSS.

use super::*;
use crate::cli::*;
use anyhow::Result;

pub fn run(a: AdaptArgs) -> Result<i32> {
    use althold_runtime::control::{ControlOp, ControlRequest};
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: ControlOp::Adapt as u32,
            adapt: match a.what.as_str() {
                "on" => 1,
                "off" => 2,
                _ => 0,
            },
            ..Default::default()
        },
    )?;
    answer(r)
}
