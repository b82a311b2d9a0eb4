//! The tunnel of a split graph (`althold node tunnel`, started by `up --part drone|ground` on
//! each host): iceoryx2's link tunnel over a Zenoh session, restricted to the services of the
//! graph table that cross between the parts ([`graph::ServiceSpec::crosses`]: the drone's
//! measurements, the commands and lockstep steps delivered to it, heartbeats and supervision).
//! Samples cross bit for bit, user header (the [`althold_wire::sample::Stamp`]) included; the
//! control plane (request-response) never crosses.
//!
//! Must never: forward a service the table does not say crosses; report ready before every
//! crossing service is bridged (a first sample would be lost, and a lockstep graph would wait
//! for it for ever); let the heartbeats of its part cross before that (the other part starts
//! its loop when it sees them).
//!
//! API boundary: [`run`] (the process) and [`zenoh_config`] (the session a `[tunnel]` section
//! asks for, checked the same way everywhere).

use althold_config::config::GraphConfig;
use althold_runtime::ports;
use althold_runtime::runtime::{Beat, NodeArgs, Process, Task};
use althold_wire::graph;
use althold_wire::graph::Part;
use althold_wire::graph::Role;
use althold_wire::sample::state;
use anyhow::{Context, Result, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::service::Service;
use iceoryx2::service::messaging_pattern::MessagingPattern;
use iceoryx2::service::service_hash::ServiceHash;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_tunnel::Tunnel;
use std::time::{Duration, Instant};

/// How often the tunnel looks for services that appeared or went on either side while it
/// bridges them. A discovery lists every local service and opens each one's configuration
/// (measured: 10-14 ms in a release build, 40-70 ms in a debug one) and holds back whatever
/// waits to cross meanwhile, so not on every wake-up.
const DISCOVER_PERIOD: Duration = Duration::from_millis(100);
/// Once every crossing service is bridged: the tunnel holds all of them open itself, so they
/// stay, and Zenoh matches the channels again by itself when the other host's tunnel comes back
/// (tested: a tunnel killed and restarted). This only catches what changed otherwise; rarely,
/// because a sample that waits through a discovery in a debug build can miss its period.
const REDISCOVER_PERIOD: Duration = Duration::from_secs(30);
/// While it stops: how long it keeps moving what its part still publishes (the last samples,
/// the final heartbeats) to the other host.
const FLUSH: Duration = Duration::from_millis(300);
/// A discovery or propagation longer than this holds a sample back noticeably (counted).
const SLOW: Duration = Duration::from_millis(5);
/// Zenoh's lease (its default, which `zenoh_config` keeps): a session that hears nothing from
/// its peer this long is closed, and what was queued in it is gone. A peer tunnel silent longer
/// than this was reached again over a new session.
const PEER_LOST: Duration = Duration::from_secs(10);

/// One service that crosses, with the hashes of its publish-subscribe and event halves (what
/// [`Link::bridges`] knows them by).
struct Crossing {
    name: String,
    pubsub: ServiceHash,
    event: ServiceHash,
    /// Published on this part: its wake-ups wake the tunnel.
    outbound: bool,
    /// Subscribed to on this part: what arrives wakes its receivers.
    subscribed_here: bool,
    template: &'static str,
    id: u32,
}

fn hash(name: &ServiceName, pattern: MessagingPattern) -> ServiceHash {
    ServiceHash::new::<<ipc::Service as Service>::ServiceNameHasher>(name, pattern)
}

/// The services that cross for drones `first..first + drones` of a graph of this mode, with
/// whether this part publishes them.
fn crossings(cfg: &GraphConfig, lockstep: bool, drones: u32) -> Result<Vec<Crossing>> {
    let part = cfg.tunnel.part;
    let first = cfg.graph.drone_id;
    let mut out = Vec::new();
    for spec in graph::SERVICES.iter().filter(|s| s.crosses()) {
        // The lockstep barrier exists only in lockstep graphs.
        if !lockstep && spec.template == graph::SIM_STEP.spec().template {
            continue;
        }
        let ids: Vec<u32> = if spec.per_drone() {
            (first..first + drones.max(1)).collect()
        } else {
            vec![0]
        };
        let outbound = spec.publishers.iter().any(|r| r.spec().side.on(part));
        let subscribed_here = spec.subscribers.iter().any(|r| r.spec().side.on(part));
        for id in ids {
            let name = spec.name(id);
            let service: ServiceName = name
                .as_str()
                .try_into()
                .with_context(|| format!("service name {name:?}"))?;
            out.push(Crossing {
                pubsub: hash(&service, MessagingPattern::PublishSubscribe),
                event: hash(&service, MessagingPattern::Event),
                name,
                outbound,
                subscribed_here,
                template: spec.template,
                id,
            });
        }
    }
    Ok(out)
}

/// What comes in through the tunnel on one service, watched from this side: the link forwards
/// the other host's samples and its wake-ups separately, and the wake-up can come first (two
/// Zenoh channels). A subscriber of the tunnel's own sees what arrived, and the tunnel wakes
/// the service's receivers once it is there.
trait Arrivals {
    /// Wakes the receivers if samples came since the last look.
    fn wake_if_any(&self) -> Result<bool>;
}

struct Probe<T: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + 'static> {
    rx: ports::Rx<T>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
}

