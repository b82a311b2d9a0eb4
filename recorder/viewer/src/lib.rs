//! The viewer process (`althold up --live`): serves the graph live over the Foxglove WebSocket
//! protocol, every recorded channel with the JSON Schema the recordings carry, plus two views made
//! for watching: `view/<id>/loop` (altitude, reference and its ±0.2 m band, thrust, Δu, one per
//! command) and `view/<id>/link` (each direction's spec and counters, twice a second).
//!
//! Off the loop's path by construction: a process of its own that only reads. It polls its
//! subscriptions every 20 ms (nobody notifies it); in real time a publisher drops a sample for a
//! full subscriber buffer rather than wait, so a stalled viewer loses samples, counted from the
//! gaps in `pub_seq` (its heartbeat's `rejected`), and never slows the loop. The WebSocket side
//! queues at most `live.backlog` messages per client (`subprotocol`'s outbox); a client that reads
//! slower loses the oldest data messages, counted (also in `rejected`). Nothing is encoded for a channel no client
//! subscribed to. No client can publish or call: the server advertises no such capability.

mod subprotocol;

use althold_recorder::mcap_io;
use althold_recorder::node::{Read, Sub, Take};
use althold_runtime::control::{LinkClient, LinkDirection, LinkRequest, LinkResponse};
use althold_runtime::runtime::{Beat, NodeArgs, Process, Task};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{BAND_M, Command, Measurement, Stamp, state};
use anyhow::{Context, Result, bail};
use foxglove::{ChannelBuilder, PartialMetadata, RawChannel, Schema};
use serde::Serialize;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How often the viewer reads its queues (each holds over a minute of samples).
const POLL_PERIOD: Duration = Duration::from_millis(20);
/// How often it asks each link for its counters (while a client watches them).
const LINK_PERIOD: Duration = Duration::from_millis(500);

/// `view/<id>/loop`: what a pilot watches, one message per command.
#[derive(Serialize)]
struct LoopView {
    k: u64,
    time_ns: u64,
    y_m: f64,
    y_r_m: f64,
    band_low_m: f64,
    band_high_m: f64,
    u: f64,
    du: f64,
    out_of_band: bool,
    drone_id: u32,
}

const LOOP_VIEW_SCHEMA: &str = r#"{"type":"object","title":"althold.LoopView","properties":{
"k":{"type":"integer","description":"sample k of the measurement the command answers"},
"time_ns":{"type":"integer","description":"graph time of that measurement [ns]"},
"y_m":{"type":"number","description":"altitude y(k) as the ground received it [m]"},
"y_r_m":{"type":"number","description":"reference y_r(k) [m]"},
"band_low_m":{"type":"number","description":"y_r - 0.2 m"},
"band_high_m":{"type":"number","description":"y_r + 0.2 m"},
"u":{"type":"number","description":"thrust u(k)"},
"du":{"type":"number","description":"increment u(k) - u(k-1)"},
"out_of_band":{"type":"boolean","description":"|y - y_r| > 0.2 m"},
"drone_id":{"type":"integer"}}}"#;

/// One direction of `view/<id>/link`.
#[derive(Serialize)]
struct DirectionView {
    spec: String,
    sent: u64,
    delivered: u64,
    lost: u64,
    duplicated: u64,
    in_flight: u64,
    delay_p50_ms: f64,
    delay_p99_ms: f64,
}

impl From<&LinkDirection> for DirectionView {
    fn from(d: &LinkDirection) -> Self {
        DirectionView {
            spec: d.spec.as_str().to_string(),
            sent: d.sent,
            delivered: d.delivered,
            lost: d.dropped_model + d.dropped_limit,
            duplicated: d.duplicated,
            in_flight: d.queued,
            delay_p50_ms: d.delay_p50_ms,
            delay_p99_ms: d.delay_p99_ms,
        }
    }
}

#[derive(Serialize)]
struct LinkView {
    drone_id: u32,
    downlink: DirectionView,
    uplink: DirectionView,
}

const LINK_VIEW_SCHEMA: &str = r##"{"type":"object","title":"althold.LinkView","definitions":{
"dir":{"type":"object","properties":{"spec":{"type":"string"},"sent":{"type":"integer"},
"delivered":{"type":"integer"},"lost":{"type":"integer"},"duplicated":{"type":"integer"},
"in_flight":{"type":"integer"},"delay_p50_ms":{"type":"number"},"delay_p99_ms":{"type":"number"}}}},
"properties":{"drone_id":{"type":"integer"},"downlink":{"$ref":"#/definitions/dir"},
"uplink":{"$ref":"#/definitions/dir"}}}"##;

/// A JSON channel of the server.
fn channel(topic: &str, schema_name: &str, schema: &str) -> Result<Arc<RawChannel>> {
    ChannelBuilder::new(topic)
        .message_encoding("json")
        .schema(Schema::new(
            schema_name,
            "jsonschema",
            schema.as_bytes().to_vec(),
        ))
        .build_raw()
        .with_context(|| format!("cannot create the live channel {topic}"))
}

