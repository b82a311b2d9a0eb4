//! `althold emulate-drone`: an AR.Drone 2.0 on UDP.

use super::*;
use crate::cli::*;
use althold_config::config::{Action, ScheduledAction};
use anyhow::{Result, bail};

pub fn run(a: EmulateArgs) -> Result<i32> {
    let config = load_config(a.config.as_ref())?;
    let mut changes = Vec::new();
    for text in &a.at {
        let at = ScheduledAction::parse_at(text)?;
        match Action::parse(&at.action)? {
            Action::Plant(c) => changes.push((at.at, c)),
            _ => bail!(
                "--at {text:?}: the emulator takes only plant changes (K:plant=gain=G,mass=M,\
                 extra_delay=N); switch, tune, ref, excite and adapt are the graph's (`althold up --at`)"
            ),
        }
    }
    althold_drone_gateway::emulator::run(&althold_drone_gateway::emulator::EmulatorOptions {
        bind: a.bind,
        at_port: a.at_port,
        navdata_port: a.navdata_port,
        video_port: a.video_port,
        seed: a.seed,
        model: config.plant_model().clone(),
        noise: !a.no_noise,
        plant: config.plant,
        changes,
    })?;
    Ok(0)
}