impl<T: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + 'static> Arrivals for Probe<T> {
    fn wake_if_any(&self) -> Result<bool> {
        if self.rx.drain(|_, _| {})? == 0 {
            return Ok(false);
        }
        self.notifier
            .notify_with_custom_event_id(EventId::new(graph::EVENT_ID))
            .context("cannot wake the receivers")?;
        Ok(true)
    }
}

/// A crossing service held open on this side.
struct Opened {
    /// Keeps the service (and so its QoS) for as long as the tunnel runs.
    service: Box<dyn std::any::Any>,
    /// Its wake-ups (what this part publishes wakes the tunnel).
    listener: Listener<ipc::Service>,
    /// What the other part publishes on it (inbound services).
    arrivals: Option<Box<dyn Arrivals>>,
}

/// The publish-subscribe services that may cross, typed: `open_typed` opens them and a test
/// checks that every service the graph table says crosses is one of them.
macro_rules! typed_topics {
    ($apply:ident) => {
        $apply!(
            graph::DRONE_MEASUREMENT,
            graph::DRONE_COMMAND,
            graph::SIM_STEP,
            graph::STATUS,
            graph::SUPERVISION,
            graph::PLANT_EVENT
        )
    };
}

/// Opens (or creates, with the table's QoS) a crossing service on this side, as its own type: a
/// service the tunnel has to create itself otherwise gets iceoryx2's default QoS, which the
/// roles then cannot open.
fn open_typed(p: &Process, c: &Crossing, inbound: bool) -> Result<Opened> {
    macro_rules! typed {
        ($($topic:expr),*) => {
            $(
                if c.template == $topic.spec().template {
                    let channel = p.channel($topic, c.id)?;
                    let listener = channel.event_listener()?;
                    let arrivals: Option<Box<dyn Arrivals>> = if inbound {
                        Some(Box::new(Probe {
                            rx: channel.subscriber_polled()?,
                            notifier: channel.event_notifier()?,
                        }))
                    } else {
                        None
                    };
                    return Ok(Opened { service: Box::new(channel), listener, arrivals });
                }
            )*
        };
    }
    typed_topics!(typed);
    bail!(
        "the graph table says {:?} crosses, and the tunnel has no type for it",
        c.name
    )
}

