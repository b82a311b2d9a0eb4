//! `althold switch|tune|ref|status`: clients of a running graph's control plane.

use althold_runtime::control::DroneOp;
use althold_runtime::control::{ControlClient, ControlOp, ControlRequest, ControlResponse};
use althold_runtime::ports;
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{ControllerKind, Status, state};
use anyhow::{Result, bail};
use core::time::Duration;
use iceoryx2::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;

/// How long a control request may take: a switch is answered within one sample period; a retune
/// also waits for its design.
pub const TIMEOUT: Duration = Duration::from_secs(3);

/// Which graph a client reached: its launcher answers for it.
#[derive(Debug, Clone, Serialize)]
pub struct GraphInfo {
    pub graph: String,
    pub launcher_pid: u32,
    pub run_dir: String,
    pub first_drone: u32,
    pub drones: u32,
    pub has_gateway: bool,
    /// Which part of a split graph runs on this host (from the run's config; `whole` if unread).
    #[serde(skip)]
    pub part: althold_wire::graph::Part,
}

impl std::fmt::Display for GraphInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "graph {:?}, launcher pid {}, run {}",
            self.graph, self.launcher_pid, self.run_dir
        )
    }
}

/// What a request needs of the graph besides the drone id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Needs {
    Nothing,
    /// `althold drone …`: the graph flies a real drone through the gateway.
    Gateway,
    /// `althold plant …`: the graph flies the simulated plant.
    SimulatedPlant,
}

/// Connects to graph `graph` and checks, with its launcher, that drone `id` is one of its drones
/// (and that it has a gateway, if `needs` says so): a wrong id or a graph without a drone fails
/// at once with the reason instead of waiting for an answer that cannot come.
fn connect(graph: &str, id: u32, needs: Needs) -> Result<(Node<ipc::Service>, GraphInfo)> {
    // Refuse before creating anything: a client on a graph that is not running would create
    // the graph's services itself and then wait for an answer that never comes.
    if althold_runtime::node::alive_nodes(graph)? == 0 {
        bail!("no graph named {graph:?} is running (start one with `althold up`, or pass --name)");
    }
    let node = althold_runtime::node::create(graph, Role::Tool, 0)?;
    let r = althold_runtime::control::SupervisorClient::new(&node, graph::SUPERVISOR, 0)
        .and_then(|c| {
            c.call(
                althold_runtime::control::SupervisorRequest::default(),
                TIMEOUT,
            )
        })
        .map_err(|e| {
            anyhow::anyhow!(
                "graph {graph:?} has live processes but its launcher does not answer: {e:#}"
            )
        })?;
    let info = GraphInfo {
        graph: graph.to_string(),
        launcher_pid: r.launcher_pid,
        run_dir: r.run_dir.as_str().to_string(),
        first_drone: r.first_drone,
        drones: r.drones,
        has_gateway: r.has_gateway != 0,
        part: althold_config::config::GraphConfig::from_file(
            &std::path::Path::new(r.run_dir.as_str()).join(crate::launcher::CONFIG_FILE),
        )
        .map_or(althold_wire::graph::Part::Whole, |c| c.tunnel.part),
    };
    let last = info.first_drone + info.drones.max(1) - 1;
    if !(info.first_drone..=last).contains(&id) {
        bail!(
            "{info} has {}: there is no drone {id} (--drone-id)",
            if info.drones <= 1 {
                format!("one drone, id {}", info.first_drone)
            } else {
                format!("drones {} to {last}", info.first_drone)
            }
        );
    }
    if needs == Needs::Gateway {
        // A ground part has no gateway: it is on the drone host.
        served_on_this_host(&info, graph::DRONE_CONTROL.spec())?;
    }
    if needs == Needs::Gateway && !info.has_gateway {
        bail!(
            "{info} flies the simulated plant: there is no drone gateway to command (start the \
             graph with `althold up --drone HOST`)"
        );
    }
    if needs == Needs::SimulatedPlant {
        // A ground part has no plant: it is on the drone host.
        served_on_this_host(&info, graph::PLANT_CONTROL.spec())?;
    }
    if needs == Needs::SimulatedPlant && info.has_gateway {
        bail!(
            "{info} flies a drone through the gateway (a real AR.Drone 2.0 or `althold \
             emulate-drone`): its dynamics are not althold's to change; `althold plant` changes \
             the simulated drone of a graph started without --drone"
        );
    }
    Ok((node, info))
}

