//! The recorder process: subscribes to every service of drone `<id>` (of each of the `--drones N`
//! from `<id>` on) and writes every sample to MCAP.
//!
//! Order and determinism: samples arrive on several services in an order that depends on scheduling,
//! so the recorder buffers them and writes in (log_time, channel) order. In lockstep it writes a tick
//! only once the plant's next measurement has arrived: by then everything of the earlier ticks is in
//! the queues (each process sends before the next tick can start). Nothing in a lockstep file depends
//! on the wall clock: no periodic flushes, and the heartbeat channel (pids, wall time) is not
//! written; same seed and config give the same bytes.
//! Loss: publishers block in lockstep rather than drop, and in real time the subscriber buffer holds
//! minutes of samples. Samples still queued when a publisher exits are drained before the file closes.

use crate::mcap_io::{self, Kind};
use crate::mcap_write::McapWriter;
use althold_runtime::ports::{self, Rx};
use althold_runtime::runtime::{Beat, NodeArgs, Process, Task};
use althold_wire::graph;
use althold_wire::graph::HEARTBEAT_PERIOD;
use althold_wire::graph::Role;
use althold_wire::sample::{
    Command, ControlEvent, LinkEvent, Measurement, Reference, Stamp, Status, StepDone,
    SupervisionEvent, state,
};
use anyhow::{Context, Result, anyhow};
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;

struct Pending {
    log_time: u64,
    /// Arrival order: keeps samples of one channel with equal times in the order they came.
    arrival: u64,
    publish_time: u64,
    channel: usize,
    data: Vec<u8>,
}

/// How a [`Sub`] is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Read {
    /// Polled, from now on (the viewer).
    Polled,
    /// Polled, starting with what each publisher still holds (the real-time recorder: after a
    /// restart, what was published while it was down).
    PolledWithHistory,
    /// Woken by every sample (the event-driven lockstep recorder).
    Woken,
}

/// One recorded channel's subscription, typed by what it carries.
pub enum Sub {
    Measurement(Rx<Measurement>),
    Command(Rx<Command>),
    Reference(Rx<Reference>),
    Event(Rx<ControlEvent>),
    LinkEvent(Rx<LinkEvent>),
    Supervision(Rx<SupervisionEvent>),
    StepDone(Rx<StepDone>),
    Status(Rx<Status>),
    ProposalRequest(Rx<althold_wire::sample::ProposalRequest>),
    Proposal(Rx<althold_wire::sample::Proposal>),
    Estimate(Rx<althold_wire::sample::Estimate>),
    PlantEvent(Rx<althold_wire::sample::PlantEvent>),
}

impl Sub {
    /// Subscribes to the recorded service `name` of the graph table. The graph-wide status
    /// service is read through `status_node` ([`althold_runtime::node::create_status_reader`]).
    pub fn open(
        node: &Node<ipc::Service>,
        status_node: &Node<ipc::Service>,
        name: &str,
        spec: &graph::ServiceSpec,
        read: Read,
    ) -> Result<Self> {
        fn rx<T: core::fmt::Debug + ZeroCopySend + Copy + 'static>(
            node: &Node<ipc::Service>,
            name: &str,
            spec: &graph::ServiceSpec,
            read: Read,
        ) -> althold_runtime::error::Result<Rx<T>> {
            let channel = ports::open_named::<T>(node, name, spec.qos)?;
            match read {
                Read::Polled => channel.subscriber_polled(),
                Read::PolledWithHistory => channel.subscriber_with_history(),
                Read::Woken => channel.subscriber(),
            }
        }
        let kind = Kind::of(spec).ok_or_else(|| anyhow!("{name}: not a recordable payload"))?;
        Ok(match kind {
            Kind::Measurement => Sub::Measurement(rx(node, name, spec, read)?),
            Kind::Command => Sub::Command(rx(node, name, spec, read)?),
            Kind::Reference => Sub::Reference(rx(node, name, spec, read)?),
            Kind::Event => Sub::Event(rx(node, name, spec, read)?),
            Kind::LinkEvent => Sub::LinkEvent(rx(node, name, spec, read)?),
            Kind::Supervision => Sub::Supervision(rx(node, name, spec, read)?),
            Kind::StepDone => Sub::StepDone(rx(node, name, spec, read)?),
            Kind::Status => Sub::Status(rx(status_node, name, spec, read)?),
            Kind::ProposalRequest => Sub::ProposalRequest(rx(node, name, spec, read)?),
            Kind::Proposal => Sub::Proposal(rx(node, name, spec, read)?),
            Kind::Estimate => Sub::Estimate(rx(node, name, spec, read)?),
            Kind::PlantEvent => Sub::PlantEvent(rx(node, name, spec, read)?),
        })
    }

    /// Hands every queued sample to `to`, with its publish time: the sample's origin time where
    /// it has one.
    pub fn drain_to<S: Take>(&self, to: &mut S) -> althold_runtime::error::Result<usize> {
        match self {
            Sub::Measurement(rx) => rx.drain(|st, m| to.measurement(&st, &m)),
            Sub::Command(rx) => rx.drain(|st, c| to.command(&st, &c)),
            Sub::Reference(rx) => rx.drain(|st, r| to.take(&st, st.sent_ns, &r)),
            Sub::Event(rx) => rx.drain(|st, e| to.take(&st, st.sent_ns, &e)),
            Sub::LinkEvent(rx) => rx.drain(|st, e| to.take(&st, e.time_ns, &e)),
            Sub::Supervision(rx) => rx.drain(|st, e| to.take(&st, e.time_ns, &e)),
            Sub::StepDone(rx) => rx.drain(|st, e| to.take(&st, e.time_ns, &e)),
            Sub::ProposalRequest(rx) => rx.drain(|st, r| to.take(&st, r.time_ns, &r)),
            Sub::Proposal(rx) => rx.drain(|st, p| to.take(&st, st.sent_ns, &p)),
            Sub::Estimate(rx) => rx.drain(|st, e| to.take(&st, st.sent_ns, &e)),
            Sub::PlantEvent(rx) => rx.drain(|st, e| to.take(&st, e.time_ns, &e)),
            Sub::Status(rx) => rx.drain(|st, status| to.status(&st, &status)),
        }
    }

    fn listener(
        &self,
    ) -> althold_runtime::error::Result<&iceoryx2::port::listener::Listener<ipc::Service>> {
        match self {
            Sub::Measurement(r) => r.listener(),
            Sub::Command(r) => r.listener(),
            Sub::Reference(r) => r.listener(),
            Sub::Event(r) => r.listener(),
            Sub::LinkEvent(r) => r.listener(),
            Sub::Supervision(r) => r.listener(),
            Sub::StepDone(r) => r.listener(),
            Sub::Status(r) => r.listener(),
            Sub::ProposalRequest(r) => r.listener(),
            Sub::Proposal(r) => r.listener(),
            Sub::Estimate(r) => r.listener(),
            Sub::PlantEvent(r) => r.listener(),
        }
    }
}

