//! `althold emulate-drone`: an AR.Drone 2.0 on UDP.

use super::*;
use crate::cli::*;
use anyhow::Result;

pub fn run(a: EmulateArgs) -> Result<i32> {
    let config = load_config(a.config.as_ref())?;
    althold_drone_gateway::emulator::run(&althold_drone_gateway::emulator::EmulatorOptions {
        bind: a.bind,
        at_port: a.at_port,
        navdata_port: a.navdata_port,
        video_port: a.video_port,
        seed: a.seed,
        model: config.plant_model().clone(),
        noise: !a.no_noise,
        plant: config.plant,
    })?;
    Ok(0)
}