/// Sends one request to drone `id`'s simulated plant and returns its answer.
pub fn plant_call(
    graph: &str,
    id: u32,
    request: althold_runtime::control::PlantRequest,
) -> Result<(althold_runtime::control::PlantResponse, GraphInfo)> {
    ask(
        graph,
        id,
        graph::PLANT_CONTROL,
        Needs::SimulatedPlant,
        request,
        TIMEOUT,
    )
}

/// Sends one request to drone `id`'s controller and returns its answer.
pub fn call(graph: &str, id: u32, request: ControlRequest) -> Result<(ControlResponse, GraphInfo)> {
    ask(
        graph,
        id,
        graph::GNC_CONTROL,
        Needs::Nothing,
        request,
        TIMEOUT,
    )
}

/// Sends `request` on control plane `plane` of drone `id` of a live graph and waits up to
/// `timeout` for the answer.
fn ask<Req: althold_wire::graph::Wire, Resp: althold_wire::graph::Wire>(
    graph: &str,
    id: u32,
    plane: althold_wire::graph::ControlPlane<Req, Resp>,
    needs: Needs,
    request: Req,
    timeout: Duration,
) -> Result<(Resp, GraphInfo)> {
    let (node, info) = connect(graph, id, needs)?;
    served_on_this_host(&info, plane.spec())?;
    let client = althold_runtime::control::Client::new(&node, plane, id)?;
    Ok((client.call(request, timeout)?, info))
}

/// Refuses at once a request to a control plane whose server runs on the other host of a split
/// graph: request-response does not cross the tunnel, so no answer could come.
fn served_on_this_host(info: &GraphInfo, plane: &althold_wire::graph::ServiceSpec) -> Result<()> {
    use althold_wire::graph::Part;
    let part = info.part;
    if part == Part::Whole || plane.subscribers.iter().any(|r| r.spec().side.on(part)) {
        return Ok(());
    }
    let other = if part == Part::Drone {
        "ground"
    } else {
        "drone"
    };
    bail!(
        "{info} is the {} part of a split graph: {:?} is served on the {other} host (requests \
         do not cross the tunnel); run this command there",
        part.name(),
        plane.template
    )
}

#[derive(Debug, Serialize)]
pub struct ProcessHealth {
    pub role: String,
    /// An external node's `[[node]]` name.
    pub node: Option<String>,
    pub drone_id: u32,
    pub pid: u32,
    pub state: String,
    /// Time since its last heartbeat.
    pub last_heartbeat_ms: f64,
    pub healthy: bool,
    pub processed: u64,
    pub rejected: u64,
    /// Times the supervisor restarted this process's role (with many drones: all drones'
    /// processes of the role together; the supervisor counts per role).
    pub restarts: u32,
    /// What keeps it from doing all of its work although it runs (the recorder: recording
    /// stopped, and why), if anything.
    pub fault: Option<String>,
}

impl ProcessHealth {
    /// One word for `status` and `top`: FAULT, ok, waiting (still starting, its heartbeats
    /// fresh: e.g. a drone part's plant waiting for its ground part) or STALE.
    pub fn health_label(&self) -> &'static str {
        if self.fault.is_some() {
            "FAULT"
        } else if self.healthy {
            "ok"
        } else if self.state == state_name(state::STARTING) && self.last_heartbeat_ms < 1000.0 {
            "waiting"
        } else {
            "STALE"
        }
    }
}

#[derive(Debug, Serialize)]
pub struct StatusReport {
    pub graph: String,
    pub launcher_pid: u32,
    pub run_dir: String,
    pub drone_id: u32,
    pub controller: String,
    pub ny: u64,
    pub lambda: f64,
    pub kp: f64,
    pub switches: u64,
    pub retunes: u64,
    pub reference_m: f64,
    pub last_k: Option<u64>,
    pub last_y_m: f64,
    pub last_u: f64,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub processes: Vec<ProcessHealth>,
    /// External controllers: samples the active one missed (the fallback answered), proposals
    /// refused or clamped, automatic fallbacks and why the last one happened.
    pub external_misses: u64,
    pub external_refused: u64,
    pub external_fallbacks: u64,
    pub last_fallback: Option<String>,
    /// The gateway's view of a real drone's link, when the graph flies one.
    pub drone_link: Option<DroneView>,
    /// Accepted measurements more than 0.2 m from the reference in force.
    pub out_of_band: u64,
    /// The real-time loop's round trip so far (the plant's heartbeat), when it has one.
    pub loop_p50_us: Option<u32>,
    pub loop_p99_us: Option<u32>,
    /// The drone side's failsafe: none, holding, hovering or landing.
    pub failsafe: String,
}

