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
use althold_runtime::clock::{DeadlineTimer, monotonic_ns};
use althold_runtime::control::{self, Answer, DroneOp, DroneResponse, DroneServer};
use althold_runtime::ports::{Rx, Tx};
use althold_runtime::runtime::{Beat, Detail, NodeArgs, Process, Task};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{
    Measurement, NO_COMMAND, SupervisionEvent, state as life, supervision_kind,
};
use anyhow::{Context, Result, anyhow, bail};
use iceoryx2::prelude::*;
use std::net::{SocketAddr, UdpSocket};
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
        // Best effort: a smaller buffer only means the kernel drops sooner.
        let _ = rustix::net::sockopt::set_socket_recv_buffer_size(&socket, 4 << 20);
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

/// Keep-alive period: well inside any watchdog (the developer guide asks for a command at least
/// every 2 s and recommends one every 30 ms).
const KEEPALIVE: Duration = Duration::from_millis(40);
/// Navdata silence after which the init datagram is sent again.
const NAVDATA_RESTART: Duration = Duration::from_secs(1);
/// ... and while the drone flies, sooner: navdata at 15 Hz or more that stops for this long
/// is lost, or another client on the drone's network asked for it (the AR.Drone streams
/// navdata to a client that sends it a datagram): asking again takes it back.
const NAVDATA_LOST_FLYING: Duration = Duration::from_millis(300);
/// Navdata packets in a row with the com-watchdog bit set, although the gateway keeps sending,
/// after which it takes the drone to be ignoring its AT sequence (a datagram with a higher
/// sequence number from someone else took over) and resets the sequence to 1.
const WATCHDOG_PACKETS: u32 = 3;
/// At most one such resync per this long.
const RESYNC_EVERY: Duration = Duration::from_secs(1);
/// A takeoff or land whose effect the navdata does not show after this long is sent again with
/// the sequence reset to 1 ...
const REF_RESEND_AFTER: Duration = Duration::from_millis(1000);
/// ... and after this long the request fails.
pub const REF_TIMEOUT: Duration = Duration::from_millis(3000);
/// A clean stop with the drone flying: how long to hover before landing, and to wait for the
/// drone to report it landed.
const STOP_HOVER: Duration = Duration::from_millis(500);
const STOP_LAND_TIMEOUT: Duration = Duration::from_secs(6);

/// A takeoff or land request waiting for the navdata to show its effect.
struct PendingRef {
    request: control::Pending<althold_runtime::control::DroneRequest, DroneResponse>,
    op: DroneOp,
    sent: Instant,
    resent: bool,
    /// The newest navdata seq when it was sent: only later packets (two on, so that one
    /// generated before the command arrived is not taken) can show its effect.
    nav_seq_at_send: u32,
}

struct Gateway {
    at: UdpSocket,
    at_addr: SocketAddr,
    nav_addr: SocketAddr,
    seq: u32,
    last_at: Instant,
    last_gaz: f32,
    /// Who asks for the control request being served ([`althold_wire::sample::origin`]):
    /// the `code` of a commanded action's event.
    request_origin: u32,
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
    events: althold_runtime::ports::Tx<SupervisionEvent>,
    drone_id: u32,
    /// Navdata in a row showing the com-watchdog bit while the gateway was sending.
    watchdog_packets: u32,
    last_resync: Option<Instant>,
    pending: Option<PendingRef>,
    /// Set by a commanded land or emergency, cleared once the navdata confirms a commanded
    /// takeoff: the failsafe is disarmed meanwhile.
    grounded_on_request: bool,
}

impl Gateway {
    /// The next command goes out with sequence number 1, which the AR.Drone takes as a reset of
    /// its sequence counter: the way back after a foreign datagram with a huge sequence number
    /// made the drone ignore every later command.
    fn resync(&mut self, why: &str) -> Result<()> {
        self.seq = 0;
        self.r.at_resyncs += 1;
        self.last_resync = Some(Instant::now());
        self.watchdog_packets = 0;
        tracing::warn!(
            "the drone stopped following the gateway's AT commands ({why}): reset the AT \
             sequence to 1 (resync {})",
            self.r.at_resyncs
        );
        let count = self.r.at_resyncs as u32;
        self.event_with(supervision_kind::AT_RESYNC, count)?;
        self.send(|seq| AtCommand::Comwdg { seq })
    }

