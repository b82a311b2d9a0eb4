//! `althold emulate-drone`: a Parrot AR.Drone 2.0 on UDP, flying the paper's identified model
//! (gaz → thrust u) with its noise, for tests and for trying the gateway without hardware.
//!
//! What a client sees: any small datagram to the navdata port makes the emulator stream navdata to
//! the sender's ip:port, from the navdata port; bootstrap packets (header + checksum) until
//! `AT*CONFIG=…,"general:navdata_demo","TRUE"`, then the command-ACK bit until `AT*CTRL=…,5,0`, and
//! 500-byte demo packets every 65 ms. `AT*REF` takes off, lands or toggles emergency; `AT*PCMD`'s
//! gaz is the thrust while flying. A command whose seq is not above the last one is ignored (seq 1
//! resets). A PCMD acts from the moment it arrives until the next one supersedes it or the
//! connection is lost: each sample's thrust is the gaz averaged over the time each was in force
//! during the period, so a ground station sending one datagram per 65 ms period (the AR Drone
//! Simulink Development-Kit) flies. As the developer guide has it: the com-watchdog bit is set
//! after 100 ms without a command (notes to the guide: "send something every 50-100 ms"), and
//! after 2 s without one the connection is lost and the drone hovers (gaz 0); this model lands it
//! after 4 s. TCP connections to the video port are accepted and kept open until the client
//! closes them (no video is sent; at most [`MAX_VIDEO_CLIENTS`] at once).
//!
//! Navdata clients: the developer guide speaks of navdata sent "to its client" and does not say
//! what a second client that asks gets. The emulator streams to every client that asked, up to
//! [`MAX_NAVDATA_CLIENTS`], and a new one evicts the oldest but never the client that was
//! flying the drone (the newest before the takeoff): a stray or hostile datagram to the navdata
//! port cannot take the flight's navdata away. (A real drone on its open Wi-Fi may behave
//! otherwise: the gateway notices navdata stopping in flight and asks for it again.)

use crate::protocol::{self, AtCommand, Demo, Navdata, state};
use althold_config::config::{ModelConfig, PlantConfig};
use althold_plant_sim::{Dynamics, Plant};
use althold_wire::control::PlantChange;
use anyhow::{Context, Result};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::{Duration, Instant};

/// Navdata clients streamed to at once.
pub const MAX_NAVDATA_CLIENTS: usize = 4;
/// Video connections held open at once; more are closed as they come.
pub const MAX_VIDEO_CLIENTS: usize = 8;

/// The clients navdata is streamed to (see the module doc).
#[derive(Debug, Default)]
pub struct NavClients {
    /// Oldest first.
    list: Vec<SocketAddr>,
    /// The client flying the drone: never evicted while it flies.
    flying: Option<SocketAddr>,
}

impl NavClients {
    /// `from` asked for navdata; true if it is new.
    pub fn ask(&mut self, from: SocketAddr) -> bool {
        if self.list.contains(&from) {
            return false;
        }
        if self.list.len() >= MAX_NAVDATA_CLIENTS
            && let Some(i) = self.list.iter().position(|c| Some(*c) != self.flying)
        {
            self.list.remove(i);
        }
        self.list.push(from);
        true
    }

    /// The drone took off (true) or is on the ground (false): the newest client is the one
    /// flying it.
    pub fn flying(&mut self, flying: bool) {
        self.flying = if flying {
            self.flying.or(self.list.last().copied())
        } else {
            None
        };
    }

    /// Every client.
    pub fn all(&self) -> &[SocketAddr] {
        &self.list
    }
}

/// Drops the video connections their clients closed (a read of 0 bytes, or an error).
fn prune_video(clients: &mut Vec<TcpStream>) {
    use std::io::Read;
    let mut buf = [0u8; 512];
    clients.retain_mut(|c| {
        loop {
            match c.read(&mut buf) {
                Ok(0) => break false,
                Ok(_) => continue,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break true,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(_) => break false,
            }
        }
    });
}

#[derive(Debug, Clone)]
pub struct EmulatorOptions {
    pub bind: String,
    pub at_port: u16,
    pub navdata_port: u16,
    pub video_port: u16,
    pub seed: u64,
    pub model: ModelConfig,
    pub noise: bool,
    /// The drone it is, where it is not the model (`[plant]`'s scenario keys; y0 is the ground).
    pub plant: PlantConfig,
    /// Changes to the drone in flight (`--at K:plant=…`), K counted in samples flown since the
    /// first takeoff, in order.
    pub changes: Vec<(u64, PlantChange)>,
}

