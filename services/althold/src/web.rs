//! The web process (`althold up --web`): mission control in a browser. One page, served from
//! this process with everything embedded (no external resource: it works offline), that plots
//! the loop as the paper's Fig. 3 lays it out (altitude with the reference and the ±0.2 m band;
//! thrust u and Δu), shows the link per direction, the processes as `top` does, the active
//! controller and its parameters, the failsafe and the events; and, with `--web-control`, sends
//! the requests the CLI sends (switch, tune, reference, link, adaptation, takeoff/land).
//!
//! Off the loop's path like the viewer: it only reads the loop's services, polled every 20 ms
//! (nobody notifies it; in real time a publisher drops a sample for it rather than wait, counted
//! as its `rejected`), and keeps the last few minutes in memory for the page, which polls it.
//! The page's requests go through the same control planes as the CLI's, with the same answers.
//!
//! Security: read-only unless `web.control`; then every request that changes something needs
//! the token printed at start (the page takes it from its URL's fragment and sends it as a
//! header, never a cookie), a JSON body (so a cross-site form cannot send one), and, if the
//! browser says where it comes from, this page's own origin; no CORS header is ever sent. The
//! Host header must name this server (a DNS-rebinding page cannot reach it by another name).

use crate::ctl;
use althold_config::config::GraphConfig;
use althold_runtime::control::{
    Answer, ControlOp, ControlRequest, DroneOp, DroneRequest, LinkOp, LinkRequest,
};
use althold_runtime::ports::{self, Rx};
use althold_runtime::runtime::{Beat, NodeArgs, Process, Task};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{
    BAND_M, Command, ControlEvent, LinkEvent, Measurement, SupervisionEvent, direction, event_kind,
    link_cause, state, supervision_kind,
};
use althold_wire::text::{NodeName, SpecText};
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::io::Read as _;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How often the process reads its queues (each holds over a minute of samples).
const POLL_PERIOD: Duration = Duration::from_millis(20);
/// How often it takes a `top` snapshot for the page.
const STATE_PERIOD: Duration = Duration::from_millis(500);
/// Loop points kept per drone for the page: 5 minutes at 65 ms, the longest window it shows.
const KEEP_POINTS: usize = 4_700;
/// Events kept per drone.
const KEEP_EVENTS: usize = 500;
/// HTTP worker threads: the page polls two endpoints; a control request may wait seconds for
/// its answer (a retune's design), and must not stall the plots.
const WORKERS: usize = 4;
/// The largest request body read (a link spec is at most a few hundred bytes).
const MAX_BODY: u64 = 16 * 1024;