/// What [`Sub::drain_to`] hands the samples to: the recorder's queue, or the viewer.
pub trait Take {
    /// One sample, stamped `st`, originally published at `publish_time`.
    fn take<T: serde::Serialize + graph::Wire>(
        &mut self,
        st: &Stamp,
        publish_time: u64,
        sample: &T,
    );
    /// A heartbeat; taken like any sample unless the taker says otherwise.
    fn status(&mut self, st: &Stamp, status: &Status) {
        self.take(st, status.wall_ns, status);
    }
    /// A measurement, published at its sample time.
    fn measurement(&mut self, st: &Stamp, m: &Measurement) {
        self.take(st, m.time_ns, m);
    }
    /// A command, published at its measurement's time.
    fn command(&mut self, st: &Stamp, c: &Command) {
        self.take(st, c.meas_time_ns, c);
    }
}

/// The recorder's queue, taking channel `ch`; `newest`: the newest stamp taken.
struct Queue<'a> {
    rec: &'a mut Recorder,
    ch: usize,
    newest: u64,
}

impl Take for Queue<'_> {
    fn take<T: serde::Serialize + graph::Wire>(
        &mut self,
        st: &Stamp,
        publish_time: u64,
        sample: &T,
    ) {
        self.newest = self.newest.max(st.sent_ns);
        self.rec.push(self.ch, st, publish_time, sample);
    }

    fn status(&mut self, st: &Stamp, status: &Status) {
        let rec = &mut *self.rec;
        if status.role == Role::Plant as u32
            && status.state == state::FINISHED
            && let Some(f) = status
                .drone_id
                .checked_sub(rec.first_drone)
                .and_then(|j| rec.finished.get_mut(j as usize))
        {
            *f = Some(status.processed);
        }
        // Heartbeats carry the wall clock: a lockstep file does not depend on it.
        if !rec.lockstep {
            rec.push(self.ch, st, status.wall_ns, status);
        }
    }
}

/// A recorded channel: its subscription, and whether it is a drone side's measurements (which
/// move the lockstep watermark).
struct Subscription {
    sub: Sub,
    drone_side: bool,
}

/// Real time: how often the recorder reads its queues. It polls rather than being woken by every
/// sample: nothing waits on it, each queue holds minutes of samples, and one wake-up per poll
/// replaces one per sample per channel (and the publishers' notification syscalls for it).
const POLL_PERIOD: core::time::Duration = core::time::Duration::from_millis(20);
/// The same in a polling lockstep graph: the loop's samples wait in the subscriber buffers
/// (SUBSCRIBER_BUFFER each) until the recorder drains them, so it must come back well before a
/// buffer fills (1024 samples: ~10 ms at 100 000 steps/s), or the chain waits for it.
const LOCKSTEP_POLL_PERIOD: core::time::Duration = core::time::Duration::from_millis(1);

/// The file's write buffer: a lockstep graph records ~100 MB/s, and with the default 8 KiB every
/// few dozen messages were a write syscall.
const WRITE_BUFFER: usize = 1 << 20;
/// A chunk closes past this many bytes of records (and every second in real time).
const CHUNK_SIZE: usize = 1 << 20;

