//! The observer: an example node that watches drone `<id>`'s altitude against the reference in
//! force, and says at the end how many samples it saw outside the paper's ±0.2 m band.
//! Optional (`althold up --with observer`); it only reads, so the loop is the same with it.

use althold_contract::graph::{self, Role};
use althold_contract::runtime::{NodeArgs, Process, node_config};
use althold_contract::sample::state;
use clap::Parser;
use std::path::PathBuf;

/// The arguments the launcher gives every node (`althold node <role> …` without the role).
#[derive(Parser)]
struct Args {
    #[arg(long)]
    config: PathBuf,
    #[arg(long)]
    lockstep: bool,
    #[arg(long, default_value_t = 0)]
    drone_index: u32,
    #[arg(long)]
    restarted: bool,
}

const BAND_M: f64 = 0.2;

fn run(a: Args) -> anyhow::Result<()> {
    let args = NodeArgs {
        config: node_config(&a.config, a.drone_index, a.lockstep)?,
        lockstep: a.lockstep,
        steps: None,
        wait_for: Vec::new(),
        drones: 1,
        output: None,
        restarted: a.restarted,
        start_seq: None,
        start_at: None,
    };
    let p = Process::new(&args, Role::Observer)?;
    let measurements = p.subscriber(graph::DRONE_MEASUREMENT)?;
    let references = p.subscriber(graph::GNC_REFERENCE)?;
    let g_meas = p.attach(measurements.listener()?)?;
    let g_ref = p.attach(references.listener()?)?;
    let _beat = p.wake_to_beat()?;
    p.heartbeat.publish(state::READY, 0, 0)?;

    let mut y_r = args.config.controller.reference_m;
    let (mut samples, mut out_of_band, mut worst) = (0u64, 0u64, 0.0f64);
    p.run(|attachment| {
        if attachment.has_event_from(&g_ref) {
            references.drain(|_, r| y_r = r.y_r_m)?;
        }
        if attachment.has_event_from(&g_meas) {
            measurements.drain(|_, m| {
                let e = (m.y_m - y_r).abs();
                samples += 1;
                out_of_band += u64::from(e > BAND_M);
                worst = worst.max(e);
            })?;
        }
        p.heartbeat.tick(state::RUNNING, samples, 0)?;
        Ok(true)
    })?;
    tracing::info!(
        samples,
        out_of_band,
        worst_m = worst,
        "observer: {samples} samples, {out_of_band} outside the ±{BAND_M} m band"
    );
    p.heartbeat.publish(state::STOPPING, samples, 0)?;
    Ok(())
}

fn main() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .without_time()
        .with_ansi(false)
        .init();
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