/// The name of a failsafe state as a heartbeat carries it ([`Status::failsafe`]).
pub fn failsafe_name(code: u32) -> &'static str {
    use althold_wire::sample::supervision_kind as k;
    match code {
        0 => "none",
        k::FAILSAFE_HOLD => "holding",
        k::FAILSAFE_HOVER => "hovering",
        k::FAILSAFE_LAND => "landing",
        _ => "unknown",
    }
}

fn state_name(s: u32) -> &'static str {
    match s {
        state::STARTING => "starting",
        state::READY => "ready",
        state::RUNNING => "running",
        state::FINISHED => "finished",
        state::STOPPING => "stopping",
        _ => "unknown",
    }
}

/// The controller's state plus every process's last heartbeat (listened to for 0.5 s).
pub fn status(graph: &str, id: u32) -> Result<StatusReport> {
    let mut w = Watch::connect(graph, id)?;
    let controller = w.controller(id)?;
    // Heartbeats come every 200 ms; 2.5 periods see each process at least twice.
    w.listen(Duration::from_millis(500))?;
    w.report(id, &controller)
}

/// A client that watches a running graph (`status`, `top`): it stays subscribed to the
/// heartbeats and keeps the last one of every process, and asks the control planes on demand.
pub struct Watch {
    node: Node<ipc::Service>,
    pub info: GraphInfo,
    status_rx: ports::Rx<Status>,
    latest: BTreeMap<(u32, u32, u32), Status>,
    controllers: BTreeMap<u32, ControlClient>,
    links: BTreeMap<u32, althold_runtime::control::LinkClient>,
    supervisor: althold_runtime::control::SupervisorClient,
}

impl Watch {
    /// Connects to graph `graph` (drone `id` must be one of its drones).
    pub fn connect(graph: &str, id: u32) -> Result<Watch> {
        let (node, info) = connect(graph, id, Needs::Nothing)?;
        let status_rx = ports::open(&node, graph::STATUS, 0)?.subscriber()?;
        let supervisor =
            althold_runtime::control::SupervisorClient::new(&node, graph::SUPERVISOR, 0)?;
        Ok(Watch {
            node,
            info,
            status_rx,
            latest: BTreeMap::new(),
            controllers: BTreeMap::new(),
            links: BTreeMap::new(),
            supervisor,
        })
    }

    /// Takes the heartbeats that came, for `d` (zero: only those already queued).
    pub fn listen(&mut self, d: Duration) -> Result<()> {
        let start = std::time::Instant::now();
        loop {
            let latest = &mut self.latest;
            self.status_rx.drain(|_, s| {
                latest.insert((s.role, s.drone_id, s.pid), s);
            })?;
            if start.elapsed() >= d
                || althold_runtime::runtime::sleep_or_stop(&self.node, Duration::from_millis(20))
            {
                return Ok(());
            }
        }
    }

    /// The last heartbeats, one per (role, drone, pid) that ever beat.
    pub fn heartbeats(&self) -> impl Iterator<Item = &Status> {
        self.latest.values()
    }

    /// Drone `id`'s controller state.
    pub fn controller(&mut self, id: u32) -> Result<ControlResponse> {
        self.controller_within(id, TIMEOUT)
    }

    /// Drone `id`'s controller state, if it answers within `timeout`.
    pub fn controller_within(&mut self, id: u32, timeout: Duration) -> Result<ControlResponse> {
        if !self.controllers.contains_key(&id) {
            served_on_this_host(&self.info, graph::GNC_CONTROL.spec())?;
            let c = ControlClient::new(&self.node, graph::GNC_CONTROL, id)?;
            self.controllers.insert(id, c);
        }
        Ok(self.controllers[&id].call(
            ControlRequest {
                op: ControlOp::Status as u32,
                ..Default::default()
            },
            timeout,
        )?)
    }