    /// Called on every navdata packet: the drone shows its com-watchdog bit although the gateway
    /// has been sending all along, so its commands are not being taken.
    fn check_following(&mut self) -> Result<()> {
        let sending = self.last_at.elapsed() < 2 * KEEPALIVE;
        if self.nav_state & state::COM_WATCHDOG != 0 && sending && self.r.at_sent > 0 {
            self.watchdog_packets += 1;
        } else {
            self.watchdog_packets = 0;
        }
        if self.watchdog_packets >= WATCHDOG_PACKETS
            && self.last_resync.is_none_or(|t| t.elapsed() >= RESYNC_EVERY)
        {
            self.resync("com-watchdog bit set while sending")?;
            // A takeoff or land sent into the ignored sequence goes again, in the new one.
            if let Some(op) = self.pending.as_ref().filter(|p| !p.resent).map(|p| p.op) {
                self.send_ref(op)?;
                if let Some(p) = self.pending.as_mut() {
                    p.resent = true;
                }
            }
        }
        Ok(())
    }

    /// Answers a takeoff or land once the navdata shows it took effect; resends it once with the
    /// sequence reset; fails it after [`REF_TIMEOUT`].
    fn finish_pending(&mut self) -> Result<()> {
        let Some(p) = &self.pending else {
            return Ok(());
        };
        let flying = self.flying;
        // Only what fresh navdata says counts: no navdata is no evidence of a landing.
        let fresh = self
            .nav_times
            .back()
            .is_some_and(|t| t.elapsed() < Duration::from_millis(500))
            && self
                .last_nav_seq
                .is_some_and(|s| s > p.nav_seq_at_send.saturating_add(1));
        let done = fresh
            && match p.op {
                DroneOp::Takeoff => flying,
                _ => !flying,
            };
        let (op, sent, resent) = (p.op, p.sent, p.resent);
        let verb = if op == DroneOp::Takeoff {
            "take off"
        } else {
            "land"
        };
        if done {
            let p = self.pending.take().expect("checked above");
            if op == DroneOp::Takeoff {
                // In the air again: the failsafe arms on the first command of this flight.
                self.grounded_on_request = false;
                self.last_cmd_at = None;
            }
            let msg = if op == DroneOp::Takeoff {
                "took off: the drone reports flying"
            } else {
                "landed: the drone reports it is on the ground"
            };
            control::answer(p.request, self.state().with_message(true, msg));
        } else if sent.elapsed() >= REF_TIMEOUT {
            let p = self.pending.take().expect("checked above");
            let msg = format!(
                "the drone did not {verb} within {:.1} s (state {:#010x}); is it the drone at the \
                 configured address, and is it in emergency?",
                REF_TIMEOUT.as_secs_f64(),
                self.nav_state
            );
            tracing::warn!("{msg}");
            control::answer(p.request, self.state().with_message(false, &msg));
        } else if !resent && sent.elapsed() >= REF_RESEND_AFTER {
            self.resync(&format!(
                "no {verb} {:?} after the command",
                REF_RESEND_AFTER
            ))?;
            self.send_ref(op)?;
            if let Some(p) = self.pending.as_mut() {
                p.resent = true;
            }
        }
        Ok(())
    }

    fn send_ref(&mut self, op: DroneOp) -> Result<()> {
        let input = if op == DroneOp::Takeoff {
            protocol::REF_TAKEOFF
        } else {
            protocol::REF_LAND
        };
        self.send(|seq| AtCommand::Ref { seq, input })
    }

    /// Landed or cut on request: the loop's last commands (still in flight for a loop delay)
    /// must not arm the failsafe, which would report a fault for what the user asked for.
    fn ground_commanded(&mut self) {
        self.grounded_on_request = true;
        self.last_cmd_at = None;
        self.failsafe = 0;
    }