/// The drone's behaviour, without sockets.
pub struct Drone {
    plant: Plant,
    scenario: PlantConfig,
    model: ModelConfig,
    noise: bool,
    seed: u64,
    flying: bool,
    emergency: bool,
    demo_mode: bool,
    ack: bool,
    /// The gaz in force and since when (a PCMD acts until superseded or the connection is lost).
    gaz: f64,
    gaz_since: Option<Instant>,
    /// ∫ gaz dt over the current period so far [s], and the period's start.
    gaz_integral: f64,
    period_start: Option<Instant>,
    last_seq: Option<u32>,
    last_command: Option<Instant>,
    navdata_seq: u32,
    /// The changes in flight still to come, the samples flown so far, and the dynamics in force
    /// (kept across a landing: a payload stays on).
    changes: std::collections::VecDeque<(u64, PlantChange)>,
    flown: u64,
    dynamics: Dynamics,
    configured: Dynamics,
    pub rejected: u64,
    pub stale: u64,
}

/// Silence after which the drone sets its com-watchdog bit (it keeps flying the last PCMD).
pub const WATCHDOG: Duration = Duration::from_millis(100);
/// Silence after which the connection is lost: the drone hovers (developer guide: two
/// consecutive commands must come within less than 2 s).
pub const CONNECTION_LOST: Duration = Duration::from_secs(2);
/// Silence after which this model lands the drone.
pub const LINK_LOST: Duration = Duration::from_secs(4);

impl Drone {
    pub fn new(model: &ModelConfig, noise: bool, seed: u64) -> Result<Drone> {
        Self::with_scenario(model, &PlantConfig::default(), noise, seed)
    }

    /// A drone that differs from `model` as `scenario` says.
    pub fn with_scenario(
        model: &ModelConfig,
        scenario: &PlantConfig,
        noise: bool,
        seed: u64,
    ) -> Result<Drone> {
        let configured = Dynamics {
            gain: 1.0,
            mass: 1.0,
            extra_delay: scenario.effective()?.extra_delay_samples,
        };
        Ok(Drone {
            plant: Self::ground(model, scenario, noise, seed)?,
            scenario: scenario.clone(),
            model: model.clone(),
            noise,
            seed,
            flying: false,
            emergency: false,
            demo_mode: false,
            ack: false,
            gaz: 0.0,
            gaz_since: None,
            gaz_integral: 0.0,
            period_start: None,
            last_seq: None,
            last_command: None,
            navdata_seq: 0,
            changes: Default::default(),
            flown: 0,
            dynamics: configured,
            configured,
            rejected: 0,
            stale: 0,
        })
    }

    /// Changes the drone in flight as `changes` say (K: samples flown since the first takeoff).
    pub fn with_changes(mut self, changes: &[(u64, PlantChange)]) -> Drone {
        let mut changes = changes.to_vec();
        // Stable: two changes at one K apply in the order given.
        changes.sort_by_key(|(at, _)| *at);
        self.changes = changes.into();
        self
    }

    /// The dynamics in force, relative to the drone as configured.
    pub fn dynamics(&self) -> Dynamics {
        self.dynamics
    }

    /// Applies the changes due at the sample about to be flown.
    fn change_dynamics(&mut self) {
        let mut changed = false;
        while let Some((at, c)) = self.changes.front()
            && *at <= self.flown
        {
            self.dynamics = self.dynamics.with(c);
            self.changes.pop_front();
            changed = true;
        }
        if changed {
            let d = self.dynamics;
            self.plant.set_dynamics(&d);
            tracing::info!(
                "the drone changed at sample {} in flight: gain {}, mass {}, extra delay {} \
                 (relative to the drone as configured)",
                self.flown,
                d.gain,
                d.mass,
                d.extra_delay
            );
        }
    }

    fn ground(
        model: &ModelConfig,
        scenario: &PlantConfig,
        noise: bool,
        seed: u64,
    ) -> Result<Plant> {
        Plant::new(
            model,
            &PlantConfig {
                y0_m: 0.0,
                noise,
                ..scenario.clone()
            },
            seed,
        )
    }

    pub fn flying(&self) -> bool {
        self.flying
    }