    /// Drone `id`'s self-tuning GMVSS as `althold adapt status` says it; None where the graph
    /// runs no estimator (or the controller does not answer within `timeout`).
    pub fn adapt_status(&mut self, id: u32, timeout: Duration) -> Option<String> {
        use althold_runtime::control::Answer;
        let c = self.controllers.get(&id)?;
        let r = c
            .call(
                ControlRequest {
                    op: ControlOp::Adapt as u32,
                    ..Default::default()
                },
                timeout,
            )
            .ok()?;
        r.is_ok().then(|| r.message().to_string())
    }

    /// Drone `id`'s link: both directions' specs and counters, if it answers within `timeout`.
    pub fn link(&mut self, id: u32, timeout: Duration) -> Result<LinkView> {
        if !self.links.contains_key(&id) {
            served_on_this_host(&self.info, graph::LINK_CONTROL.spec())?;
            let c = althold_runtime::control::LinkClient::new(&self.node, graph::LINK_CONTROL, id)?;
            self.links.insert(id, c);
        }
        let r = self.links[&id].call(
            althold_runtime::control::LinkRequest {
                op: althold_runtime::control::LinkOp::Show as u32,
                ..Default::default()
            },
            timeout,
        )?;
        Ok(link_view(&r))
    }

    /// The report of drone `id` with controller state `r`, from the heartbeats taken so far.
    pub fn report(&mut self, id: u32, r: &ControlResponse) -> Result<StatusReport> {
        let info = &self.info;
        let supervisor = self
            .supervisor
            .call(
                althold_runtime::control::SupervisorRequest::default(),
                Duration::from_millis(500),
            )
            .ok();
        // A node started by hand is not the supervisor's: the controller knows it by its
        // proposals (in the order of the run's controller nodes).
        let run_config = althold_config::config::GraphConfig::from_file(
            &std::path::Path::new(&info.run_dir).join(crate::launcher::CONFIG_FILE),
        )
        .ok();
        let who = Who::new(supervisor, run_config.as_ref(), r);
        let now = althold_runtime::clock::monotonic_ns();
        let latest = who.live_beats(&self.latest, info.first_drone, now);
        // Drone `id`'s drone side (plant or gateway): its loop figures and failsafe.
        let drone_side = latest
            .values()
            .filter(|s| {
                s.drone_id == id && (s.role == Role::Plant as u32 || s.role == Role::Gateway as u32)
            })
            .max_by_key(|s| s.wall_ns)
            .copied();
        let processes: Vec<ProcessHealth> = latest.values().map(|s| who.health(s, now)).collect();
        let has_gateway = processes.iter().any(|p| p.role == "gateway");
        Ok(StatusReport {
            graph: info.graph.to_string(),
            launcher_pid: info.launcher_pid,
            run_dir: info.run_dir.clone(),
            drone_id: id,
            // External controllers are named by the run's config (the effective one, in the run
            // folder); the wire id alone says only "the n-th".
            controller: run_config.as_ref().map_or_else(
                || ControllerKind::name_of(r.active).to_string(),
                |c| c.controller_name(r.active),
            ),
            external_misses: r.ext_misses,
            external_refused: r.ext_refused,
            external_fallbacks: r.ext_fallbacks,
            last_fallback: {
                use althold_runtime::control::Answer;
                (r.message() != "status").then(|| r.message().to_string())
            },
            ny: r.ny,
            lambda: r.lambda,
            kp: r.kp,
            switches: r.switches,
            retunes: r.retunes,
            reference_m: r.y_r_m,
            last_k: (r.last_seq != u64::MAX).then_some(r.last_seq),
            last_y_m: r.last_y_m,
            last_u: r.last_u,
            out_of_band: r.out_of_band,
            loop_p50_us: drone_side
                .filter(|s| s.loop_p50_us > 0)
                .map(|s| s.loop_p50_us),
            loop_p99_us: drone_side.filter(|s| s.detail > 0).map(|s| s.detail),
            failsafe: failsafe_name(drone_side.map_or(0, |s| s.failsafe)).to_string(),
            drone_link: has_gateway.then(|| drone_link(&self.node, id)).flatten(),
            processes,
        })
    }
}

/// Drone `id`'s link to the real drone, as its gateway shows it, if it answers.
fn drone_link(node: &Node<ipc::Service>, id: u32) -> Option<DroneView> {
    althold_runtime::control::DroneClient::new(node, graph::DRONE_CONTROL, id)
        .and_then(|c| {
            c.call(
                althold_runtime::control::DroneRequest {
                    op: DroneOp::Show as u32,
                    origin: 0,
                },
                TIMEOUT,
            )
        })
        .ok()
        .map(|r| drone_view(&r))
}

