//! `althold switch`: change the running graph's active controller.

use super::*;
use crate::cli::*;
use althold_config::config::SwitchTarget;
use althold_wire::text::NodeName;
use anyhow::Result;

pub fn run(a: SwitchArgs) -> Result<i32> {
    use althold_runtime::control::{ControlOp, ControlRequest};
    // The controller checks an external name against its own list (and answers with the
    // known names): the CLI does not know the running graph's config.
    let (controller, node) = match SwitchTarget::parse(&a.controller)? {
        SwitchTarget::Builtin(k) => (k as u32, NodeName::default()),
        SwitchTarget::External(name) => (0, NodeName::cut(&name)),
    };
    let r = althold::ctl::call(
        &a.target.name,
        a.target.drone_id,
        ControlRequest {
            op: ControlOp::Switch as u32,
            controller,
            node,
            ..Default::default()
        },
    )?;
    answer(r)
}
