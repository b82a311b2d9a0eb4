//! `althold-bench`, what `althold bench` runs: the real graph measured against a baseline in the
//! same run (the measurements are this crate's library). Not in the product: `althold bench`
//! finds this executable next to its own and hands it its arguments, and the althold that
//! started it in `ALTHOLD_BIN`, which runs the graphs it measures.

mod cli;

/// Counts allocations, as althold's own main does: the in-process benchmarks report them.
#[global_allocator]
static ALLOCATOR: althold_runtime::alloc_count::Counting = althold_runtime::alloc_count::Counting;

fn main() {
    let args = BenchArgs::parse();
    althold_runtime::runtime::init_logging(false);
    match run(args) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}

use althold_bench as bench;
use althold_config::duration::parse_duration;
use althold_wire::graph::MAX_DRONES;
use anyhow::{Result, bail};
use clap::Parser;
use cli::*;
use serde::Serialize;

/// How `--json` prints: one line (one bench's figures) or indented (every bench, scale runs).
#[derive(Clone, Copy)]
enum Json {
    Line,
    Pretty,
}

/// Prints `figures` as JSON (`--json`) or as `text` renders them.
fn emit<T: Serialize>(
    json: Option<Json>,
    figures: &T,
    text: impl FnOnce(&T) -> String,
) -> Result<i32> {
    if let Some(style) = json {
        let out = match style {
            Json::Line => serde_json::to_string(figures)?,
            Json::Pretty => serde_json::to_string_pretty(figures)?,
        };
        println!("{out}");
    } else {
        print!("{}", text(figures));
    }
    Ok(0)
}

fn rate_ok(rate: f64) -> bool {
    rate.is_finite() && rate > 0.0 && rate <= 100_000.0
}