/// Which process is which: the supervisor's live pids and external nodes, and the nodes the
/// controller knows by their proposals.
struct Who {
    supervisor: Option<althold_runtime::control::SupervisorResponse>,
    /// External nodes: one role, many processes; the supervisor lists them by name.
    node_names: Vec<String>,
    /// (pid, name) of the external controllers proposing, started by hand or not.
    proposing: Vec<(u32, String)>,
}

impl Who {
    fn new(
        supervisor: Option<althold_runtime::control::SupervisorResponse>,
        run_config: Option<&althold_config::config::GraphConfig>,
        r: &ControlResponse,
    ) -> Self {
        let node_names: Vec<String> = supervisor
            .map(|r| {
                r.node_names
                    .as_str()
                    .split(',')
                    .filter(|n| !n.is_empty())
                    .map(str::to_string)
                    .collect()
            })
            .unwrap_or_default();
        let proposing: Vec<(u32, String)> = run_config
            .iter()
            .flat_map(|c| {
                c.external_controllers()
                    .map(|n| n.name.clone())
                    .collect::<Vec<_>>()
            })
            .zip(r.external_pids)
            .filter(|(_, pid)| *pid != 0)
            .map(|(name, pid)| (pid, name))
            .collect();
        Who {
            supervisor,
            node_names,
            proposing,
        }
    }

    /// Figures per role come in arrays indexed by Role::index; an unknown role has none.
    fn slot(role: u32) -> Option<usize> {
        Role::from_u32(role).map(Role::index)
    }

    fn live_pid(&self, role: u32) -> Option<u32> {
        self.supervisor
            .zip(Self::slot(role))
            .map(|(r, i)| r.pids[i])
    }

    fn node_of(&self, pid: u32) -> Option<String> {
        self.supervisor
            .and_then(|r| {
                let i = r.node_pids.iter().position(|&p| p != 0 && p == pid)?;
                self.node_names.get(i).cloned()
            })
            .or_else(|| {
                self.proposing
                    .iter()
                    .find(|(p, _)| *p == pid)
                    .map(|(_, name)| name.clone())
            })
    }

    /// Only the live process of each role: a restarted one leaves its predecessor's last beat.
    fn live_beats(
        &self,
        latest: &BTreeMap<(u32, u32, u32), Status>,
        first_drone: u32,
        now: u64,
    ) -> BTreeMap<(u32, u32, u32), Status> {
        let mut latest = latest.clone();
        let external = Role::External as u32;
        // The newest beat of each (role, drone): the supervisor names the live pids of the first
        // drone's processes only; of another drone's, a restarted one's predecessor beat last
        // before it.
        let mut newest: BTreeMap<(u32, u32), u64> = BTreeMap::new();
        for ((role, drone, _), s) in &latest {
            let t = newest.entry((*role, *drone)).or_default();
            *t = (*t).max(s.wall_ns);
        }
        latest.retain(|(role, drone, pid), s| {
            if *role == external {
                // Launched ones by the supervisor's list; one started by hand while it beats.
                self.node_of(*pid).is_some() || now.saturating_sub(s.wall_ns) < 1_000_000_000
            } else if *drone == first_drone {
                self.live_pid(*role).is_none_or(|p| p == 0 || p == *pid)
            } else {
                newest.get(&(*role, *drone)) == Some(&s.wall_ns)
            }
        });
        latest
    }

    /// One process's health from its last beat `s`, at `now`.
    fn health(&self, s: &Status, now: u64) -> ProcessHealth {
        let external = Role::External as u32;
        let age_ms = now.saturating_sub(s.wall_ns) as f64 / 1e6;
        ProcessHealth {
            role: Role::from_u32(s.role)
                .map_or("unknown", Role::name)
                .to_string(),
            node: (s.role == external).then(|| self.node_of(s.pid)).flatten(),
            drone_id: s.drone_id,
            pid: s.pid,
            state: state_name(s.state).to_string(),
            last_heartbeat_ms: age_ms,
            healthy: age_ms < 1000.0
                && matches!(s.state, state::READY | state::RUNNING)
                && s.fault == 0,
            processed: s.processed,
            rejected: s.rejected,
            restarts: if s.role == external {
                self.supervisor
                    .and_then(|r| {
                        let i = r.node_pids.iter().position(|&p| p == s.pid)?;
                        Some(r.node_restarts[i])
                    })
                    .unwrap_or(0)
            } else {
                self.supervisor
                    .zip(Self::slot(s.role))
                    .map_or(0, |(r, i)| r.restarts[i])
            },
            fault: (s.fault != 0)
                .then(|| althold_wire::sample::RecorderFault::describe(s.fault).to_string()),
        }
    }
}

