//! `althold bench`: figures measured on the real graph, each against a baseline in the same run.
//!
//! `bench link`: the real-time precision of a link delay. The graph runs twice in real time with an
//! open-loop controller (so the loop's dynamics cannot matter): first with `delay 0ms` both ways (the
//! baseline: what relaying alone costs), then with the delay asked for. From the recordings, each
//! sample's delay is its stamp on leaving the link minus its stamp on entering it.

use althold::launcher::{UpOptions, up};
use althold::procfs::{machine_ticks, ticks_per_second};
use althold_config::config::GraphConfig;
use althold_runtime::sys::Signal;
use anyhow::{Context, Result, bail};
use core::time::Duration;
use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct DelayFigures {
    pub spec_delay_ms: f64,
    pub samples: usize,
    /// Delay seen minus the spec's delay, in µs.
    pub extra_min_us: f64,
    pub extra_p50_us: f64,
    pub extra_p99_us: f64,
    pub extra_p999_us: f64,
    pub extra_max_us: f64,
}

#[derive(Debug, Serialize)]
pub struct LinkBench {
    pub duration_s: f64,
    pub baseline: DelayFigures,
    pub delayed: DelayFigures,
}

fn figures(run: &std::path::Path, spec_delay_ns: u64) -> Result<DelayFigures> {
    let rec = althold_recorder::mcap_io::read(run)?;
    let entered: std::collections::HashMap<u64, u64> = rec
        .drone_measurements
        .iter()
        .map(|(t, m)| (m.seq, *t))
        .collect();
    let mut extra: Vec<f64> = Vec::new();
    for (left, m) in &rec.gnc_measurements {
        if let Some(t) = entered.get(&m.seq) {
            extra.push((*left as f64 - *t as f64 - spec_delay_ns as f64) / 1e3);
        }
    }
    let sent: std::collections::HashMap<u64, u64> =
        rec.gnc_commands.iter().map(|(t, c)| (c.seq, *t)).collect();
    for (left, c) in &rec.drone_commands {
        if let Some(t) = sent.get(&c.seq) {
            extra.push((*left as f64 - *t as f64 - spec_delay_ns as f64) / 1e3);
        }
    }
    if extra.is_empty() {
        bail!("no delayed sample in {}", run.display());
    }
    extra.sort_by(f64::total_cmp);
    let q = |p: f64| extra[((extra.len() - 1) as f64 * p).round() as usize];
    Ok(DelayFigures {
        spec_delay_ms: spec_delay_ns as f64 / 1e6,
        samples: extra.len(),
        extra_min_us: extra[0],
        extra_p50_us: q(0.5),
        extra_p99_us: q(0.99),
        extra_p999_us: q(0.999),
        extra_max_us: extra[extra.len() - 1],
    })
}