/// Real time: message buffers allocated up front.
const SPARE_BUFFERS: usize = 1024;
const MESSAGE_CAPACITY: usize = 1024;

/// Why recording stopped while the graph went on flying.
#[derive(Debug, Clone)]
struct Stopped {
    fault: u32,
    why: String,
}

const ENOSPC: i32 = rustix::io::Errno::NOSPC.raw_os_error();
const EDQUOT: i32 = rustix::io::Errno::DQUOT.raw_os_error();
const EFBIG: i32 = rustix::io::Errno::FBIG.raw_os_error();

/// A write error in plain words: the cause a user can act on, not the MCAP layer's wording.
/// The errno of an I/O error, also when it is wrapped: `io::Error::new(kind, inner)` keeps it
/// only in the inner error, and the mcap crate's binrw error inside `io::Error::other` only in
/// its text ("File too large (os error 27)").
fn errno_of(io: &std::io::Error) -> Option<i32> {
    use std::io::ErrorKind;
    let direct = io.raw_os_error().or(match io.kind() {
        ErrorKind::StorageFull => Some(ENOSPC),
        ErrorKind::QuotaExceeded => Some(EDQUOT),
        ErrorKind::FileTooLarge => Some(EFBIG),
        _ => None,
    });
    direct
        .or_else(|| {
            io.get_ref()
                .and_then(|inner| inner.downcast_ref::<std::io::Error>())
                .and_then(errno_of)
        })
        .or_else(|| {
            let text = io.to_string();
            let digits: String = text
                .split("os error ")
                .nth(1)?
                .chars()
                .take_while(char::is_ascii_digit)
                .collect();
            digits.parse().ok()
        })
}

/// A write error in plain words: the cause a user can act on, not the MCAP layer's wording.
fn stop_reason(e: &std::io::Error, path: &std::path::Path) -> Stopped {
    use althold_wire::sample::RecorderFault;
    let errno = errno_of(e);
    let (fault, what) = match errno {
        Some(ENOSPC) => (RecorderFault::DiskFull as u32, "disk full".to_string()),
        Some(EDQUOT) => (RecorderFault::DiskFull as u32, "disk quota exceeded".into()),
        Some(EFBIG) => (
            RecorderFault::FileTooLarge as u32,
            "file size limit reached (RLIMIT_FSIZE or the file system's limit)".into(),
        ),
        _ => (
            RecorderFault::WriteError as u32,
            format!("write error: {e}"),
        ),
    };
    Stopped {
        fault,
        why: format!("{what} writing {}", path.display()),
    }
}

struct Recorder {
    /// None once recording stopped (disk full, write error): the graph keeps flying, the queues
    /// are still drained so no publisher backs up, and what was written stays readable.
    writer: Option<McapWriter<BufWriter<File>>>,
    /// `recorder.encoding`.
    encoding: mcap_io::Encoding,
    path: std::path::PathBuf,
    stopped: Option<Stopped>,
    /// Messages received after recording stopped.
    not_recorded: u64,
    channel_ids: Vec<u16>,
    topics: Vec<String>,
    sequence: Vec<u32>,
    written: Vec<u64>,
    /// Per channel: messages taken (an earlier segment's or a repeat through the tunnel not).
    received: Vec<u64>,
    pending: Vec<Pending>,
    /// Encoded-message buffers to reuse: no allocation per sample once they have grown.
    spare: Vec<Vec<u8>>,
    arrivals: u64,
    lockstep: bool,
    /// Lockstep: graph time of the newest plant measurement seen.
    watermark: u64,
    /// Lockstep: the newest log time written, and the messages that came at or before it after
    /// it was written (their place in the file then depended on timing: never, if every
    /// publisher delivers to the recorder first; see the launcher).
    written_up_to: Option<u64>,
    late: u64,
    /// Per recorded drone: the steps its plant reported FINISHED with.
    finished: Vec<Option<u64>>,
    first_drone: u32,
    /// A restarted recorder: digests of the messages the earlier segments hold, so that the
    /// history the publishers deliver again is not recorded twice ([`Earlier`]).
    earlier: Earlier,
    /// The ground part of a split graph: what came through the tunnel lately ([`Recent`]).
    recent: Option<Recent>,
}

impl Recorder {
    fn plant_finished(&self) -> bool {
        self.finished.iter().all(Option::is_some)
    }

    /// Lockstep, once the plant finished: what its measurements' channel lacks
    /// ([`missing_measurements`]).
    fn missing_measurements(&self) -> Option<String> {
        if !self.lockstep {
            return None;
        }
        missing_measurements(
            &self.topics,
            &self.received,
            self.first_drone,
            &self.finished,
        )
    }

