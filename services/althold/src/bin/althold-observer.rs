//! The observer: an example node that watches drone `<id>`'s altitude against the reference in
//! force, and says at the end how many samples it saw outside the paper's ±0.2 m band.
//! Optional (`althold up --with observer`); it only reads, so the loop is the same with it.

use althold_runtime::ports::Rx;
use althold_runtime::runtime::{Beat, NodeArgs, Process, Task, node_config};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{Measurement, Reference, state};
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

/// What the observer keeps, and the ports it reads.
struct Observer<'a> {
    measurements: &'a Rx<Measurement>,
    references: &'a Rx<Reference>,
    y_r: f64,
    samples: u64,
    out_of_band: u64,
    worst: f64,
}

/// What wakes the observer.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    Measurement,
    Reference,
    Beat,
}

impl Task for Observer<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> anyhow::Result<bool> {
        match woke {
            Woke::Reference => {
                self.references.drain(|_, r| self.y_r = r.y_r_m)?;
            }
            Woke::Measurement => {
                self.measurements.drain(|_, m| {
                    let e = (m.y_m - self.y_r).abs();
                    self.samples += 1;
                    self.out_of_band += u64::from(e > BAND_M);
                    self.worst = self.worst.max(e);
                })?;
            }
            Woke::Beat => {}
        }
        Ok(true)
    }

    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.samples,
            ..Beat::default()
        }
    }

    fn stop(self, _done: bool) -> anyhow::Result<Beat> {
        let (samples, out_of_band) = (self.samples, self.out_of_band);
        tracing::info!(
            samples,
            out_of_band,
            worst_m = self.worst,
            "observer: {samples} samples, {out_of_band} outside the ±{BAND_M} m band"
        );
        Ok(Beat {
            state: state::STOPPING,
            ..self.beat()
        })
    }
}

fn run(a: Args) -> anyhow::Result<()> {
    let args = NodeArgs {
        restarted: a.restarted,
        ..NodeArgs::new(node_config(&a.config, a.drone_index)?, a.lockstep)
    };
    let p = Process::new(&args, Role::Observer)?;
    let measurements = p.subscriber(graph::DRONE_MEASUREMENT)?;
    let references = p.subscriber(graph::GNC_REFERENCE)?;
    let mut inputs = p.inputs();
    inputs.on(measurements.listener()?, Woke::Measurement)?;
    inputs.on(references.listener()?, Woke::Reference)?;
    inputs.every_beat(Woke::Beat)?;
    p.heartbeat.publish(state::READY, 0, 0)?;
    let observer = Observer {
        measurements: &measurements,
        references: &references,
        y_r: args.config.controller.reference_m,
        samples: 0,
        out_of_band: 0,
        worst: 0.0,
    };
    p.drive(observer, inputs)
}

fn main() {
    althold_runtime::runtime::init_logging(true);
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