/// The Zenoh session a `[tunnel]` section asks for: peer mode, no scouting (it reaches exactly
/// the endpoints given), the endpoints, the graph's namespace (the carrier's keys do not name
/// the graph) and user/password authentication from `secret_file`.
pub fn zenoh_config(cfg: &GraphConfig) -> Result<zenoh::Config> {
    let t = &cfg.tunnel;
    t.validate()?;
    let mut json = serde_json::json!({
        "mode": "peer",
        "listen": { "endpoints": t.listen },
        "connect": { "endpoints": t.connect },
        "namespace": t.zenoh_namespace(&cfg.graph.name),
        "scouting": {
            "multicast": { "enabled": false },
            "gossip": { "enabled": false },
        },
    });
    if !t.secret_file.is_empty() {
        let (user, password) = read_secret(&t.secret_file)?;
        json["transport"] = serde_json::json!({
            "auth": { "usrpwd": {
                "user": user,
                "password": password,
                "dictionary_file": t.secret_file,
            } }
        });
    }
    zenoh::Config::from_json5(&json.to_string())
        .map_err(anyhow::Error::from_boxed)
        .context("the [tunnel] section makes no valid Zenoh config")
}

/// The credential this host presents: the first `user:password` line of `path`.
fn read_secret(path: &str) -> Result<(String, String)> {
    let text = althold_config::files::read_to_string(
        std::path::Path::new(path),
        althold_config::files::SECRET,
    )
    .context("tunnel.secret_file")?;
    let line = text
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#'))
        .with_context(|| format!("tunnel.secret_file {path:?} holds no user:password line"))?;
    match line.split_once(':') {
        Some((u, p)) if !u.is_empty() && !p.is_empty() => Ok((u.to_string(), p.to_string())),
        _ => bail!("tunnel.secret_file {path:?}: the first line is not user:password"),
    }
}

type ZLink = Link<ipc::Service, Tunnel<ZenohCarrier>>;

struct TunnelTask<'a> {
    link: ZLink,
    crossings: Vec<Crossing>,
    remote: &'a Listener<iceoryx2_link_backend::WakeService>,
    locals: &'a [Listener<ipc::Service>],
    arrivals: &'a [Box<dyn Arrivals>],
    /// The drone part: heartbeats, to see the ground's tunnel come back as a new process.
    statuses: Option<&'a ports::Rx<althold_wire::sample::Status>>,
    /// The pid of the other part's tunnel, once seen running.
    peer: Option<u32>,
    /// When its last heartbeat came.
    peer_heard: Option<Instant>,
    next_discover: Instant,
    /// Wake-ups by the other host (Zenoh) and by this host's publishers.
    remote_wakes: u64,
    local_wakes: u64,
    /// The longest discovery and propagation (they hold back what waits to cross).
    slowest_discover: Duration,
    slowest_propagate: Duration,
    slow_discovers: u64,
    slow_propagates: u64,
    bridged: bool,
    propagations: u64,
    failures: u64,
    last_warning: Option<Instant>,
}

impl TunnelTask<'_> {
    fn all_bridged(&self) -> bool {
        let b = self.link.bridges();
        self.crossings
            .iter()
            .all(|c| b.contains(&c.pubsub) && b.contains(&c.event))
    }

    fn warn(&mut self, what: &str) {
        self.failures += 1;
        if self
            .last_warning
            .is_none_or(|t| t.elapsed() > Duration::from_secs(5))
        {
            self.last_warning = Some(Instant::now());
            tracing::warn!("tunnel: {what} ({} failures so far)", self.failures);
        }
    }

    fn cycle(&mut self) {
        let _ = self.remote.try_wait(|_| {});
        for l in self.locals {
            let _ = l.try_wait(|_| {});
        }
        if Instant::now() >= self.next_discover {
            let t = Instant::now();
            if let Err(e) = self.link.discover() {
                self.warn(&format!("discovery failed: {e}"));
            }
            if self.bridged {
                self.slowest_discover = self.slowest_discover.max(t.elapsed());
                self.slow_discovers += u64::from(t.elapsed() > SLOW);
            }
            self.next_discover = Instant::now()
                + if self.bridged {
                    REDISCOVER_PERIOD
                } else {
                    DISCOVER_PERIOD
                };
            if !self.bridged && self.all_bridged() {
                self.bridged = true;
                tracing::info!("tunnel: {} services bridged", self.crossings.len());
            }
        }
        let t = Instant::now();
        if let Err(e) = self.link.propagate() {
            self.warn(&format!("propagation failed: {e}"));
        }
        for a in self.arrivals {
            if let Err(e) = a.wake_if_any() {
                self.warn(&format!("{e:#}"));
            }
        }
        if self.bridged {
            if t.elapsed() > SLOW {
                tracing::debug!(
                    took_us = t.elapsed().as_micros() as u64,
                    at_ns = althold_runtime::clock::monotonic_ns(),
                    "tunnel: slow propagation"
                );
            }
            self.slowest_propagate = self.slowest_propagate.max(t.elapsed());
            self.slow_propagates += u64::from(t.elapsed() > SLOW);
        }
        self.propagations += 1;
    }
}

