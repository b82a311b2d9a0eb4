//! `althold drone takeoff|land|emergency|show`: the real drone behind the gateway.

use crate::cli::*;
use anyhow::{Result, bail};

pub fn run(cmd: DroneCmd) -> Result<i32> {
    use althold_runtime::control::{Answer, DroneOp, DroneRequest};
    let (op, target, json) = match cmd {
        DroneCmd::Takeoff(t) => (DroneOp::Takeoff as u32, t, false),
        DroneCmd::Land(t) => (DroneOp::Land as u32, t, false),
        DroneCmd::Emergency(t) => (DroneOp::Emergency as u32, t, false),
        DroneCmd::Show(a) => (DroneOp::Show as u32, a.target, a.json),
    };
    let (r, info) = althold::ctl::drone_call(
        &target.name,
        target.drone_id,
        DroneRequest { op, origin: 0 },
    )?;
    if !r.is_ok() {
        bail!("{info}: {}", r.message());
    }
    let view = althold::ctl::drone_view(&r);
    super::print_state(
        json,
        op == DroneOp::Show as u32,
        r.message(),
        &info,
        target.drone_id,
        &view,
        althold::ctl::render_drone,
    )
}