pub fn render_status(s: &StatusReport) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "graph {:?}, drone {} (launcher pid {}, run {})",
        s.graph, s.drone_id, s.launcher_pid, s.run_dir
    );
    let _ = writeln!(
        out,
        "controller: {} (GMVSS Ny = {}, lambda = {:?}; P kp = {:?}), {} switches, {} retunes",
        s.controller, s.ny, s.lambda, s.kp, s.switches, s.retunes
    );
    let _ = writeln!(
        out,
        "reference: {:?} m, {} samples out of the ±0.2 m band, failsafe {}",
        s.reference_m, s.out_of_band, s.failsafe
    );
    if let (Some(p50), Some(p99)) = (s.loop_p50_us, s.loop_p99_us) {
        let _ = writeln!(out, "loop round trip: p50 {p50} us, p99 {p99} us");
    }
    match s.last_k {
        Some(k) => {
            let _ = writeln!(
                out,
                "last sample: k = {k}, y = {:.4} m, u = {:.4}",
                s.last_y_m, s.last_u
            );
        }
        None => {
            let _ = writeln!(out, "last sample: none yet");
        }
    }
    if s.external_misses + s.external_refused + s.external_fallbacks > 0 {
        let _ = writeln!(
            out,
            "external controllers: {} missed samples (the fallback answered), {} proposals refused or clamped, {} fallbacks",
            s.external_misses, s.external_refused, s.external_fallbacks
        );
    }
    if let Some(why) = &s.last_fallback {
        let _ = writeln!(out, "last fallback: {why}");
    }
    if let Some(d) = &s.drone_link {
        out.push_str(&render_drone(d));
    }
    let _ = writeln!(out, "processes:");
    for p in &s.processes {
        let _ = writeln!(
            out,
            "  {:<10} pid {:>7}  {:<8} {:>7.0} ms ago  {:<5}  processed {} rejected {} restarts {}",
            p.node.as_deref().unwrap_or(&p.role),
            p.pid,
            p.state,
            p.last_heartbeat_ms,
            p.health_label(),
            p.processed,
            p.rejected,
            p.restarts
        );
        if let Some(f) = &p.fault {
            let _ = writeln!(
                out,
                "             {f} ({} messages not recorded)",
                p.rejected
            );
        }
    }
    out
}

/// Sends one request to drone `id`'s link and returns its answer.
pub fn link_call(
    graph: &str,
    id: u32,
    request: althold_runtime::control::LinkRequest,
) -> Result<(althold_runtime::control::LinkResponse, GraphInfo)> {
    ask(
        graph,
        id,
        graph::LINK_CONTROL,
        Needs::Nothing,
        request,
        TIMEOUT,
    )
}

#[derive(Debug, Serialize)]
pub struct LinkDirectionView {
    pub spec: String,
    pub sent: u64,
    pub delivered: u64,
    pub dropped_by_model: u64,
    pub dropped_by_limit: u64,
    pub duplicated: u64,
    pub reordered: u64,
    pub queued: u64,
    /// In flight longer than the spec in force delays a sample (an earlier spec's, a rate's).
    pub overdue: u64,
    /// Released earlier than due by changes of spec (`link set`, `--clear`, `--reset`).
    pub released_early: u64,
    pub delay_mean_ms: f64,
    pub delay_p50_ms: f64,
    pub delay_p99_ms: f64,
}

#[derive(Debug, Serialize)]
pub struct LinkView {
    pub uplink: LinkDirectionView,
    pub downlink: LinkDirectionView,
}

fn direction_view(d: &althold_runtime::control::LinkDirection) -> LinkDirectionView {
    LinkDirectionView {
        spec: d.spec.as_str().to_string(),
        sent: d.sent,
        delivered: d.delivered,
        dropped_by_model: d.dropped_model,
        dropped_by_limit: d.dropped_limit,
        duplicated: d.duplicated,
        reordered: d.reordered,
        queued: d.queued,
        overdue: d.overdue,
        released_early: d.released_early,
        delay_mean_ms: d.delay_mean_ms,
        delay_p50_ms: d.delay_p50_ms,
        delay_p99_ms: d.delay_p99_ms,
    }
}