pub fn run(a: BenchArgs) -> Result<i32> {
    let Some(which) = a.which else {
        let all = bench::all(a.quick, &a.name, a.python.as_deref())?;
        return emit(a.json.then_some(Json::Pretty), &all, bench::render_all);
    };
    match which {
        BenchCmd::Controller(a) => emit(
            a.json.then_some(Json::Line),
            &bench::controller_cost(a.quick)?,
            bench::render_controller,
        ),
        BenchCmd::Hop(a) => {
            if !rate_ok(a.rate) || a.samples == 0 {
                bail!("--rate must be in (0, 100000] Hz and --samples >= 1");
            }
            emit(
                a.json.then_some(Json::Line),
                &bench::hop(&a.name, a.samples, a.rate)?,
                |r| bench::render_hop(r),
            )
        }
        BenchCmd::Lockstep(a) if a.formats => {
            if a.steps == 0 {
                bail!("--steps must be >= 1");
            }
            let rows = bench::lockstep_formats(a.steps, &a.name)?;
            emit(a.json.then_some(Json::Line), &rows, |rows| {
                let mut s = format!(
                    "lockstep, {} steps, recording every sample, against the polling ring of 4 processes:\n",
                    a.steps
                );
                for (label, rate, vs) in rows {
                    s += &format!("  {label:<10} {rate:>8.0} steps/s = {vs:.2}x the ring\n");
                }
                s
            })
        }
        BenchCmd::Lockstep(a) => {
            if a.steps == 0 {
                bail!("--steps must be >= 1");
            }
            emit(
                a.json.then_some(Json::Line),
                &bench::lockstep(a.steps, &a.name)?,
                |b| {
                    format!(
                        "lockstep, {} steps: graph (4 processes) {:.0} steps/s = {:.0}x real time = {:.2}x the polling ring of 4 processes ({:.0} laps/s); event-driven (lockstep_spin_us = 0) {:.0} steps/s ({:.1}x slower); the same models in one process {:.0} steps/s ({:.1}x the graph)\n",
                        b.steps,
                        b.graph_steps_per_s,
                        b.graph_vs_real_time,
                        b.graph_vs_ring,
                        b.ring_laps_per_s,
                        b.event_driven_steps_per_s,
                        b.polling_vs_event_driven,
                        b.in_process_steps_per_s,
                        b.in_process_vs_graph
                    ) + &match (b.pinned_steps_per_s, b.pinned_vs_default) {
                        (Some(p), Some(r)) => format!(
                            "pinned (graph.lockstep_cpus = {:?}: the loop there, the recorder on the other CPUs): {p:.0} steps/s = {r:.2}x the default graph in rounds of their own\n",
                            b.pinned_cpus
                        ),
                        _ => "pinned: not measured (one CPU)\n".to_string(),
                    }
                },
            )
        }
        BenchCmd::Recorder(a) => {
            if !rate_ok(a.rate) {
                bail!("--rate must be between 0 and 100000 Hz");
            }
            let d = parse_duration(&a.duration)?;
            let window = parse_duration(&a.flight_window)?;
            if a.flights.iter().any(|&n| n == 0 || n as usize > MAX_DRONES) {
                bail!("--flights: each drone count must be 1 to {MAX_DRONES}");
            }
            let formats = recorder_formats(&a.formats)?;
            let mut runs = Vec::new();
            for f in &formats {
                eprintln!("bench recorder: {} ...", bench::format_label(f));
                runs.push(bench::recorder(a.rate, d, &a.name, f)?);
            }
            if !a.flights.is_empty() {
                let mut flights = Vec::new();
                for &n in &a.flights {
                    eprintln!(
                        "bench recorder: a real-time flight of {n} drone(s), {:.0} s window ...",
                        window.as_secs_f64()
                    );
                    let run = bench::scale_run(n, window, &format!("{}-flight-{n}", a.name))?;
                    flights.push(bench::RecordingRate {
                        drones: n,
                        format: run.recording_format,
                        mb_per_hour: run.recording_mb_per_hour,
                    });
                }
                let both = bench::RecorderFigures {
                    formats: runs,
                    flights,
                };
                return emit(a.json.then_some(Json::Pretty), &both, |b| {
                    let mut s: String = b.formats.iter().map(bench::render_recorder).collect();
                    for f in &b.flights {
                        s += &format!(
                            "a real-time flight of {} drone(s), recording {}: {:.1} MB per hour\n",
                            f.drones, f.format, f.mb_per_hour
                        );
                    }
                    s
                });
            }
            if runs.len() == 1 {
                return emit(
                    a.json.then_some(Json::Line),
                    &runs[0],
                    bench::render_recorder,
                );
            }
            emit(a.json.then_some(Json::Pretty), &runs, |runs| {
                runs.iter().map(bench::render_recorder).collect()
            })
        }
        BenchCmd::Scale(a) => {
            let window = parse_duration(&a.window)?;
            if a.drones.iter().any(|&n| n == 0 || n as usize > MAX_DRONES) {
                bail!("--drones: each count must be 1 to {MAX_DRONES}");
            }
            let mut runs = Vec::new();
            for &n in &a.drones {
                eprintln!(
                    "bench scale: {n} drone(s), {:.0} s window ...",
                    window.as_secs_f64()
                );
                runs.push(bench::scale_run(n, window, &format!("{}-{n}", a.name))?);
            }
            emit(a.json.then_some(Json::Pretty), &runs, |r| {
                bench::render_scale(r)
            })
        }
        BenchCmd::Live(a) => {
            let runs = paired(
                &a.drones,
                &a.window,
                a.rounds,
                &a.name,
                bench::Reader::Live,
                ("bench live", "live view + 2 clients", "no viewer"),
            )?;
            emit(a.json.then_some(Json::Pretty), &runs, |r| {
                bench::render_live(r)
            })
        }
        BenchCmd::Web(a) => {
            let runs = paired(
                &a.drones,
                &a.window,
                a.rounds,
                &a.name,
                bench::Reader::Web,
                ("bench web", "mission control + 1 page", "no page"),
            )?;
            emit(a.json.then_some(Json::Pretty), &runs, |r| {
                bench::render_web(r)
            })
        }
        BenchCmd::Realtime(a) => {
            let d = parse_duration(&a.duration)?;
            if d.is_zero() || a.rounds == 0 || !(1..=99).contains(&a.priority) || a.hogs > 64 {
                bail!(
                    "--duration must be > 0, --rounds >= 1, --priority 1..=99, --hogs at most 64"
                );
            }
            emit(
                a.json.then_some(Json::Pretty),
                &bench::realtime(d, a.rounds, a.hogs, a.priority, &a.name)?,
                |r| bench::render_realtime(r),
            )
        }
        BenchCmd::Tunnel(a) => {
            let d = parse_duration(&a.duration)?;
            if d.is_zero() || a.rounds == 0 {
                bail!("--duration must be > 0 and --rounds >= 1");
            }
            if !althold::tunnel::AVAILABLE {
                bail!("bench tunnel: {}", althold::tunnel::MISSING);
            }
            emit(
                a.json.then_some(Json::Pretty),
                &bench::tunnel(d, a.rounds, &a.name)?,
                bench::render_tunnel,
            )
        }
        BenchCmd::External(a) => {
            if a.steps == 0 {
                bail!("--steps must be >= 1");
            }
            let d = parse_duration(&a.duration)?;
            if d.is_zero() {
                bail!("--duration must be longer than 0 s");
            }
            let nodes = bench::default_nodes(a.python.as_deref());
            emit(
                a.json.then_some(Json::Line),
                &bench::external(&nodes, a.steps, d, &a.name)?,
                bench::render_external,
            )
        }
        BenchCmd::Link(a) => {
            let d = parse_duration(&a.duration)?;
            emit(
                a.json.then_some(Json::Line),
                &bench::link(&a.spec, d, &a.name)?,
                bench::render,
            )
        }
    }
}