    /// A commanded land: the loop's commands stop for good, so the failsafe is disarmed (it
    /// would report a fault for what the user asked for).
    fn commanded_land(&mut self) -> Result<()> {
        self.ground_commanded();
        self.last_gaz = 0.0;
        self.event(supervision_kind::COMMANDED_LAND)?;
        self.send_ref(DroneOp::Land)
    }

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
        self.event_with(kind, 0)
    }

    fn event_with(&self, kind: u32, count: u32) -> Result<()> {
        let now = monotonic_ns();
        // k in the measurements' numbering (navdata seq − the first flying one).
        let k = match (self.last_nav_seq, self.first_nav_seq) {
            (Some(last), Some(first)) => last.wrapping_sub(first) as u64,
            _ => 0,
        };
        Ok(self.events.send(
            &SupervisionEvent {
                time_ns: now,
                k,
                kind,
                role: Role::Gateway as u32,
                pid: std::process::id(),
                count,
                code: if supervision_kind::is_command(kind) {
                    self.request_origin as i32
                } else {
                    0
                },
                drone_id: self.drone_id,
            },
            now,
        )?)
    }

    /// Commands stopped (controller or link dead): hold the last one, then hover (gaz 0), then
    /// land, as the drone would by itself; resume when they return.
    fn failsafe(&mut self) -> Result<()> {
        let Some(t) = self.last_cmd_at.filter(|_| !self.grounded_on_request) else {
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
                self.send_ref(DroneOp::Land)?;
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

    /// Takes one navdata datagram: only from the drone, only if it parses, only if newer than
    /// the last (each refusal counted); updates the drone's state and the navdata rate.
    fn take_navdata(&mut self, datagram: &[u8], from: SocketAddr) -> Option<protocol::Navdata> {
        if from != self.nav_addr {
            self.r.dropped_foreign += 1;
            return None;
        }
        let Ok(nd) = protocol::parse_navdata(datagram) else {
            self.r.rejected_navdata += 1;
            return None;
        };
        if self.last_nav_seq.is_some_and(|last| nd.seq <= last) {
            self.r.stale_navdata += 1;
            return None;
        }
        let now = Instant::now();
        self.last_nav_seq = Some(nd.seq);
        self.last_nav_at = now;
        self.nav_state = nd.state;
        self.flying = nd.state & state::FLYING != 0;
        self.nav_times.push_back(now);
        while self
            .nav_times
            .front()
            .is_some_and(|t| now - *t > Duration::from_secs(1))
        {
            self.nav_times.pop_front();
        }
        Some(nd)
    }

    fn state(&self) -> DroneResponse {
        let mut r = self.r;
        r.navdata_rate_hz = self.nav_times.len() as f64;
        r.last_navdata_seq = self.last_nav_seq.unwrap_or(0) as u64;
        r.state = self.nav_state;
        r
    }
}

/// The gateway process's task: the gateway, its counts and the ports and sockets it borrows.
struct GatewayTask<'a> {
    gw: Gateway,
    /// Measurements published.
    published: u64,
    buf: [u8; 4096],
    drone_id: u32,
    on_stop: &'a str,
    nav: &'a WaitableUdp,
    meas_tx: &'a Tx<Measurement>,
    cmd_rx: &'a Rx<althold_wire::sample::Command>,
    server: &'a DroneServer,
    timer: &'a DeadlineTimer,
    meter: LoopMeter,
    /// Where the loop statistics go at the end (`loop-<id>.json`, as the plant's).
    output: Option<&'a std::path::Path>,
}

/// What the plant's loop statistics measure, at the gateway: from a navdata datagram's arrival
/// (the time its measurement is stamped with) to the PCMD datagram sent for the command that
/// answers it. The UDP hops to and from the drone come on top (`bench hop` measures one).
struct LoopMeter {
    round_trip: althold_runtime::stats::LatencyHistogram,
    /// Commands that answered a measurement, the first [`WARMUP_COMMANDS`] included.
    commands: u64,
    late: u64,
    period_ns: u64,
}

/// Commands at the start of a flight the statistics leave out (the plant leaves out its first
/// 16 samples: process start-up).
const WARMUP_COMMANDS: u64 = 16;

impl LoopMeter {
    fn take(&mut self, c: &althold_wire::sample::Command, sent_ns: u64) {
        if c.flags & althold_wire::sample::command_flags::NOOP != 0 {
            return;
        }
        self.commands += 1;
        if self.commands <= WARMUP_COMMANDS {
            return;
        }
        let took = sent_ns.saturating_sub(c.meas_time_ns);
        self.round_trip.record_ns(took);
        self.late += u64::from(took > self.period_ns);
    }
}