    fn push<T: serde::Serialize + graph::Wire>(
        &mut self,
        channel: usize,
        stamp: &Stamp,
        publish_time: u64,
        sample: &T,
    ) {
        let mut data = self
            .spare
            .pop()
            .unwrap_or_else(|| Vec::with_capacity(MESSAGE_CAPACITY));
        self.encoding.encode_into(&mut data, stamp, sample);
        let again = self.earlier.recorded(&self.topics[channel], &data)
            || self
                .recent
                .as_mut()
                .is_some_and(|r| r.again(channel, &self.topics[channel], &data));
        if again {
            self.spare.push(data);
            return;
        }
        self.arrivals += 1;
        self.received[channel] += 1;
        if self.lockstep && self.written_up_to.is_some_and(|t| stamp.sent_ns <= t) {
            self.late += 1;
        }
        self.pending.push(Pending {
            log_time: stamp.sent_ns,
            arrival: self.arrivals,
            publish_time,
            channel,
            data,
        });
    }

    /// Moves every queued sample into `pending`, channel by channel in the fixed order; each
    /// drone's measurements come first of its channels, so the watermark never runs ahead of
    /// what the other queues hold.
    /// Drains every channel; how many messages came.
    fn drain(&mut self, subs: &[Subscription]) -> Result<usize> {
        let mut n = 0;
        for (ch, s) in subs.iter().enumerate() {
            n += self.drain_one(ch, s)?;
        }
        Ok(n)
    }

    /// Drains channel `ch`; a drone side's measurements move the watermark.
    fn drain_one(&mut self, ch: usize, s: &Subscription) -> althold_runtime::error::Result<usize> {
        let watermark = self.watermark;
        let mut into = Queue {
            rec: self,
            ch,
            newest: watermark,
        };
        let n = s.sub.drain_to(&mut into)?;
        let newest = into.newest;
        if s.drone_side {
            self.watermark = newest;
        }
        Ok(n)
    }

    /// Writes pending samples in (log_time, channel) order: all of them, or in lockstep only the
    /// ticks before the watermark.
    fn write(&mut self, all: bool) -> Result<()> {
        // Unstable sort on a total key: the same order as a stable sort, without its buffer.
        self.pending
            .sort_unstable_by_key(|p| (p.log_time, p.channel, p.arrival));
        let cut = if all || !self.lockstep {
            self.pending.len()
        } else {
            self.pending
                .partition_point(|p| p.log_time < self.watermark)
        };
        let mut failed = None;
        for p in self.pending.drain(..cut) {
            let data = p.data;
            let writer = match self.writer.as_mut() {
                Some(w) if failed.is_none() => w,
                _ => {
                    self.not_recorded += 1;
                    self.spare.push(data);
                    continue;
                }
            };
            let seq = self.sequence[p.channel];
            // A chunk's buffers and indexes grow to their size in the first chunks and are kept;
            // the zstd and lz4 encoders are a dependency's allocations.
            let written = althold_runtime::alloc_count::outside(|| {
                writer.write(
                    self.channel_ids[p.channel],
                    seq,
                    p.log_time,
                    p.publish_time,
                    &data,
                )
            });
            match written {
                Ok(()) => {
                    self.sequence[p.channel] = seq.wrapping_add(1);
                    self.written_up_to = Some(self.written_up_to.unwrap_or(0).max(p.log_time));
                    self.written[p.channel] += 1;
                }
                Err(e) => {
                    failed = Some(e);
                    self.not_recorded += 1;
                }
            }
            self.spare.push(data);
        }
        if let Some(e) = failed {
            self.stop(&e);
        }
        Ok(())
    }

    /// Closes a chunk (real time, every second), so a crash loses at most that much.
    fn flush(&mut self) {
        if let Some(w) = self.writer.as_mut()
            && let Err(e) = althold_runtime::alloc_count::outside(|| w.flush())
        {
            self.stop(&e);
        }
    }

    /// Stops recording after a write error; the file keeps what reached the disk.
    fn stop(&mut self, e: &std::io::Error) {
        let s = stop_reason(e, &self.path);
        tracing::error!(
            "recording stopped: {}; the graph keeps flying, nothing more is recorded \
             (what was written stays readable with `althold report`)",
            s.why
        );
        if let Some(w) = self.writer.take() {
            // Drop the unwritten buffer instead of letting the BufWriter's drop write it: a
            // summary or chunk written after a gap (space freed later) would corrupt the file.
            let (_file, _unwritten) = w.into_inner().into_parts();
        }
        self.stopped = Some(s);
    }

    fn fault(&self) -> u32 {
        self.stopped.as_ref().map_or(0, |s| s.fault)
    }

    /// Closes the file; `finished_run`: the plant finished its steps (otherwise the run was
    /// stopped, and the file says so: a lockstep run cut off by a signal is not a whole run).
    fn finish(mut self, finished_run: bool) -> Result<u64> {
        self.write(true)?;
        let total = self.written.iter().sum();
        let mut meta = BTreeMap::new();
        meta.insert(
            "run_end".to_string(),
            if finished_run { "finished" } else { "stopped" }.to_string(),
        );
        let again = self.earlier.dropped + self.recent.as_ref().map_or(0, |r| r.dropped);
        if again > 0 {
            meta.insert("already_recorded".to_string(), again.to_string());
        }
        for (topic, n) in self.topics.iter().zip(&self.written) {
            meta.insert(format!("written:{topic}"), n.to_string());
        }
        let Some(writer) = self.writer.as_mut() else {
            return Ok(total);
        };
        let closed = writer
            .write_metadata("recorder", &meta)
            .and_then(|()| writer.finish());
        if let Err(e) = closed {
            self.stop(&e);
        }
        Ok(total)
    }
}

