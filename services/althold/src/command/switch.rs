//! `althold switch`: change the running graph's active controller.

use super::*;
use crate::cli::*;
use althold_contract::config::ControllerKind;
use anyhow::{Result, bail};

pub fn run(a: SwitchArgs) -> Result<i32> {
    use althold_contract::control::{ControlOp, ControlRequest};
    let id = match ControllerKind::parse(&a.controller) {
        Some(k @ (ControllerKind::P | ControllerKind::Gmvss)) => k as u32,
        _ => bail!("unknown controller {:?}: p or gmvss", a.controller),
    };
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: ControlOp::Switch as u32,
            controller: id,
            ..Default::default()
        },
    )?;
    answer(r)
}