impl GatewayTask<'_> {
    /// Every navdata datagram queued: the state it asks to answer, and a measurement in flight.
    fn navdata(&mut self) -> Result<()> {
        let id = self.drone_id;
        let Self {
            nav,
            meas_tx,
            gw,
            published,
            buf,
            ..
        } = self;

        while let Ok((n, from)) = nav.socket.recv_from(buf) {
            let Some(nd) = gw.take_navdata(&buf[..n], from) else {
                continue;
            };
            gw.check_following()?;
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
                // navdata demo's vz is in mm/s (taken as upwards, like the altitude).
                vz_m_s: f64::from(demo.vz) / 1000.0,
                applied_u: gw.last_gaz as f64,
                applied_cmd_seq: gw.last_cmd_seq,
                drone_id: id,
                flags: nd.state,
            };
            meas_tx.send(&m, t)?;
            *published += 1;
        }
        Ok(())
    }

    /// The link's commands: the newest valid one flies (PCMD).
    fn commands(&mut self) -> Result<()> {
        let Self {
            cmd_rx, gw, meter, ..
        } = self;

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
            if !gw.grounded_on_request {
                gw.last_cmd_at = Some(Instant::now());
            }
            if gw.failsafe != 0 {
                gw.failsafe = 0;
                tracing::warn!("failsafe: commands are back");
                gw.event(supervision_kind::FAILSAFE_RESUME)?;
            }
            gw.pcmd(gaz)?;
            meter.take(&c, monotonic_ns());
        }
        Ok(())
    }

    /// `althold drone …`: answered now, or once the navdata shows the takeoff or landing.
    fn control(&mut self) -> Result<()> {
        let Self { server, gw, .. } = self;

        server.drain(|request| {
            let raw_op = request.payload().op;
            gw.request_origin = request.payload().origin;
            let op = DroneOp::from_u32(raw_op);
            let busy = gw.pending.is_some();
            let r = match op {
                Some(DroneOp::Show) => Ok("drone link state"),
                Some(DroneOp::Takeoff | DroneOp::Land) if busy => Ok("busy"),
                Some(DroneOp::Takeoff) => gw
                    .event(supervision_kind::COMMANDED_TAKEOFF)
                    .and_then(|()| gw.send_ref(DroneOp::Takeoff))
                    .map(|()| "pending"),
                Some(DroneOp::Land) => gw.commanded_land().map(|()| "pending"),
                Some(DroneOp::Emergency) => gw
                    .event(supervision_kind::COMMANDED_EMERGENCY)
                    .and_then(|()| {
                        // Motors cut on request: no failsafe to run for a drone that fell.
                        gw.ground_commanded();
                        gw.send(|seq| AtCommand::Ref {
                            seq,
                            input: protocol::REF_EMERGENCY,
                        })
                    })
                    .map(|()| "emergency sent: motors cut"),
                _ => Ok(""),
            };
            match (r, op) {
                // Answered once the navdata shows the drone took off or landed.
                (Ok("pending"), Some(op)) => {
                    gw.pending = Some(PendingRef {
                        request,
                        op,
                        sent: Instant::now(),
                        resent: false,
                        nav_seq_at_send: gw.last_nav_seq.unwrap_or(0),
                    });
                }
                (Ok("busy"), _) => control::answer(
                    request,
                    gw.state()
                        .with_message(false, "a takeoff or land is still under way"),
                ),
                (Ok(""), _) => control::answer(
                    request,
                    gw.state()
                        .with_message(false, &format!("unknown drone request op {raw_op}")),
                ),
                (Ok(msg), _) => control::answer(request, gw.state().with_message(true, msg)),
                // Answered with the reason, and logged: a request that failed is not the
                // gateway's end.
                (Err(e), _) => {
                    tracing::warn!("drone request failed: {e:#}");
                    let response = gw.state().with_message(false, &format!("{e:#}"));
                    control::answer(request, response);
                }
            }
        })?;
        // What the gateway does by itself from here (a clean stop's land) is nobody's request.
        gw.request_origin = 0;
        Ok(())
    }

    /// After every wake-up: pending answers, the failsafe, the keepalive, navdata restarts, the next timer.
    fn housekeeping(&mut self) -> Result<()> {
        let Self { nav, timer, gw, .. } = self;
        gw.finish_pending()?;
        gw.failsafe()?;
        gw.keepalive()?;
        let silence = gw.last_nav_at.elapsed();
        let lost_in_flight = gw.flying && silence > NAVDATA_LOST_FLYING;
        if silence > NAVDATA_RESTART || lost_in_flight {
            nav.socket
                .send_to(&[1, 0, 0, 0], gw.nav_addr)
                .context("cannot restart navdata")?;
            gw.last_nav_at = Instant::now();
            gw.r.navdata_restarts += 1;
            if lost_in_flight {
                let count = gw.r.navdata_restarts as u32;
                gw.event_with(supervision_kind::NAVDATA_LOST, count)?;
                tracing::warn!(
                    "no navdata for {:.0} ms while flying (lost, or another client on the \
                     drone's network asked for it): asked for it again (restart {})",
                    silence.as_secs_f64() * 1e3,
                    gw.r.navdata_restarts
                );
            } else {
                tracing::warn!(
                    "no navdata for {:?}: sent the init datagram again",
                    NAVDATA_RESTART
                );
            }
        }
        let next = gw.last_at + KEEPALIVE;
        let wait = next.saturating_duration_since(Instant::now());
        timer.arm_at(monotonic_ns() + wait.as_nanos() as u64)?;
        Ok(())
    }
}

