//! The benchmark-only processes that `althold bench` starts: not roles of a graph, so not in the
//! product's `althold node`.

use althold_config::config::GraphConfig;
use althold_runtime::runtime::NodeArgs;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "Benchmark workers started by `althold bench` (not for direct use)")]
struct Cli {
    #[command(subcommand)]
    worker: Worker,
}

#[derive(Subcommand)]
enum Worker {
    /// `bench hop`: receives the 64-byte hops and answers them (event | poll | udp)
    Hopper {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value = "event")]
        hop_mode: String,
        #[arg(long, default_value_t = 1000)]
        steps: u64,
        #[arg(long, default_value_t = 0)]
        hop_port: u16,
        #[arg(long, default_value = "althold-bench-hop")]
        hop_graph: String,
    },
    /// `bench lockstep`'s baseline: one member of the polling ring
    Ring {
        #[arg(long)]
        ring_graph: String,
        #[arg(long)]
        ring_index: usize,
        #[arg(long)]
        ring_size: usize,
    },
    /// `bench live`: a Foxglove WebSocket client subscribed to every channel, reading (counts
    /// the messages, prints the count when the time is up) or, with --stall, never reading
    LiveClient {
        #[arg(long)]
        url: String,
        #[arg(long)]
        seconds: f64,
        #[arg(long)]
        stall: bool,
    },
    /// `bench realtime`: a CPU-bound process that spins until killed
    Hog,
    /// `bench recorder`: publishes on every recorded channel at `--rate` samples per second
    Loadgen {
        #[arg(long)]
        config: PathBuf,
        #[arg(long, default_value_t = 10_000.0)]
        rate: f64,
        #[arg(long)]
        steps: Option<u64>,
    },
}

fn main() {
    let result = match Cli::parse().worker {
        Worker::Hopper {
            hop_mode,
            steps,
            hop_port,
            hop_graph,
            ..
        } => althold_bench::hop_receiver(&hop_graph, &hop_mode, steps, hop_port),
        Worker::Ring {
            ring_graph,
            ring_index,
            ring_size,
        } => althold_bench::ring_member(&ring_graph, ring_index, ring_size),
        Worker::Hog => althold_bench::hog(),
        Worker::LiveClient {
            url,
            seconds,
            stall,
        } => althold_bench::live_client(&url, seconds, stall),
        Worker::Loadgen {
            config,
            rate,
            steps,
        } => GraphConfig::from_file(&config).and_then(|config| {
            let args = NodeArgs {
                steps,
                ..NodeArgs::new(config, false)
            };
            althold_bench::loadgen(&args, rate)
        }),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