const INDEX_HTML: &str = include_str!("../assets/web/index.html");
const APP_JS: &str = include_str!("../assets/web/app.js");
const APP_CSS: &str = include_str!("../assets/web/app.css");
const UPLOT_JS: &str = include_str!("../assets/web/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("../assets/web/uPlot.min.css");
const UPLOT_LICENSE: &str = include_str!("../assets/web/uPlot-LICENSE");

/// The page and what it loads: path, content type, body.
const ASSETS: [(&str, &str, &str); 6] = [
    ("/", "text/html; charset=utf-8", INDEX_HTML),
    ("/app.js", "text/javascript; charset=utf-8", APP_JS),
    ("/app.css", "text/css; charset=utf-8", APP_CSS),
    ("/uplot.js", "text/javascript; charset=utf-8", UPLOT_JS),
    ("/uplot.css", "text/css; charset=utf-8", UPLOT_CSS),
    ("/licenses", "text/plain; charset=utf-8", UPLOT_LICENSE),
];

/// One command with the altitude it answered: a point of the page's plots.
#[derive(Clone, Copy)]
struct Point {
    /// This drone's running count of points (the page asks for those after the last it has).
    n: u64,
    k: u64,
    /// Seconds of graph time since the first point of any drone.
    t_s: f64,
    y_m: f64,
    y_r_m: f64,
    u: f64,
    du: f64,
}

#[derive(Clone, Serialize)]
struct EventView {
    n: u64,
    t_s: f64,
    k: u64,
    text: String,
}

#[derive(Default)]
struct DroneHub {
    points: VecDeque<Point>,
    next_point: u64,
    events: VecDeque<EventView>,
    next_event: u64,
    /// The last ground-side altitude (what the controller answered).
    y_m: f64,
}

/// What the loop-reading task writes and the HTTP workers read.
#[derive(Default)]
struct Hub {
    drones: BTreeMap<u32, DroneHub>,
    /// Graph time of the first point (ns).
    t0_ns: Option<u64>,
    /// The latest `top` snapshot, as JSON.
    snapshot: Option<serde_json::Value>,
    /// Why there is none yet.
    snapshot_error: String,
}

impl Hub {
    fn t_s(&mut self, time_ns: u64) -> f64 {
        let t0 = *self.t0_ns.get_or_insert(time_ns);
        (time_ns as f64 - t0 as f64) * 1e-9
    }

    fn event(&mut self, drone: u32, time_ns: u64, k: u64, text: String) {
        let t_s = self.t_s(time_ns);
        let d = self.drones.entry(drone).or_default();
        d.events.push_back(EventView {
            n: d.next_event,
            t_s,
            k,
            text,
        });
        d.next_event += 1;
        if d.events.len() > KEEP_EVENTS {
            d.events.pop_front();
        }
    }
}

/// One drone's subscriptions.
struct DronePorts {
    id: u32,
    measurements: Rx<Measurement>,
    commands: Rx<Command>,
    events: Rx<ControlEvent>,
    link_events: Rx<LinkEvent>,
}

struct WebTask {
    drones: Vec<DronePorts>,
    supervision: Rx<SupervisionEvent>,
    hub: Arc<Mutex<Hub>>,
    cfg: GraphConfig,
    read: u64,
    /// Samples the publishers dropped for this process (gaps in their numbering).
    missed: u64,
    last_seq: BTreeMap<(u32, u8), u64>,
}

impl WebTask {
    fn count(&mut self, drone: u32, channel: u8, pub_seq: u64) {
        if let Some(&last) = self.last_seq.get(&(drone, channel))
            && pub_seq > last + 1
        {
            self.missed += pub_seq - last - 1;
        }
        self.last_seq.insert((drone, channel), pub_seq);
        self.read += 1;
    }
}

impl Task for WebTask {
    /// One input: the polling period.
    type Input = ();

    fn on_wake(&mut self, (): ()) -> Result<bool> {
        let hub = self.hub.clone();
        let mut hub = hub.lock().unwrap_or_else(|e| e.into_inner());
        let mut seen = Vec::new();
        for d in &self.drones {
            let id = d.id;
            d.measurements.drain(|st, m| {
                seen.push((id, 0, st.pub_seq));
                hub.drones.entry(id).or_default().y_m = m.y_m;
            })?;
            d.commands.drain(|st, c| {
                seen.push((id, 1, st.pub_seq));
                let t_s = hub.t_s(c.meas_time_ns);
                let h = hub.drones.entry(id).or_default();
                let p = Point {
                    n: h.next_point,
                    k: c.seq,
                    t_s,
                    y_m: h.y_m,
                    y_r_m: c.y_r_m,
                    u: c.u,
                    du: c.du,
                };
                h.next_point += 1;
                h.points.push_back(p);
                if h.points.len() > KEEP_POINTS {
                    h.points.pop_front();
                }
            })?;
            d.events.drain(|st, e| {
                seen.push((id, 2, st.pub_seq));
                let text = format!(
                    "{} → {} (Ny = {}, λ = {}, y_r = {} m){}",
                    event_kind::name(e.kind),
                    self.cfg.controller_name(e.controller),
                    e.ny,
                    e.lambda,
                    e.y_r_m,
                    if e.origin == althold_wire::sample::origin::WEB {
                        ", from this page"
                    } else {
                        ""
                    }
                );
                hub.event(id, st.sent_ns, e.k, text);
            })?;
            d.link_events.drain(|st, e| {
                seen.push((id, 3, st.pub_seq));
                let text = format!(
                    "link {} {:?} ({})",
                    direction::name(e.direction),
                    e.spec.as_str(),
                    link_cause::name(e.cause)
                );
                hub.event(id, e.time_ns.max(st.sent_ns), 0, text);
            })?;
        }
        self.supervision.drain(|st, e| {
            let role = Role::from_u32(e.role).map_or("?", Role::name);
            let text = format!("{} ({role})", supervision_kind::name(e.kind));
            hub.event(e.drone_id, e.time_ns.max(st.sent_ns), e.k, text);
        })?;
        drop(hub);
        for (id, ch, seq) in seen {
            self.count(id, ch, seq);
        }
        Ok(true)
    }

    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.read,
            rejected: self.missed,
            fault: 0,
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        tracing::info!(
            read = self.read,
            missed = self.missed,
            "mission control closed"
        );
        Ok(Beat {
            state: state::FINISHED,
            processed: self.read,
            rejected: self.missed,
            fault: 0,
        })
    }
}