/// What wakes the gateway.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    /// A navdata datagram from the drone.
    Navdata,
    /// The link's commands.
    Command,
    /// `althold drone …`.
    Control,
    /// The keepalive and failsafe timer.
    Timer,
    /// Time to beat.
    Beat,
}

impl Task for GatewayTask<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        match woke {
            Woke::Navdata => self.navdata()?,
            Woke::Command => self.commands()?,
            Woke::Control => self.control()?,
            Woke::Timer => {
                self.timer.clear();
            }
            Woke::Beat => {}
        }
        self.housekeeping()?;
        Ok(true)
    }

    fn beat(&self) -> Beat {
        Beat {
            state: life::RUNNING,
            processed: self.published,
            rejected: self.gw.r.dropped_foreign + self.gw.r.rejected_navdata,
            fault: 0,
        }
    }

    fn detail(&self) -> Detail {
        Detail {
            failsafe: self.gw.failsafe,
            ..Detail::default()
        }
    }

    fn stop(mut self, _done: bool) -> Result<Beat> {
        let gw = &mut self.gw;
        if let Some(p) = gw.pending.take() {
            control::answer(
                p.request,
                gw.state()
                    .with_message(false, "the graph is stopping: request abandoned"),
            );
        }
        if gw.flying {
            stop_flying(gw, self.nav, self.on_stop)?;
        }
        if let Some(path) = self.output {
            let m = &self.meter;
            althold_runtime::stats::LoopStats {
                drone_id: self.drone_id,
                samples: self.published,
                warmup_samples: WARMUP_COMMANDS,
                late_ticks: 0,
                commands: m.commands.saturating_sub(WARMUP_COMMANDS),
                late_commands: m.late,
                round_trip: m.round_trip.summary(),
            }
            .write_or_warn(path);
        }
        tracing::info!(
            navdata = self.published,
            dropped_foreign = gw.r.dropped_foreign,
            rejected_navdata = gw.r.rejected_navdata,
            at_sent = gw.r.at_sent,
            "gateway stopped"
        );
        Ok(Beat {
            state: life::STOPPING,
            processed: self.published,
            rejected: gw.r.dropped_foreign,
            fault: 0,
        })
    }
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let d = &cfg.drone;
    if d.host.is_empty() {
        bail!("the gateway needs the drone's address (up --drone HOST)");
    }
    // The same resolution `up` checked before it started anything.
    let ip = d.ipv4()?;
    let (at_addr, nav_addr) = (
        SocketAddr::from((ip, d.at_port)),
        SocketAddr::from((ip, d.navdata_port)),
    );
    let local = if at_addr.ip().is_loopback() {
        "127.0.0.1:0"
    } else {
        "0.0.0.0:0"
    };
    let at = UdpSocket::bind(local).context("cannot open the AT socket")?;
    let nav = WaitableUdp::new(UdpSocket::bind(local).context("cannot open the navdata socket")?)?;

    // Real time only (`up --drone` refuses lockstep): publishers never block.
    let p = Process::new(args, Role::Gateway)?;
    let meas_tx = p.publisher(graph::DRONE_MEASUREMENT)?;
    let cmd_rx = p.subscriber(graph::DRONE_COMMAND)?;
    let server = DroneServer::new(&p.node, graph::DRONE_CONTROL, id)?;
    let heartbeat = &p.heartbeat;
    heartbeat.publish(life::STARTING, 0, 0)?;
    if !p.wait_for_roles(&args.wait_for, cfg.connect_patience())? {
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
        request_origin: 0,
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
        events: p.publisher(graph::SUPERVISION)?,
        drone_id: id,
        watchdog_packets: 0,
        last_resync: None,
        pending: None,
        grounded_on_request: false,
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

    let timer = DeadlineTimer::new()?;
    let mut inputs = p.inputs();
    inputs.on(&nav, Woke::Navdata)?;
    inputs.on(cmd_rx.listener()?, Woke::Command)?;
    inputs.on(server.listener(), Woke::Control)?;
    inputs.on(&timer, Woke::Timer)?;
    inputs.every_beat(Woke::Beat)?;
    timer.arm_at(monotonic_ns() + KEEPALIVE.as_nanos() as u64)?;
    let task = GatewayTask {
        gw,
        published: 0,
        buf: [0u8; 4096],
        drone_id: id,
        on_stop: &cfg.drone.on_stop,
        nav: &nav,
        meas_tx: &meas_tx,
        cmd_rx: &cmd_rx,
        server: &server,
        timer: &timer,
        meter: LoopMeter {
            round_trip: althold_runtime::stats::LatencyHistogram::new(),
            commands: 0,
            late: 0,
            period_ns: (cfg.model.ts_s * 1e9) as u64,
        },
        output: args.output.as_deref(),
    };
    p.drive(task, inputs)
}

