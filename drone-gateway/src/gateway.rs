//! The gateway: the drone side of the graph for a real AR.Drone 2.0 (or the emulator), in place of
//! plant-sim. Navdata altitude → `drone/<id>/measurement`; `drone/<id>/command` → `AT*PCMD`.
//!
//! It starts navdata (an init datagram, `general:navdata_demo`, the CTRL ack), keeps the link
//! alive (a PCMD or COMWDG at least every 40 ms: the drone's watchdog trips at 50 ms), resends the
//! init when navdata stops for a second, ignores stale or duplicate navdata by its sequence, takes
//! datagrams only from the drone's address (everything else is dropped and counted), clamps
//! commands to [−1, 1] and refuses non-finite ones. Measurements flow only while the drone reports
//! it is flying (`althold drone takeoff` first). Sample index k = navdata seq − the first flying
//! one, so a lost navdata packet is a gap the controller sees.

use crate::protocol::{self, AtCommand, state};
use althold_services::clock::{DeadlineTimer, monotonic_ns};
use althold_services::control::{self, Answer, DroneResponse, DroneServer, drone_op};
use althold_services::names;
use althold_services::ports::{self, Delivery};
use althold_services::runtime::{
    HEARTBEAT_PERIOD, Heartbeat, NodeArgs, event_loop, wait_for_roles, ws_err,
};
use althold_services::sample::{
    Command, Measurement, NO_COMMAND, Role, SupervisionEvent, state as life, supervision_kind,
};
use anyhow::{Context, Result, anyhow, bail};
use iceoryx2::prelude::*;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant};

/// A std UDP socket the iceoryx2 WaitSet can wait on.
#[derive(Debug)]
struct WaitableUdp {
    socket: UdpSocket,
    fd: FileDescriptor,
}

