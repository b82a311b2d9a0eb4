//! The recorder process: subscribes to every service of drone `<id>` and writes every sample to MCAP.
//!
//! Order and determinism: samples arrive on several services in an order that depends on scheduling,
//! so the recorder buffers them and writes in (log_time, channel) order. In lockstep it writes a tick
//! only once the plant's next measurement has arrived: by then everything of the earlier ticks is in
//! the queues (each process sends before the next tick can start). Nothing in a lockstep file depends
//! on the wall clock: no periodic flushes, and the heartbeat channel (pids, wall time) is not
//! written; same seed and config give the same bytes.
//! Loss: publishers block in lockstep rather than drop, and in real time the subscriber buffer holds
//! minutes of samples. Samples still queued when a publisher exits are drained before the file closes.

use crate::mcap_io::{self, Kind, channels};
use althold_services::names;
use althold_services::ports::{self, Rx};
use althold_services::runtime::{HEARTBEAT_PERIOD, Heartbeat, NodeArgs, event_loop, ws_err};
use althold_services::sample::{
    Command, ControlEvent, LinkEvent, Measurement, Reference, Role, Stamp, Status, StepDone,
    SupervisionEvent, state,
};
use anyhow::{Context, Result, anyhow};
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;

struct Pending {
    log_time: u64,
    publish_time: u64,
    channel: usize,
    data: Vec<u8>,
}

struct Subscriptions {
    drone_meas: Rx<Measurement>,
    gnc_meas: Rx<Measurement>,
    gnc_cmd: Rx<Command>,
    drone_cmd: Rx<Command>,
    reference: Rx<Reference>,
    event: Rx<ControlEvent>,
    link_event: Rx<LinkEvent>,
    supervision: Rx<SupervisionEvent>,
    step: Rx<StepDone>,
    status: Rx<Status>,
}

struct Recorder {
    writer: mcap::Writer<BufWriter<File>>,
    channel_ids: Vec<u16>,
    topics: Vec<String>,
    sequence: Vec<u32>,
    written: Vec<u64>,
    pending: Vec<Pending>,
    lockstep: bool,
    /// Lockstep: graph time of the newest plant measurement seen.
    watermark: u64,
    plant_finished: bool,
    drone_id: u32,
}

impl Recorder {
    fn push(&mut self, channel: usize, stamp: &Stamp, publish_time: u64, data: Vec<u8>) {
        self.pending.push(Pending {
            log_time: stamp.sent_ns,
            publish_time,
            channel,
            data,
        });
    }

    /// Moves every queued sample into `pending`, channel by channel in the fixed order; the plant's
    /// measurements first, so the watermark never runs ahead of what the other queues hold.
    fn drain(&mut self, s: &Subscriptions) -> Result<()> {
        let mut batch: Vec<(usize, Stamp, u64, Vec<u8>)> = Vec::new();
        let mut newest = self.watermark;
        s.drone_meas.drain(|st, m| {
            newest = newest.max(st.sent_ns);
            batch.push((0, st, m.time_ns, mcap_io::encode(&st, &m)));
        })?;
        s.gnc_meas
            .drain(|st, m| batch.push((1, st, m.time_ns, mcap_io::encode(&st, &m))))?;
        s.gnc_cmd
            .drain(|st, c| batch.push((2, st, c.meas_time_ns, mcap_io::encode(&st, &c))))?;
        s.drone_cmd
            .drain(|st, c| batch.push((3, st, c.meas_time_ns, mcap_io::encode(&st, &c))))?;
        s.reference
            .drain(|st, r| batch.push((4, st, st.sent_ns, mcap_io::encode(&st, &r))))?;
        s.event
            .drain(|st, e| batch.push((5, st, st.sent_ns, mcap_io::encode(&st, &e))))?;
        s.link_event
            .drain(|st, e| batch.push((6, st, e.time_ns, mcap_io::encode(&st, &e))))?;
        s.supervision
            .drain(|st, e| batch.push((7, st, e.time_ns, mcap_io::encode(&st, &e))))?;
        s.step
            .drain(|st, d| batch.push((8, st, d.time_ns, mcap_io::encode(&st, &d))))?;
        let lockstep = self.lockstep;
        let drone_id = self.drone_id;
        let mut finished = false;
        s.status.drain(|st, status| {
            if status.role == Role::Plant as u32
                && status.drone_id == drone_id
                && status.state == state::FINISHED
            {
                finished = true;
            }
            if !lockstep {
                batch.push((9, st, status.wall_ns, mcap_io::encode(&st, &status)));
            }
        })?;
        for (channel, stamp, publish_time, data) in batch {
            self.push(channel, &stamp, publish_time, data);
        }
        self.watermark = newest;
        self.plant_finished |= finished;
        Ok(())
    }