/// A random token of 128 bits, as hex.
fn new_token() -> Result<String> {
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .context("cannot read /dev/urandom for the page's token")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// What the HTTP workers share.
struct Site {
    hub: Arc<Mutex<Hub>>,
    graph: String,
    drones: Vec<u32>,
    controllers: Vec<String>,
    /// `Some(token)` when the page may command the graph.
    token: Option<String>,
    /// Host header values that name this server.
    hosts: Vec<String>,
    /// The page's own origin(s), for the Origin check.
    origins: Vec<String>,
    has_gateway: bool,
}

fn header<'a>(req: &'a tiny_http::Request, name: &'static str) -> Option<&'a str> {
    req.headers()
        .iter()
        .find(|h| h.field.equiv(name))
        .map(|h| h.value.as_str())
}

fn respond(req: tiny_http::Request, status: u16, content_type: &str, body: impl Into<Vec<u8>>) {
    let mut r = tiny_http::Response::from_data(body.into()).with_status_code(status);
    for (k, v) in [
        ("Content-Type", content_type),
        ("Cache-Control", "no-store"),
        ("X-Content-Type-Options", "nosniff"),
        ("X-Frame-Options", "DENY"),
        ("Referrer-Policy", "no-referrer"),
        (
            "Content-Security-Policy",
            "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; \
             connect-src 'self'; frame-ancestors 'none'",
        ),
    ] {
        if let Ok(h) = tiny_http::Header::from_bytes(k.as_bytes(), v.as_bytes()) {
            r.add_header(h);
        }
    }
    // A client that went away is not an error of ours.
    let _ = req.respond(r);
}

fn json(req: tiny_http::Request, status: u16, value: &serde_json::Value) {
    respond(req, status, "application/json", value.to_string());
}

/// `{"ok": false, "message": …}` with `status`.
fn refuse(req: tiny_http::Request, status: u16, message: &str) {
    json(
        req,
        status,
        &serde_json::json!({ "ok": false, "message": message }),
    );
}

fn query(url: &str, key: &str) -> Option<String> {
    let q = url.split_once('?')?.1;
    q.split('&').find_map(|kv| {
        let (k, v) = kv.split_once('=')?;
        (k == key).then(|| v.to_string())
    })
}

impl Site {
    fn drone_of(&self, url: &str) -> Result<u32, String> {
        let id = match query(url, "drone") {
            Some(v) => v
                .parse::<u32>()
                .map_err(|_| format!("drone={v:?}: not a drone id"))?,
            None => self.drones[0],
        };
        if self.drones.contains(&id) {
            Ok(id)
        } else {
            Err(format!("there is no drone {id} (drones {:?})", self.drones))
        }
    }

    fn handle(&self, mut req: tiny_http::Request) {
        let url = req.url().to_string();
        let path = url.split('?').next().unwrap_or("").to_string();
        // A page that reached this server by another name (DNS rebinding) is not served.
        let host_ok = header(&req, "Host").is_some_and(|h| self.hosts.iter().any(|x| x == h));
        if !host_ok {
            return refuse(req, 403, "this server answers only to its own address");
        }
        if *req.method() == tiny_http::Method::Get
            && let Some((_, content_type, body)) = ASSETS.iter().find(|a| a.0 == path)
        {
            return respond(req, 200, content_type, *body);
        }
        match (req.method(), path.as_str()) {
            (tiny_http::Method::Get, "/api/info") => {
                let v = serde_json::json!({
                    "graph": self.graph,
                    "drones": self.drones,
                    "controllers": self.controllers,
                    "control": self.token.is_some(),
                    "has_gateway": self.has_gateway,
                    "band_m": BAND_M,
                });
                json(req, 200, &v)
            }
            (tiny_http::Method::Get, "/api/samples") => match self.drone_of(&url) {
                Ok(id) => {
                    let after = query(&url, "after").and_then(|v| v.parse::<u64>().ok());
                    let events_after =
                        query(&url, "events_after").and_then(|v| v.parse::<u64>().ok());
                    let v = self.samples(id, after, events_after);
                    json(req, 200, &v)
                }
                Err(e) => refuse(req, 400, &e),
            },
            (tiny_http::Method::Get, "/api/state") => match self.drone_of(&url) {
                Ok(id) => {
                    let v = self.state(id);
                    json(req, 200, &v)
                }
                Err(e) => refuse(req, 400, &e),
            },
            (tiny_http::Method::Post, p) if p.starts_with("/api/") => {
                if let Err((status, why)) = self.allowed(&req) {
                    return refuse(req, status, &why);
                }
                let mut body = String::new();
                if req
                    .as_reader()
                    .take(MAX_BODY)
                    .read_to_string(&mut body)
                    .is_err()
                {
                    return refuse(req, 400, "the request's body is not UTF-8 text");
                }
                let v: serde_json::Value = match serde_json::from_str(&body) {
                    Ok(v) => v,
                    Err(e) => return refuse(req, 400, &format!("the body is not JSON: {e}")),
                };
                let id = match self.drone_of(&url) {
                    Ok(id) => id,
                    Err(e) => return refuse(req, 400, &e),
                };
                let p = p.to_string();
                match self.command(&p, id, &v) {
                    Ok(message) => {
                        tracing::info!("web: {p} drone {id}: ok: {message}");
                        json(
                            req,
                            200,
                            &serde_json::json!({"ok": true, "message": message}),
                        )
                    }
                    Err(e) => {
                        let message = format!("{e:#}");
                        tracing::info!("web: {p} drone {id}: refused: {message}");
                        refuse(req, 200, &message)
                    }
                }
            }
            _ => refuse(req, 404, "no such page"),
        }
    }

    /// Whether a request may change something: control on, the token, JSON, this origin.
    fn allowed(&self, req: &tiny_http::Request) -> Result<(), (u16, String)> {
        let Some(token) = &self.token else {
            return Err((
                403,
                "this page is read-only (start the graph with `up --web --web-control`)".into(),
            ));
        };
        if header(req, "X-Althold-Token") != Some(token.as_str()) {
            return Err((
                403,
                "no valid token: open the page with the address `up` printed (it ends in \
                 #token=…)"
                    .into(),
            ));
        }
        if let Some(origin) = header(req, "Origin")
            && !self.origins.iter().any(|o| o == origin)
        {
            return Err((403, format!("requests from {origin} are not accepted")));
        }
        let json = header(req, "Content-Type").is_some_and(|c| {
            c.split(';')
                .next()
                .is_some_and(|t| t.trim() == "application/json")
        });
        if !json {
            return Err((
                415,
                "a command's body is JSON (Content-Type: application/json)".into(),
            ));
        }
        Ok(())
    }

    fn samples(&self, id: u32, after: Option<u64>, events_after: Option<u64>) -> serde_json::Value {
        let hub = self.hub.lock().unwrap_or_else(|e| e.into_inner());
        let Some(d) = hub.drones.get(&id) else {
            return serde_json::json!({"next": 0, "samples": [], "events": [], "next_event": 0});
        };
        let samples: Vec<serde_json::Value> = d
            .points
            .iter()
            .filter(|p| after.is_none_or(|a| p.n > a))
            .map(|p| serde_json::json!([p.n, p.k, p.t_s, p.y_m, p.y_r_m, p.u, p.du]))
            .collect();
        let events: Vec<&EventView> = d
            .events
            .iter()
            .filter(|e| events_after.is_none_or(|a| e.n > a))
            .collect();
        serde_json::json!({
            "samples": samples,
            "events": events,
            "next": d.next_point,
            "next_event": d.next_event,
        })
    }

    fn state(&self, id: u32) -> serde_json::Value {
        let hub = self.hub.lock().unwrap_or_else(|e| e.into_inner());
        let Some(s) = &hub.snapshot else {
            return serde_json::json!({"ready": false, "why": hub.snapshot_error});
        };
        let drone = s["drones"]
            .as_array()
            .and_then(|ds| ds.iter().find(|d| d["drone_id"] == id))
            .cloned()
            .unwrap_or(serde_json::Value::Null);
        serde_json::json!({
            "ready": true,
            "graph": s["graph"],
            "running": s["running"],
            "processes": s["processes"],
            "drone": drone,
        })
    }

    /// One command of the page, through the control planes as the CLI sends it.
    fn command(&self, path: &str, id: u32, v: &serde_json::Value) -> Result<String> {
        let graph_name = &self.graph;
        let text = |key: &str| v[key].as_str().map(str::to_string);
        let controller = |request: ControlRequest| -> Result<String> {
            let request = ControlRequest {
                origin: althold_wire::sample::origin::WEB,
                ..request
            };
            let (r, info) = ctl::call(graph_name, id, request)?;
            answered(&r, &info)
        };
        match path {
            "/api/switch" => {
                let name = text("controller").context("give {\"controller\": NAME}")?;
                let (controller_id, node) =
                    match althold_config::config::SwitchTarget::parse(&name)? {
                        althold_config::config::SwitchTarget::Builtin(k) => {
                            (k as u32, NodeName::default())
                        }
                        althold_config::config::SwitchTarget::External(n) => (0, NodeName::cut(&n)),
                    };
                controller(ControlRequest {
                    op: ControlOp::Switch as u32,
                    controller: controller_id,
                    node,
                    ..Default::default()
                })
            }
            "/api/tune" => {
                let ny = v["ny"]
                    .as_i64()
                    .context("give {\"ny\": N, \"lambda\": L}")?;
                let lambda = v["lambda"]
                    .as_f64()
                    .context("give {\"ny\": N, \"lambda\": L}")?;
                if ny < 1 {
                    bail!("Ny = {ny}: the horizon Ny must be >= 1");
                }
                if !(lambda.is_finite() && lambda >= 0.0) {
                    bail!("lambda = {lambda}: lambda must be >= 0");
                }
                controller(ControlRequest {
                    op: ControlOp::Tune as u32,
                    ny: ny as u64,
                    lambda,
                    ..Default::default()
                })
            }
            "/api/ref" => {
                let y_r_m = v["y_r_m"].as_f64().context("give {\"y_r_m\": METRES}")?;
                controller(ControlRequest {
                    op: ControlOp::Reference as u32,
                    y_r_m,
                    ..Default::default()
                })
            }
            "/api/adapt" => {
                let adapt = match text("adapt").as_deref() {
                    Some("on") => 1,
                    Some("off") => 2,
                    _ => bail!("give {{\"adapt\": \"on\"}} or \"off\""),
                };
                controller(ControlRequest {
                    op: ControlOp::Adapt as u32,
                    adapt,
                    ..Default::default()
                })
            }
            "/api/link" => link_command(graph_name, id, v),
            "/api/drone" => {
                let op = match text("op").as_deref() {
                    Some("takeoff") => DroneOp::Takeoff,
                    Some("land") => DroneOp::Land,
                    _ => bail!("give {{\"op\": \"takeoff\"}} or \"land\""),
                };
                let (r, info) = ctl::drone_call(
                    graph_name,
                    id,
                    DroneRequest {
                        op: op as u32,
                        origin: althold_wire::sample::origin::WEB,
                    },
                )?;
                answered(&r, &info)
            }
            other => bail!("no command {other}"),
        }
    }
}

/// `/api/link`: `althold link set|clear|reset`, with the same words and errors.
fn link_command(graph_name: &str, id: u32, v: &serde_json::Value) -> Result<String> {
    let text = |key: &str| v[key].as_str().map(str::to_string);
    let op = match text("op").as_deref().unwrap_or("set") {
        "set" => LinkOp::Set,
        "clear" => LinkOp::Clear,
        "reset" => LinkOp::Reset,
        other => bail!("op {other:?}: set, clear or reset"),
    };
    let (uplink, downlink) = (text("uplink"), text("downlink"));
    if op == LinkOp::Set && uplink.is_none() && downlink.is_none() {
        bail!("give an uplink and/or a downlink spec");
    }
    // The same words and errors as `althold link set`.
    for (name, s) in [("uplink", &uplink), ("downlink", &downlink)] {
        if let Some(s) = s {
            althold_wire::spec::Spec::parse(s)
                .with_context(|| format!("{name} {:?}", althold_wire::spec::shorten(s)))?;
        }
    }
    let spec = |s: &Option<String>| {
        SpecText::new(s.as_deref().unwrap_or("")).context("a spec is longer than the link takes")
    };
    let (r, info) = ctl::link_call(
        graph_name,
        id,
        LinkRequest {
            op: op as u32,
            set_uplink: u32::from(uplink.is_some()),
            set_downlink: u32::from(downlink.is_some()),
            origin: althold_wire::sample::origin::WEB,
            uplink: spec(&uplink)?,
            downlink: spec(&downlink)?,
        },
    )?;
    answered(&r, &info)
}

/// A control plane's answer as the CLI words it: what was done, or why it was refused.
fn answered(r: &impl Answer, info: &ctl::GraphInfo) -> Result<String> {
    if r.is_ok() {
        Ok(format!("{} ({info})", r.message()))
    } else {
        bail!("refused by {info}: {}", r.message())
    }
}

/// Takes a `top` snapshot for the page every [`STATE_PERIOD`] until `stop` is dropped.
fn watch_state(
    graph: String,
    ids: Vec<u32>,
    hub: Arc<Mutex<Hub>>,
    stop: std::sync::mpsc::Receiver<()>,
) {
    let mut top = None;
    loop {
        let started = Instant::now();
        if top.is_none() {
            match crate::top::Top::connect(&graph, ids[0]) {
                Ok(t) => top = Some(t),
                Err(e) => {
                    hub.lock().unwrap_or_else(|e| e.into_inner()).snapshot_error = format!("{e:#}");
                }
            }
        }
        if let Some(t) = top.as_mut() {
            match t
                .snapshot(&ids, Duration::from_millis(20))
                .and_then(|s| Ok(serde_json::to_value(&s)?))
            {
                Ok(v) => hub.lock().unwrap_or_else(|e| e.into_inner()).snapshot = Some(v),
                Err(e) => {
                    hub.lock().unwrap_or_else(|e| e.into_inner()).snapshot_error = format!("{e:#}")
                }
            }
        }
        // Woken at once when the process stops (the sender is dropped).
        match stop.recv_timeout(STATE_PERIOD.saturating_sub(started.elapsed())) {
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            _ => return,
        }
    }
}

/// How long a stopping web process waits for its threads: a snapshot or a control request in
/// flight may wait seconds for a graph that is stopping too, and the launcher kills a process
/// that takes longer than a second to stop (seen in CI: "web did not stop within 1.05s").
const EXIT_GRACE: Duration = Duration::from_millis(400);

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = args.config.clone();
    if args.lockstep {
        bail!(
            "mission control runs in real time only: in lockstep a reader that falls behind would \
             pace the loop"
        );
    }
    let addr = cfg.web.socket_addr()?;
    let first = cfg.graph.drone_id;
    let ids: Vec<u32> = (first..first + args.drones.max(1)).collect();
    let p = Process::new(args, Role::Web)?;
    let node = &p.node;
    let mut drones = Vec::new();
    for &id in &ids {
        drones.push(DronePorts {
            id,
            measurements: ports::open(node, graph::GNC_MEASUREMENT, id)?.subscriber_polled()?,
            commands: ports::open(node, graph::GNC_COMMAND, id)?.subscriber_polled()?,
            events: ports::open(node, graph::GNC_EVENT, id)?.subscriber_polled()?,
            link_events: ports::open(node, graph::LINK_EVENT, id)?.subscriber_polled()?,
        });
    }
    let supervision = ports::open(node, graph::SUPERVISION, first)?.subscriber_polled()?;

    let server = tiny_http::Server::http(addr)
        .map_err(anyhow::Error::from_boxed)
        .with_context(|| format!("web.addr {addr}: cannot listen"))?;
    let bound = server
        .server_addr()
        .to_ip()
        .context("the web server's address")?;
    let token = if cfg.web.control {
        Some(new_token()?)
    } else {
        None
    };
    let mut hosts = vec![bound.to_string()];
    if bound.ip().is_loopback() {
        hosts.push(format!("localhost:{}", bound.port()));
    }
    let origins = hosts.iter().map(|h| format!("http://{h}")).collect();
    let hub = Arc::new(Mutex::new(Hub::default()));
    let site = Arc::new(Site {
        hub: hub.clone(),
        graph: cfg.graph.name.clone(),
        drones: ids.clone(),
        controllers: cfg.controller_names(),
        token: token.clone(),
        hosts,
        origins,
        has_gateway: !cfg.drone.host.is_empty(),
    });
    let server = Arc::new(server);
    let mut workers = Vec::new();
    for _ in 0..WORKERS {
        let (server, site) = (server.clone(), site.clone());
        workers.push(std::thread::spawn(move || {
            while let Ok(req) = server.recv() {
                site.handle(req);
            }
        }));
    }
    let (stop, stopped) = std::sync::mpsc::channel::<()>();
    let state_thread = {
        let (graph, ids, hub) = (cfg.graph.name.clone(), ids.clone(), hub.clone());
        std::thread::spawn(move || watch_state(graph, ids, hub, stopped))
    };
    let mut inputs = p.inputs();
    inputs.every(POLL_PERIOD, ())?;
    p.heartbeat.publish(state::READY, 0, 0)?;
    match &token {
        Some(t) => tracing::info!(
            "mission control at http://{bound}/#token={t} (the token lets the page command the \
             graph: share it only with who may)"
        ),
        None => tracing::info!("mission control at http://{bound}/ (read-only)"),
    }
    let task = WebTask {
        drones,
        supervision,
        hub,
        cfg,
        read: 0,
        missed: 0,
        last_seq: BTreeMap::new(),
    };
    let r = p.drive(task, inputs);
    drop(stop);
    for _ in 0..WORKERS {
        server.unblock();
    }
    // A thread still inside a call after the grace ends with the process.
    let mut threads = workers;
    threads.push(state_thread);
    let deadline = Instant::now() + EXIT_GRACE;
    while threads.iter().any(|t| !t.is_finished()) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    for t in threads.into_iter().filter(|t| t.is_finished()) {
        let _ = t.join();
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_query_is_read_by_key() {
        assert_eq!(
            query("/api/samples?drone=2&after=17", "after").as_deref(),
            Some("17")
        );
        assert_eq!(query("/api/samples?drone=2", "after"), None);
        assert_eq!(query("/api/samples", "drone"), None);
    }

    #[test]
    fn tokens_are_random_hex() {
        let (a, b) = (new_token().unwrap(), new_token().unwrap());
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
    }
}