/// Per drone: its derived channels, the last ground-side altitude, its link's client.
struct DroneView {
    loop_view: Arc<RawChannel>,
    link_view: Arc<RawChannel>,
    y_m: f64,
    link: LinkClient,
    asked: Option<althold_runtime::control::Asked<LinkRequest, LinkResponse>>,
}

/// Takes the drained samples of channel `ch` to the server.
struct Forward<'a> {
    channel: &'a RawChannel,
    ch: usize,
    per_drone: bool,
    /// Monotonic → Unix time (Foxglove's log times are Unix ns).
    to_unix_ns: i128,
    buf: &'a mut Vec<u8>,
    forwarded: &'a mut u64,
    missed: &'a mut u64,
    last_seq: &'a mut HashMap<(usize, u32), u64>,
    drones: &'a mut HashMap<u32, DroneView>,
}

impl Forward<'_> {
    fn log_time(&self, st: &Stamp) -> u64 {
        (i128::from(st.sent_ns) + self.to_unix_ns).max(0) as u64
    }

    fn send_json<T: Serialize>(&mut self, channel: &RawChannel, st: &Stamp, value: &T) {
        self.buf.clear();
        let _ = serde_json::to_writer(&mut *self.buf, value);
        channel.log_with_meta(self.buf, PartialMetadata::with_log_time(self.log_time(st)));
    }
}

impl Take for Forward<'_> {
    fn take<T: Serialize>(&mut self, st: &Stamp, _publish_time: u64, sample: &T) {
        // A gap in a publisher's pub_seq: samples its publisher dropped for this viewer. Only
        // on a drone's own channels: there each role has one publisher (graph-wide ones have one
        // per drone, which the stamp does not tell apart).
        if self.per_drone {
            let key = (self.ch, st.role);
            if let Some(&last) = self.last_seq.get(&key)
                && st.pub_seq > last + 1
            {
                *self.missed += st.pub_seq - last - 1;
            }
            self.last_seq.insert(key, st.pub_seq);
        }
        *self.forwarded += 1;
        if self.channel.has_sinks() {
            althold_recorder::flat_json::encode_into(self.buf, st, sample);
            self.channel
                .log_with_meta(self.buf, PartialMetadata::with_log_time(self.log_time(st)));
        }
    }

    fn measurement(&mut self, st: &Stamp, m: &Measurement) {
        // The ground side's altitude is what the loop view shows against the reference.
        if st.role == Role::Link as u32
            && let Some(d) = self.drones.get_mut(&m.drone_id)
        {
            d.y_m = m.y_m;
        }
        self.take(st, m.time_ns, m);
    }

    fn command(&mut self, st: &Stamp, c: &Command) {
        self.take(st, c.meas_time_ns, c);
        if st.role != Role::Controller as u32 {
            return;
        }
        let Some(d) = self.drones.get(&c.drone_id) else {
            return;
        };
        if !d.loop_view.has_sinks() {
            return;
        }
        let view = LoopView {
            k: c.seq,
            time_ns: c.meas_time_ns,
            y_m: d.y_m,
            y_r_m: c.y_r_m,
            band_low_m: c.y_r_m - BAND_M,
            band_high_m: c.y_r_m + BAND_M,
            u: c.u,
            du: c.du,
            out_of_band: (d.y_m - c.y_r_m).abs() > BAND_M,
            drone_id: c.drone_id,
        };
        let channel = d.loop_view.clone();
        self.send_json(&channel, st, &view);
    }
}

struct ViewerTask {
    /// Each recorded service's subscription, its live channel, and whether it is a drone's own.
    subs: Vec<(Sub, Arc<RawChannel>, bool)>,
    drones: HashMap<u32, DroneView>,
    to_unix_ns: i128,
    buf: Vec<u8>,
    forwarded: u64,
    missed: u64,
    last_seq: HashMap<(usize, u32), u64>,
    last_link_ask: Instant,
}

impl ViewerTask {
    /// Asks every watched link for its counters; sends the answers that came.
    fn links(&mut self) {
        let due = self.last_link_ask.elapsed() >= LINK_PERIOD;
        if due {
            self.last_link_ask = Instant::now();
        }
        let now = althold_runtime::clock::monotonic_ns();
        let unix = (i128::from(now) + self.to_unix_ns).max(0) as u64;
        for (&id, d) in &mut self.drones {
            if let Some(r) = d.asked.as_ref().and_then(|a| a.answer()) {
                d.asked = None;
                let view = LinkView {
                    drone_id: id,
                    downlink: (&r.downlink).into(),
                    uplink: (&r.uplink).into(),
                };
                self.buf.clear();
                let _ = serde_json::to_writer(&mut self.buf, &view);
                d.link_view
                    .log_with_meta(&self.buf, PartialMetadata::with_log_time(unix));
            }
            if due && d.link_view.has_sinks() {
                // An unanswered question is dropped (the link restarts, or is busy): ask anew.
                d.asked = d
                    .link
                    .ask(LinkRequest {
                        op: althold_runtime::control::LinkOp::Show as u32,
                        ..Default::default()
                    })
                    .ok();
            }
        }
    }
}