/// `bench recorder --format`: none = the default format; `all` = every one.
fn recorder_formats(names: &[String]) -> Result<Vec<althold_config::config::RecorderConfig>> {
    let all = bench::recorder_formats();
    if names.is_empty() {
        return Ok(vec![althold_config::config::RecorderConfig::default()]);
    }
    let mut out = Vec::new();
    for n in names {
        if n == "all" {
            out.extend(all.iter().cloned());
            continue;
        }
        match all.iter().find(|f| bench::format_label(f) == *n) {
            Some(f) => out.push(f.clone()),
            None => bail!(
                "--format {n:?}: one of {}, or all",
                all.iter()
                    .map(bench::format_label)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }
    Ok(out)
}

/// `bench live` and `bench web`: per drone count, `rounds` pairs of runs, the graph alone and
/// then with `reader`, interleaved (the VM's speed moves between runs; a pair compares within
/// minutes). `says`: the bench's name and what each run of a pair is, for the progress lines.
fn paired(
    drones: &[u32],
    window: &str,
    rounds: u32,
    name: &str,
    reader: bench::Reader,
    says: (&str, &str, &str),
) -> Result<Vec<bench::ScaleRun>> {
    let window = parse_duration(window)?;
    if drones.iter().any(|&n| n == 0 || n as usize > MAX_DRONES) {
        bail!("--drones: each count must be 1 to {MAX_DRONES}");
    }
    if rounds == 0 {
        bail!("--rounds must be at least 1");
    }
    let mut runs = Vec::new();
    for &n in drones {
        for round in 1..=rounds {
            for with in [false, true] {
                eprintln!(
                    "{}: {n} drone(s), round {round}/{rounds}, {}, {:.0} s window ...",
                    says.0,
                    if with { says.1 } else { says.2 },
                    window.as_secs_f64()
                );
                let r = if with { reader } else { bench::Reader::None };
                runs.push(bench::scale_run_with(n, window, &format!("{name}-{n}"), r)?);
            }
        }
    }
    Ok(runs)
}
