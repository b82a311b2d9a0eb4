//! `althold link set|show|clear|reset`: the running graph's link impairments.

use crate::cli::*;
use anyhow::{Context, Result, bail};

pub fn run(cmd: LinkCmd) -> Result<i32> {
    use althold_runtime::control::{Answer, LinkOp, LinkRequest};
    use althold_wire::text::SpecText;
    let text = |s: &str| {
        SpecText::new(s).ok_or_else(|| {
            anyhow::anyhow!(
                "spec {:?} is longer than {} bytes",
                althold_wire::spec::shorten(s),
                althold_wire::text::SPEC_LEN
            )
        })
    };
    let (target, request, json) = match cmd {
        LinkCmd::Show(a) => (
            a.target,
            LinkRequest {
                op: LinkOp::Show as u32,
                ..Default::default()
            },
            a.json,
        ),
        LinkCmd::Set(a) => {
            let op = if a.clear {
                LinkOp::Clear as u32
            } else if a.reset {
                LinkOp::Reset as u32
            } else if a.uplink.is_none() && a.downlink.is_none() {
                bail!("give --uplink SPEC and/or --downlink SPEC, or --clear, or --reset");
            } else {
                LinkOp::Set as u32
            };
            // Check the words here too, for an error before anything is sent.
            for (name, s) in [("--uplink", &a.uplink), ("--downlink", &a.downlink)] {
                if let Some(s) = s {
                    althold_wire::spec::Spec::parse(s)
                        .with_context(|| format!("{name} {:?}", althold_wire::spec::shorten(s)))?;
                }
            }
            let request = LinkRequest {
                op,
                set_uplink: u32::from(a.uplink.is_some()),
                set_downlink: u32::from(a.downlink.is_some()),
                origin: 0,
                uplink: text(a.uplink.as_deref().unwrap_or(""))?,
                downlink: text(a.downlink.as_deref().unwrap_or(""))?,
            };
            (a.target, request, false)
        }
    };
    let (r, info) = althold::ctl::link_call(&target.name, target.drone_id, request)?;
    if !r.is_ok() {
        bail!("refused by {info}: {}", r.message());
    }
    let view = althold::ctl::link_view(&r);
    super::print_state(
        json,
        request.op == LinkOp::Show as u32,
        r.message(),
        &info,
        target.drone_id,
        &view,
        althold::ctl::render_link,
    )
}