impl TunnelTask<'_> {
    /// The drone part: when the ground's tunnel comes back as a new process, or over a new
    /// Zenoh session after a network cut longer than the lease ([`PEER_LOST`]), what the drone
    /// published meanwhile reached nobody over there. iceoryx2 hands a publisher's history only
    /// to a subscriber that is new, so this tunnel ends (exit 1) and the supervisor starts it
    /// again: its new subscribers get the drone's last samples (60 per publisher, 3.9 s, and
    /// the failsafe's transitions), which cross, and the ground's recorder keeps the ones it
    /// lacks. Only the drone part does it: the ground's side of the loop is commands, which a
    /// cut loses as a real link would (the drone's failsafe flies on).
    fn watch_peer(&mut self) -> Result<bool> {
        let Some(rx) = self.statuses else {
            return Ok(true);
        };
        let me = std::process::id();
        let now = Instant::now();
        let (mut back, mut silent) = (None, None);
        rx.drain(|_, s| {
            if s.role == Role::Tunnel as u32 && s.pid != me && s.state == state::RUNNING {
                match self.peer {
                    None => self.peer = Some(s.pid),
                    Some(p) if p != s.pid => back = Some((p, s.pid)),
                    Some(_) => {
                        if let Some(t) = self.peer_heard.filter(|t| now - *t > PEER_LOST) {
                            silent = Some(now - t);
                        }
                    }
                }
                self.peer_heard = Some(now);
            }
        })?;
        if let Some((old, new)) = back {
            bail!(
                "the ground's tunnel came back (pid {old} -> {new}): restarting this one so \
                 that what the drone published meanwhile crosses"
            );
        }
        if let Some(silent) = silent {
            bail!(
                "the ground's tunnel is back after {:.1} s out of reach (longer than Zenoh's \
                 lease: a new session): restarting this one so that what the drone published \
                 meanwhile crosses",
                silent.as_secs_f64()
            );
        }
        Ok(true)
    }
}

/// What wakes the tunnel.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    /// The other part's samples arrived over Zenoh.
    Remote,
    /// A local service to bridge has samples.
    Local,
    /// Time to beat.
    Beat,
    /// Time to look for the other part's services again.
    Discover,
}

impl Task for TunnelTask<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        match woke {
            Woke::Remote => self.remote_wakes += 1,
            // As before the inputs had names: every wake-up but the remote's counts as local.
            Woke::Local | Woke::Beat | Woke::Discover => self.local_wakes += 1,
        }
        self.cycle();
        self.watch_peer()
    }

    fn beat(&self) -> Beat {
        Beat {
            state: if self.bridged {
                state::RUNNING
            } else {
                state::STARTING
            },
            processed: self.propagations,
            rejected: self.failures,
            fault: 0,
        }
    }

    fn stop(mut self, _done: bool) -> Result<Beat> {
        let until = Instant::now() + FLUSH;
        while Instant::now() < until {
            self.cycle();
            std::thread::sleep(Duration::from_millis(1));
        }
        tracing::info!(
            propagations = self.propagations,
            remote_wakes = self.remote_wakes,
            local_wakes = self.local_wakes,
            slowest_discover_us = self.slowest_discover.as_micros() as u64,
            slowest_propagate_us = self.slowest_propagate.as_micros() as u64,
            slow_discovers = self.slow_discovers,
            slow_propagates = self.slow_propagates,
            failures = self.failures,
            "tunnel stopped"
        );
        Ok(Beat {
            state: state::STOPPING,
            ..self.beat()
        })
    }
}