/// What the earlier segments of this run hold, as digests of (topic, message bytes): the
/// history a publisher delivers to a restarted recorder is the last samples it sent, some of
/// which its predecessor flushed. A message is its stamp (graph time in ns, the publisher's
/// count, role) and payload, so equal bytes on one topic are the same sample.
#[derive(Default)]
struct Earlier {
    digests: std::collections::HashSet<u64>,
    /// Messages dropped as already recorded.
    dropped: u64,
}

/// Of the loop's channels, only what the last this many ns of the earlier segments hold can
/// come again (a publisher keeps [`graph::DATA_HISTORY`] samples, 8.3 s at 65 ms); the rare
/// channels (events, the reference, supervision) are kept whole.
const EARLIER_WINDOW_NS: u64 = 60_000_000_000;

impl Earlier {
    fn digest(topic: &str, data: &[u8]) -> u64 {
        use std::hash::{Hash, Hasher};
        let mut h = std::hash::DefaultHasher::new();
        topic.hash(&mut h);
        data.hash(&mut h);
        h.finish()
    }

    /// Reads `segments`; one that cannot be read is named and skipped (a duplicate recorded is
    /// better than a recorder that does not start).
    fn of(segments: &[std::path::PathBuf]) -> Self {
        let mut all: Vec<(u64, bool, u64)> = Vec::new();
        for seg in segments {
            let read = mcap_io::scan(seg, |m| {
                let frequent = m.topic.ends_with("/measurement")
                    || m.topic.ends_with("/command")
                    || m.topic.ends_with("/status")
                    || m.topic.ends_with("/step")
                    || m.topic.ends_with("/request")
                    || m.topic.ends_with("/proposal");
                all.push((m.log_time, frequent, Self::digest(m.topic, m.raw)));
                Ok(())
            });
            if let Err(e) = read {
                tracing::warn!(
                    "cannot read the earlier segment {}: {e:#}; samples it holds may be recorded twice",
                    seg.display()
                );
            }
        }
        let newest = all.iter().map(|m| m.0).max().unwrap_or(0);
        let from = newest.saturating_sub(EARLIER_WINDOW_NS);
        let digests = all
            .into_iter()
            .filter(|&(t, frequent, _)| !frequent || t >= from)
            .map(|m| m.2)
            .collect::<std::collections::HashSet<_>>();
        if !segments.is_empty() {
            tracing::info!(
                segments = segments.len(),
                messages = digests.len(),
                "continuing a recording: samples the earlier segments hold are not written again"
            );
        }
        Earlier {
            digests,
            dropped: 0,
        }
    }

    /// Whether `data` on `topic` is in an earlier segment (then it is not written again).
    fn recorded(&mut self, topic: &str, data: &[u8]) -> bool {
        if self.digests.is_empty() {
            return false;
        }
        let seen = self.digests.remove(&Self::digest(topic, data));
        self.dropped += u64::from(seen);
        seen
    }
}

/// The channels that cross from the other host of a split graph, and digests of their last
/// messages. A tunnel that restarts subscribes again, and the publishers on the other host
/// deliver it their history (which is how what was published during the cut still arrives):
/// the samples the recording already holds come a second time, byte for byte.
struct Recent {
    /// Per channel: crosses, and the digests of its last messages, oldest first.
    channels: Vec<Option<std::collections::VecDeque<u64>>>,
    seen: std::collections::HashSet<u64>,
    dropped: u64,
}

/// Digests kept per crossing channel: twice what a publisher's history holds, per publisher
/// of a drone's data (heartbeats: the status service has many publishers, each 32 deep).
const RECENT_PER_CHANNEL: usize = 8 * graph::DATA_HISTORY;

impl Recent {
    fn new(topics: &[String], crossing: &[String]) -> Recent {
        Recent {
            channels: topics
                .iter()
                .map(|t| crossing.contains(t).then(std::collections::VecDeque::new))
                .collect(),
            seen: std::collections::HashSet::new(),
            dropped: 0,
        }
    }

    /// Whether `data` on `topic` came lately (then it is not written again).
    fn again(&mut self, channel: usize, topic: &str, data: &[u8]) -> bool {
        let Some(Some(last)) = self.channels.get_mut(channel) else {
            return false;
        };
        let digest = Earlier::digest(topic, data);
        if !self.seen.insert(digest) {
            self.dropped += 1;
            return true;
        }
        last.push_back(digest);
        if last.len() > RECENT_PER_CHANNEL
            && let Some(old) = last.pop_front()
        {
            self.seen.remove(&old);
        }
        false
    }
}