    /// Writes pending samples in (log_time, channel) order: all of them, or in lockstep only the
    /// ticks before the watermark.
    fn write(&mut self, all: bool) -> Result<()> {
        self.pending.sort_by_key(|p| (p.log_time, p.channel));
        let cut = if all || !self.lockstep {
            self.pending.len()
        } else {
            self.pending
                .partition_point(|p| p.log_time < self.watermark)
        };
        for p in self.pending.drain(..cut) {
            let seq = self.sequence[p.channel];
            self.sequence[p.channel] = seq.wrapping_add(1);
            self.written[p.channel] += 1;
            self.writer
                .write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: self.channel_ids[p.channel],
                        sequence: seq,
                        log_time: p.log_time,
                        publish_time: p.publish_time,
                    },
                    &p.data,
                )
                .map_err(|e| anyhow!("cannot write to the recording: {e}"))?;
        }
        Ok(())
    }

    fn finish(mut self) -> Result<u64> {
        self.write(true)?;
        let mut meta = BTreeMap::new();
        let mut total = 0;
        for (topic, n) in self.topics.iter().zip(&self.written) {
            meta.insert(format!("written:{topic}"), n.to_string());
            total += n;
        }
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: "recorder".into(),
                metadata: meta,
            })
            .map_err(|e| anyhow!("cannot write the recorder summary: {e}"))?;
        self.writer
            .finish()
            .map_err(|e| anyhow!("cannot finish the recording: {e}"))?;
        Ok(total)
    }
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let path = args
        .output
        .as_ref()
        .ok_or_else(|| anyhow!("the recorder needs --output FILE.mcap"))?;
    // A restarted recorder continues into the next segment: recording.1.mcap, recording.2.mcap, …
    let path = &crate::mcap_io::next_segment(path);
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let options = mcap::WriteOptions::new()
        .compression(None)
        .profile("althold")
        .chunk_size(Some(64 * 1024));
    let mut writer = options
        .create(BufWriter::new(file))
        .map_err(|e| anyhow!("cannot start the MCAP file: {e}"))?;

    let mut meta = BTreeMap::new();
    meta.insert(
        "mode".into(),
        if args.lockstep {
            "lockstep"
        } else {
            "realtime"
        }
        .into(),
    );
    meta.insert("seed".into(), cfg.graph.seed.to_string());
    meta.insert("althold_version".into(), env!("CARGO_PKG_VERSION").into());
    meta.insert("iceoryx2_version".into(), "0.10.0".into());
    meta.insert("git_commit".into(), env!("ALTHOLD_GIT_COMMIT").into());
    meta.insert("drone_id".into(), id.to_string());
    meta.insert("ts_ns".into(), cfg.model.ts_ns().to_string());
    meta.insert(
        "loop_delay_samples".into(),
        cfg.link.loop_delay_samples(cfg.model.ts_ns()).to_string(),
    );
    if let Some(steps) = args.steps {
        meta.insert("steps".into(), steps.to_string());
    }
    meta.insert("config".into(), cfg.to_toml());
    writer
        .write_metadata(&mcap::records::Metadata {
            name: "althold".into(),
            metadata: meta,
        })
        .map_err(|e| anyhow!("cannot write metadata: {e}"))?;

    let layout = channels(id);
    let mut channel_ids = Vec::new();
    let mut schema_ids: BTreeMap<&str, u16> = BTreeMap::new();
    for (topic, kind) in &layout {
        let schema_id = match schema_ids.get(kind.schema_name()) {
            Some(s) => *s,
            None => {
                let s = writer
                    .add_schema(
                        kind.schema_name(),
                        "jsonschema",
                        kind.json_schema().as_bytes(),
                    )
                    .map_err(|e| anyhow!("cannot add schema: {e}"))?;
                schema_ids.insert(kind.schema_name(), s);
                s
            }
        };
        let ch = writer
            .add_channel(schema_id, topic, "json", &BTreeMap::new())
            .map_err(|e| anyhow!("cannot add channel {topic}: {e}"))?;
        channel_ids.push(ch);
    }
    debug_assert!(matches!(layout[7].1, Kind::Supervision) && matches!(layout[9].1, Kind::Status));

    let node = althold_services::node::create(&cfg.graph.name, Role::Recorder, id)?;
    let subs = Subscriptions {
        drone_meas: ports::open(&node, &names::drone_measurement(id))?.subscriber()?,
        gnc_meas: ports::open(&node, &names::gnc_measurement(id))?.subscriber()?,
        gnc_cmd: ports::open(&node, &names::gnc_command(id))?.subscriber()?,
        drone_cmd: ports::open(&node, &names::drone_command(id))?.subscriber()?,
        reference: ports::open(&node, &names::gnc_reference(id))?.subscriber()?,
        event: ports::open(&node, &names::gnc_event(id))?.subscriber()?,
        link_event: ports::open(&node, &names::link_event(id))?.subscriber()?,
        supervision: ports::open(&node, names::SUPERVISION)?.subscriber()?,
        step: ports::open(&node, &names::sim_step(id))?.subscriber()?,
        status: ports::open(&node, names::STATUS)?.subscriber()?,
    };
    let heartbeat = Heartbeat::new(&node, Role::Recorder, id)?;
    let mut rec = Recorder {
        writer,
        channel_ids,
        topics: layout.iter().map(|(t, _)| t.clone()).collect(),
        sequence: vec![0; layout.len()],
        written: vec![0; layout.len()],
        pending: Vec::with_capacity(4096),
        lockstep: args.lockstep,
        watermark: 0,
        plant_finished: false,
        drone_id: id,
    };

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ws_err)?;
    let listeners = [
        subs.drone_meas.listener(),
        subs.gnc_meas.listener(),
        subs.gnc_cmd.listener(),
        subs.drone_cmd.listener(),
        subs.reference.listener(),
        subs.event.listener(),
        subs.link_event.listener(),
        subs.supervision.listener(),
        subs.step.listener(),
        subs.status.listener(),
    ];
    let mut guards = Vec::new();
    for l in listeners {
        guards.push(waitset.attach_notification(l).map_err(ws_err)?);
    }
    // Wakes an idle process so that it still beats; a busy one beats from `Heartbeat::tick`.
    let _wake_to_beat = waitset.attach_interval(HEARTBEAT_PERIOD).map_err(ws_err)?;
    heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(file = %path.display(), "recorder ready");

    let mut last_flush = std::time::Instant::now();
    event_loop(&waitset, "recorder", |attachment| {
        if guards.iter().any(|g| attachment.has_event_from(g)) {
            rec.drain(&subs)?;
            rec.write(false)?;
        }
        // Every wake-up may beat (the interval alone starves under load).
        let written: u64 = rec.written.iter().sum();
        heartbeat.tick(state::RUNNING, written, 0)?;
        // Real time: close a chunk every second, so a crash loses at most ~1 s.
        if !rec.lockstep && last_flush.elapsed() >= std::time::Duration::from_secs(1) {
            last_flush = std::time::Instant::now();
            rec.writer
                .flush()
                .map_err(|e| anyhow!("cannot flush the recording: {e}"))?;
        }
        // Lockstep: the plant finished, everything it caused is queued: close the file.
        Ok(!rec.plant_finished)
    })?;
    // Whatever is still queued (also from publishers that already exited) goes into the file.
    rec.drain(&subs)?;
    let finished_run = rec.plant_finished;
    let total = rec.finish()?;
    heartbeat.publish(state::FINISHED, total, 0)?;
    tracing::info!(
        messages = total,
        file = %path.display(),
        "recording closed{}",
        if finished_run { " (run finished)" } else { "" }
    );
    Ok(())
}