impl Task for ViewerTask {
    /// One input: the polling period.
    type Input = ();

    fn on_wake(&mut self, (): ()) -> Result<bool> {
        for (ch, (sub, channel, per_drone)) in self.subs.iter().enumerate() {
            let mut forward = Forward {
                channel,
                ch,
                per_drone: *per_drone,
                to_unix_ns: self.to_unix_ns,
                buf: &mut self.buf,
                forwarded: &mut self.forwarded,
                missed: &mut self.missed,
                last_seq: &mut self.last_seq,
                drones: &mut self.drones,
            };
            sub.drain_to(&mut forward)?;
        }
        self.links();
        Ok(true)
    }

    /// `rejected`: samples missed by the viewer, plus messages dropped for slow clients.
    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.forwarded,
            rejected: self.missed + subprotocol::dropped(),
            fault: 0,
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        let dropped = subprotocol::dropped();
        tracing::info!(
            read = self.forwarded,
            missed = self.missed,
            dropped_for_slow_clients = dropped,
            "live view closed"
        );
        Ok(Beat {
            state: state::FINISHED,
            processed: self.forwarded,
            rejected: self.missed + dropped,
            fault: 0,
        })
    }
}

/// Monotonic ns + this = Unix ns, now.
fn monotonic_to_unix_ns() -> i128 {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128);
    unix - i128::from(althold_runtime::clock::monotonic_ns())
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    if args.lockstep {
        bail!(
            "the live view runs in real time only: in lockstep a subscriber that falls behind \
             would pace the loop"
        );
    }
    // Checked here too: a bad address must fail before anything is opened.
    cfg.live.host_port()?;
    let id = cfg.graph.drone_id;
    let drones = args.drones.max(1);
    let optional = cfg.optional();
    let services = graph::recorded_services(id, drones, optional);
    let layout = mcap_io::channels_of(id, drones, optional);

    let p = Process::new(args, Role::Viewer)?;
    let node = &p.node;
    let status_node =
        althold_runtime::node::create_status_reader(&cfg.graph.name, Role::Viewer, id)?;
    let mut subs = Vec::new();
    for ((name, spec), (topic, kind)) in services.iter().zip(&layout) {
        let sub = Sub::open(node, &status_node, name, spec, Read::Polled)?;
        let channel = channel(topic, kind.schema_name(), &kind.json_schema())?;
        subs.push((sub, channel, spec.per_drone()));
    }
    let mut views = HashMap::new();
    for d in id..id + drones {
        views.insert(
            d,
            DroneView {
                loop_view: channel(
                    &format!("view/{d}/loop"),
                    "althold.LoopView",
                    LOOP_VIEW_SCHEMA,
                )?,
                link_view: channel(
                    &format!("view/{d}/link"),
                    "althold.LinkView",
                    LINK_VIEW_SCHEMA,
                )?,
                y_m: f64::NAN,
                link: LinkClient::new(node, graph::LINK_CONTROL, d)?,
                asked: None,
            },
        );
    }
    // The crate's server on a loopback port of its own; the configured address is served by
    // the shim that also accepts the protocol's old name (`subprotocol`).
    let server = foxglove::WebSocketServer::new()
        .name(format!("althold graph {}", cfg.graph.name))
        .bind("127.0.0.1", 0)
        .message_backlog_size(cfg.live.backlog)
        .start_blocking()
        .context("cannot start the live view's WebSocket server")?;
    let inner = std::net::SocketAddr::from(([127, 0, 0, 1], server.port()));
    let public = subprotocol::serve(&cfg.live.addr, inner, cfg.live.backlog)
        .context("live.addr / up --live")?;
    let mut inputs = p.inputs();
    inputs.every(POLL_PERIOD, ())?;
    p.heartbeat.publish(state::READY, 0, 0)?;
    tracing::info!(
        "live view on ws://{public} (Foxglove: Open connection → Foxglove WebSocket; \
         subprotocol {} or {})",
        subprotocol::CURRENT,
        subprotocol::LEGACY
    );
    let task = ViewerTask {
        subs,
        drones: views,
        to_unix_ns: monotonic_to_unix_ns(),
        buf: Vec::with_capacity(1024),
        forwarded: 0,
        missed: 0,
        last_seq: HashMap::new(),
        last_link_ask: Instant::now(),
    };
    let r = p.drive(task, inputs);
    let _ = server.stop();
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_derived_schemas_are_json() {
        for s in [LOOP_VIEW_SCHEMA, LINK_VIEW_SCHEMA] {
            let v: serde_json::Value = serde_json::from_str(s).expect("valid JSON");
            assert_eq!(v["type"], "object");
        }
    }
}