pub fn link_view(r: &althold_runtime::control::LinkResponse) -> LinkView {
    LinkView {
        uplink: direction_view(&r.uplink),
        downlink: direction_view(&r.downlink),
    }
}

pub fn render_link(v: &LinkView) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    for (name, d) in [
        ("uplink (commands)", &v.uplink),
        ("downlink (measurements)", &v.downlink),
    ] {
        let spec = if d.spec.is_empty() {
            "clean (no impairment)"
        } else {
            d.spec.as_str()
        };
        let _ = writeln!(out, "{name}: {spec}");
        let _ = writeln!(
            out,
            "  sent {}  delivered {}  dropped by model {}  dropped by limit {}  released early by changes {}  duplicated {}  reordered {}  in flight {} ({} overdue)",
            d.sent,
            d.delivered,
            d.dropped_by_model,
            d.dropped_by_limit,
            d.released_early,
            d.duplicated,
            d.reordered,
            d.queued,
            d.overdue
        );
        let _ = writeln!(
            out,
            "  delay mean {:.3} ms  p50 {:.3} ms  p99 {:.3} ms (last 4096 samples)",
            d.delay_mean_ms, d.delay_p50_ms, d.delay_p99_ms
        );
    }
    out
}

/// Sends one request to drone `id`'s gateway and returns its answer.
pub fn drone_call(
    graph: &str,
    id: u32,
    request: althold_runtime::control::DroneRequest,
) -> Result<(althold_runtime::control::DroneResponse, GraphInfo)> {
    // A takeoff or land is answered once the drone shows it took effect.
    let timeout = althold_drone_gateway::gateway::REF_TIMEOUT + Duration::from_secs(2);
    ask(
        graph,
        id,
        graph::DRONE_CONTROL,
        Needs::Gateway,
        request,
        timeout,
    )
}

#[derive(Debug, Serialize)]
pub struct DroneView {
    pub navdata_rate_hz: f64,
    pub last_navdata_seq: u64,
    pub state_bits: u32,
    pub flying: bool,
    pub com_watchdog: bool,
    pub emergency: bool,
    pub navdata_port_local: u32,
    pub dropped_foreign: u64,
    pub rejected_navdata: u64,
    pub stale_navdata: u64,
    pub rejected_commands: u64,
    pub at_sent: u64,
    pub navdata_restarts: u64,
    pub at_resyncs: u64,
}

pub fn drone_view(r: &althold_runtime::control::DroneResponse) -> DroneView {
    use althold_drone_gateway::protocol::state;
    DroneView {
        navdata_rate_hz: r.navdata_rate_hz,
        last_navdata_seq: r.last_navdata_seq,
        state_bits: r.state,
        flying: r.state & state::FLYING != 0,
        com_watchdog: r.state & state::COM_WATCHDOG != 0,
        emergency: r.state & state::EMERGENCY != 0,
        navdata_port_local: r.navdata_port_local,
        dropped_foreign: r.dropped_foreign,
        rejected_navdata: r.rejected_navdata,
        stale_navdata: r.stale_navdata,
        rejected_commands: r.rejected_commands,
        at_sent: r.at_sent,
        navdata_restarts: r.navdata_restarts,
        at_resyncs: r.at_resyncs,
    }
}

pub fn render_drone(v: &DroneView) -> String {
    format!(
        "drone link: navdata {:.0} Hz, last seq {}, state {:#010x} (flying {}, com watchdog {}, emergency {})\n  \
         AT commands sent {}, AT sequence resyncs {}, navdata restarts {}, dropped from foreign senders {}, bad navdata {}, \
         stale navdata {}, refused commands {}; gateway navdata port {}\n",
        v.navdata_rate_hz,
        v.last_navdata_seq,
        v.state_bits,
        v.flying,
        v.com_watchdog,
        v.emergency,
        v.at_sent,
        v.at_resyncs,
        v.navdata_restarts,
        v.dropped_foreign,
        v.rejected_navdata,
        v.stale_navdata,
        v.rejected_commands,
        v.navdata_port_local
    )
}