/// What the measurement channels of a lockstep recording lack: the plant publishes one
/// measurement per step, the recorder subscribed before it began, and a lossless publisher
/// drops nothing, so anything short of the step count its plant `finished` with was lost on
/// the way (an iceoryx2 connection that was never made; the log says which). `received`: per
/// channel of `topics`; the drones from `first_drone` on.
fn missing_measurements(
    topics: &[String],
    received: &[u64],
    first_drone: u32,
    finished: &[Option<u64>],
) -> Option<String> {
    let short: Vec<String> = (first_drone..)
        .zip(finished)
        .filter_map(|(id, steps)| {
            let steps = (*steps)?;
            let topic = graph::DRONE_MEASUREMENT.spec().name(id);
            let got = topics
                .iter()
                .position(|t| *t == topic)
                .map_or(0, |ch| received[ch]);
            (got != steps).then(|| format!("{topic} holds {got} of the plant's {steps}"))
        })
        .collect();
    (!short.is_empty()).then(|| short.join(", "))
}

/// The recorder process's task: the recorder and the subscriptions it drains.
struct RecorderTask<'a> {
    rec: Recorder,
    subs: &'a [Subscription],
    /// Lockstep: the attachments of the subscriptions (real time polls instead).
    polled: bool,
    last_flush: std::time::Instant,
    /// Lockstep: polls in a row that found nothing.
    idle_polls: u32,
}

/// Lockstep: after this many empty polls in a row (the graph paused or waiting), the recorder
/// sleeps [`IDLE_POLL_PERIOD`] between polls: a millisecond's poll of a dozen queues cost a
/// paused debug graph's recorder 11–13 % of a core. When the graph goes on, its first samples
/// wait at most that long in their 1024-sample buffers.
const IDLE_POLLS: u32 = 8;
const IDLE_POLL_PERIOD: core::time::Duration = core::time::Duration::from_millis(8);

/// What wakes the recorder.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    /// A subscriber has samples (when it is not polled).
    Data,
    /// The polling period, or (not polled) time to beat.
    Interval,
}

impl Task for RecorderTask<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        let rec = &mut self.rec;
        let read = match woke {
            Woke::Data => true,
            Woke::Interval => self.polled,
        };
        if read {
            let n = rec.drain(self.subs)?;
            rec.write(false)?;
            if rec.lockstep && self.polled {
                self.idle_polls = if n == 0 { self.idle_polls + 1 } else { 0 };
                if self.idle_polls > IDLE_POLLS {
                    std::thread::sleep(IDLE_POLL_PERIOD);
                }
            }
        }
        // Real time: close a chunk every second, so a crash loses at most ~1 s.
        if !rec.lockstep && self.last_flush.elapsed() >= std::time::Duration::from_secs(1) {
            self.last_flush = std::time::Instant::now();
            rec.flush();
        }
        // Lockstep: the plant finished, everything it caused is queued: close the file.
        Ok(!rec.plant_finished())
    }

    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.rec.written.iter().sum(),
            rejected: self.rec.not_recorded,
            fault: self.rec.fault(),
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        let mut rec = self.rec;
        // Whatever is still queued (also from publishers that already exited) goes into the file.
        rec.drain(self.subs)?;
        let finished_run = rec.plant_finished();
        let missing = rec.missing_measurements();
        let (fault, not_recorded, stopped) = (rec.fault(), rec.not_recorded, rec.stopped.clone());
        let path = rec.path.clone();
        if rec.late > 0 {
            tracing::error!(
                "{} messages came after later ones were written: this lockstep recording's order \
                 depended on timing and may not be reproducible",
                rec.late
            );
        }
        let total = rec.finish(finished_run)?;
        match stopped {
            None => tracing::info!(
                messages = total,
                file = %path.display(),
                "recording closed{}",
                if finished_run { " (run finished)" } else { "" }
            ),
            Some(s) => tracing::error!(
                "recording incomplete: {}; {total} messages recorded before it stopped, \
                 {not_recorded} after it were not",
                s.why
            ),
        }
        // The file is closed and readable; the run still failed: a lockstep recording is
        // complete or it is wrong.
        if let Some(m) = missing {
            anyhow::bail!(
                "the lockstep recording {} lost messages: {m} (no lockstep sample may be \
                 lost; look above for a connection iceoryx2 could not make)",
                path.display()
            );
        }
        Ok(Beat {
            state: state::FINISHED,
            processed: total,
            rejected: not_recorded,
            fault,
        })
    }
}

/// The recording's metadata: how it was made (mode, seed, versions, commit, config, encoding).
fn metadata(args: &NodeArgs, encoding: mcap_io::Encoding) -> BTreeMap<String, String> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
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
    meta.insert("git_commit".into(), crate::GIT_COMMIT.into());
    meta.insert("drone_id".into(), id.to_string());
    if args.drones > 1 {
        meta.insert("drones".into(), args.drones.to_string());
    }
    meta.insert("ts_ns".into(), cfg.model.ts_ns().to_string());
    meta.insert(
        "loop_delay_samples".into(),
        cfg.link.loop_delay_samples(cfg.model.ts_ns()).to_string(),
    );
    if let Some(steps) = args.steps {
        meta.insert("steps".into(), steps.to_string());
    }
    meta.insert("config".into(), cfg.to_toml());
    meta.insert("encoding".into(), encoding.message_encoding().into());
    meta.insert(
        "compression".into(),
        cfg.recorder.compression_for(args.lockstep).name().into(),
    );
    meta
}