pub fn link(delay: &str, duration: Duration, name: &str) -> Result<LinkBench> {
    let spec = althold_wire::spec::Spec::parse(delay)?;
    let dir = std::env::temp_dir().join(format!("althold-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut results = Vec::new();
    for (phase, text) in [
        ("baseline", "delay 0ms".to_string()),
        ("delayed", spec.to_string()),
    ] {
        let mut config = GraphConfig::default();
        config.graph.name = name.to_string();
        config.controller.kind = "openloop".into();
        config.link.uplink = text.clone();
        config.link.downlink = text.clone();
        let run = dir.join(phase);
        eprintln!(
            "bench link: {phase} phase, \"{text}\" both ways, {:.0} s in real time",
            duration.as_secs_f64()
        );
        let code = up(&UpOptions {
            config,
            lockstep: false,
            steps: None,
            duration: Some(duration),
            record_dir: run.clone(),
            drones: 1,
            scratch: true,
            with: Vec::new(),
        })?;
        if code != 0 {
            bail!("the {phase} run failed");
        }
        let delay_ns = if phase == "baseline" {
            0
        } else {
            spec.delay_ns
        };
        results.push(figures(&run, delay_ns)?);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let delayed = results.pop().unwrap_or_else(|| unreachable!());
    let baseline = results.pop().unwrap_or_else(|| unreachable!());
    Ok(LinkBench {
        duration_s: duration.as_secs_f64(),
        baseline,
        delayed,
    })
}

pub fn render(b: &LinkBench) -> String {
    let row = |name: &str, f: &DelayFigures| {
        format!(
            "{name:<10} {:>8.1} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}\n",
            f.spec_delay_ms,
            f.samples,
            f.extra_min_us,
            f.extra_p50_us,
            f.extra_p99_us,
            f.extra_p999_us,
            f.extra_max_us
        )
    };
    let mut s = format!(
        "link delay precision, real time, {:.0} s per phase (extra = delay seen - delay asked, us)\n",
        b.duration_s
    );
    s += &format!(
        "{:<10} {:>8} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "phase", "ask ms", "samples", "min", "p50", "p99", "p99.9", "max"
    );
    s += &row("baseline", &b.baseline);
    s += &row("delayed", &b.delayed);
    s += &format!(
        "p99 extra delay over the baseline: {:.1} us\n",
        b.delayed.extra_p99_us - b.baseline.extra_p99_us
    );
    s
}

/// `bench recorder`: the recorder process, fed by a load generator at `rate` Hz on every data
/// channel, in real time (publishers never block, so a recorder that falls behind loses samples).
#[derive(Debug, Serialize)]
pub struct RecorderBench {
    /// `recorder.encoding` and `recorder.compression`.
    pub encoding: String,
    pub compression: String,
    pub rate_hz: f64,
    pub channels: usize,
    pub duration_s: f64,
    pub published: u64,
    pub recorded: u64,
    pub dropped: u64,
    /// Recorder CPU time over wall time while the load ran, % of one core.
    pub recorder_cpu_pct: f64,
    pub recorder_cpu_us_per_message: f64,
    /// The same encode + MCAP write in one process, no IPC: CPU µs per message.
    pub baseline_us_per_message: f64,
    /// Of the baseline, the encode alone (the rest is the MCAP write, chunking and
    /// compression included).
    pub encode_us_per_message: f64,
    /// The same encode + write with the mcap crate's writer (the recorder's before
    /// `mcap_write`), in this run.
    pub mcap_crate_us_per_message: f64,
    pub file_mb: f64,
    /// File bytes per recorded message (data channels and the rest).
    pub bytes_per_message: f64,
}

/// A real-time flight's recording: MB per hour of flight (`bench recorder --flights`).
#[derive(Debug, Serialize)]
pub struct RecordingRate {
    pub drones: u32,
    pub format: String,
    pub mb_per_hour: f64,
}

/// `bench recorder` with `--flights`: the recorder at its rate in each format, then the flights.
#[derive(Debug, Serialize)]
pub struct RecorderFigures {
    pub formats: Vec<RecorderBench>,
    pub flights: Vec<RecordingRate>,
}

/// Every `recorder.encoding` × `recorder.compression`.
pub fn recorder_formats() -> Vec<althold_config::config::RecorderConfig> {
    use althold_config::config::{RecordCompression as C, RecordEncoding as E, RecorderConfig};
    let mut out = Vec::new();
    for encoding in [E::Json, E::Cdr] {
        for compression in [C::None, C::Zstd, C::Lz4] {
            out.push(RecorderConfig {
                encoding,
                compression,
            });
        }
    }
    out
}

/// `json+none`, `cdr+zstd`, …
pub fn format_label(r: &althold_config::config::RecorderConfig) -> String {
    format!("{}+{}", r.encoding.name(), r.compression.name())
}

/// CPU ticks (user + system) process `pid` has used; None if it is gone.
fn cpu_ticks(pid: u32) -> Option<u64> {
    althold::procfs::stat(pid).map(|s| s.cpu_ticks)
}

/// The in-process baseline: encode and write `n` samples of each kind to an MCAP file in memory,
/// in the recorder's format `r`, with the recorder's writer and with the mcap crate's (what it
/// replaced), one after the other in this run.
/// Returns µs per message of the encode alone, of encode + the recorder's write, and of encode +
/// the mcap crate's write.
fn baseline_us_per_message(
    n: u64,
    r: &althold_config::config::RecorderConfig,
) -> Result<(f64, f64, f64)> {
    use althold_recorder::mcap_io;
    use althold_recorder::mcap_write::{Compression, McapWriter};
    use althold_wire::sample::*;
    let encoding = mcap_io::Encoding::from(r.encoding);
    let compression = mcap_io::chunk_compression(r.compression_for(false));
    let mut direct = McapWriter::new(Vec::new(), "bench", compression, 1024 * 1024)?;
    let schema = direct.add_schema("s", "jsonschema", b"{}")?;
    let direct_ch = direct.add_channel(schema, "x", encoding.message_encoding())?;
    let mut krate = mcap::WriteOptions::new()
        .compression(compression.map(|c| match c {
            Compression::Zstd => mcap::Compression::Zstd,
            Compression::Lz4 => mcap::Compression::Lz4,
        }))
        .chunk_size(Some(1024 * 1024))
        .create(std::io::Cursor::new(Vec::new()))?;
    let schema = krate.add_schema("s", "jsonschema", b"{}")?;
    let krate_ch = krate.add_channel(
        schema,
        "x",
        encoding.message_encoding(),
        &Default::default(),
    )?;
    let mut seconds = [0.0; 3];
    for (pass, took) in seconds.iter_mut().enumerate() {
        let start = std::time::Instant::now();
        let mut data = Vec::new();
        for i in 0..n {
            let st = Stamp {
                sent_ns: i,
                pub_seq: i,
                role: 1,
                _reserved: 0,
            };
            let m = Measurement {
                seq: i,
                time_ns: i,
                y_m: 1.0 + i as f64 * 1e-6,
                y_true_m: 1.0,
                vz_m_s: 0.01,
                applied_u: 0.1,
                applied_cmd_seq: i,
                drone_id: 0,
                flags: 0,
            };
            let c = Command {
                seq: i,
                meas_time_ns: i,
                u: 0.1,
                du: 0.001,
                y_r_m: 1.0,
                excitation: 0.0,
                controller: 2,
                drone_id: 0,
                flags: 0,
                _reserved: 0,
            };
            for which in 0..2 {
                if which == 0 {
                    encoding.encode_into(&mut data, &st, &m);
                } else {
                    encoding.encode_into(&mut data, &st, &c);
                }
                match pass {
                    0 => {
                        std::hint::black_box(&data);
                    }
                    1 => direct.write(direct_ch, i as u32, i, i, &data)?,
                    _ => krate.write_to_known_channel(
                        &mcap::records::MessageHeader {
                            channel_id: krate_ch,
                            sequence: i as u32,
                            log_time: i,
                            publish_time: i,
                        },
                        &data,
                    )?,
                }
            }
        }
        match pass {
            0 => {}
            1 => direct.finish()?,
            _ => {
                krate.finish()?;
            }
        }
        *took = start.elapsed().as_secs_f64();
    }
    let per = |s: f64| s * 1e6 / (2 * n) as f64;
    Ok((per(seconds[0]), per(seconds[1]), per(seconds[2])))
}

pub fn recorder(
    rate_hz: f64,
    duration: Duration,
    name: &str,
    format: &althold_config::config::RecorderConfig,
) -> Result<RecorderBench> {
    let dir = std::env::temp_dir().join(format!("althold-bench-rec-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut config = GraphConfig::default();
    config.graph.name = name.to_string();
    config.recorder = format.clone();
    let cfg_path = dir.join("config.toml");
    std::fs::write(&cfg_path, config.to_toml())?;
    let out = dir.join("recording.mcap");
    althold_runtime::node::cleanup_dead_nodes(name)?;
    let exe = althold::launcher::althold_exe()?;
    // Found before anything starts: a missing worker must not leave a recorder running.
    let worker = worker_exe()?;
    let mut rec = std::process::Command::new(&exe)
        .args(["node", "recorder", "--config"])
        .arg(&cfg_path)
        .arg("--output")
        .arg(&out)
        .stderr(std::process::Stdio::null())
        .spawn()?;
    let load = std::process::Command::new(worker)
        .args(["loadgen", "--config"])
        .arg(&cfg_path)
        .args([
            "--rate",
            &rate_hz.to_string(),
            "--steps",
            &((rate_hz * duration.as_secs_f64()) as u64).to_string(),
        ])
        .stderr(std::process::Stdio::inherit())
        .output();
    let load = match load {
        Ok(load) => load,
        Err(e) => {
            let _ = rec.kill();
            let _ = rec.wait();
            return Err(anyhow::Error::new(e).context("cannot start the load generator"));
        }
    };
    if !load.status.success() {
        let _ = rec.kill();
        let _ = rec.wait();
        bail!("the load generator failed");
    }
    // The load generator prints the recorder's CPU ticks and the wall time of the loaded phase.
    let text = String::from_utf8_lossy(&load.stdout).to_string();
    let mut cpu = 0.0;
    let mut wall = 0.0;
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("recorder_cpu_s=") {
            cpu = v.parse().unwrap_or(0.0);
        }
        if let Some(v) = line.strip_prefix("wall_s=") {
            wall = v.parse().unwrap_or(0.0);
        }
    }
    let status = rec.wait()?;
    if !status.success() {
        bail!("the recorder failed: {status}");
    }
    let recording = althold_recorder::mcap_io::read(&out)?;
    let data_channels: Vec<&String> = recording
        .published
        .keys()
        .filter(|t| !t.starts_with("graph/"))
        .collect();
    let published: u64 = data_channels.iter().map(|t| recording.published[*t]).sum();
    let recorded: u64 = data_channels.iter().map(|t| recording.counts[*t]).sum();
    let file_mb = std::fs::metadata(&out)
        .map(|m| m.len() as f64 / 1e6)
        .unwrap_or(0.0);
    // As many messages as the run recorded (within 20 000 .. 200 000): enough for a figure,
    // without a short run's baseline taking longer than the run.
    let (encode_us, baseline, mcap_crate) =
        baseline_us_per_message(published.clamp(20_000, 200_000), format)?;
    let all_messages: u64 = recording.counts.values().sum();
    let _ = std::fs::remove_dir_all(&dir);
    let _ = althold_runtime::node::remove_graph_resources(name);
    let label = format_label(format);
    let (encoding, compression) = label.split_once('+').unwrap_or((&label, ""));
    Ok(RecorderBench {
        encoding: encoding.to_string(),
        compression: compression.to_string(),
        bytes_per_message: if all_messages > 0 {
            file_mb * 1e6 / all_messages as f64
        } else {
            0.0
        },
        rate_hz,
        channels: data_channels.len(),
        duration_s: wall,
        published,
        recorded,
        dropped: published.saturating_sub(recorded),
        recorder_cpu_pct: if wall > 0.0 { cpu / wall * 100.0 } else { 0.0 },
        recorder_cpu_us_per_message: if recorded > 0 {
            cpu * 1e6 / recorded as f64
        } else {
            0.0
        },
        baseline_us_per_message: baseline,
        encode_us_per_message: encode_us,
        mcap_crate_us_per_message: mcap_crate,
        file_mb,
    })
}

pub fn render_recorder(b: &RecorderBench) -> String {
    format!(
        "recorder ({}+{}) at {:.0} Hz on each of {} channels for {:.1} s (real time, publishers never block):\n  \
         published {}  recorded {}  dropped {}\n  \
         recorder CPU {:.1} % of one core, {:.2} us per message; in-process encode+write baseline {:.2} us per message ({:.1}x; the encode {:.3} us of it; with the mcap crate's writer {:.2} us)\n  \
         file {:.1} MB, {:.1} bytes per message\n",
        b.encoding,
        b.compression,
        b.rate_hz,
        b.channels,
        b.duration_s,
        b.published,
        b.recorded,
        b.dropped,
        b.recorder_cpu_pct,
        b.recorder_cpu_us_per_message,
        b.baseline_us_per_message,
        b.recorder_cpu_us_per_message / b.baseline_us_per_message.max(1e-9),
        b.encode_us_per_message,
        b.mcap_crate_us_per_message,
        b.file_mb,
        b.bytes_per_message
    )
}

/// The load generator process of `bench recorder`: publishes every data channel of drone 0 at
/// `rate_hz`, `steps` times, on absolute deadlines; then plays the plant's part in ending a run
/// (a FINISHED status), so the recorder drains and closes its file.
pub fn loadgen(args: &althold_runtime::runtime::NodeArgs, rate_hz: f64) -> Result<()> {
    use althold_runtime::clock::{DeadlineTimer, monotonic_ns};
    use althold_runtime::ports::{self, Delivery};
    use althold_runtime::runtime::{Heartbeat, wait_for_roles};
    use althold_wire::graph;
    use althold_wire::graph::Role;
    use althold_wire::sample::*;
    use iceoryx2::prelude::*;
    let cfg = &args.config;
    let node = althold_runtime::node::create(&cfg.graph.name, Role::Tool, 0)?;
    let d = Delivery::NeverBlock;
    let meas = [graph::DRONE_MEASUREMENT, graph::GNC_MEASUREMENT]
        .into_iter()
        .map(|t| ports::open(&node, t, 0)?.publisher(Role::Plant, d))
        .collect::<althold_runtime::error::Result<Vec<_>>>()?;
    let cmds = [graph::GNC_COMMAND, graph::DRONE_COMMAND]
        .into_iter()
        .map(|t| ports::open(&node, t, 0)?.publisher(Role::Controller, d))
        .collect::<althold_runtime::error::Result<Vec<_>>>()?;
    let reference = ports::open(&node, graph::GNC_REFERENCE, 0)?.publisher(Role::Controller, d)?;
    let events = ports::open(&node, graph::GNC_EVENT, 0)?.publisher(Role::Controller, d)?;
    let link_events = ports::open(&node, graph::LINK_EVENT, 0)?.publisher(Role::Link, d)?;
    let steps_tx = ports::open(&node, graph::SIM_STEP, 0)?.publisher(Role::Link, d)?;
    let finish = ports::open(&node, graph::STATUS, 0)?.publisher(Role::Plant, d)?;
    let heartbeat = Heartbeat::new(&node, Role::Tool, 0, althold_wire::graph::Part::Whole)?;
    if !wait_for_roles(
        &node,
        &[Role::Recorder],
        0,
        althold_config::config::Patience::For(Duration::from_secs(20)),
        &heartbeat,
        althold_wire::graph::Part::Whole,
    )? {
        return Ok(());
    }
    // The recorder's pid, for its CPU time.
    let recorder_pid = {
        let rx = ports::open(&node, graph::STATUS, 0)?.subscriber()?;
        let mut pid = None;
        let start = std::time::Instant::now();
        while pid.is_none() && start.elapsed() < Duration::from_secs(5) {
            rx.drain(|_, s| {
                if s.role == Role::Recorder as u32 {
                    pid = Some(s.pid);
                }
            })?;
            std::thread::sleep(Duration::from_millis(20));
        }
        pid.ok_or_else(|| anyhow::anyhow!("no heartbeat from the recorder"))?
    };
    let period_ns = (1e9 / rate_hz).round() as u64;
    let total = args.steps.unwrap_or(10_000);
    let timer = DeadlineTimer::new()?;
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(althold_runtime::runtime::ws_err)?;
    let _g = waitset
        .attach_notification(&timer)
        .map_err(althold_runtime::runtime::ws_err)?;
    let cpu0 = cpu_ticks(recorder_pid).unwrap_or(0);
    let t0 = monotonic_ns();
    let mut k = 0u64;
    timer.arm_at(t0)?;
    while k < total {
        match waitset.wait_and_process_once(|_| CallbackProgression::Continue) {
            Ok(
                iceoryx2::waitset::WaitSetRunResult::TerminationRequest
                | iceoryx2::waitset::WaitSetRunResult::Interrupt,
            ) => break,
            Ok(_) => {}
            Err(e) => return Err(anyhow::Error::new(e).context("waitset")),
        }
        timer.clear();
        let now = monotonic_ns();
        // Catch up on every period that is due (a late wake-up publishes what it owes).
        while k < total && t0 + k * period_ns <= now {
            let m = Measurement {
                seq: k,
                time_ns: now,
                y_m: 1.0,
                y_true_m: 1.0,
                vz_m_s: 0.01,
                applied_u: 0.0,
                applied_cmd_seq: k,
                drone_id: 0,
                flags: 0,
            };
            let c = Command {
                seq: k,
                meas_time_ns: now,
                u: 0.0,
                du: 0.0,
                y_r_m: 1.0,
                excitation: 0.0,
                controller: ControllerKind::Gmvss as u32,
                drone_id: 0,
                flags: 0,
                _reserved: 0,
            };
            for tx in &meas {
                tx.send(&m, now)?;
            }
            for tx in &cmds {
                tx.send(&c, now)?;
            }
            reference.send(
                &Reference {
                    seq: k,
                    y_r_m: 1.0,
                    drone_id: 0,
                    _reserved: 0,
                },
                now,
            )?;
            events.send(
                &ControlEvent {
                    k,
                    ..Default::default()
                },
                now,
            )?;
            link_events.send(
                &LinkEvent {
                    time_ns: now,
                    direction: direction::UPLINK,
                    drone_id: 0,
                    spec: Default::default(),
                    ..Default::default()
                },
                now,
            )?;
            steps_tx.send(
                &StepDone {
                    tick: k,
                    time_ns: now,
                    commands: 0,
                },
                now,
            )?;
            k += 1;
        }
        timer.arm_at(t0 + k * period_ns)?;
    }
    let wall = (monotonic_ns() - t0) as f64 / 1e9;
    let cpu = cpu_ticks(recorder_pid).unwrap_or(0).saturating_sub(cpu0) as f64 / ticks_per_second();
    println!("recorder_cpu_s={cpu}");
    println!("wall_s={wall}");
    let now = monotonic_ns();
    finish.send(
        &Status {
            wall_ns: now,
            processed: k,
            rejected: 0,
            pid: std::process::id(),
            role: Role::Plant as u32,
            state: state::FINISHED,
            drone_id: 0,
            ..Default::default()
        },
        now,
    )?;
    Ok(())
}

/// A 64-byte sample for the hop benchmark (its send time travels in the Stamp header).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("althold::BenchHop")]
pub struct Hop {
    pub seq: u64,
    pub pad: [u8; 56],
}

#[derive(Debug, Serialize, Clone)]
pub struct Latency {
    pub transport: String,
    pub samples: usize,
    pub min_us: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    /// UDP loopback p50 / this p50 (how many times lower than the baseline).
    pub vs_udp_p50: f64,
}

fn latency(transport: &str, mut us: Vec<f64>) -> Latency {
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    Latency {
        transport: transport.into(),
        samples: us.len(),
        min_us: us[0],
        p50_us: q(0.5),
        p99_us: q(0.99),
        p999_us: q(0.999),
        max_us: us[us.len() - 1],
        vs_udp_p50: 0.0,
    }
}

/// The receiving process of `bench hop`: takes `n` samples by `mode` and prints each one-way
/// latency (µs, one per line) on stdout.
pub fn hop_receiver(graph: &str, mode: &str, n: u64, udp_port: u16) -> Result<()> {
    use althold_runtime::clock::monotonic_ns;
    use althold_runtime::ports;
    use iceoryx2::prelude::*;
    let mut out = Vec::with_capacity(n as usize);
    match mode {
        "udp" => {
            let sock = std::net::UdpSocket::bind(("127.0.0.1", udp_port))?;
            println!("ready");
            let mut buf = [0u8; 64];
            while (out.len() as u64) < n {
                let (len, _) = sock.recv_from(&mut buf)?;
                let now = monotonic_ns();
                if len == 64 {
                    let t = u64::from_le_bytes(buf[..8].try_into().unwrap_or([0; 8]));
                    out.push(now.saturating_sub(t));
                }
            }
        }
        _ => {
            let node = althold_runtime::node::create(graph, althold_wire::graph::Role::Tool, 0)?;
            let rx =
                ports::open_named::<Hop>(&node, "bench/hop", althold_wire::graph::QosClass::Data)?
                    .subscriber()?;
            println!("ready");
            if mode == "poll" {
                while (out.len() as u64) < n {
                    if let Some((stamp, _)) = rx.next()? {
                        out.push(monotonic_ns().saturating_sub(stamp.sent_ns));
                    } else {
                        std::hint::spin_loop();
                    }
                }
            } else {
                let waitset = WaitSetBuilder::new()
                    .create::<ipc::Service>()
                    .map_err(althold_runtime::runtime::ws_err)?;
                let _g = waitset
                    .attach_notification(rx.listener()?)
                    .map_err(althold_runtime::runtime::ws_err)?;
                while (out.len() as u64) < n {
                    let _ = waitset.wait_and_process_once(|_| CallbackProgression::Continue);
                    rx.drain(|stamp, _| out.push(monotonic_ns().saturating_sub(stamp.sent_ns)))?;
                }
            }
        }
    }
    for ns in out {
        println!("{}", ns as f64 / 1e3);
    }
    Ok(())
}

/// `bench live`'s WebSocket client (`althold-bench-worker live-client`): connects to the live view
/// with the protocol's old subprotocol name, subscribes to every advertised channel and reads for
/// `seconds`, then prints how many messages came; with `stall`, subscribes and never reads.
pub fn live_client(url: &str, seconds: f64, stall: bool) -> Result<()> {
    use tungstenite::Message;
    use tungstenite::client::IntoClientRequest;
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    let (mut ws, _) = loop {
        let mut request = url.into_client_request()?;
        request.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            "foxglove.websocket.v1".parse().expect("a header value"),
        );
        match tungstenite::connect(request) {
            Ok(c) => break c,
            Err(e) if std::time::Instant::now() > deadline => {
                bail!("cannot connect to {url}: {e}")
            }
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_millis(200)))?;
    }
    println!("ready");
    let end = std::time::Instant::now() + Duration::from_secs_f64(seconds);
    let mut messages = 0u64;
    let mut next_id = 1u64;
    while std::time::Instant::now() < end {
        match ws.read() {
            Ok(Message::Text(t)) => {
                let v: serde_json::Value = serde_json::from_str(t.as_str())?;
                if v["op"] == "advertise" {
                    let subs: Vec<serde_json::Value> = v["channels"]
                        .as_array()
                        .map(|a| a.as_slice())
                        .unwrap_or_default()
                        .iter()
                        .map(|ch| {
                            next_id += 1;
                            serde_json::json!({"id": next_id, "channelId": ch["id"]})
                        })
                        .collect();
                    let msg = serde_json::json!({"op": "subscribe", "subscriptions": subs});
                    ws.send(Message::Text(msg.to_string().into()))?;
                    if stall {
                        std::thread::sleep(
                            end.saturating_duration_since(std::time::Instant::now()),
                        );
                        break;
                    }
                }
            }
            Ok(Message::Binary(b)) if b.first() == Some(&1) => messages += 1,
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => break,
            Err(e) => bail!("reading {url}: {e}"),
        }
    }
    println!("{messages}");
    Ok(())
}

/// The service member `i` of a ring of `bench ring` reads from.
fn ring_service(i: usize) -> String {
    format!("bench/ring/{i}")
}

/// The token that ends a ring: its members pass it on once and leave.
const RING_STOP: u64 = u64::MAX;

/// Member `index` (1 ..< size) of the polling ring (`bench lockstep`'s baseline): takes the
/// token from its own service by polling the subscriber's shared memory (yielding the CPU
/// between polls, never blocking) and hands it to the next member without a notification.
pub fn ring_member(graph: &str, index: usize, size: usize) -> Result<()> {
    use althold_runtime::ports::{self, Delivery};
    use althold_wire::graph::QosClass;
    use althold_wire::graph::Role;
    let node = althold_runtime::node::create(graph, Role::Tool, index as u32)?;
    let rx = ports::open_named::<Hop>(&node, &ring_service(index), QosClass::Data)?
        .subscriber_polled()?;
    let tx = ports::open_named::<Hop>(&node, &ring_service((index + 1) % size), QosClass::Data)?
        .publisher(Role::Tool, Delivery::Lossless)?;
    println!("ready");
    loop {
        match rx.next()? {
            Some((_, token)) => {
                tx.send_quiet(&token, 0)?;
                if token.seq == RING_STOP {
                    return Ok(());
                }
            }
            None => std::thread::yield_now(),
        }
    }
}

/// The polling ring: `size` processes (this one and `size - 1` workers) hand one token around,
/// polling, for `laps` laps; returns laps per second. The bound of any lockstep chain of `size`
/// processes on this machine: no work, no kernel on the path.
pub fn ring(graph: &str, size: usize, laps: u64) -> Result<f64> {
    use althold_runtime::ports::{self, Delivery};
    use althold_wire::graph::QosClass;
    use althold_wire::graph::Role;
    if size < 2 {
        bail!("a ring needs at least 2 processes");
    }
    let worker = worker_exe()?;
    let mut children = Vec::new();
    let result = (|| -> Result<f64> {
        for i in 1..size {
            let mut command = std::process::Command::new(&worker);
            command.args(["ring", "--ring-graph", graph]).args([
                "--ring-index",
                &i.to_string(),
                "--ring-size",
                &size.to_string(),
            ]);
            let (child, _) = start_worker(command, &format!("ring member {i}"))?;
            children.push(child);
        }
        let node = althold_runtime::node::create(graph, Role::Tool, 0)?;
        let rx = ports::open_named::<Hop>(&node, &ring_service(0), QosClass::Data)?
            .subscriber_polled()?;
        let tx = ports::open_named::<Hop>(&node, &ring_service(1), QosClass::Data)?
            .publisher(Role::Tool, Delivery::Lossless)?;
        let mut token = Hop {
            seq: 0,
            pad: [0; 56],
        };
        let lap = |token: &mut Hop| -> Result<()> {
            tx.send_quiet(token, 0)?;
            loop {
                if let Some((_, t)) = rx.next()? {
                    *token = t;
                    return Ok(());
                }
                std::thread::yield_now();
            }
        };
        // Warm-up laps: page faults and first scheduling are not the ring.
        for _ in 0..laps.min(1000) {
            lap(&mut token)?;
        }
        let t = std::time::Instant::now();
        for _ in 0..laps {
            token.seq += 1;
            lap(&mut token)?;
        }
        let s = t.elapsed().as_secs_f64();
        token.seq = RING_STOP;
        lap(&mut token)?;
        Ok(laps as f64 / s)
    })();
    for mut c in children {
        if result.is_err() {
            let _ = c.kill();
        }
        let _ = c.wait();
    }
    let _ = althold_runtime::node::remove_graph_resources(graph);
    result
}

/// Starts a benchmark worker and waits for its "ready" line; returns it and the rest of its
/// stdout. A worker that does not get ready is killed.
fn start_worker(
    mut command: std::process::Command,
    what: &str,
) -> Result<(
    std::process::Child,
    std::io::Lines<std::io::BufReader<std::process::ChildStdout>>,
)> {
    use std::io::BufRead;
    let mut child = command.stdout(std::process::Stdio::piped()).spawn()?;
    let mut lines = child
        .stdout
        .take()
        .map(|out| std::io::BufReader::new(out).lines())
        .ok_or_else(|| anyhow::anyhow!("{what}: no stdout"))?;
    if lines.next().transpose()?.as_deref() != Some("ready") {
        let _ = child.kill();
        let _ = child.wait();
        bail!("{what} did not start");
    }
    Ok((child, lines))
}

/// The benchmark-only processes (`hopper`, `loadgen`): their own binary, built next to
/// `althold`, so that the product's `althold node` knows only the graph's roles.
fn worker_exe() -> Result<std::path::PathBuf> {
    let exe = std::env::current_exe()?.with_file_name("althold-bench-worker");
    if !exe.exists() {
        anyhow::bail!(
            "{} is missing: `cargo build -p althold-bench` builds it next to althold-bench \
             (with --release for a release build)",
            exe.display()
        );
    }
    Ok(exe)
}

/// `bench hop`: one-way latency of a 64-byte sample between two processes.
pub fn hop(graph: &str, samples: u64, rate_hz: f64) -> Result<Vec<Latency>> {
    use althold_runtime::clock::monotonic_ns;
    use althold_runtime::ports::{self, Delivery};
    let worker = worker_exe()?;
    let mut results = Vec::new();
    for mode in ["event", "poll", "udp"] {
        let port = std::net::UdpSocket::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let mut command = std::process::Command::new(&worker);
        command
            .args([
                "hopper",
                "--config",
                "/dev/null",
                "--hop-mode",
                mode,
                "--steps",
                &samples.to_string(),
            ])
            .args(["--hop-port", &port.to_string(), "--hop-graph", graph]);
        let (mut child, lines) = start_worker(command, &format!("the {mode} receiver"))?;
        std::thread::sleep(Duration::from_millis(200));
        let node = althold_runtime::node::create(graph, althold_wire::graph::Role::Tool, 0)?;
        let tx = ports::open_named::<Hop>(&node, "bench/hop", althold_wire::graph::QosClass::Data)?
            .publisher(althold_wire::graph::Role::Tool, Delivery::NeverBlock)?;
        let sock = std::net::UdpSocket::bind("127.0.0.1:0")?;
        let period = (1e9 / rate_hz) as u64;
        let t0 = monotonic_ns();
        for i in 0..samples {
            // Paced by spinning: the sender's own timing must not add to what is measured.
            while monotonic_ns() < t0 + i * period {
                std::hint::spin_loop();
            }
            if mode == "udp" {
                let mut buf = [0u8; 64];
                buf[..8].copy_from_slice(&monotonic_ns().to_le_bytes());
                buf[8..16].copy_from_slice(&i.to_le_bytes());
                sock.send_to(&buf, ("127.0.0.1", port))?;
            } else {
                tx.send(
                    &Hop {
                        seq: i,
                        pad: [0; 56],
                    },
                    monotonic_ns(),
                )?;
            }
        }
        let us: Vec<f64> = lines
            .map_while(|l| l.ok())
            .filter_map(|l| l.trim().parse().ok())
            .collect();
        let _ = child.wait();
        if us.is_empty() {
            bail!("the {mode} receiver reported nothing");
        }
        results.push(latency(
            match mode {
                "event" => "iceoryx2, event (WaitSet wake-up)",
                "poll" => "iceoryx2, polling",
                _ => "UDP loopback (baseline)",
            },
            us,
        ));
    }
    let udp = results[2].p50_us;
    for r in &mut results {
        r.vs_udp_p50 = udp / r.p50_us.max(1e-9);
    }
    let _ = althold_runtime::node::remove_graph_resources(graph);
    Ok(results)
}

pub fn render_hop(rs: &[Latency]) -> String {
    let mut s = format!(
        "{:<36} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}\n",
        "one-way, 64 bytes, process to process",
        "samples",
        "min us",
        "p50 us",
        "p99 us",
        "p99.9 us",
        "max us",
        "vs UDP p50"
    );
    for r in rs {
        s += &format!(
            "{:<36} {:>8} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.1} {:>9.1}x\n",
            r.transport, r.samples, r.min_us, r.p50_us, r.p99_us, r.p999_us, r.max_us, r.vs_udp_p50
        );
    }
    s
}

#[derive(Debug, Serialize)]
pub struct LockstepBench {
    pub steps: u64,
    pub graph_steps_per_s: f64,
    /// The baseline: as many processes as the lockstep graph handing one token around by polling,
    /// no work ([`ring`]), laps per second, measured in the same run.
    pub ring_laps_per_s: f64,
    /// The graph's steps/s over the ring's laps/s (target ≥ 0.6).
    pub graph_vs_ring: f64,
    /// The same graph waiting the event-driven way (`graph.lockstep_spin_us = 0`: every sample
    /// notifies, every receiver blocks), in the same run.
    pub event_driven_steps_per_s: f64,
    /// Polling over event-driven.
    pub polling_vs_event_driven: f64,
    /// The same graph with `graph.lockstep_cpus` = `pinned_cpus` (the loop's processes on that
    /// CPU, the recorder on the others), measured last, in rounds interleaved with the default
    /// graph (not with the ring: see [`lockstep`]); none on a machine of one CPU.
    pub pinned_cpus: Vec<usize>,
    pub pinned_steps_per_s: Option<f64>,
    /// Pinned over the default graph of those rounds.
    pub pinned_vs_default: Option<f64>,
    pub in_process_steps_per_s: f64,
    pub real_time_steps_per_s: f64,
    pub graph_vs_real_time: f64,
    pub in_process_vs_graph: f64,
}

/// Processes of a one-drone lockstep graph: plant, link, controller, recorder.
pub const LOCKSTEP_PROCESSES: usize = 4;

/// Rounds of `bench lockstep`: the ring and the graph alternate (then the pinned graph and the
/// default), and each figure is the median of its rounds, so that a ratio compares the two at
/// the same moments (this VM's speed moves within minutes; a round of 20 000 laps is ~0.1 s, and
/// with three rounds one slow ring moved the ratio by 0.1).
const LOCKSTEP_ROUNDS: usize = 5;

/// `bench lockstep`: the four-process graph in lockstep vs the polling ring of as many processes
/// (rounds interleaved, medians), the event-driven wait, the same models in one process, and the
/// graph pinned (`graph.lockstep_cpus`) against the default, all in the same run.
pub fn lockstep(steps: u64, name: &str) -> Result<LockstepBench> {
    let mut config = GraphConfig::default();
    config.graph.name = name.to_string();
    let (mut ring_rates, mut graph_rates) = (Vec::new(), Vec::new());
    for round in 0..LOCKSTEP_ROUNDS {
        eprintln!(
            "bench lockstep: round {} of {LOCKSTEP_ROUNDS} ...",
            round + 1
        );
        ring_rates.push(ring(&format!("{name}-ring"), LOCKSTEP_PROCESSES, steps)?);
        graph_rates.push(steps as f64 / lockstep_graph(&config, steps)?);
    }
    let ring_laps_per_s = median(ring_rates);
    let graph_steps_per_s = median(graph_rates);
    eprintln!("bench lockstep: the event-driven wait ...");
    let mut event_driven = config.clone();
    event_driven.graph.name = format!("{name}-event");
    event_driven.graph.lockstep_spin_us = 0;
    let event_s = lockstep_graph(&event_driven, steps)?;
    let t = std::time::Instant::now();
    let run = althold_studies::sim::simulate(&config, steps)?;
    let sim_s = t.elapsed().as_secs_f64();
    let _ = run;
    // Pinned, after everything else and against the default graph in rounds of its own: a
    // pinned run leaves this VM slower for a while (the ring after one ran 153 000 – 159 000
    // laps/s against 173 000 – 187 000 without, the graph less so), which would flatter a ratio
    // to the ring measured beside it.
    let mut pinned = config.clone();
    pinned.graph.name = format!("{name}-pinned");
    let allowed = althold_runtime::rt::allowed_cpus();
    let (mut pinned_rates, mut unpinned_rates) = (Vec::new(), Vec::new());
    if allowed.len() >= 2 {
        pinned.graph.lockstep_cpus = vec![allowed[0]];
        for round in 0..LOCKSTEP_ROUNDS {
            eprintln!(
                "bench lockstep: pinned (graph.lockstep_cpus = {:?}) and not, round {} of \
                 {LOCKSTEP_ROUNDS} ...",
                pinned.graph.lockstep_cpus,
                round + 1
            );
            pinned_rates.push(steps as f64 / lockstep_graph(&pinned, steps)?);
            unpinned_rates.push(steps as f64 / lockstep_graph(&config, steps)?);
        }
    }
    let pinned_steps_per_s = (!pinned_rates.is_empty()).then(|| median(pinned_rates));
    let pinned_vs_default = pinned_steps_per_s.map(|p| p / median(unpinned_rates));
    let rt = 1.0 / config.model.ts_s;
    Ok(LockstepBench {
        steps,
        graph_steps_per_s,
        ring_laps_per_s,
        graph_vs_ring: graph_steps_per_s / ring_laps_per_s,
        event_driven_steps_per_s: steps as f64 / event_s,
        polling_vs_event_driven: graph_steps_per_s * event_s / steps as f64,
        pinned_cpus: pinned.graph.lockstep_cpus.clone(),
        pinned_steps_per_s,
        pinned_vs_default,
        in_process_steps_per_s: steps as f64 / sim_s,
        real_time_steps_per_s: rt,
        graph_vs_real_time: graph_steps_per_s / rt,
        in_process_vs_graph: steps as f64 / sim_s / graph_steps_per_s,
    })
}

/// `bench lockstep --formats`: the lockstep graph recording in each format against the polling
/// ring, rounds interleaved (ring, then every format), medians: (format, steps/s, × ring).
pub fn lockstep_formats(steps: u64, name: &str) -> Result<Vec<(String, f64, f64)>> {
    let formats = recorder_formats();
    let mut ring_rates = Vec::new();
    let mut rates = vec![Vec::new(); formats.len()];
    for round in 0..LOCKSTEP_ROUNDS {
        eprintln!(
            "bench lockstep --formats: round {} of {LOCKSTEP_ROUNDS} ...",
            round + 1
        );
        ring_rates.push(ring(&format!("{name}-ring"), LOCKSTEP_PROCESSES, steps)?);
        for (i, f) in formats.iter().enumerate() {
            let mut config = GraphConfig::default();
            config.graph.name = format!("{name}-{i}");
            config.recorder = f.clone();
            rates[i].push(steps as f64 / lockstep_graph(&config, steps)?);
        }
    }
    let ring = median(ring_rates);
    Ok(formats
        .iter()
        .zip(rates)
        .map(|(f, r)| {
            let m = median(r);
            (format_label(f), m, m / ring)
        })
        .collect())
}

/// Seconds a lockstep graph of `config` takes for `steps` steps, from its first sample to its
/// last step as the plant measured them (process start-up and shutdown are not stepping).
fn lockstep_graph(config: &GraphConfig, steps: u64) -> Result<f64> {
    let dir = std::env::temp_dir().join(format!(
        "althold-bench-ls-{}-{}",
        std::process::id(),
        config.graph.name
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let outcome = althold::launcher::run(&UpOptions {
        config: config.clone(),
        lockstep: true,
        steps: Some(steps),
        duration: None,
        record_dir: dir.clone(),
        drones: 1,
        scratch: true,
        with: Vec::new(),
    });
    let _ = std::fs::remove_dir_all(&dir);
    let outcome = outcome?;
    if outcome.code != 0 {
        bail!("the lockstep run failed");
    }
    // The plant's own stepping time; the launcher's view (±10 ms) if it did not report one.
    Ok(outcome
        .stepping
        .or(outcome.running)
        .ok_or_else(|| anyhow::anyhow!("the lockstep run never reported running"))?
        .as_secs_f64())
}

/// An external controller node to measure (`bench external`): a label and its command.
#[derive(Debug, Clone)]
pub struct NodeUnderTest {
    pub label: String,
    pub run: Vec<String>,
}

/// One external controller, active from the first sample: lockstep throughput and the real-time
/// hop to it, each against the graph without it in the same run.
#[derive(Debug, Serialize, Clone)]
pub struct ExternalFigures {
    pub node: String,
    pub lockstep_steps_per_s: f64,
    /// Its lockstep steps/s over the built-in GMVSS's.
    pub lockstep_vs_builtin: f64,
    /// Real time: samples measured, and the hop request -> proposal (controller to node and
    /// back, the node's step included).
    pub samples: u64,
    pub hop_p50_us: f64,
    pub hop_p99_us: f64,
    pub hop_max_us: f64,
    /// The loop's command latency (measurement in -> command out at the controller) with it
    /// active, and with the built-in GMVSS in the same run.
    pub answer_p50_us: f64,
    pub answer_p99_us: f64,
    pub builtin_answer_p50_us: f64,
    pub builtin_answer_p99_us: f64,
    /// Samples the fallback answered (a proposal later than the deadline).
    pub fallback_samples: u64,
}

#[derive(Debug, Serialize, Clone)]
pub struct ExternalBench {
    pub steps: u64,
    /// Lockstep runs per controller (interleaved: the VM's speed drifts); figures are medians.
    pub repeats: usize,
    pub real_time_s: f64,
    /// The graph with the built-in GMVSS (no external node), lockstep.
    pub builtin_steps_per_s: f64,
    pub nodes: Vec<ExternalFigures>,
    /// Nodes that could not be measured, and why.
    pub skipped: Vec<String>,
}

/// Measurement-in to command-out at the controller, per sample (µs), sorted.
fn answer_latencies(rec: &althold_recorder::mcap_io::Recording, active: Option<u32>) -> Vec<f64> {
    let arrived: std::collections::BTreeMap<u64, u64> = rec
        .gnc_measurements
        .iter()
        .map(|(t, m)| (m.seq, *t))
        .collect();
    let mut us: Vec<f64> = rec
        .gnc_commands
        .iter()
        .filter(|(_, c)| active.is_none_or(|id| c.controller == id))
        .filter_map(|(t, c)| Some(t.saturating_sub(*arrived.get(&c.seq)?) as f64 / 1e3))
        .collect();
    us.sort_by(f64::total_cmp);
    us
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Runs the graph once (lockstep `steps`, or real time for `real_time`) with `node` as
/// external controller `pd`, active from the first sample; returns (steps/s, recording).
fn external_run(
    name: &str,
    node: Option<&NodeUnderTest>,
    lockstep: bool,
    steps: u64,
    real_time: Duration,
) -> Result<(f64, althold_recorder::mcap_io::Recording)> {
    let mut config = GraphConfig::default();
    config.graph.name = name.to_string();
    if let Some(n) = node {
        config.node.push(althold_config::config::NodeConfig {
            name: "pd".into(),
            kind: althold_config::config::NodeKind::Controller,
            run: n.run.clone(),
        });
        config
            .schedule
            .push(althold_config::config::ScheduledAction {
                at: 0,
                action: "switch=ext:pd".into(),
            });
    }
    config.validate()?;
    let dir = std::env::temp_dir().join(format!("althold-bench-ext-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let outcome = althold::launcher::run(&UpOptions {
        config,
        lockstep,
        steps: lockstep.then_some(steps),
        duration: (!lockstep).then_some(real_time),
        record_dir: dir.clone(),
        drones: 1,
        scratch: true,
        with: Vec::new(),
    })?;
    let rec = althold_recorder::mcap_io::read(&dir);
    let _ = std::fs::remove_dir_all(&dir);
    if outcome.code != 0 {
        bail!("the run failed (see the log above)");
    }
    let running = outcome
        .running
        .ok_or_else(|| anyhow::anyhow!("the run never reported running"))?
        .as_secs_f64();
    Ok((steps as f64 / running, rec?))
}

/// `bench external`: each node as the active controller, against the built-in GMVSS in the same
/// run: lockstep steps/s, and in real time the hop to the node and the loop's answer latency.
pub fn external(
    nodes: &[NodeUnderTest],
    steps: u64,
    real_time: Duration,
    name: &str,
) -> Result<ExternalBench> {
    let step = |what: &str| eprintln!("bench external: {what} ...");
    let mut out = ExternalBench {
        steps,
        repeats: LOCKSTEP_REPEATS,
        real_time_s: real_time.as_secs_f64(),
        builtin_steps_per_s: f64::NAN,
        nodes: Vec::new(),
        skipped: Vec::new(),
    };
    let mut runnable: Vec<&NodeUnderTest> = Vec::new();
    for n in nodes {
        match n.run.first().map(std::path::Path::new) {
            Some(program) if program.is_absolute() && !program.exists() => {
                out.skipped.push(format!(
                    "{}: {} is missing (cargo build --release -p althold-node --example pd_controller)",
                    n.label,
                    program.display()
                ));
            }
            _ => runnable.push(n),
        }
    }
    // Lockstep: built-in, then each node, LOCKSTEP_REPEATS rounds, so that a drift of the
    // machine's speed hits all alike.
    let mut rates: Vec<Vec<f64>> = vec![Vec::new(); runnable.len() + 1];
    let mut failed: Vec<Option<String>> = vec![None; runnable.len()];
    for round in 0..LOCKSTEP_REPEATS {
        step(&format!(
            "lockstep {steps} steps, round {}/{LOCKSTEP_REPEATS}",
            round + 1
        ));
        let (sps, _) = external_run(&format!("{name}-ls"), None, true, steps, real_time)?;
        rates[0].push(sps);
        for (i, n) in runnable.iter().enumerate() {
            if failed[i].is_some() {
                continue;
            }
            match external_run(&format!("{name}-ls{i}"), Some(n), true, steps, real_time) {
                Ok((sps, _)) => rates[i + 1].push(sps),
                Err(e) => failed[i] = Some(format!("{e:#}")),
            }
        }
    }
    let builtin = median(rates[0].clone());
    out.builtin_steps_per_s = builtin;
    step(&format!(
        "built-in GMVSS, real time {:.0} s",
        real_time.as_secs_f64()
    ));
    let (_, builtin_rt) = external_run(&format!("{name}-rt"), None, false, steps, real_time)?;
    let builtin_answer = answer_latencies(&builtin_rt, None);
    for (i, n) in runnable.iter().enumerate() {
        if let Some(why) = &failed[i] {
            out.skipped.push(format!("{}: {why}", n.label));
            continue;
        }
        step(&format!(
            "{}: real time {:.0} s",
            n.label,
            real_time.as_secs_f64()
        ));
        let rec = match external_run(&format!("{name}-rt{i}"), Some(n), false, steps, real_time) {
            Ok((_, rec)) => rec,
            Err(e) => {
                out.skipped.push(format!("{}: {e:#}", n.label));
                continue;
            }
        };
        let report = althold_analysis::report::build(&rec, 0)?;
        let ext = report.externals.first().ok_or_else(|| {
            anyhow::anyhow!("{}: no external controller in the recording", n.label)
        })?;
        let answer = answer_latencies(&rec, Some(althold_wire::sample::EXTERNAL_CONTROLLER_BASE));
        let sps = median(rates[i + 1].clone());
        out.nodes.push(ExternalFigures {
            node: n.label.clone(),
            lockstep_steps_per_s: sps,
            lockstep_vs_builtin: sps / builtin.max(1e-9),
            samples: ext.proposals,
            hop_p50_us: ext.hop_p50_us.unwrap_or(f64::NAN),
            hop_p99_us: ext.hop_p99_us.unwrap_or(f64::NAN),
            hop_max_us: ext.hop_max_us.unwrap_or(f64::NAN),
            answer_p50_us: pct(&answer, 0.5),
            answer_p99_us: pct(&answer, 0.99),
            builtin_answer_p50_us: pct(&builtin_answer, 0.5),
            builtin_answer_p99_us: pct(&builtin_answer, 0.99),
            fallback_samples: ext.fallback_samples,
        });
    }
    Ok(out)
}

/// Lockstep runs per controller in `bench external`.
const LOCKSTEP_REPEATS: usize = 3;

pub fn render_external(b: &ExternalBench) -> String {
    let mut s = format!(
        "external controllers, active from the first sample (lockstep {} steps, median of {} interleaved runs each; real time {:.0} s)\n  baseline: the built-in GMVSS in the same run, lockstep {:.0} steps/s\n",
        b.steps, b.repeats, b.real_time_s, b.builtin_steps_per_s
    );
    for n in &b.nodes {
        s += &format!(
            "  {:<8} lockstep {:.0} steps/s ({:.2}x the built-in)\n           real time, {} samples: hop controller -> node -> controller p50 {:.0} us, p99 {:.0} us, max {:.0} us\n           measurement in -> command out p50 {:.0} us, p99 {:.0} us (built-in: p50 {:.0} us, p99 {:.0} us); {} samples answered by the fallback\n",
            n.node,
            n.lockstep_steps_per_s,
            n.lockstep_vs_builtin,
            n.samples,
            n.hop_p50_us,
            n.hop_p99_us,
            n.hop_max_us,
            n.answer_p50_us,
            n.answer_p99_us,
            n.builtin_answer_p50_us,
            n.builtin_answer_p99_us,
            n.fallback_samples
        );
    }
    for why in &b.skipped {
        s += &format!("  skipped {why}\n");
    }
    s
}

/// The example nodes `bench external` measures by default: the Rust example next to this
/// binary (`cargo build -p althold-node --example pd_controller`), and the Python one with
/// `python` (an interpreter that has PyPI iceoryx2 0.10.0) if given.
pub fn default_nodes(python: Option<&str>) -> Vec<NodeUnderTest> {
    let mut nodes = Vec::new();
    if let Ok(exe) = althold::launcher::althold_exe() {
        let rust = exe.with_file_name("examples").join("pd_controller");
        nodes.push(NodeUnderTest {
            label: "rust".into(),
            run: vec![rust.to_string_lossy().into_owned()],
        });
    }
    if let Some(py) = python {
        nodes.push(NodeUnderTest {
            label: "python".into(),
            run: vec![py.to_string(), "examples/python/pd_controller.py".into()],
        });
    }
    nodes
}

/// One process of a running graph, as `/proc` shows it.
#[derive(Debug, Clone)]
struct ProcSample {
    pid: u32,
    role: String,
    cpu_ticks: u64,
    rss_kb: u64,
}

/// Every process whose parent is `parent`, with its role (`althold node <role>`, or "launcher").
fn children_of(parent: u32) -> Vec<ProcSample> {
    althold::procfs::pids()
        .into_iter()
        .filter(|&pid| althold::procfs::stat(pid).is_some_and(|s| s.ppid == parent))
        .filter_map(proc_sample)
        .collect()
}

fn proc_sample(pid: u32) -> Option<ProcSample> {
    let args = althold::procfs::cmdline(pid)?;
    let role = match args.iter().position(|a| a == "node") {
        Some(i) => args.get(i + 1)?.clone(),
        None => "launcher".to_string(),
    };
    Some(ProcSample {
        pid,
        role,
        cpu_ticks: cpu_ticks(pid)?,
        rss_kb: althold::procfs::rss_kib(pid).unwrap_or(0),
    })
}

fn cores() -> f64 {
    std::thread::available_parallelism().map_or(1.0, |n| n.get() as f64)
}

/// CPU share and memory of one role's processes over the measured window.
#[derive(Debug, Serialize, Clone)]
pub struct RoleFigures {
    pub role: String,
    pub processes: usize,
    /// Summed over the role's processes, in % of one core.
    pub cpu_pct_of_core: f64,
    pub rss_mb_mean: f64,
    pub rss_mb_max: f64,
}

/// `bench scale`: one `up --drones N` run in real time.
#[derive(Debug, Serialize, Clone)]
pub struct ScaleRun {
    pub drones: u32,
    pub processes: usize,
    pub window_s: f64,
    /// The graph's processes (launcher included) over the window, in % of the whole machine
    /// (all cores): the target is < 25 % at N = 100.
    pub graph_cpu_pct_of_machine: f64,
    /// The same in % of one core.
    pub graph_cpu_pct_of_core: f64,
    /// Everything the machine ran over the window (/proc/stat), in % of all cores.
    pub machine_busy_pct: f64,
    pub roles: Vec<RoleFigures>,
    pub samples: u64,
    /// Per-drone loop round trip (measurement published → its command at the plant), µs: the
    /// median over drones of each drone's p50, p99 and p99.9, and the worst of each.
    pub loop_p50_us_median: f64,
    pub loop_p99_us_median: f64,
    pub loop_p99_us_worst: f64,
    pub loop_p999_us_worst: f64,
    pub loop_min_us: f64,
    pub loop_max_us: f64,
    /// Ticks taken more than Ts/2 late, over all drones.
    pub late_ticks: u64,
    /// Commands that arrived more than a period after their measurement (a missed period).
    pub late_commands: u64,
    /// With the live view (`bench live`): messages its reading client received in the window
    /// and after it (a stalled client is connected too).
    pub live_messages: Option<u64>,
    /// With mission control (`bench web`): the loop's points the open page received.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub web_points: Option<u64>,
    /// The run's recording, in the default `recorder.encoding` + `recorder.compression` of real
    /// time: its bytes over the graph time its messages span, as MB per hour of flight.
    pub recording_format: String,
    pub recording_mb_per_hour: f64,
    /// With the live view: messages it dropped for the slow (stalled) client, from its last log
    /// line.
    pub live_dropped_for_slow_clients: Option<u64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs `althold up --drones N` as a child with an unimpaired link, measures CPU and memory of
/// its processes over `window` once all of them run, stops it with SIGINT, and reads every
/// plant's loop statistics.
pub fn scale_run(drones: u32, window: Duration, name: &str) -> Result<ScaleRun> {
    scale_run_with(drones, window, name, Reader::None)
}

/// [`scale_run`], with `live`: the live view on, one Foxglove client reading every channel and
/// one that subscribes to every channel and never reads.
/// What reads the graph beside the recorder in a [`scale_run_with`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reader {
    None,
    /// The live view (`up --live`) with a reading and a stalled Foxglove client.
    Live,
    /// Mission control (`up --web`) with one page open, polling as the page does.
    Web,
}

/// GET `path` from the HTTP server at `addr`: the body.
fn http_get(addr: &str, path: &str) -> Result<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    let (head, body) = out
        .split_once("\r\n\r\n")
        .ok_or_else(|| anyhow::anyhow!("GET {path}: no HTTP answer"))?;
    if !head.starts_with("HTTP/1.1 200") {
        bail!("GET {path}: {}", head.lines().next().unwrap_or(""));
    }
    Ok(body.to_string())
}

/// One open mission-control page: polls the loop's points every 250 ms and the state every
/// 500 ms, as the page does, for `seconds`; the points it got.
fn web_page_client(addr: String, seconds: f64) -> Result<u64> {
    let end = std::time::Instant::now() + Duration::from_secs_f64(seconds);
    let (mut after, mut got, mut polls) = (None::<u64>, 0u64, 0u64);
    while std::time::Instant::now() < end {
        let path = match after {
            Some(a) => format!("/api/samples?after={a}"),
            None => "/api/samples".into(),
        };
        let v: serde_json::Value = serde_json::from_str(&http_get(&addr, &path)?)?;
        let samples = v["samples"].as_array().map_or(&[][..], Vec::as_slice);
        got += samples.len() as u64;
        if let Some(n) = samples.last().and_then(|s| s[0].as_u64()) {
            after = Some(n);
        }
        if polls % 2 == 0 {
            http_get(&addr, "/api/state")?;
        }
        polls += 1;
        std::thread::sleep(Duration::from_millis(250));
    }
    Ok(got)
}

pub fn scale_run_with(
    drones: u32,
    window: Duration,
    name: &str,
    reader: Reader,
) -> Result<ScaleRun> {
    let live = reader == Reader::Live;
    use althold_runtime::stats::LoopStats;
    use anyhow::Context;
    let dir = std::env::temp_dir().join(format!(
        "althold-bench-scale-{}-{drones}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let mut config = GraphConfig::default();
    config.graph.name = name.to_string();
    config.link.uplink = "delay 0ms".into();
    config.link.downlink = "delay 0ms".into();
    let config_path = dir.join("bench.toml");
    std::fs::write(&config_path, config.to_toml())?;
    let log = std::fs::File::create(dir.join("up.log"))?;
    let run_dir = dir.join("run");
    let exe = althold::launcher::althold_exe()?;
    let live_addr = if reader != Reader::None {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        Some(format!("127.0.0.1:{port}"))
    } else {
        None
    };
    let mut child = std::process::Command::new(exe)
        .arg("up")
        .arg("--config")
        .arg(&config_path)
        .arg("--record")
        .arg(&run_dir)
        .args(["--drones", &drones.to_string()])
        .args(
            live_addr
                .iter()
                .flat_map(|a| [if live { "--live" } else { "--web" }, a.as_str()]),
        )
        .stdin(std::process::Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("cannot start althold up")?;
    let launcher = child.id();
    let expected = 3 * drones as usize + 1 + usize::from(reader != Reader::None);
    let started = std::time::Instant::now();
    let fail = |child: &mut std::process::Child, why: String| -> anyhow::Error {
        althold_runtime::sys::signal_or_log(child.id(), Signal::INT, "althold up");
        let _ = child.wait();
        anyhow::anyhow!("{why} (log: {})", dir.join("up.log").display())
    };
    loop {
        if let Ok(Some(s)) = child.try_wait() {
            bail!(
                "althold up --drones {drones} ended early ({s}); log: {}",
                dir.join("up.log").display()
            );
        }
        if children_of(launcher)
            .iter()
            .filter(|p| p.role == "plant")
            .count()
            == drones as usize
        {
            break;
        }
        if started.elapsed() > Duration::from_secs(120) {
            return Err(fail(
                &mut child,
                "the graph did not start within 120 s".into(),
            ));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    // Let the last plants get going (and pass their warm-up), then measure.
    // (They tick from a common start, 0.5 s + 20 ms per drone after the launcher began spawning
    // them, then leave out 16 samples; spawning itself can take ~50 ms per plant.)
    let settle = Duration::from_secs(3) + Duration::from_millis(50) * drones;
    let mut clients = Vec::new();
    let mut page = None;
    if let (Some(addr), Reader::Web) = (&live_addr, reader) {
        let (addr, seconds) = (addr.clone(), (settle + window).as_secs_f64());
        page = Some(std::thread::spawn(move || web_page_client(addr, seconds)));
    }
    if let (Some(addr), true) = (&live_addr, live) {
        let url = format!("ws://{addr}");
        let seconds = (settle + window).as_secs_f64() + 1.0;
        for stall in [false, true] {
            let mut command = std::process::Command::new(worker_exe()?);
            command.args([
                "live-client",
                "--url",
                &url,
                "--seconds",
                &seconds.to_string(),
            ]);
            if stall {
                command.arg("--stall");
            }
            match start_worker(command, "live client") {
                Ok(c) => clients.push(c),
                Err(e) => return Err(fail(&mut child, format!("{e:#}"))),
            }
        }
    }
    std::thread::sleep(settle);
    let snapshot = || {
        let mut v = children_of(launcher);
        v.extend(proc_sample(launcher));
        v
    };
    let a = snapshot();
    let (busy_a, total_a) = machine_ticks();
    let t_a = std::time::Instant::now();
    std::thread::sleep(window);
    let b = snapshot();
    let (busy_b, total_b) = machine_ticks();
    let window_s = t_a.elapsed().as_secs_f64();
    // The reading client ends by itself just after the window and prints its count.
    let mut live_messages = None;
    for (i, (mut c, mut lines)) in clients.into_iter().enumerate() {
        if i == 0 {
            live_messages = lines
                .next()
                .and_then(|l| l.ok())
                .and_then(|l| l.trim().parse().ok());
        }
        let _ = c.kill();
        let _ = c.wait();
    }
    let web_points = match page.map(|p| p.join()) {
        Some(Ok(Ok(n))) => Some(n),
        Some(Ok(Err(e))) => return Err(fail(&mut child, format!("the page client: {e:#}"))),
        Some(Err(_)) => return Err(fail(&mut child, "the page client panicked".into())),
        None => None,
    };
    // The launcher stops the graph as on Ctrl-C.
    althold_runtime::sys::signal_or_log(launcher, Signal::INT, "althold up");
    let status = child.wait()?;
    if b.len() < expected {
        bail!(
            "only {} of {expected} graph processes were alive at the end of the window; log: {}",
            b.len() - 1,
            dir.join("up.log").display()
        );
    }
    let tps = ticks_per_second();
    let mut roles: std::collections::BTreeMap<String, (usize, f64, Vec<f64>)> =
        std::collections::BTreeMap::new();
    let mut total_cpu = 0.0;
    for p in &b {
        let Some(before) = a.iter().find(|q| q.pid == p.pid) else {
            continue;
        };
        let cpu_s = p.cpu_ticks.saturating_sub(before.cpu_ticks) as f64 / tps;
        total_cpu += cpu_s;
        let e = roles.entry(p.role.clone()).or_default();
        e.0 += 1;
        e.1 += cpu_s;
        e.2.push(p.rss_kb as f64 / 1024.0);
    }
    let roles = roles
        .into_iter()
        .map(|(role, (n, cpu, rss))| RoleFigures {
            role,
            processes: n,
            cpu_pct_of_core: cpu / window_s * 100.0,
            rss_mb_mean: rss.iter().sum::<f64>() / rss.len().max(1) as f64,
            rss_mb_max: rss.iter().copied().fold(0.0, f64::max),
        })
        .collect();
    let mut stats = Vec::new();
    for i in 0..drones {
        let path = run_dir.join(althold::launcher::loop_stats_file(
            config.graph.drone_id + i,
        ));
        let text = althold_config::files::read_to_string(&path, althold_config::files::OUTPUT)
            .with_context(|| {
                format!(
                    "no loop statistics from drone {i} ({}); launcher ended with {status}",
                    path.display()
                )
            })?;
        let s: LoopStats = serde_json::from_str(&text)
            .with_context(|| format!("bad loop statistics in {}", path.display()))?;
        stats.push(s);
    }
    let rt = |f: fn(&LoopStats) -> f64| stats.iter().map(f).collect::<Vec<f64>>();
    let worst = |v: Vec<f64>| v.into_iter().fold(0.0, f64::max);
    let run = ScaleRun {
        drones,
        processes: b.len(),
        window_s,
        graph_cpu_pct_of_machine: total_cpu / window_s / cores() * 100.0,
        graph_cpu_pct_of_core: total_cpu / window_s * 100.0,
        machine_busy_pct: (busy_b - busy_a) as f64 / (total_b - total_a).max(1) as f64 * 100.0,
        roles,
        samples: stats.iter().map(|s| s.samples).sum(),
        loop_p50_us_median: median(rt(|s| s.round_trip.p50_us)),
        loop_p99_us_median: median(rt(|s| s.round_trip.p99_us)),
        loop_p99_us_worst: worst(rt(|s| s.round_trip.p99_us)),
        loop_p999_us_worst: worst(rt(|s| s.round_trip.p999_us)),
        loop_min_us: rt(|s| s.round_trip.min_us)
            .into_iter()
            .fold(f64::INFINITY, f64::min),
        loop_max_us: worst(rt(|s| s.round_trip.max_us)),
        late_ticks: stats.iter().map(|s| s.late_ticks).sum(),
        late_commands: stats.iter().map(|s| s.late_commands).sum(),
        live_messages,
        web_points,
        recording_format: format_label(&althold_config::config::RecorderConfig {
            compression: config.recorder.compression_for(false),
            ..config.recorder.clone()
        }),
        recording_mb_per_hour: recording_mb_per_hour(&run_dir)?,
        live_dropped_for_slow_clients: live_addr.as_ref().filter(|_| live).and_then(|_| {
            let log = std::fs::read_to_string(dir.join("up.log")).ok()?;
            let (_, rest) = log.rsplit_once("dropped_for_slow_clients=")?;
            rest.split(|c: char| !c.is_ascii_digit())
                .next()?
                .parse()
                .ok()
        }),
    };
    let _ = std::fs::remove_dir_all(&dir);
    Ok(run)
}

/// The recording segments in `run_dir`: their bytes per hour of the graph time their messages
/// span (from each file's summary statistics; a file without one, from a killed recorder, is
/// left out).
fn recording_mb_per_hour(run_dir: &std::path::Path) -> Result<f64> {
    let (mut bytes, mut first, mut last) = (0u64, u64::MAX, 0u64);
    for entry in std::fs::read_dir(run_dir)? {
        let path = entry?.path();
        if path.extension().is_none_or(|e| e != "mcap") {
            continue;
        }
        let file = std::fs::read(&path)?;
        let Ok(Some(summary)) = mcap::Summary::read(&file) else {
            continue;
        };
        let Some(stats) = summary.stats else { continue };
        bytes += file.len() as u64;
        first = first.min(stats.message_start_time);
        last = last.max(stats.message_end_time);
    }
    if bytes == 0 || last <= first {
        bail!("no finished recording in {}", run_dir.display());
    }
    Ok(bytes as f64 / 1e6 / ((last - first) as f64 / 1e9) * 3600.0)
}

/// `bench live`: one line per run.
pub fn render_live(runs: &[ScaleRun]) -> String {
    let row = |cells: [String; 10]| {
        let widths = [6, 6, 11, 11, 9, 10, 10, 6, 10, 8];
        let padded: Vec<String> = cells
            .iter()
            .zip(widths)
            .map(|(c, w)| format!("{c:>w$}"))
            .collect();
        padded.join(" ") + "\n"
    };
    let dash = || "-".to_string();
    let mut s = row([
        "drones",
        "viewer",
        "viewer CPU%",
        "viewer MiB",
        "loop p50",
        "p99 (med)",
        "p99 worst",
        "late",
        "received",
        "dropped",
    ]
    .map(String::from));
    for r in runs {
        let viewer = r.roles.iter().find(|f| f.role == "viewer");
        s += &row([
            r.drones.to_string(),
            if r.live_messages.is_some() {
                "on"
            } else {
                "off"
            }
            .into(),
            viewer.map_or_else(dash, |v| format!("{:.1}", v.cpu_pct_of_core)),
            viewer.map_or_else(dash, |v| format!("{:.1}", v.rss_mb_max)),
            format!("{:.0}", r.loop_p50_us_median),
            format!("{:.0}", r.loop_p99_us_median),
            format!("{:.0}", r.loop_p99_us_worst),
            r.late_commands.to_string(),
            r.live_messages.map_or_else(dash, |n| n.to_string()),
            r.live_dropped_for_slow_clients
                .map_or_else(dash, |n| n.to_string()),
        ]);
    }
    s += "loop: µs from a measurement's publication to its command at the plant (clean link), \
          per drone; late: commands more than a period late; received: messages of the reading \
          client; dropped: messages the viewer dropped for the stalled client (subscribed to \
          every channel, never reading)\n";
    s
}

/// `bench web`: the loop with and without mission control and one open page.
pub fn render_web(runs: &[ScaleRun]) -> String {
    let dash = || "-".to_string();
    let mut s = format!(
        "{:>6} {:>5} {:>8} {:>8} {:>9} {:>10} {:>10} {:>6} {:>8} {:>8}\n",
        "drones",
        "web",
        "web CPU%",
        "web MiB",
        "loop p50",
        "p99 (med)",
        "p99 worst",
        "late",
        "samples",
        "page got"
    );
    for r in runs {
        let web = r.roles.iter().find(|f| f.role == "web");
        s += &format!(
            "{:>6} {:>5} {:>8} {:>8} {:>9.0} {:>10.0} {:>10.0} {:>6} {:>8} {:>8}\n",
            r.drones,
            if r.web_points.is_some() { "on" } else { "off" },
            web.map_or_else(dash, |v| format!("{:.1}", v.cpu_pct_of_core)),
            web.map_or_else(dash, |v| format!("{:.1}", v.rss_mb_max)),
            r.loop_p50_us_median,
            r.loop_p99_us_median,
            r.loop_p99_us_worst,
            r.late_commands,
            r.samples,
            r.web_points.map_or_else(dash, |n| n.to_string()),
        );
    }
    s += "loop: µs from a measurement's publication to its command at the plant (clean link), \
          per drone; late: commands more than a period late; samples: the drones' samples in \
          the loop statistics; page got: the points (one per command, drone 0) the page polled, \
          settling included\n";
    s
}

pub fn render_scale(runs: &[ScaleRun]) -> String {
    let mut s = format!(
        "{:>6} {:>6} {:>9} {:>9} {:>9} {:>10} {:>10} {:>10} {:>10} {:>6} {:>6}\n",
        "drones",
        "procs",
        "CPU %all",
        "CPU %core",
        "machine%",
        "loop p50",
        "p99 (med)",
        "p99 worst",
        "max",
        "late",
        "missed"
    );
    for r in runs {
        s += &format!(
            "{:>6} {:>6} {:>9.1} {:>9.1} {:>9.1} {:>8.0}us {:>8.0}us {:>8.0}us {:>8.0}us {:>6} {:>6}\n",
            r.drones,
            r.processes,
            r.graph_cpu_pct_of_machine,
            r.graph_cpu_pct_of_core,
            r.machine_busy_pct,
            r.loop_p50_us_median,
            r.loop_p99_us_median,
            r.loop_p99_us_worst,
            r.loop_max_us,
            r.late_ticks,
            r.late_commands
        );
    }
    for r in runs {
        s += &format!(
            "recording ({}), {} drone(s): {:.1} MB per hour of flight\n",
            r.recording_format, r.drones, r.recording_mb_per_hour
        );
    }
    s += "per role (last run): ";
    if let Some(r) = runs.last() {
        for f in &r.roles {
            s += &format!(
                "{} ×{}: {:.1} % of a core, RSS {:.1} MB mean / {:.1} MB max; ",
                f.role, f.processes, f.cpu_pct_of_core, f.rss_mb_mean, f.rss_mb_max
            );
        }
    }
    s.push('\n');
    s
}

/// One run of `bench realtime`: the loop under CPU hogs, with or without `[realtime]`.
#[derive(Debug, Serialize, Clone)]
pub struct RealtimeRun {
    pub realtime: bool,
    pub priority: u32,
    pub hogs: u32,
    pub duration_s: f64,
    pub samples: u64,
    /// Periods longer than 1.5 Ts between consecutive plant samples (the report's "late
    /// periods"): a tick the plant could not take in time.
    pub missed_periods: u64,
    /// Ticks taken more than half a period late (the plant's own count).
    pub late_ticks: u64,
    pub period_jitter_p99_us: f64,
    pub period_jitter_max_us: f64,
    /// The loop's round trip (measurement published → its command at the plant) minus the
    /// link's delays (130 + 195 ms): the graph's own share.
    pub loop_p50_us: f64,
    pub loop_p99_us: f64,
    pub loop_max_us: f64,
    /// `althold replay` of the run: samples that differ from its lockstep twin, and how many of
    /// them no recorded cause explains.
    pub replay_differences: usize,
    pub replay_unexplained: usize,
}

/// A CPU-bound process for `bench realtime`: spins until killed.
pub fn hog() -> ! {
    println!("ready");
    let mut x: u64 = 1;
    loop {
        x = std::hint::black_box(x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1));
    }
}

/// `bench realtime`: the loop (the paper's link: 130 ms down, 195 ms up) with `hogs` CPU-bound
/// processes on the machine, without and with real-time scheduling (SCHED_FIFO at `priority`,
/// memory locked), in interleaved pairs so both see the same machine; each run is replayed
/// against its lockstep twin (`althold replay`).
pub fn realtime(
    duration: Duration,
    rounds: u32,
    hogs: u32,
    priority: u32,
    name: &str,
) -> Result<Vec<RealtimeRun>> {
    use anyhow::Context;
    let rt = althold_config::config::RealtimeConfig {
        priority,
        lock_memory: true,
        ..Default::default()
    };
    althold_runtime::rt::check(&rt).context(
        "bench realtime compares with real-time scheduling, which is not permitted here",
    )?;
    let dir = std::env::temp_dir().join(format!("althold-bench-rt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut runs = Vec::new();
    for round in 1..=rounds {
        for realtime in [false, true] {
            eprintln!(
                "bench realtime: round {round}/{rounds}, {}, {hogs} CPU hog(s), {:.0} s ...",
                if realtime {
                    format!("SCHED_FIFO {priority} + mlockall")
                } else {
                    "normal scheduling".to_string()
                },
                duration.as_secs_f64()
            );
            let mut config = GraphConfig::default();
            config.graph.name = format!("{name}-{round}-{}", u8::from(realtime));
            config.link.uplink = "delay 195ms".into();
            config.link.downlink = "delay 130ms".into();
            if realtime {
                config.realtime = rt.clone();
            }
            let mut hog_procs = Vec::new();
            for _ in 0..hogs {
                let mut c = std::process::Command::new(worker_exe()?);
                c.arg("hog");
                hog_procs.push(start_worker(c, "a CPU hog")?.0);
            }
            let run_dir = dir.join(format!("{round}-{realtime}"));
            let result = up(&UpOptions {
                config: config.clone(),
                lockstep: false,
                steps: None,
                duration: Some(duration),
                record_dir: run_dir.clone(),
                drones: 1,
                scratch: true,
                with: Vec::new(),
            });
            for mut h in hog_procs {
                let _ = h.kill();
                let _ = h.wait();
            }
            if result? != 0 {
                bail!("the run failed (its log is above)");
            }
            let stats = loop_stats(&run_dir, config.graph.drone_id)?;
            let rec = althold_recorder::mcap_io::read(&run_dir)?;
            let meas: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
            let jitter = althold_analysis::report::jitter(&meas, config.model.ts_ns())
                .context("no plant periods recorded")?;
            let twin = althold_studies::replay::closed_loop(&rec)?;
            let link_us = 325_000.0;
            runs.push(RealtimeRun {
                realtime,
                priority: if realtime { priority } else { 0 },
                hogs,
                duration_s: duration.as_secs_f64(),
                samples: stats.samples,
                missed_periods: jitter.missed,
                late_ticks: stats.late_ticks,
                period_jitter_p99_us: jitter.p99_abs_us,
                period_jitter_max_us: jitter.max_abs_us,
                loop_p50_us: stats.round_trip.p50_us - link_us,
                loop_p99_us: stats.round_trip.p99_us - link_us,
                loop_max_us: stats.round_trip.max_us - link_us,
                replay_differences: twin.differences.len(),
                replay_unexplained: twin.unexplained,
            });
            let _ = std::fs::remove_dir_all(&run_dir);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(runs)
}

/// `bench realtime`: one line per run.
pub fn render_realtime(runs: &[RealtimeRun]) -> String {
    let mut s = format!(
        "{:<22} {:>5} {:>8} {:>7} {:>6} {:>11} {:>11} {:>10} {:>10} {:>10} {:>8}\n",
        "scheduling",
        "hogs",
        "samples",
        "missed",
        "late",
        "jitter p99",
        "jitter max",
        "loop p50",
        "loop p99",
        "loop max",
        "replay"
    );
    for r in runs {
        let sched = if r.realtime {
            format!("SCHED_FIFO {} + mlock", r.priority)
        } else {
            "normal".to_string()
        };
        s += &format!(
            "{sched:<22} {:>5} {:>8} {:>7} {:>6} {:>9.0}us {:>9.0}us {:>8.0}us {:>8.0}us {:>8.0}us {:>4}/{:<3}\n",
            r.hogs,
            r.samples,
            r.missed_periods,
            r.late_ticks,
            r.period_jitter_p99_us,
            r.period_jitter_max_us,
            r.loop_p50_us,
            r.loop_p99_us,
            r.loop_max_us,
            r.replay_differences,
            r.replay_unexplained
        );
    }
    s += "missed: periods > 1.5 Ts between plant samples; late: ticks > Ts/2 late; loop: measurement published -> its command at \
          the plant, minus the link's 325 ms; replay: samples differing from the lockstep twin (late \
          commands) / of them unexplained\n";
    s
}

/// Controller cost measured in this binary (the criterion benches in `controller` are the
/// reference; these are the same calls, timed with a plain loop so `bench` can show them).
#[derive(Debug, Serialize, Clone)]
pub struct ControllerCost {
    pub gmvss_step_ns: f64,
    pub gmvss_design_ms_min: f64,
    pub gmvss_design_ms_median: f64,
    /// The baseline: a P step.
    pub p_step_ns: f64,
    pub gmvss_step_vs_p: f64,
    /// The self-tuning GMVSS's estimator: one recursive IV update, and against a GMVSS step
    /// (it runs on every sample beside the law).
    pub rls_update_ns: f64,
    pub rls_update_vs_gmvss_step: f64,
    /// What runs on every sample by default: the bank of `controller.adaptive.delay_search` + 1
    /// estimators, one update each, and against a GMVSS step.
    pub bank_update_ns: f64,
    pub bank_update_vs_gmvss_step: f64,
    /// One adaptive redesign off the loop: the design and the closed-loop check it must pass.
    pub redesign_ms_median: f64,
}

pub fn controller_cost(quick: bool) -> Result<ControllerCost> {
    use althold_controller::gmvss::{Gmvss, Tuning, design};
    use althold_controller::p::P;
    use althold_controller::{Controller, Model};
    use std::hint::black_box;
    let model = Model::paper();
    let mut designs = Vec::new();
    let mut d = None;
    for _ in 0..if quick { 5 } else { 30 } {
        let t = std::time::Instant::now();
        let out = design(black_box(&model), black_box(Tuning::default()))
            .context("GMVSS design failed")?;
        designs.push(t.elapsed().as_secs_f64() * 1e3);
        d = Some(out);
    }
    let d = d.ok_or_else(|| anyhow::anyhow!("no design"))?;
    let n: u64 = if quick { 200_000 } else { 2_000_000 };
    let mut g = Gmvss::new(d, 0.0, 0.0);
    let t = std::time::Instant::now();
    for k in 0..n {
        black_box(g.step_law(black_box(1.0 + (k % 7) as f64 * 1e-3), black_box(1.0)));
    }
    let gmvss_step_ns = t.elapsed().as_secs_f64() * 1e9 / n as f64;
    let mut p = P::new(1.0, 0.0);
    let t = std::time::Instant::now();
    for k in 0..n {
        black_box(p.step(black_box(k), black_box(0.98), black_box(1.0)));
    }
    let p_step_ns = t.elapsed().as_secs_f64() * 1e9 / n as f64;
    let theta = [[0.9995, 0.0119, 0.0370], [-0.0080, 0.1823, 0.5699]];
    let rls_cfg = althold_controller::rls::RlsConfig {
        d: 6,
        forgetting: 0.999,
        p0: 10.0,
        trace_max: 30.0,
    };
    let mut rls = althold_controller::rls::Rls::new(rls_cfg, theta);
    let sample = |k: u64| {
        let wiggle = (k % 13) as f64 * 1e-3;
        (
            black_box(k),
            black_box(1.0 + wiggle),
            black_box(wiggle),
            black_box(0.1 - wiggle),
        )
    };
    let t = std::time::Instant::now();
    for k in 0..n {
        let (k, y, vz, u) = sample(k);
        black_box(rls.update(k, y, vz, u));
    }
    let rls_update_ns = t.elapsed().as_secs_f64() * 1e9 / n as f64;
    let search = althold_config::config::AdaptiveConfig::default().delay_search as usize;
    let mut bank = althold_controller::rls::DelayBank::new(rls_cfg, search, theta);
    let t = std::time::Instant::now();
    for k in 0..n {
        let (k, y, vz, u) = sample(k);
        black_box(bank.update(k, y, vz, u));
    }
    let bank_update_ns = t.elapsed().as_secs_f64() * 1e9 / n as f64;
    let cfg = althold_config::config::GraphConfig::default();
    let mut redesigns = Vec::new();
    for _ in 0..if quick { 2 } else { 5 } {
        let t = std::time::Instant::now();
        design(black_box(&model), Tuning::default()).context("GMVSS design failed")?;
        althold_studies::sim::tuning_check(black_box(&cfg))?;
        redesigns.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let min = designs.iter().copied().fold(f64::INFINITY, f64::min);
    Ok(ControllerCost {
        gmvss_step_ns,
        gmvss_design_ms_min: min,
        gmvss_design_ms_median: median(designs),
        p_step_ns,
        gmvss_step_vs_p: gmvss_step_ns / p_step_ns.max(1e-3),
        rls_update_ns,
        rls_update_vs_gmvss_step: rls_update_ns / gmvss_step_ns.max(1e-3),
        bank_update_ns,
        bank_update_vs_gmvss_step: bank_update_ns / gmvss_step_ns.max(1e-3),
        redesign_ms_median: median(redesigns),
    })
}

/// `bench controller` (and part 4 of `bench`).
pub fn render_controller(c: &ControllerCost) -> String {
    format!(
        "controller cost: GMVSS step {:.1} ns ({:.1}x a P step, {:.1} ns); GMVSS design (Ny = 25) {:.3} ms min, {:.3} ms median; \
         self-tuning: estimator update {:.1} ns ({:.2}x a GMVSS step), the default bank of delays {:.1} ns ({:.2}x), \
         redesign with its closed-loop check {:.1} ms median\n",
        c.gmvss_step_ns,
        c.gmvss_step_vs_p,
        c.p_step_ns,
        c.gmvss_design_ms_min,
        c.gmvss_design_ms_median,
        c.rls_update_ns,
        c.rls_update_vs_gmvss_step,
        c.bank_update_ns,
        c.bank_update_vs_gmvss_step,
        c.redesign_ms_median
    )
}

/// The graph's own overhead in real time: the loop round trip of one drone with an unimpaired
/// link, against the sum of the four single hops it takes (plant → link → controller → link →
/// plant), each the event-driven hop of `bench hop` in the same run.
#[derive(Debug, Serialize, Clone)]
pub struct LoopOverhead {
    pub samples: u64,
    pub min_us: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub four_hops_p50_us: f64,
    pub four_hops_p99_us: f64,
    /// Loop p50 / (4 × hop p50): what the graph adds beyond the hops themselves.
    pub p50_vs_hops: f64,
    pub p99_vs_hops: f64,
    /// p99 in % of the 65 ms period.
    pub p99_pct_of_period: f64,
}

/// Everything `althold bench` measures, in one run.
#[derive(Debug, Serialize)]
pub struct Summary {
    pub machine: String,
    pub quick: bool,
    pub hop: Vec<Latency>,
    pub loop_overhead: LoopOverhead,
    pub lockstep: LockstepBench,
    /// Lockstep steps/s that the event-driven hop latency allows: one tick is five hops in a
    /// row (measurement to link and controller, command back through the link, the step done).
    pub lockstep_hop_bound_steps_per_s: f64,
    /// The graph's steps/s over that bound (above 1: faster than five idle-machine wake-ups).
    pub lockstep_vs_hop_bound: f64,
    pub controller: ControllerCost,
    pub scale: Vec<ScaleRun>,
    /// External controllers in the loop (the examples that are built / given).
    pub external: ExternalBench,
}

fn machine() -> String {
    let (model, mem_gib) = althold::procfs::cpu_and_memory();
    format!("{} × {model}, {mem_gib:.0} GiB", cores() as u32)
}

/// `althold bench`: every figure, each against its baseline, in one run.
pub fn all(quick: bool, name: &str, python: Option<&str>) -> Result<Summary> {
    let step = |what: &str| eprintln!("bench: {what} ...");
    step("hop latency (iceoryx2 event, polling; UDP loopback)");
    let hop = hop(
        &format!("{name}-hop"),
        if quick { 3_000 } else { 20_000 },
        2_000.0,
    )?;
    step("controller cost");
    let controller = controller_cost(quick)?;
    step("lockstep throughput");
    let lockstep = lockstep(if quick { 3_000 } else { 20_000 }, &format!("{name}-ls"))?;
    let counts: &[u32] = if quick { &[1, 10] } else { &[1, 10, 100] };
    let window = Duration::from_secs(if quick { 6 } else { 20 });
    let mut scale = Vec::new();
    for &n in counts {
        step(&format!(
            "scale: {n} drone(s) in real time, {} s window",
            window.as_secs()
        ));
        scale.push(scale_run(n, window, &format!("{name}-scale-{n}"))?);
    }
    step("external controllers");
    let external = external(
        &default_nodes(python),
        if quick { 3_000 } else { 10_000 },
        Duration::from_secs(if quick { 8 } else { 20 }),
        &format!("{name}-ext"),
    )?;
    let event = &hop[0];
    let one = &scale[0];
    let (hops_p50, hops_p99) = (4.0 * event.p50_us, 4.0 * event.p99_us);
    let loop_overhead = LoopOverhead {
        samples: one.samples,
        min_us: one.loop_min_us,
        p50_us: one.loop_p50_us_median,
        p99_us: one.loop_p99_us_median,
        p999_us: one.loop_p999_us_worst,
        max_us: one.loop_max_us,
        four_hops_p50_us: hops_p50,
        four_hops_p99_us: hops_p99,
        p50_vs_hops: one.loop_p50_us_median / hops_p50.max(1e-9),
        p99_vs_hops: one.loop_p99_us_median / hops_p99.max(1e-9),
        p99_pct_of_period: one.loop_p99_us_median / 65_000.0 * 100.0,
    };
    let bound = 1e6 / (5.0 * event.p50_us.max(1e-9));
    Ok(Summary {
        machine: machine(),
        quick,
        lockstep_hop_bound_steps_per_s: bound,
        lockstep_vs_hop_bound: lockstep.graph_steps_per_s / bound.max(1e-9),
        hop,
        loop_overhead,
        lockstep,
        controller,
        scale,
        external,
    })
}

pub fn render_all(s: &Summary) -> String {
    let mut out = format!(
        "althold bench on {}{}\n\n",
        s.machine,
        if s.quick { " (--quick)" } else { "" }
    );
    out += "1. one-way hop latency, 64-byte sample, process to process (baseline: UDP loopback)\n";
    out += &render_hop(&s.hop);
    let l = &s.loop_overhead;
    out += &format!(
        "\n2. loop overhead in real time, plant -> link -> controller -> link -> plant ({} samples)\n   \
         min {:.0} us, p50 {:.0} us, p99 {:.0} us ({:.2} % of the period), p99.9 {:.0} us, max {:.0} us\n   \
         baseline, the sum of four event-driven hops: p50 {:.0} us, p99 {:.0} us -> loop / hops: p50 {:.2}x, p99 {:.2}x\n",
        l.samples,
        l.min_us,
        l.p50_us,
        l.p99_us,
        l.p99_pct_of_period,
        l.p999_us,
        l.max_us,
        l.four_hops_p50_us,
        l.four_hops_p99_us,
        l.p50_vs_hops,
        l.p99_vs_hops
    );
    let b = &s.lockstep;
    out += &format!(
        "\n3. lockstep, {} steps: the graph {:.0} steps/s = {:.0}x real time ({:.1} steps/s) = {:.2}x the polling ring ({:.0} laps/s); the same models in one process {:.0} steps/s ({:.1}x the graph); \
         five event hops at their p50 allow {:.0} steps/s (the graph runs at {:.1}x that)\n",
        b.steps,
        b.graph_steps_per_s,
        b.graph_vs_real_time,
        b.real_time_steps_per_s,
        b.graph_vs_ring,
        b.ring_laps_per_s,
        b.in_process_steps_per_s,
        b.in_process_vs_graph,
        s.lockstep_hop_bound_steps_per_s,
        s.lockstep_vs_hop_bound
    );
    let c = &s.controller;
    out += "\n4. ";
    out += &render_controller(c);
    out += "\n5. scale: althold up --drones N in real time\n";
    out += &render_scale(&s.scale);
    out += "\n6. ";
    out += &render_external(&s.external);
    out
}

/// How a `bench tunnel` run's loop reaches the drone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LoopPath {
    /// The simulated plant, every process on one host.
    OneHost,
    /// The simulated plant on the drone part, the rest on the ground part, over the tunnel.
    Split,
    /// The gateway to `emulate-drone` over UDP on loopback (the real drone's path).
    Gateway,
}

impl LoopPath {
    fn label(self) -> &'static str {
        match self {
            LoopPath::OneHost => "one host",
            LoopPath::Split => "split",
            LoopPath::Gateway => "gateway",
        }
    }
}

/// One run of `bench tunnel`: the loop's round trip minus the link's delays (325 ms), as the
/// plant measures it (from publishing y(k) to the command answering it) or, on the gateway
/// path, the gateway (from the navdata datagram's arrival to the PCMD datagram it sends; the
/// two UDP hops to and from the drone come on top: the hop below measures one).
#[derive(Debug, Clone, serde::Serialize)]
pub struct TunnelRun {
    pub path: LoopPath,
    pub round: u32,
    pub commands: u64,
    pub loop_p50_us: f64,
    pub loop_p99_us: f64,
    pub loop_max_us: f64,
    /// Samples whose command drove the plant other than 6 samples later (the gateway's drone
    /// answers in its own time: not counted there).
    pub loop_delay_not_6: Option<usize>,
}

/// `bench tunnel`: the whole report (runs, and the hop of the same run).
#[derive(Debug, Clone, serde::Serialize)]
pub struct TunnelBench {
    pub runs: Vec<TunnelRun>,
    pub hop: Vec<Latency>,
}

/// The loop statistics the plant (or gateway) of drone `id` wrote into run directory `run`.
fn loop_stats(run: &std::path::Path, id: u32) -> Result<althold_runtime::stats::LoopStats> {
    use anyhow::Context;
    let path = run.join(althold::launcher::loop_stats_file(id));
    let text = althold_config::files::read_to_string(&path, althold_config::files::OUTPUT)?;
    serde_json::from_str(&text)
        .with_context(|| format!("bad loop statistics in {}", path.display()))
}

/// Runs `althold ARGS` as a child; its output goes to `log`.
fn althold_child(args: &[String], log: &std::path::Path) -> Result<std::process::Child> {
    use anyhow::Context;
    let out =
        std::fs::File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    std::process::Command::new(althold::launcher::althold_exe()?)
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out)
        .spawn()
        .with_context(|| format!("cannot start althold {}", args.join(" ")))
}

/// Runs `althold up ARGS` as a child; its output goes to `log`.
fn up_child(args: &[String], log: &std::path::Path) -> Result<std::process::Child> {
    let mut all = vec!["up".to_string()];
    all.extend_from_slice(args);
    althold_child(&all, log)
}

fn wait_ok(mut child: std::process::Child, what: &str, log: &std::path::Path) -> Result<()> {
    let status = child.wait()?;
    if !status.success() {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        bail!("the {what} run failed ({status}):\n{text}");
    }
    Ok(())
}

/// Kills a child on drop (the emulator, whatever the run's outcome).
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The gateway path: `emulate-drone` on free loopback ports, `up --drone 127.0.0.1` for
/// `duration` once it is flying (`drone takeoff` as soon as the graph is connected).
fn gateway_run(common: Vec<String>, dir: &std::path::Path, tag: &str, graph: &str) -> Result<()> {
    use anyhow::Context;
    let (at, nav, video) = althold_drone_gateway::emulator::free_local_ports()?;
    let emulator = KillOnDrop(althold_child(
        &[
            "emulate-drone".into(),
            "--bind".into(),
            "127.0.0.1".into(),
            "--at-port".into(),
            at.to_string(),
            "--navdata-port".into(),
            nav.to_string(),
            "--video-port".into(),
            video.to_string(),
        ],
        &dir.join(format!("{tag}-emulator.log")),
    )?);
    let start = std::time::Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", video)).is_err() {
        if start.elapsed() > Duration::from_secs(10) {
            bail!("the emulator did not start");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut args = common;
    args.extend([
        "--drone".into(),
        "127.0.0.1".into(),
        "--at-port".into(),
        at.to_string(),
        "--navdata-port".into(),
        nav.to_string(),
    ]);
    let log = dir.join(format!("{tag}-gateway.log"));
    let up = up_child(&args, &log)?;
    let start = std::time::Instant::now();
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("graph connected")
    {
        if start.elapsed() > Duration::from_secs(60) {
            bail!(
                "the gateway graph did not connect:\n{}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let takeoff = std::process::Command::new(althold::launcher::althold_exe()?)
        .args(["drone", "takeoff", "--name", graph])
        .output()
        .context("cannot run althold drone takeoff")?;
    if !takeoff.status.success() {
        bail!(
            "drone takeoff failed: {}",
            String::from_utf8_lossy(&takeoff.stderr)
        );
    }
    wait_ok(up, "gateway", &log)?;
    drop(emulator);
    Ok(())
}

/// `bench tunnel`: interleaved real-time runs of each [`LoopPath`], each `duration`; then
/// `bench hop`'s one-way latencies in the same run.
pub fn tunnel(duration: Duration, rounds: u32, name: &str) -> Result<TunnelBench> {
    let dir = std::env::temp_dir().join(format!("althold-bench-tunnel-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let secs = |d: Duration| format!("{}s", d.as_secs());
    let mut runs = Vec::new();
    for round in 1..=rounds {
        for (i, path) in [LoopPath::OneHost, LoopPath::Split, LoopPath::Gateway]
            .into_iter()
            .enumerate()
        {
            eprintln!(
                "bench tunnel: round {round}/{rounds}, {}, {} s ...",
                match path {
                    LoopPath::OneHost => "one host",
                    LoopPath::Split => "split over the tunnel",
                    LoopPath::Gateway => "the gateway to the emulator over UDP",
                },
                duration.as_secs()
            );
            let run = dir.join(format!("{round}-{i}"));
            let (drone_dir, graph) = (run.join("drone"), format!("{name}-{round}-{i}"));
            let common = |graph: &str, d: Duration, record: &std::path::Path| -> Vec<String> {
                vec![
                    "--name".into(),
                    graph.into(),
                    "--duration".into(),
                    secs(d),
                    "--record".into(),
                    record.display().to_string(),
                ]
            };
            match path {
                LoopPath::Split => {
                    let port = std::net::TcpListener::bind("127.0.0.1:0")?
                        .local_addr()?
                        .port();
                    let endpoint = format!("tcp/127.0.0.1:{port}");
                    let mut g = common(&format!("{graph}g"), duration, &run.join("ground"));
                    g.extend([
                        "--part".into(),
                        "ground".into(),
                        "--listen".into(),
                        endpoint.clone(),
                        "--namespace".into(),
                        graph.clone(),
                    ]);
                    let mut d = common(
                        &format!("{graph}d"),
                        duration + Duration::from_secs(2),
                        &drone_dir,
                    );
                    d.extend([
                        "--part".into(),
                        "drone".into(),
                        "--connect".into(),
                        endpoint,
                        "--namespace".into(),
                        graph.clone(),
                    ]);
                    let (gl, dl) = (
                        dir.join(format!("{round}-g.log")),
                        dir.join(format!("{round}-d.log")),
                    );
                    let ground = up_child(&g, &gl)?;
                    let drone = up_child(&d, &dl)?;
                    wait_ok(drone, "drone part", &dl)?;
                    wait_ok(ground, "ground part", &gl)?;
                }
                LoopPath::OneHost => {
                    let log = dir.join(format!("{round}-one.log"));
                    wait_ok(
                        up_child(&common(&graph, duration, &drone_dir), &log)?,
                        "one-host",
                        &log,
                    )?;
                }
                LoopPath::Gateway => gateway_run(
                    common(&graph, duration, &drone_dir),
                    &dir,
                    &round.to_string(),
                    &graph,
                )?,
            }
            let stats = loop_stats(&drone_dir, 0)?;
            let loop_delay_not_6 = if path == LoopPath::Gateway {
                None
            } else {
                let recorded = if path == LoopPath::Split {
                    run.join("ground")
                } else {
                    drone_dir.clone()
                };
                let rec = althold_recorder::mcap_io::read(&recorded)?;
                Some(
                    rec.drone_measurements
                        .iter()
                        .filter(|(_, m)| {
                            m.applied_cmd_seq != u64::MAX && m.seq != m.applied_cmd_seq + 6
                        })
                        .count(),
                )
            };
            let link_us = 325_000.0;
            runs.push(TunnelRun {
                path,
                round,
                commands: stats.commands,
                loop_p50_us: stats.round_trip.p50_us - link_us,
                loop_p99_us: stats.round_trip.p99_us - link_us,
                loop_max_us: stats.round_trip.max_us - link_us,
                loop_delay_not_6,
            });
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!("bench tunnel: the one-way hop over iceoryx2 and UDP ...");
    let hop = hop(&format!("{name}-hop"), 20_000, 2000.0)?;
    Ok(TunnelBench { runs, hop })
}

/// `bench tunnel`: one line per run, then the hop.
pub fn render_tunnel(b: &TunnelBench) -> String {
    let mut s = format!(
        "{:<10} {:>5} {:>8} {:>16} {:>16} {:>16} {:>12}\n",
        "loop",
        "round",
        "commands",
        "overhead p50 us",
        "overhead p99 us",
        "overhead max us",
        "delay != 6"
    );
    for r in &b.runs {
        s += &format!(
            "{:<10} {:>5} {:>8} {:>16.0} {:>16.0} {:>16.0} {:>12}\n",
            r.path.label(),
            r.round,
            r.commands,
            r.loop_p50_us,
            r.loop_p99_us,
            r.loop_max_us,
            r.loop_delay_not_6
                .map_or_else(|| "-".to_string(), |n| n.to_string())
        );
    }
    s += "(overhead: the plant's round trip from y(k) to the command answering it, minus the link's 325 ms; \
          gateway: from the navdata datagram's arrival to the PCMD datagram sent, the two UDP hops not included)\n";
    s += &render_hop(&b.hop);
    s
}