    /// Takes one AT datagram.
    pub fn at(&mut self, bytes: &[u8], now: Instant) {
        let parsed = protocol::parse_at(bytes);
        self.rejected += parsed.rejected as u64;
        for cmd in parsed.commands {
            let seq = cmd.seq();
            if seq != 1 && self.last_seq.is_some_and(|last| seq <= last) {
                self.stale += 1;
                continue;
            }
            self.last_seq = Some(seq);
            self.last_command = Some(now);
            match cmd {
                AtCommand::Ref { input, .. } => {
                    if input & (1 << 8) != 0 {
                        self.emergency = !self.emergency;
                        if self.emergency {
                            self.land();
                        }
                    } else if input & (1 << 9) != 0 {
                        if !self.flying && !self.emergency {
                            self.flying = true;
                            self.gaz = 0.0;
                        }
                    } else {
                        self.land();
                    }
                }
                AtCommand::Pcmd { flag, gaz, .. } => {
                    if !gaz.is_finite() {
                        self.rejected += 1;
                    } else if self.flying {
                        // Flag 0 asks for hover.
                        let gaz = if flag & 1 == 1 {
                            (gaz as f64).clamp(-1.0, 1.0)
                        } else {
                            0.0
                        };
                        self.set_gaz(gaz, now);
                    }
                }
                AtCommand::Config { key, value, .. } => {
                    if key == "general:navdata_demo" {
                        self.demo_mode = value.eq_ignore_ascii_case("TRUE");
                    }
                    self.ack = true;
                }
                AtCommand::Ctrl { mode: 5, .. } => self.ack = false,
                _ => {}
            }
        }
    }

    fn land(&mut self) {
        self.flying = false;
        self.gaz = 0.0;
        self.gaz_since = None;
        self.gaz_integral = 0.0;
    }

    /// Integrates the gaz in force up to `t`, then makes `gaz` the one in force from `t` on.
    fn set_gaz(&mut self, gaz: f64, t: Instant) {
        if let Some(since) = self.gaz_since {
            let from = self.period_start.map_or(since, |p| since.max(p));
            self.gaz_integral += self.gaz * t.saturating_duration_since(from).as_secs_f64();
        }
        self.gaz = gaz;
        self.gaz_since = Some(t);
    }

    /// One sample period; returns the navdata packet to stream.
    pub fn tick(&mut self, now: Instant) -> Result<Vec<u8>> {
        let silence = self.last_command.map(|t| now - t);
        let watchdog = silence.is_none_or(|s| s > WATCHDOG);
        if self.flying
            && let Some(t) = self.last_command
            && silence.is_some_and(|s| s > CONNECTION_LOST)
            && self.gaz != 0.0
        {
            // The connection was lost at t + CONNECTION_LOST: hover from then on.
            self.set_gaz(0.0, t + CONNECTION_LOST);
        }
        if self.flying && silence.is_some_and(|s| s > LINK_LOST) {
            self.land();
        }
        // This period's thrust: the gaz of each command averaged over the time it was in force.
        let start = self.period_start;
        let gaz = self.gaz;
        if self.gaz_since.is_some() {
            self.set_gaz(gaz, now);
        }
        let u = match start {
            Some(start) if now > start => self.gaz_integral / (now - start).as_secs_f64(),
            _ => gaz,
        };
        self.gaz_integral = 0.0;
        self.period_start = Some(now);
        let (altitude_mm, vz_mm_s) = if self.flying {
            self.change_dynamics();
            self.flown += 1;
            let _ = self.plant.apply(self.navdata_seq as u64, u);
            self.plant.advance();
            let out = self.plant.sample();
            (
                (out.y_m.max(0.0) * 1000.0).round() as i32,
                (out.vz_m_s * 1000.0) as f32,
            )
        } else {
            // On the ground: the model restarts from 0 m at the next takeoff.
            self.plant = Self::ground(
                &self.model,
                &self.scenario,
                self.noise,
                self.seed.wrapping_add(self.navdata_seq as u64),
            )?;
            if self.dynamics != self.configured {
                let d = self.dynamics;
                self.plant.set_dynamics(&d);
            }
            (0, 0.0)
        };
        let mut bits = state::ALTITUDE_CONTROL | state::CONTROL;
        if self.flying {
            bits |= state::FLYING;
        }
        if self.emergency {
            bits |= state::EMERGENCY;
        }
        if watchdog {
            bits |= state::COM_WATCHDOG;
        }
        if self.ack {
            bits |= state::COMMAND_ACK;
        }
        bits |= if self.demo_mode {
            state::NAVDATA_DEMO
        } else {
            state::NAVDATA_BOOTSTRAP
        };
        self.navdata_seq = self.navdata_seq.wrapping_add(1);
        let nav = Navdata {
            state: bits,
            seq: self.navdata_seq,
            vision_flag: 1,
            demo: self.demo_mode.then_some(Demo {
                ctrl_state: if self.flying {
                    0x0003_0000
                } else {
                    0x0002_0000
                },
                battery_pct: 87,
                altitude_mm,
                vz: vz_mm_s,
                ..Demo::default()
            }),
        };
        Ok(protocol::encode_navdata(&nav))
    }
}