/// One channel per recorded service, each with its kind's schema (added once per kind); their
/// ids in `layout`'s order.
fn add_channels<W: std::io::Write + std::io::Seek>(
    writer: &mut McapWriter<W>,
    layout: &[(String, Kind)],
    encoding: mcap_io::Encoding,
) -> Result<Vec<u16>> {
    let mut channel_ids = Vec::new();
    let mut schema_ids: BTreeMap<&str, u16> = BTreeMap::new();
    for (topic, kind) in layout {
        let schema_id = match schema_ids.get(kind.schema_name()) {
            Some(s) => *s,
            None => {
                let (name, schema_encoding, text) = kind.schema(encoding);
                let s = writer
                    .add_schema(&name, schema_encoding, text.as_bytes())
                    .context("cannot add a schema")?;
                schema_ids.insert(kind.schema_name(), s);
                s
            }
        };
        let ch = writer
            .add_channel(schema_id, topic, encoding.message_encoding())
            .with_context(|| format!("cannot add channel {topic}"))?;
        channel_ids.push(ch);
    }
    Ok(channel_ids)
}

impl Recorder {
    /// The recorder of `layout`'s channels, writing to `writer` at `path`.
    fn new(
        args: &NodeArgs,
        writer: McapWriter<BufWriter<File>>,
        path: &std::path::Path,
        encoding: mcap_io::Encoding,
        channel_ids: Vec<u16>,
        layout: &[(String, Kind)],
    ) -> Recorder {
        let cfg = &args.config;
        let id = cfg.graph.drone_id;
        let drones = args.drones.max(1);
        // Messages in flight at most: lockstep drains every queue at once, so up to a full subscriber
        // buffer per channel (a slow recorder under load gets there); real time writes everything it
        // read every POLL_PERIOD, a few messages per drone, so more is allocated only if the file
        // cannot keep up.
        let in_flight = if args.lockstep {
            layout.len() * graph::SUBSCRIBER_BUFFER
        } else {
            SPARE_BUFFERS
        };
        let mut rec = Recorder {
            encoding,
            writer: Some(writer),
            path: path.to_path_buf(),
            stopped: None,
            not_recorded: 0,
            channel_ids,
            topics: layout.iter().map(|(t, _)| t.clone()).collect(),
            sequence: vec![0; layout.len()],
            written: vec![0; layout.len()],
            received: vec![0; layout.len()],
            pending: Vec::with_capacity(in_flight),
            // Buffers for the messages in flight, allocated once: a message (JSON) is well under
            // MESSAGE_CAPACITY bytes.
            spare: (0..in_flight)
                .map(|_| Vec::with_capacity(MESSAGE_CAPACITY))
                .collect(),
            arrivals: 0,
            lockstep: args.lockstep,
            watermark: 0,
            written_up_to: None,
            late: 0,
            finished: vec![None; drones as usize],
            first_drone: id,
            earlier: Earlier::of(&crate::mcap_io::earlier_segments(path)),
            recent: None,
        };
        if cfg.tunnel.part == althold_wire::graph::Part::Ground {
            let crossing: Vec<String> = graph::SERVICES
                .iter()
                .filter(|s| s.crosses())
                .flat_map(|s| (id..id + drones).map(|d| s.name(d)))
                .collect();
            rec.recent = Some(Recent::new(&rec.topics, &crossing));
        }
        rec
    }
}