/// The tunnel process of this host's part.
pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    if cfg.tunnel.part == Part::Whole {
        bail!("the tunnel runs only in a split graph: tunnel.part must be drone or ground");
    }
    let zenoh = zenoh_config(cfg)?;
    let crossings = crossings(cfg, args.lockstep, args.drones)?;
    let p = Process::new(args, Role::Tunnel)?;
    let iox = althold_wire::iceoryx::config(&cfg.graph.name)?;
    // The link's own node: what it bridges is what other nodes (this process's included) offer.
    let node = NodeBuilder::new()
        .name(&"althold-tunnel-link".try_into().context("node name")?)
        .config(&iox)
        .create::<ipc::Service>()
        .context("cannot create the tunnel's iceoryx2 node")?;
    let carrier = ZenohCarrier::create(zenoh).with_context(|| {
        format!(
            "cannot open the Zenoh session (listen {:?}, connect {:?})",
            cfg.tunnel.listen, cfg.tunnel.connect
        )
    })?;
    let names: Vec<String> = crossings.iter().map(|c| c.name.clone()).collect();
    let mut link = Link::new(node, Tunnel::new(carrier, &iox))
        .with_filter(move |n| names.iter().any(|c| c == n.as_str()));
    let remote = link
        .listener()
        .context("cannot create the tunnel's wake-up")?;
    // Every crossing service exists on this side with the table's QoS, and the wake-ups of
    // what this part publishes wake the tunnel.
    let mut services = Vec::new();
    let mut locals = Vec::new();
    let mut arrivals = Vec::new();
    for c in &crossings {
        // Heartbeats and supervision go both ways and are read by polling: no probe for them.
        let inbound = c.subscribed_here && !c.outbound;
        let Opened {
            service,
            listener,
            arrivals: probe,
        } = open_typed(&p, c, inbound)?;
        services.push(service);
        arrivals.extend(probe);
        if c.outbound {
            locals.push(listener);
        }
    }
    let mut inputs = p.inputs();
    inputs.on(&remote, Woke::Remote)?;
    let statuses = match cfg.tunnel.part {
        Part::Drone => Some(p.subscriber(graph::STATUS)?),
        _ => None,
    };
    for l in &locals {
        inputs.on(l, Woke::Local)?;
    }
    inputs.every_beat(Woke::Beat)?;
    inputs.every(DISCOVER_PERIOD, Woke::Discover)?;
    tracing::info!(
        part = cfg.tunnel.part.name(),
        services = crossings.len(),
        listen = ?cfg.tunnel.listen,
        connect = ?cfg.tunnel.connect,
        authenticated = !cfg.tunnel.secret_file.is_empty(),
        "tunnel up"
    );
    let mut task = TunnelTask {
        link,
        crossings,
        remote: &remote,
        locals: &locals,
        arrivals: &arrivals,
        statuses: statuses.as_ref(),
        peer: None,
        peer_heard: None,
        next_discover: Instant::now(),
        remote_wakes: 0,
        local_wakes: 0,
        slowest_discover: Duration::ZERO,
        slowest_propagate: Duration::ZERO,
        slow_discovers: 0,
        slow_propagates: 0,
        bridged: false,
        propagations: 0,
        failures: 0,
        last_warning: None,
    };
    task.cycle();
    p.drive(task, inputs)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A service added to the graph table that crosses needs a type here, or the tunnel stops
    /// at start ("the tunnel has no type for it"): found here, not by a split graph failing.
    #[test]
    fn every_service_that_crosses_has_a_type() {
        macro_rules! templates {
            ($($topic:expr),*) => { [$($topic.spec().template),*] };
        }
        let typed = typed_topics!(templates);
        for spec in graph::SERVICES.iter().filter(|s| s.crosses()) {
            assert!(
                typed.contains(&spec.template),
                "{} crosses and has no type in the tunnel",
                spec.template
            );
        }
    }
}