/// Runs the emulator until SIGINT or SIGTERM.
/// Free ports on 127.0.0.1 for an emulator and the gateway that flies it: AT and navdata (UDP)
/// and video (TCP). Released before use, so another process may take one first: a small race,
/// fine for tests and `althold paper` on one machine.
pub fn free_local_ports() -> std::io::Result<(u16, u16, u16)> {
    let at = UdpSocket::bind("127.0.0.1:0")?;
    let nav = UdpSocket::bind("127.0.0.1:0")?;
    let video = TcpListener::bind("127.0.0.1:0")?;
    Ok((
        at.local_addr()?.port(),
        nav.local_addr()?.port(),
        video.local_addr()?.port(),
    ))
}

pub fn run(opts: &EmulatorOptions) -> Result<()> {
    // Stop on SIGINT and SIGTERM like every other command, also when started with `&` from a
    // script (which starts it with SIGINT ignored): the handler replaces that disposition. It
    // goes in before the ports are bound: whoever sees them open may signal at once.
    static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    ctrlc::set_handler(|| STOP.store(true, std::sync::atomic::Ordering::Relaxed))
        .context("cannot install the SIGINT/SIGTERM handler")?;
    let at = UdpSocket::bind((opts.bind.as_str(), opts.at_port))
        .with_context(|| format!("cannot bind the AT port {}:{}", opts.bind, opts.at_port))?;
    let nav = UdpSocket::bind((opts.bind.as_str(), opts.navdata_port)).with_context(|| {
        format!(
            "cannot bind the navdata port {}:{}",
            opts.bind, opts.navdata_port
        )
    })?;
    let video = TcpListener::bind((opts.bind.as_str(), opts.video_port)).with_context(|| {
        format!(
            "cannot bind the video port {}:{}",
            opts.bind, opts.video_port
        )
    })?;
    for s in [&at, &nav] {
        s.set_nonblocking(true)?;
    }
    video.set_nonblocking(true)?;
    tracing::info!(
        "AR.Drone 2.0 emulator on {}: AT {}/udp, navdata {}/udp, video {}/tcp",
        opts.bind,
        opts.at_port,
        opts.navdata_port,
        opts.video_port
    );
    let mut drone = Drone::with_scenario(&opts.model, &opts.plant, opts.noise, opts.seed)?
        .with_changes(&opts.changes);
    let mut clients = NavClients::default();
    let mut video_clients: Vec<TcpStream> = Vec::new();
    let period = Duration::from_secs_f64(opts.model.ts_s);
    let start = Instant::now();
    let mut k: u32 = 1;
    let mut buf = [0u8; 2048];
    while !STOP.load(std::sync::atomic::Ordering::Relaxed) {
        let deadline = start + period * k;
        let now = Instant::now();
        if now >= deadline {
            let packet = drone.tick(now)?;
            clients.flying(drone.flying());
            for c in clients.all() {
                let _ = nav.send_to(&packet, c);
            }
            prune_video(&mut video_clients);
            k += 1;
            continue;
        }
        {
            use rustix::event::{PollFd, PollFlags, Timespec, poll};
            let wait = deadline - now;
            let mut fds = [
                PollFd::new(&at, PollFlags::IN),
                PollFd::new(&nav, PollFlags::IN),
                PollFd::new(&video, PollFlags::IN),
            ];
            // Woken by a datagram or a connection, or at the tick's deadline; an interrupted
            // poll (a signal) is a wake-up like any other.
            let _ = poll(
                &mut fds,
                Some(&Timespec {
                    tv_sec: wait.as_secs() as i64,
                    tv_nsec: wait.subsec_nanos() as _,
                }),
            );
        }
        while let Ok((n, _from)) = at.recv_from(&mut buf) {
            drone.at(&buf[..n], Instant::now());
        }
        while let Ok((n, from)) = nav.recv_from(&mut buf) {
            // Any small datagram (`01 00 00 00`, `01`, `01 0D`) asks for navdata to be sent back.
            if n <= 16 && clients.ask(from) {
                tracing::info!("navdata client {from}");
            }
        }
        while let Ok((stream, from)) = video.accept() {
            prune_video(&mut video_clients);
            if video_clients.len() >= MAX_VIDEO_CLIENTS {
                tracing::warn!(
                    "video client {from} refused: {MAX_VIDEO_CLIENTS} connections are open"
                );
                continue;
            }
            tracing::info!("video client {from} (kept open; no video is sent)");
            if stream.set_nonblocking(true).is_ok() {
                video_clients.push(stream);
            }
        }
    }
    tracing::info!("emulator stopped");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(seq: u32, body: &str) -> Vec<u8> {
        format!("AT*{body}\r")
            .replace("SEQ", &seq.to_string())
            .into_bytes()
    }

    /// 40 periods of gaz 0.5 from `t` (AT seq 4 on), handing each period's navdata to `each`:
    /// the time and altitude after them.
    fn climb(d: &mut Drone, mut t: Instant, mut each: impl FnMut(&Navdata)) -> (Instant, i32) {
        let mut alt = 0;
        for i in 0..40 {
            t += Duration::from_millis(65);
            d.at(
                &at(
                    4 + i,
                    &format!("PCMD=SEQ,1,0,0,{},0", protocol::float_arg(0.5)),
                ),
                t,
            );
            let p = protocol::parse_navdata(&d.tick(t).unwrap()).unwrap();
            each(&p);
            alt = p.demo.unwrap().altitude_mm;
        }
        (t, alt)
    }

    /// A flood of navdata requests from other sockets never evicts the client flying the drone;
    /// on the ground the oldest client makes room.
    #[test]
    fn the_flying_client_keeps_its_navdata() {
        let addr = |port: u16| SocketAddr::from(([127, 0, 0, 1], port));
        let mut c = NavClients::default();
        assert!(c.ask(addr(1000)));
        assert!(!c.ask(addr(1000)), "asking again changes nothing");
        c.flying(true);
        for port in 2000..22_000 {
            c.ask(addr(port));
        }
        assert!(c.all().contains(&addr(1000)));
        assert_eq!(c.all().len(), MAX_NAVDATA_CLIENTS);
        assert!(c.all().contains(&addr(21_999)), "the newest get it too");
        c.flying(false);
        for port in 30_000..30_004 {
            c.ask(addr(port));
        }
        assert!(
            !c.all().contains(&addr(1000)),
            "on the ground nobody is pinned"
        );
    }

    /// The emulator flies `[plant]`'s scenario: the same gaz climbs less on a drone with less
    /// thrust and a negative thrust offset (the "real-flight" preset) than on the model.
    #[test]
    fn the_emulator_flies_the_scenario_not_the_model() {
        let fly = |scenario: &str| {
            let plant = PlantConfig {
                scenario: scenario.into(),
                ..PlantConfig::default()
            };
            let mut d = Drone::with_scenario(&ModelConfig::default(), &plant, false, 1).unwrap();
            let t0 = Instant::now();
            d.at(&at(1, "CONFIG=SEQ,\"general:navdata_demo\",\"TRUE\""), t0);
            d.tick(t0).unwrap();
            d.at(&at(2, "CTRL=SEQ,5,0"), t0);
            d.at(&at(3, &format!("REF=SEQ,{}", protocol::REF_TAKEOFF)), t0);
            climb(&mut d, t0, |_| {}).1
        };
        let (model, real) = (fly(""), fly("real-flight"));
        assert!(
            real < model - 100,
            "model {model} mm, real-flight {real} mm"
        );
    }

    /// `--at K:plant=…`: the drone flies as configured for K samples in flight, then with the
    /// change (the same gaz climbs less with less thrust), and the change outlives a landing.
    #[test]
    fn a_change_in_flight_acts_at_its_sample_and_stays() {
        let fly = |changes: &[(u64, PlantChange)]| {
            let mut d = Drone::new(&ModelConfig::default(), false, 1)
                .unwrap()
                .with_changes(changes);
            let t0 = Instant::now();
            d.at(&at(1, "CONFIG=SEQ,\"general:navdata_demo\",\"TRUE\""), t0);
            d.tick(t0).unwrap();
            d.at(&at(2, "CTRL=SEQ,5,0"), t0);
            d.at(&at(3, &format!("REF=SEQ,{}", protocol::REF_TAKEOFF)), t0);
            let mut alts = Vec::new();
            let (t, _) = climb(&mut d, t0, |p| alts.push(p.demo.unwrap().altitude_mm));
            d.at(&at(100, &format!("REF=SEQ,{}", protocol::REF_LAND)), t);
            d.tick(t + Duration::from_millis(65)).unwrap();
            (alts, d.dynamics())
        };
        let change = PlantChange::parse("gain=0.5,extra_delay=2").unwrap();
        let (before, same) = fly(&[]);
        let (after, changed) = fly(&[(20, change)]);
        assert_eq!(before[..20], after[..20], "as configured until sample 20");
        assert!(
            after[39] < before[39] - 50,
            "less thrust after: {} vs {} mm",
            after[39],
            before[39]
        );
        assert_eq!(
            same,
            Drone::new(&ModelConfig::default(), false, 1)
                .unwrap()
                .dynamics()
        );
        assert_eq!(
            (changed.gain, changed.mass, changed.extra_delay),
            (0.5, 1.0, 2)
        );
    }

    #[test]
    fn takes_off_climbs_with_gaz_and_lands_without_commands() {
        let mut d = Drone::new(&ModelConfig::default(), false, 1).unwrap();
        let t0 = Instant::now();
        d.at(&at(1, "CONFIG=SEQ,\"general:navdata_demo\",\"TRUE\""), t0);
        let p = protocol::parse_navdata(&d.tick(t0).unwrap()).unwrap();
        assert!(p.state & state::COMMAND_ACK != 0 && p.demo.is_some());
        d.at(&at(2, "CTRL=SEQ,5,0"), t0);
        d.at(&at(3, &format!("REF=SEQ,{}", protocol::REF_TAKEOFF)), t0);
        let (mut t, alt) = climb(&mut d, t0, |p| {
            assert!(p.state & state::FLYING != 0 && p.state & state::COMMAND_ACK == 0);
        });
        assert!(alt > 300, "gaz 0.5 for 2.6 s climbs: {alt} mm");
        // A stale command is ignored.
        d.at(
            &at(
                10,
                &format!("PCMD=SEQ,1,0,0,{},0", protocol::float_arg(-1.0)),
            ),
            t,
        );
        assert_eq!(d.stale, 1);
        // Silence: the watchdog bit after 100 ms (still flying the last PCMD), hover once the
        // connection is lost (2 s), landed after 4 s.
        t += Duration::from_millis(150);
        let p = protocol::parse_navdata(&d.tick(t).unwrap()).unwrap();
        assert!(p.state & state::COM_WATCHDOG != 0 && p.state & state::FLYING != 0);
        assert_eq!(d.gaz, 0.5, "the last PCMD is still in force");
        t += Duration::from_millis(2000);
        let p = protocol::parse_navdata(&d.tick(t).unwrap()).unwrap();
        assert!(p.state & state::FLYING != 0 && d.gaz == 0.0, "hovering");
        t += Duration::from_millis(2000);
        let p = protocol::parse_navdata(&d.tick(t).unwrap()).unwrap();
        assert!(
            p.state & state::FLYING == 0,
            "landed after 4 s without commands"
        );
    }

    /// A command arriving mid-period acts for the rest of it: the period's thrust is the
    /// time-weighted gaz, and one PCMD per 65 ms period keeps acting for the whole next period.
    #[test]
    fn thrust_is_integrated_over_the_time_each_command_was_in_force() {
        let mut d = Drone::new(&ModelConfig::default(), false, 1).unwrap();
        let t0 = Instant::now();
        d.at(&at(1, &format!("REF=SEQ,{}", protocol::REF_TAKEOFF)), t0);
        d.tick(t0).unwrap();
        let pcmd = |g: f64| format!("PCMD=SEQ,1,0,0,{},0", protocol::float_arg(g as f32));
        // 0 for the first 13 ms of the period, then 1.0 for 52 ms: u = 0.8.
        d.at(&at(2, &pcmd(1.0)), t0 + Duration::from_millis(13));
        let t1 = t0 + Duration::from_millis(65);
        d.tick(t1).unwrap();
        let u = d.plant.held().0;
        assert!((u - 0.8).abs() < 1e-9, "u = {u}");
        // No command in the next period: the PCMD is still in force for all of it.
        d.tick(t1 + Duration::from_millis(65)).unwrap();
        let u = d.plant.held().0;
        assert!((u - 1.0).abs() < 1e-9, "u = {u}");
    }
}