pub fn run(args: &NodeArgs) -> Result<()> {
    // Past RLIMIT_FSIZE a write gets SIGXFSZ, whose default is to kill the process: take the
    // EFBIG error instead and handle it like a full disk.
    althold_runtime::sys::ignore(althold_runtime::sys::Signal::XFSZ);
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let path = args
        .output
        .as_ref()
        .ok_or_else(|| anyhow!("the recorder needs --output FILE.mcap"))?;
    // A restarted recorder continues into the next segment: recording.1.mcap, recording.2.mcap, …
    let path = &crate::mcap_io::next_segment(path);
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let encoding = mcap_io::Encoding::from(cfg.recorder.encoding);
    let compression = mcap_io::chunk_compression(cfg.recorder.compression_for(args.lockstep));
    let mut writer = McapWriter::new(
        BufWriter::with_capacity(WRITE_BUFFER, file),
        "althold",
        compression,
        CHUNK_SIZE,
    )
    .with_context(|| format!("cannot start the MCAP file {}", path.display()))?;

    let meta = metadata(args, encoding);
    writer
        .write_metadata("althold", &meta)
        .context("cannot write the recording's metadata")?;

    let drones = args.drones.max(1);
    if args.lockstep && drones > 1 {
        anyhow::bail!("a lockstep recording holds one drone (--drones {drones} needs real time)");
    }
    let optional = cfg.optional();
    let services = graph::recorded_services(id, drones, optional);
    let layout = mcap_io::channels_of(id, drones, optional);
    let channel_ids = add_channels(&mut writer, &layout, encoding)?;

    let p = Process::new(args, Role::Recorder)?;
    let node = &p.node;
    let status_node =
        althold_runtime::node::create_status_reader(&cfg.graph.name, Role::Recorder, id)?;
    // Real time polls; so does lockstep when its loop polls (`graph.lockstep_spin_us` > 0): the
    // recorder is then no receiver on the loop's path, senders skip its wake-ups, and the
    // (log_time, channel) order of the file does not depend on when it drains. Lockstep with
    // `lockstep_spin_us = 0` is event-driven, as before.
    let polled = !args.lockstep || cfg.graph.lockstep_spin_us > 0;
    // Real time asks for the publishers' history: a restarted recorder then receives what was
    // published while it was down and what its predecessor had not flushed. Lockstep restarts
    // nothing, and its recorder subscribes before anything is published.
    let read = match (polled, args.lockstep) {
        (true, false) => Read::PolledWithHistory,
        (true, true) => Read::Polled,
        (false, _) => Read::Woken,
    };
    let subs = services
        .iter()
        .map(|(name, spec)| {
            Ok(Subscription {
                sub: Sub::open(node, &status_node, name, spec, read)?,
                drone_side: spec.template == graph::DRONE_MEASUREMENT.spec().template,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let heartbeat = &p.heartbeat;
    let rec = Recorder::new(args, writer, path, encoding, channel_ids, &layout);

    let mut inputs = p.inputs();
    if !polled {
        for s in &subs {
            inputs.on(s.sub.listener()?, Woke::Data)?;
        }
    }
    // Polled: the polling period. Not polled: wakes an idle process so that it still beats (a
    // busy one beats from `Heartbeat::tick`).
    inputs.every(
        match (polled, args.lockstep) {
            (true, false) => POLL_PERIOD,
            (true, true) => LOCKSTEP_POLL_PERIOD,
            (false, _) => HEARTBEAT_PERIOD,
        },
        Woke::Interval,
    )?;
    heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(file = %path.display(), "recorder ready");

    let task = RecorderTask {
        rec,
        subs: &subs,
        polled,
        last_flush: std::time::Instant::now(),
        idle_polls: 0,
    };
    p.drive(task, inputs)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lockstep recording with fewer measurements than its plant's steps is said to lack them
    /// (once a recording lacked every one, and nothing said so); one with all of them, or whose
    /// plant did not finish, is not.
    #[test]
    fn a_lockstep_recording_short_of_the_plants_steps_lacks_measurements() {
        let topics: Vec<String> = [
            "drone/3/command",
            "drone/3/measurement",
            "gnc/3/measurement",
        ]
        .map(String::from)
        .into();
        let lacks = |received: [u64; 3], finished: Option<u64>| {
            missing_measurements(&topics, &received, 3, &[finished])
        };
        assert_eq!(lacks([495, 500, 498], Some(500)), None);
        assert_eq!(
            lacks([495, 0, 498], Some(500)).as_deref(),
            Some("drone/3/measurement holds 0 of the plant's 500")
        );
        assert!(lacks([495, 499, 498], Some(500)).is_some());
        assert_eq!(lacks([495, 0, 498], None), None, "the plant did not finish");
        // A recording without the channel at all lacks every measurement.
        let other = [String::from("drone/4/measurement")];
        assert!(missing_measurements(&other, &[500], 3, &[Some(500)]).is_some());
    }

    /// The cause of a write error is found however the mcap crate wrapped it.
    #[test]
    fn write_errors_are_named_by_their_cause() {
        use althold_wire::sample::RecorderFault;
        use std::io::Error;
        #[derive(Debug)]
        struct Opaque;
        impl std::fmt::Display for Opaque {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("File too large (os error 27)")
            }
        }
        impl std::error::Error for Opaque {}
        let path = std::path::Path::new("/run/recording.mcap");
        let fault = |e: Error| stop_reason(&e, path);
        assert_eq!(
            fault(Error::from_raw_os_error(ENOSPC)).fault,
            RecorderFault::DiskFull as u32
        );
        let nested = fault(Error::other(Error::from_raw_os_error(EFBIG)));
        assert_eq!(nested.fault, RecorderFault::FileTooLarge as u32);
        assert_eq!(
            fault(Error::other(Opaque)).fault,
            RecorderFault::FileTooLarge as u32
        );
        let other = fault(Error::from_raw_os_error(
            rustix::io::Errno::IO.raw_os_error(),
        ));
        assert_eq!(other.fault, RecorderFault::WriteError as u32);
        assert!(other.why.contains("/run/recording.mcap"), "{}", other.why);
        assert!(
            fault(Error::from_raw_os_error(ENOSPC))
                .why
                .starts_with("disk full")
        );
    }
}