impl WaitableUdp {
    fn new(socket: UdpSocket) -> Result<Self> {
        socket.set_nonblocking(true)?;
        // Room for bursts (Wi-Fi, or a flood from a stranger) before the kernel drops datagrams
        // the gateway could have counted; the kernel caps it at net.core.rmem_max.
        let size: libc::c_int = 4 << 20;
        // SAFETY: setsockopt on our own socket with a valid int option value.
        unsafe {
            libc::setsockopt(
                socket.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&size as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
        let fd = FileDescriptor::non_owning_new(socket.as_raw_fd())
            .ok_or_else(|| anyhow!("invalid socket descriptor"))?;
        Ok(Self { socket, fd })
    }
}

impl FileDescriptorBased for WaitableUdp {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}
impl SynchronousMultiplexing for WaitableUdp {}

/// Keep-alive period: the drone sets its com-watchdog bit after 50 ms without a command.
const KEEPALIVE: Duration = Duration::from_millis(40);
/// Navdata silence after which the init datagram is sent again.
const NAVDATA_RESTART: Duration = Duration::from_secs(1);

struct Gateway {
    at: UdpSocket,
    at_addr: SocketAddr,
    nav_addr: SocketAddr,
    seq: u32,
    last_at: Instant,
    last_gaz: f32,
    last_cmd_seq: u64,
    first_nav_seq: Option<u32>,
    last_nav_seq: Option<u32>,
    last_nav_at: Instant,
    nav_state: u32,
    nav_times: std::collections::VecDeque<Instant>,
    flying: bool,
    r: DroneResponse,
    /// When the last command from the graph arrived (None before the first one).
    last_cmd_at: Option<Instant>,
    failsafe: u32,
    hold: Duration,
    land_after: Duration,
    events: althold_services::ports::Tx<SupervisionEvent>,
    drone_id: u32,
}

impl Gateway {
    fn send(&mut self, cmd: impl FnOnce(u32) -> AtCommand) -> Result<()> {
        self.seq = self.seq.wrapping_add(1);
        let text = cmd(self.seq).encode();
        self.at
            .send_to(text.as_bytes(), self.at_addr)
            .context("cannot send an AT command")?;
        self.last_at = Instant::now();
        self.r.at_sent += 1;
        Ok(())
    }

    fn pcmd(&mut self, gaz: f32) -> Result<()> {
        self.send(|seq| AtCommand::Pcmd {
            seq,
            flag: 1,
            roll: 0.0,
            pitch: 0.0,
            gaz,
            yaw: 0.0,
        })
    }

    fn event(&self, kind: u32) -> Result<()> {
        let now = monotonic_ns();
        self.events.send(
            &SupervisionEvent {
                time_ns: now,
                k: self.last_nav_seq.unwrap_or(0) as u64,
                kind,
                role: Role::Gateway as u32,
                pid: std::process::id(),
                drone_id: self.drone_id,
                ..Default::default()
            },
            now,
        )
    }

    /// Commands stopped (controller or link dead): hold the last one, then hover (gaz 0), then
    /// land, as the drone would by itself; resume when they return.
    fn failsafe(&mut self) -> Result<()> {
        let Some(t) = self.last_cmd_at else {
            return Ok(());
        };
        let quiet = t.elapsed();
        let next = if quiet > self.land_after {
            supervision_kind::FAILSAFE_LAND
        } else if quiet > self.hold {
            supervision_kind::FAILSAFE_HOVER
        } else {
            return Ok(());
        };
        if next != self.failsafe {
            self.failsafe = next;
            tracing::warn!("failsafe: {}", supervision_kind::name(next));
            self.event(next)?;
            self.last_gaz = 0.0;
            if next == supervision_kind::FAILSAFE_LAND {
                self.send(|seq| AtCommand::Ref {
                    seq,
                    input: protocol::REF_LAND,
                })?;
            }
        }
        Ok(())
    }

    fn keepalive(&mut self) -> Result<()> {
        if self.last_at.elapsed() >= KEEPALIVE {
            if self.flying {
                let g = self.last_gaz;
                self.pcmd(g)?;
            } else {
                self.send(|seq| AtCommand::Comwdg { seq })?;
            }
        }
        Ok(())
    }

    fn state(&self) -> DroneResponse {
        let mut r = self.r;
        r.navdata_rate_hz = self.nav_times.len() as f64;
        r.last_navdata_seq = self.last_nav_seq.unwrap_or(0) as u64;
        r.state = self.nav_state;
        r
    }
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let d = &cfg.drone;
    if d.host.is_empty() {
        bail!("the gateway needs the drone's address (up --drone HOST)");
    }
    let resolve = |port: u16| -> Result<SocketAddr> {
        (d.host.as_str(), port)
            .to_socket_addrs()
            .with_context(|| format!("cannot resolve the drone address {:?}", d.host))?
            .find(|a| a.is_ipv4())
            .ok_or_else(|| anyhow!("no IPv4 address for {:?}", d.host))
    };
    let (at_addr, nav_addr) = (resolve(d.at_port)?, resolve(d.navdata_port)?);
    let local = if at_addr.ip().is_loopback() {
        "127.0.0.1:0"
    } else {
        "0.0.0.0:0"
    };
    let at = UdpSocket::bind(local).context("cannot open the AT socket")?;
    let nav = WaitableUdp::new(UdpSocket::bind(local).context("cannot open the navdata socket")?)?;

    let node = althold_services::node::create(&cfg.graph.name, Role::Gateway, id)?;
    let meas_tx = ports::open::<Measurement>(&node, &names::drone_measurement(id))?
        .publisher(Role::Gateway, Delivery::NeverBlock)?;
    let cmd_rx = ports::open::<Command>(&node, &names::drone_command(id))?.subscriber()?;
    let server = DroneServer::new(&node, &names::drone_control(id))?;
    let heartbeat = Heartbeat::new(&node, Role::Gateway, id)?;
    heartbeat.publish(life::STARTING, 0, 0)?;
    if !wait_for_roles(
        &node,
        &args.wait_for,
        id,
        Duration::from_secs_f64(cfg.graph.connect_timeout_s),
        &heartbeat,
    )? {
        return Ok(());
    }
    heartbeat.publish(life::RUNNING, 0, 0)?;

    let mut gw = Gateway {
        at,
        at_addr,
        nav_addr,
        seq: 0,
        last_at: Instant::now(),
        last_gaz: 0.0,
        last_cmd_seq: NO_COMMAND,
        first_nav_seq: None,
        last_nav_seq: None,
        last_nav_at: Instant::now(),
        nav_state: 0,
        nav_times: std::collections::VecDeque::new(),
        flying: false,
        r: DroneResponse::default(),
        last_cmd_at: None,
        failsafe: 0,
        hold: Duration::from_secs_f64(
            cfg.supervision.failsafe_hold_samples as f64 * cfg.model.ts_s,
        ),
        land_after: Duration::from_secs_f64(cfg.supervision.failsafe_land_after_s),
        events: ports::open::<SupervisionEvent>(&node, names::SUPERVISION)?
            .publisher(Role::Gateway, Delivery::NeverBlock)?,
        drone_id: id,
    };
    gw.r.navdata_port_local = nav
        .socket
        .local_addr()
        .map(|a| a.port() as u32)
        .unwrap_or(0);
    nav.socket
        .send_to(&[1, 0, 0, 0], nav_addr)
        .context("cannot start navdata")?;
    tracing::info!(drone = %d.host, at = %at_addr, navdata = %nav_addr, "gateway started navdata");

    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ws_err)?;
    let g_nav = waitset.attach_notification(&nav).map_err(ws_err)?;
    let g_cmd = waitset
        .attach_notification(cmd_rx.listener()?)
        .map_err(ws_err)?;
    let g_ctl = waitset
        .attach_notification(server.listener())
        .map_err(ws_err)?;
    let timer = DeadlineTimer::new()?;
    let g_timer = waitset.attach_notification(&timer).map_err(ws_err)?;
    let _wake_to_beat = waitset.attach_interval(HEARTBEAT_PERIOD).map_err(ws_err)?;
    timer.arm_at(monotonic_ns() + KEEPALIVE.as_nanos() as u64)?;
    let mut published: u64 = 0;
    let mut buf = [0u8; 4096];
    event_loop(&waitset, "gateway", |attachment| {
        if attachment.has_event_from(&g_nav) {
            while let Ok((n, from)) = nav.socket.recv_from(&mut buf) {
                if from != gw.nav_addr {
                    gw.r.dropped_foreign += 1;
                    continue;
                }
                let nd = match protocol::parse_navdata(&buf[..n]) {
                    Ok(nd) => nd,
                    Err(_) => {
                        gw.r.rejected_navdata += 1;
                        continue;
                    }
                };
                if gw.last_nav_seq.is_some_and(|last| nd.seq <= last) {
                    gw.r.stale_navdata += 1;
                    continue;
                }
                let now = Instant::now();
                gw.last_nav_seq = Some(nd.seq);
                gw.last_nav_at = now;
                gw.nav_state = nd.state;
                gw.flying = nd.state & state::FLYING != 0;
                gw.nav_times.push_back(now);
                while gw
                    .nav_times
                    .front()
                    .is_some_and(|t| now - *t > Duration::from_secs(1))
                {
                    gw.nav_times.pop_front();
                }
                // Bootstrap → ask for demo mode; an ACK → acknowledge it.
                if nd.state & state::NAVDATA_BOOTSTRAP != 0 || nd.demo.is_none() {
                    gw.send(|seq| AtCommand::Config {
                        seq,
                        key: "general:navdata_demo".into(),
                        value: "TRUE".into(),
                    })?;
                }
                if nd.state & state::COMMAND_ACK != 0 {
                    gw.send(|seq| AtCommand::Ctrl {
                        seq,
                        mode: 5,
                        arg: 0,
                    })?;
                }
                let Some(demo) = nd.demo else { continue };
                // The loop runs only in the air: on the ground the altitude says nothing
                // about thrust, and a controller fed y = 0 would wind its thrust up.
                if !gw.flying {
                    continue;
                }
                let first = *gw.first_nav_seq.get_or_insert(nd.seq);
                let t = monotonic_ns();
                let m = Measurement {
                    seq: nd.seq.wrapping_sub(first) as u64,
                    time_ns: t,
                    y_m: demo.altitude_mm as f64 / 1000.0,
                    y_true_m: f64::NAN,
                    applied_u: gw.last_gaz as f64,
                    applied_cmd_seq: gw.last_cmd_seq,
                    drone_id: id,
                    flags: nd.state,
                };
                meas_tx.send(&m, t)?;
                published += 1;
            }
        }
        if attachment.has_event_from(&g_cmd) {
            let mut cmds = Vec::new();
            cmd_rx.drain(|_, c| cmds.push(c))?;
            for c in cmds {
                if !c.u.is_finite() {
                    gw.r.rejected_commands += 1;
                    continue;
                }
                if gw.last_cmd_seq != NO_COMMAND && c.seq <= gw.last_cmd_seq {
                    continue; // stale or duplicated on the link
                }
                let gaz = c.u.clamp(-1.0, 1.0) as f32;
                gw.last_gaz = gaz;
                gw.last_cmd_seq = c.seq;
                gw.last_cmd_at = Some(Instant::now());
                if gw.failsafe != 0 {
                    gw.failsafe = 0;
                    tracing::warn!("failsafe: commands are back");
                    gw.event(supervision_kind::FAILSAFE_RESUME)?;
                }
                gw.pcmd(gaz)?;
            }
        }
        if attachment.has_event_from(&g_ctl) {
            let mut err = None;
            server.drain(|request| {
                let op = request.payload().op;
                let r = match op {
                    drone_op::SHOW => Ok("drone link state"),
                    drone_op::TAKEOFF => gw
                        .send(|seq| AtCommand::Ref {
                            seq,
                            input: protocol::REF_TAKEOFF,
                        })
                        .map(|()| "takeoff sent"),
                    drone_op::LAND => gw
                        .send(|seq| AtCommand::Ref {
                            seq,
                            input: protocol::REF_LAND,
                        })
                        .map(|()| "land sent"),
                    drone_op::EMERGENCY => gw
                        .send(|seq| AtCommand::Ref {
                            seq,
                            input: protocol::REF_EMERGENCY,
                        })
                        .map(|()| "emergency sent: motors cut"),
                    _ => Ok(""),
                };
                let response = match r {
                    Ok("") => gw
                        .state()
                        .with_message(false, &format!("unknown drone request op {op}")),
                    Ok(msg) => gw.state().with_message(true, msg),
                    Err(e) => {
                        let response = gw.state().with_message(false, &format!("{e:#}"));
                        err = Some(e);
                        response
                    }
                };
                control::answer(request, response);
            })?;
            if let Some(e) = err {
                tracing::warn!("drone request failed: {e:#}");
            }
        }
        if attachment.has_event_from(&g_timer) {
            timer.clear();
        }
        gw.failsafe()?;
        gw.keepalive()?;
        if gw.last_nav_at.elapsed() > NAVDATA_RESTART {
            nav.socket
                .send_to(&[1, 0, 0, 0], gw.nav_addr)
                .context("cannot restart navdata")?;
            gw.last_nav_at = Instant::now();
            gw.r.navdata_restarts += 1;
            tracing::warn!(
                "no navdata for {:?}: sent the init datagram again",
                NAVDATA_RESTART
            );
        }
        let next = gw.last_at + KEEPALIVE;
        let wait = next.saturating_duration_since(Instant::now());
        timer.arm_at(monotonic_ns() + wait.as_nanos() as u64)?;
        heartbeat.tick(
            life::RUNNING,
            published,
            gw.r.dropped_foreign + gw.r.rejected_navdata,
        )?;
        Ok(true)
    })?;
    let _ = heartbeat.publish(life::STOPPING, published, gw.r.dropped_foreign);
    tracing::info!(
        navdata = published,
        dropped_foreign = gw.r.dropped_foreign,
        rejected_navdata = gw.r.rejected_navdata,
        at_sent = gw.r.at_sent,
        "gateway stopped"
    );
    Ok(())
}