/// The graph stopped cleanly with the drone in the air: its last thrust must not stay latched.
/// Hover for a moment, then land (or leave it hovering, `drone.on_stop = "hover"`), and say so.
fn stop_flying(gw: &mut Gateway, nav: &WaitableUdp, on_stop: &str) -> Result<()> {
    gw.last_gaz = 0.0;
    let hover = |gw: &mut Gateway| {
        gw.send(|seq| AtCommand::Pcmd {
            seq,
            flag: 0,
            roll: 0.0,
            pitch: 0.0,
            gaz: 0.0,
            yaw: 0.0,
        })
    };
    hover(gw)?;
    if on_stop == "hover" {
        tracing::warn!(
            "the graph stopped with the drone flying: it was told to hover and is left hovering \
             (drone.on_stop = \"hover\"); it lands by itself once it hears nothing for a while"
        );
        return Ok(());
    }
    tracing::warn!("the graph stopped with the drone flying: hovering, then landing");
    let start = Instant::now();
    let mut landing = false;
    let mut buf = [0u8; 4096];
    while start.elapsed() < STOP_HOVER + STOP_LAND_TIMEOUT {
        if !landing && start.elapsed() >= STOP_HOVER {
            landing = true;
            gw.commanded_land()?;
        }
        while let Ok((n, from)) = nav.socket.recv_from(&mut buf) {
            gw.take_navdata(&buf[..n], from);
        }
        if landing && !gw.flying {
            tracing::info!(
                "the drone landed ({:.1} s after the stop)",
                start.elapsed().as_secs_f64()
            );
            return Ok(());
        }
        if gw.last_at.elapsed() >= KEEPALIVE {
            if landing {
                gw.send_ref(DroneOp::Land)?;
            } else {
                hover(gw)?;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    tracing::error!(
        "the drone still reports flying {:.1} s after the land command: land it by hand",
        STOP_LAND_TIMEOUT.as_secs_f64()
    );
    Ok(())
}
