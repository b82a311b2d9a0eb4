//! What every process of the graph shares at run time: its arguments, its heartbeat, and the wait for
//! the rest of the graph to be connected.

use anyhow::{Context, Result, bail};
use core::time::Duration;
use iceoryx2::prelude::*;
pub use iceoryx2::waitset::WaitSetRunResult;
use std::collections::BTreeSet;
use std::path::PathBuf;

use crate::alloc_count::{inside, outside};
use crate::doorbell::{ASLEEP, AWAKE, Bells, Doorbell, POLLING_ROLES};
use crate::ports::{self, Delivery, Polled, Rx, Tx};
use althold_config::GraphConfig;
use althold_config::config::Patience;
use althold_wire::graph::HEARTBEAT_PERIOD;
use althold_wire::graph::Role;
use althold_wire::graph::{self, Part, Topic, Wire};
use althold_wire::sample::{Status, state};
use std::rc::Rc;

/// Arguments the launcher passes to each process (`althold node <role> …`).
#[derive(Debug, Clone)]
pub struct NodeArgs {
    /// The graph config, for this drone (`--drone-index` applied).
    pub config: GraphConfig,
    /// Simulated graph time, as fast as the graph allows; otherwise real time.
    pub lockstep: bool,
    /// Plant: number of samples to run (lockstep: required; real time: optional).
    pub steps: Option<u64>,
    /// Plant: roles that must report ready before the first sample.
    pub wait_for: Vec<Role>,
    /// Recorder: how many drones to record, from `graph.drone_id` on (`up --drones N`).
    pub drones: u32,
    /// Recorder: the MCAP file to write. Plant (real time): where to write its loop statistics.
    pub output: Option<PathBuf>,
    /// This process replaces one that died (the supervisor restarted it).
    pub restarted: bool,
    /// Plant, when restarted: the sample index to continue from.
    pub start_seq: Option<u64>,
    /// Plant (real time): graph time (CLOCK_MONOTONIC ns) of its first tick, or of the schedule
    /// it joins at the next period boundary if that has passed.
    pub start_at: Option<u64>,
    /// Real time: the file it keeps what a restarted process continues from (the plant: its
    /// flight, at every tick; the controller and the link: the operator's settings, at every
    /// change), and resumes from when restarted.
    pub state: Option<PathBuf>,
}

impl NodeArgs {
    /// The arguments of a process that needs only its config and mode (an observer, an
    /// external node, a benchmark's worker): nothing to count, wait for or write.
    pub fn new(config: GraphConfig, lockstep: bool) -> NodeArgs {
        NodeArgs {
            config,
            lockstep,
            steps: None,
            wait_for: Vec::new(),
            drones: 1,
            output: None,
            restarted: false,
            start_seq: None,
            start_at: None,
            state: None,
        }
    }
}

/// Logs to stderr at `ALTHOLD_LOG`'s level (trace, debug, info — the default —, warn, error).
/// A `child` of the launcher logs plain lines without time (the launcher prefixes each with the
/// process's name); on a terminal, colours. A closed or full stderr never panics a process that
/// flies: its lines are lost.
pub fn init_logging(child: bool) {
    let level = match std::env::var("ALTHOLD_LOG").as_deref() {
        Ok("trace") => tracing::Level::TRACE,
        Ok("debug") => tracing::Level::DEBUG,
        Ok("warn") => tracing::Level::WARN,
        Ok("error") => tracing::Level::ERROR,
        _ => tracing::Level::INFO,
    };
    use std::io::IsTerminal;
    use tracing_subscriber::filter::{LevelFilter, Targets};
    use tracing_subscriber::prelude::*;
    // The live view's WebSocket crate reports every client that leaves without a close
    // handshake (a closed tab) as an ERROR; the viewer logs departures itself, at info.
    let filter = Targets::new().with_default(level).with_target(
        "foxglove::websocket::connected_client::poller",
        LevelFilter::OFF,
    );
    let layer = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(false)
        // tracing-subscriber's own report of a failed write would panic in `eprintln!`.
        .log_internal_errors(false)
        .with_ansi(!child && std::io::stderr().is_terminal());
    let _ = if child {
        tracing_subscriber::registry()
            .with(layer.without_time().with_filter(filter))
            .try_init()
    } else {
        tracing_subscriber::registry()
            .with(layer.with_filter(filter))
            .try_init()
    };
}

/// The config a process of drone index `drone_index` runs with (`--config`, `--drone-index`):
/// drone j of `up --drones N` gets its own services (id + j) and its own noise (seed + j).
pub fn node_config(path: &std::path::Path, drone_index: u32) -> Result<GraphConfig> {
    use anyhow::Context;
    let mut config = GraphConfig::from_file(path)?;
    if drone_index > 0 {
        config.graph.drone_id = config
            .graph
            .drone_id
            .checked_add(drone_index)
            .context("--drone-index: drone id out of range")?;
        config.graph.seed = config.graph.seed.wrapping_add(u64::from(drone_index));
    }
    Ok(config)
}

/// Installs iceoryx2's SIGINT/SIGTERM handler now. iceoryx2 installs it only at a node's first
/// wait, so a signal that came after the process made its node (and services) but before that
/// killed it by the default action, in the middle of its start, leaving its shared-memory files
/// (measured: `up` SIGTERM'd 5 ms in died with 143 and left 20 files). Called first thing by
/// the processes that fly or supervise a graph (`up`, `node`, and [`Process::new`] for external
/// nodes); their loops then see the signal at their first wait and stop as on any other signal.
pub fn catch_termination_early() {
    // Making iceoryx2's handler singleton reads and clears the last signal. One caught before
    // (the handler was already installed: a second call, or a node already waited) is raised
    // again, so no stop request is lost.
    if let Some(sig) = iceoryx2_bb_posix::signal::SignalHandler::last_signal() {
        // Its handler is installed (it has just caught it).
        if let Some(sig) = crate::sys::Signal::from_named_raw(sig as i32) {
            crate::sys::raise(sig);
        }
    }
}

/// Takes SIGHUP as a stop too, for a process on a terminal (`top`): closing the terminal window
/// would otherwise kill it by the default action, its node and the graph's last files left in
/// /dev/shm.
pub fn catch_hangup() {
    crate::sys::catch_hangup();
}

/// Whether SIGINT, SIGTERM (or, after [`catch_hangup`], SIGHUP) asked the process to stop since
/// the last look (for a loop that waits on something else than a node, such as `top`'s
/// terminal; [`catch_termination_early`] first). Reading clears it.
pub fn stop_requested() -> bool {
    iceoryx2_bb_posix::signal::SignalHandler::termination_requested() || crate::sys::hung_up()
}

/// Sleeps up to `d` on `node`; true when SIGINT or SIGTERM asked the process to stop. A sleep
/// cut short by EINTR alone (the process stopped and continued: SIGSTOP/SIGCONT, Ctrl-Z and fg)
/// is not a stop: iceoryx2 reports it as `Interrupt` like a SIGINT, so the handler's flag is
/// looked at once more. (`TerminationRequest` means iceoryx2 read the flag, which reading
/// clears: it is a stop as it is, and a second look would miss it.)
pub fn sleep_or_stop(node: &Node<ipc::Service>, d: Duration) -> bool {
    use iceoryx2::node::NodeWaitFailure;
    match node.wait(d) {
        Ok(()) => false,
        Err(NodeWaitFailure::TerminationRequest) => true,
        Err(NodeWaitFailure::Interrupt) => node.wait(Duration::ZERO).is_err(),
    }
}

/// One graph process at run time, whatever its role: its iceoryx2 node (the graph's prefix), its
/// heartbeat, and the WaitSet its event loop blocks in, which also wakes it to beat when idle.
/// A role's process is one of these plus its node implementation (the plant's `PlantTask`, the
/// link's `LinkTask`, the controller's `Host`, …) and the services the graph table gives it.
pub struct Process {
    /// The iceoryx2 node, named after the role and drone (shared with the doorbells its
    /// publishers open later).
    pub node: Rc<Node<ipc::Service>>,
    /// Its status on `graph/status`.
    pub heartbeat: Heartbeat,
    /// What its event loop blocks in (a task names its attachments in [`Inputs`]).
    waitset: WaitSet<ipc::Service>,
    /// Its role.
    pub role: Role,
    /// The drone it serves.
    pub drone_id: u32,
    /// Lockstep: publishers block instead of dropping.
    pub delivery: Delivery,
    /// A polling lockstep process: its doorbell and how long it polls an idle graph before it
    /// blocks ([`Self::drive`]).
    polling: Option<(Doorbell, Duration)>,
    /// How long its real-time event loop spins after a wake-up before it blocks
    /// (`graph.spin_us`; zero in lockstep, whose chain polls instead).
    spin: Duration,
    /// Its part of a split graph (`[tunnel] part`): the services' history depends on it.
    pub part: Part,
}

impl Process {
    /// The process of `role` for `args` (graph, drone, mode).
    pub fn new(args: &NodeArgs, role: Role) -> Result<Self> {
        // Before the node exists, so a signal during the start stops the process, not kills it
        // half made (external nodes do not pass through `althold`'s main).
        catch_termination_early();
        let cfg = &args.config;
        let drone_id = cfg.graph.drone_id;
        if !args.lockstep && cfg.realtime.enabled() && crate::rt::REALTIME_ROLES.contains(&role) {
            use anyhow::Context;
            crate::rt::apply(&cfg.realtime).context("[realtime]")?;
            let (policy, priority) = crate::rt::current();
            tracing::info!(
                policy,
                priority,
                cpus = ?cfg.realtime.cpus,
                memory_locked = cfg.realtime.lock_memory,
                "real-time scheduling"
            );
        }
        if args.lockstep
            && let Some(cpus) = crate::rt::pin_lockstep(role, &cfg.graph.lockstep_cpus)?
        {
            tracing::info!(?cpus, "pinned (graph.lockstep_cpus)");
        }
        let node = crate::node::create(&cfg.graph.name, role, drone_id)?;
        let heartbeat = Heartbeat::new(&node, role, drone_id, cfg.tunnel.part)?;
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(ws_err)?;
        let spin = Duration::from_micros(cfg.graph.lockstep_spin_us);
        let polling = if args.lockstep && !spin.is_zero() && POLLING_ROLES.contains(&role) {
            Some((Doorbell::create(&node, role, drone_id)?, spin))
        } else {
            None
        };
        Ok(Process {
            node: Rc::new(node),
            heartbeat,
            waitset,
            role,
            drone_id,
            delivery: Delivery::for_mode(args.lockstep),
            polling,
            spin: Duration::from_micros(if args.lockstep { 0 } else { cfg.graph.spin_us }),
            part: cfg.tunnel.part,
        })
    }

    /// A publisher of `topic` for this drone (graph-wide topics have one name for all). In a
    /// polling lockstep process it rings its receivers' doorbells instead of notifying them
    /// while they poll ([`crate::doorbell`]).
    pub fn publisher<T: Wire>(&self, topic: Topic<T>) -> Result<Tx<T>> {
        let channel = self.channel(topic, self.drone_id)?;
        let bells = self
            .polling
            .as_ref()
            .and_then(|_| Bells::for_service(&self.node, topic.spec(), self.drone_id));
        let tx = match bells {
            Some(bells) => {
                channel.into_publisher_with_doorbells(self.role, self.delivery, bells)?
            }
            None => channel.publisher(self.role, self.delivery)?,
        };
        self.heartbeat.keep_connected(tx.reconnect());
        Ok(tx)
    }

    /// A subscriber of `topic` for this drone, whose listener a task names in its [`Inputs`].
    pub fn subscriber<T: Wire>(&self, topic: Topic<T>) -> Result<Rx<T>> {
        Ok(self.channel(topic, self.drone_id)?.subscriber()?)
    }

    /// Service `topic` of drone `id`, opened with the QoS of this process's graph part.
    pub fn channel<T: Wire>(&self, topic: Topic<T>, id: u32) -> Result<ports::Channel<T>> {
        Ok(ports::open_for(&self.node, topic, id, self.part)?)
    }

    /// [`wait_for_roles`] for this process.
    pub fn wait_for_roles(&self, roles: &[Role], patience: Patience) -> Result<bool> {
        wait_for_roles(
            &self.node,
            roles,
            self.drone_id,
            patience,
            &self.heartbeat,
            self.part,
        )
    }

    /// The inputs of a task of this process, to name with [`Inputs::on`], [`Inputs::every`]
    /// and [`Inputs::poll`] and hand to [`Self::drive`].
    pub fn inputs<I: Copy + PartialEq>(&self) -> Inputs<'_, I> {
        Inputs {
            waitset: &self.waitset,
            guards: Vec::new(),
            intervals: Vec::new(),
            which: Vec::new(),
            polled: Vec::new(),
        }
    }

    /// Runs `task` until its work is done or the process is told to stop ([`Task`]), woken by
    /// `inputs`: on every wake-up it is handed the input that fired. In lockstep, for the roles
    /// that poll ([`crate::doorbell::POLLING_ROLES`], `graph.lockstep_spin_us` > 0), the loop
    /// takes the samples of the subscribers named by [`Inputs::poll`] by polling their shared
    /// memory, yielding the CPU between polls, and blocks only after the graph was idle for
    /// `lockstep_spin_us`; its other inputs (control plane, timers, the beat) are looked at
    /// about every [`OTHERS_PERIOD`]. Otherwise it is the event loop, which spins for
    /// `graph.spin_us` in real time before it blocks.
    pub fn drive<T: Task>(&self, mut task: T, inputs: Inputs<'_, T::Input>) -> Result<()> {
        let Inputs {
            waitset: _,
            guards: _guards,
            intervals: _intervals,
            which,
            polled,
        } = inputs;
        let mut step = |woke: Wake| {
            // Every attachment is named (`Inputs` makes them all); one that is not has no task
            // work, but the wake-up still beats.
            let more = match which.iter().find(|(w, _)| *w == woke) {
                Some((_, input)) => task.on_wake(*input)?,
                None => true,
            };
            let b = task.beat();
            // Every wake-up may beat (the interval alone starves under load).
            self.heartbeat
                .tick_with(b.state, b.processed, b.rejected, b.fault, || task.detail())?;
            Ok(more)
        };
        let before = crate::alloc_count::allocations();
        let told_to_stop = match &self.polling {
            Some((bell, spin)) if !polled.is_empty() => {
                poll_loop(&self.waitset, bell, *spin, &polled, &mut step)
            }
            _ => run_event_loop(&self.waitset, self.spin, &mut step),
        }
        .with_context(|| self.role.name().to_string());
        crate::alloc_count::report(self.role.name(), before);
        let told_to_stop = told_to_stop?;
        // The last figure (the plant's stepping time in lockstep) goes with the final status.
        let detail = task.detail();
        let last = task.stop(!told_to_stop)?;
        // The graph may be going away around it: a status that cannot go out is not a failure.
        if let Err(e) = self.heartbeat.send(
            last.state,
            last.processed,
            last.rejected,
            last.fault,
            detail,
            true,
        ) {
            tracing::warn!("cannot publish the final status: {e:#}");
        }
        Ok(())
    }
}

/// Which attachment of a WaitSet fired (inside the runtime; a task is handed its own
/// [`Task::Input`]).
type Wake = WaitSetAttachmentId<ipc::Service>;

/// A task's inputs: which of its own wake-ups ([`Task::Input`]) each WaitSet attachment is, and,
/// in a polling lockstep process, which subscribers the loop polls. Made by
/// [`Process::inputs`]; [`Process::drive`] holds the attachments for as long as its loop runs.
pub struct Inputs<'a, I> {
    waitset: &'a WaitSet<ipc::Service>,
    guards: Vec<WaitSetGuard<'a, 'a, ipc::Service>>,
    intervals: Vec<WaitSetGuard<'a, 'static, ipc::Service>>,
    which: Vec<(Wake, I)>,
    polled: Vec<(Wake, &'a dyn Polled)>,
}

impl<'a, I: Copy + PartialEq> Inputs<'a, I> {
    /// Wakes the task with `input` when `source` (a listener, a timer, a socket) has an event.
    pub fn on<S: SynchronousMultiplexing + core::fmt::Debug + ?Sized>(
        &mut self,
        source: &'a S,
        input: I,
    ) -> Result<()> {
        let waitset: &'a WaitSet<ipc::Service> = self.waitset;
        let guard = waitset.attach_notification(source).map_err(ws_err)?;
        self.keep(guard, input);
        Ok(())
    }

    /// Wakes the task with `input` every `period`.
    pub fn every(&mut self, period: Duration, input: I) -> Result<()> {
        let waitset: &'a WaitSet<ipc::Service> = self.waitset;
        let guard = waitset.attach_interval(period).map_err(ws_err)?;
        self.which
            .push((WaitSetAttachmentId::from_guard(&guard), input));
        self.intervals.push(guard);
        Ok(())
    }

    /// Wakes an idle task with `input` every heartbeat period, so that it still beats (a busy
    /// one beats on its other wake-ups, [`Heartbeat::tick`]).
    pub fn every_beat(&mut self, input: I) -> Result<()> {
        self.every(HEARTBEAT_PERIOD, input)
    }

    /// In a polling lockstep process, the loop polls `rx` and hands the task `input` when it has
    /// samples: the input [`Self::on`] named for `rx`'s listener (elsewhere the listener wakes
    /// it, and this changes nothing).
    pub fn poll(&mut self, rx: &'a dyn Polled, input: I) -> Result<()> {
        let Some((wake, _)) = self.which.iter().find(|(_, i)| *i == input) else {
            bail!("a polled input must be attached first (`Inputs::on` its listener)");
        };
        self.polled.push((wake.clone(), rx));
        Ok(())
    }

    fn keep(&mut self, guard: WaitSetGuard<'a, 'a, ipc::Service>, input: I) {
        self.which
            .push((WaitSetAttachmentId::from_guard(&guard), input));
        self.guards.push(guard);
    }
}

/// What a task's heartbeat says now ([`Task::beat`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct Beat {
    /// Its lifecycle state ([`state`]).
    pub state: u32,
    /// Samples it handled.
    pub processed: u64,
    /// Samples it rejected.
    pub rejected: u64,
    /// A fault it runs with ([`Status::fault`]), 0 = none.
    pub fault: u32,
}

/// The role-specific figures of a heartbeat ([`Status::detail`], [`Status::loop_p50_us`],
/// [`Status::failsafe`]); 0 = none.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Detail {
    /// [`Status::detail`].
    pub figure: u32,
    /// [`Status::loop_p50_us`].
    pub loop_p50_us: u32,
    /// [`Status::failsafe`].
    pub failsafe: u32,
}

/// The lifecycle every role's process implements (plant, link, controller, gateway, recorder,
/// and nodes built on their own), as copper-rs's tasks: a task is created from the config, with
/// the ports and WaitSet attachments it borrows from its [`Process`]; [`Process::drive`] owns the
/// loop: on every wake-up it calls [`Task::on_wake`] and then beats with [`Task::beat`]; when the
/// loop ends — the task's work done, or the process told to stop — it calls [`Task::stop`] once.
pub trait Task {
    /// What wakes it, in its own words: typically an enum with a variant per subscriber, timer
    /// or control plane, each named once in its [`Inputs`].
    type Input: Copy + PartialEq;
    /// One wake-up: `input` fired. `Ok(false)`: its work is done.
    fn on_wake(&mut self, input: Self::Input) -> Result<bool>;
    /// What its heartbeat carries now.
    fn beat(&self) -> Beat;
    /// The role-specific figures of the heartbeat, computed only when a beat is due.
    fn detail(&self) -> Detail {
        Detail::default()
    }
    /// The loop ended: `done` is true when the task's work is finished, false when the process
    /// was told to stop. Its last words; returns the final status to publish (FINISHED or
    /// STOPPING, with its figures).
    fn stop(self, done: bool) -> Result<Beat>;
}

/// Publishes this process's [`Status`] on the graph's status service.
pub struct Heartbeat {
    tx: Tx<Status>,
    role: Role,
    drone_id: u32,
    pid: u32,
    last: core::cell::Cell<Option<std::time::Instant>>,
    /// The process's publishers, whose connections each beat updates ([`Tx::reconnect`]).
    publishers: core::cell::RefCell<Vec<ports::Reconnect>>,
}

impl Heartbeat {
    /// The heartbeat of `role` for drone `drone_id`, in graph part `part`.
    pub fn new(node: &Node<ipc::Service>, role: Role, drone_id: u32, part: Part) -> Result<Self> {
        let tx =
            ports::open_for(node, graph::STATUS, 0, part)?.publisher(role, Delivery::NeverBlock)?;
        Ok(Self {
            tx,
            role,
            drone_id,
            pid: std::process::id(),
            last: core::cell::Cell::new(None),
            publishers: core::cell::RefCell::new(Vec::new()),
        })
    }

    /// Updates `publisher`'s connections at every beat, so a subscriber that came late (a
    /// restarted recorder) gets its history within a beat even if it sends rarely.
    pub fn keep_connected(&self, publisher: ports::Reconnect) {
        self.publishers.borrow_mut().push(publisher);
    }

    /// Publishes if a heartbeat period has passed since the last one. Called on every wake-up: a
    /// WaitSet that always has an event ready (lockstep) never lets its interval fire, so the
    /// interval attachment alone would starve the heartbeat of a busy process.
    pub fn tick(&self, st: u32, processed: u64, rejected: u64) -> Result<()> {
        self.tick_with(st, processed, rejected, 0, Detail::default)
    }

    /// Whether the next [`Self::tick`] publishes.
    pub fn is_due(&self) -> bool {
        self.last
            .get()
            .is_none_or(|t| t.elapsed() >= HEARTBEAT_PERIOD)
    }

    /// [`Self::tick`] with a fault code ([`Status::fault`]) and the role-specific figures,
    /// computed only when a beat is due.
    pub fn tick_with(
        &self,
        st: u32,
        processed: u64,
        rejected: u64,
        fault: u32,
        detail: impl FnOnce() -> Detail,
    ) -> Result<()> {
        if self.is_due() {
            self.send(st, processed, rejected, fault, detail(), false)?;
        }
        Ok(())
    }

    /// Publishes now and wakes the readers: for changes of state (ready, running, finished), which
    /// a plant waiting for its graph or a recorder waiting for the end reacts to. Periodic beats
    /// ([`Self::tick`]) are published quietly: their readers poll them.
    pub fn publish(&self, st: u32, processed: u64, rejected: u64) -> Result<()> {
        self.send(st, processed, rejected, 0, Detail::default(), true)
    }

    /// [`Self::publish`] with a fault code ([`Status::fault`]).
    pub fn publish_with(&self, st: u32, processed: u64, rejected: u64, fault: u32) -> Result<()> {
        self.send(st, processed, rejected, fault, Detail::default(), true)
    }

    fn send(
        &self,
        st: u32,
        processed: u64,
        rejected: u64,
        fault: u32,
        detail: Detail,
        wake: bool,
    ) -> Result<()> {
        self.last.set(Some(std::time::Instant::now()));
        let now = crate::clock::monotonic_ns();
        let status = Status {
            wall_ns: now,
            processed,
            rejected,
            pid: self.pid,
            role: self.role as u32,
            state: st,
            drone_id: self.drone_id,
            fault,
            detail: detail.figure,
            loop_p50_us: detail.loop_p50_us,
            failsafe: detail.failsafe,
        };
        if wake {
            self.tx.send(&status, now)?;
        } else {
            self.tx.send_quiet(&status, now)?;
        }
        for p in self.publishers.borrow().iter() {
            p.update();
        }
        Ok(())
    }
}

/// Blocks until every role in `roles` has reported READY (or later) for `drone_id`, or fails as
/// `patience` says, naming the ones that did not. Returns early (Ok(false)) on SIGINT/SIGTERM.
pub fn wait_for_roles(
    node: &Node<ipc::Service>,
    roles: &[Role],
    drone_id: u32,
    patience: Patience,
    heartbeat: &Heartbeat,
    part: Part,
) -> Result<bool> {
    if roles.is_empty() {
        return Ok(true);
    }
    let status_rx: Rx<Status> = ports::open_for(node, graph::STATUS, 0, part)?.subscriber()?;
    let mut missing: BTreeSet<Role> = roles.iter().copied().collect();
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .context("cannot create waitset")?;
    let guard = waitset
        .attach_notification(status_rx.listener()?)
        .context("cannot attach to waitset")?;
    let tick = waitset
        .attach_interval(HEARTBEAT_PERIOD)
        .context("cannot attach interval")?;
    let (Patience::For(timeout) | Patience::Forever(timeout)) = patience;
    let mut start = std::time::Instant::now();
    let mut failure = None;
    while !missing.is_empty() {
        if start.elapsed() > timeout {
            let names: Vec<_> = missing.iter().map(|r| r.name()).collect();
            if let Patience::Forever(_) = patience {
                tracing::warn!(
                    "still waiting for the other part of the graph: no ready report from {} \
                     yet (is it started, and can the tunnels reach each other?)",
                    names.join(", ")
                );
                start = std::time::Instant::now();
                continue;
            }
            bail!(
                "the graph did not connect within {:.1} s: no ready report from {}",
                timeout.as_secs_f64(),
                names.join(", ")
            );
        }
        let result = waitset.wait_and_process_once(|id| {
            if id.has_event_from(&guard)
                && let Err(e) = status_rx.drain(|_, s| {
                    if s.state >= state::READY
                        && s.state <= state::FINISHED
                        && (s.drone_id == drone_id || s.role == Role::Recorder as u32)
                        && let Some(r) = Role::from_u32(s.role)
                    {
                        missing.remove(&r);
                    }
                })
            {
                failure = Some(anyhow::Error::from(e));
            }
            if id.has_event_from(&tick)
                && let Err(e) = heartbeat.publish(state::STARTING, 0, 0)
            {
                failure = Some(e);
            }
            CallbackProgression::Continue
        });
        if let Some(e) = failure.take() {
            return Err(e);
        }
        match result {
            Ok(WaitSetRunResult::TerminationRequest) => return Ok(false),
            // EINTR is not a stop: see `wait_once`.
            Ok(WaitSetRunResult::Interrupt) => {}
            Ok(_) => {}
            Err(e) => return Err(anyhow::Error::new(e).context("waitset failed")),
        }
    }
    Ok(true)
}

/// A WaitSet error, kept as the source of the error returned.
pub fn ws_err<E: core::error::Error + Send + Sync + 'static>(e: E) -> anyhow::Error {
    anyhow::Error::new(e).context("waitset")
}

/// A process's event loop: `step` on every wake-up of `waitset`, until SIGINT or SIGTERM
/// (returns `Ok(true)`) or until `step` returns `Ok(false)`, its work done (returns `Ok(false)`).
/// After each wake-up it polls for up to `spin` (yielding between polls) before it sleeps in the
/// kernel: the next sample of a chain usually comes within tens of µs, and a process still on its
/// CPU takes it without the wake-up (scheduler plus idle exit) that dominates the event-driven
/// hop. Polls yield, so on 2 cores the process with work gets the CPU from the ones spinning.
fn run_event_loop<F>(waitset: &WaitSet<ipc::Service>, spin: Duration, step: &mut F) -> Result<bool>
where
    F: FnMut(WaitSetAttachmentId<ipc::Service>) -> Result<bool>,
{
    loop {
        if let Some(told_to_stop) = wait_once(waitset, spin, true, step)? {
            return Ok(told_to_stop);
        }
    }
}

/// One round of a WaitSet: spin for up to `spin` (yielding between zero-timeout polls), then,
/// if `block` and nothing fired, wait until something does; `step` for every attachment that
/// fired. `Some(told_to_stop)` when the loop is over: `step`'s work done (`false`) or
/// SIGINT/SIGTERM (`true`).
fn wait_once<F>(
    waitset: &WaitSet<ipc::Service>,
    spin: Duration,
    block: bool,
    step: &mut F,
) -> Result<Option<bool>>
where
    F: FnMut(WaitSetAttachmentId<ipc::Service>) -> Result<bool>,
{
    use core::cell::Cell;
    let failure = Cell::new(None);
    let done = Cell::new(false);
    let fired = Cell::new(false);
    let mut on_event = |attachment: WaitSetAttachmentId<ipc::Service>| {
        fired.set(true);
        match inside(|| step(attachment)) {
            Ok(true) => CallbackProgression::Continue,
            Ok(false) => {
                done.set(true);
                CallbackProgression::Stop
            }
            Err(e) => {
                failure.set(Some(e));
                CallbackProgression::Stop
            }
        }
    };
    let mut result = None;
    if !spin.is_zero() || !block {
        let until = std::time::Instant::now() + spin;
        loop {
            let r = outside(|| {
                waitset.wait_and_process_once_with_timeout(&mut on_event, Duration::ZERO)
            });
            let idle = matches!(r, Ok(WaitSetRunResult::AllEventsHandled)) && !fired.get();
            if !idle || std::time::Instant::now() >= until {
                if !idle || !block {
                    result = Some(r);
                }
                break;
            }
            std::thread::yield_now();
        }
    }
    let result = result.unwrap_or_else(|| outside(|| waitset.wait_and_process_once(&mut on_event)));
    if let Some(e) = failure.take() {
        return Err(e);
    }
    if done.get() {
        return Ok(Some(false));
    }
    match result {
        Ok(WaitSetRunResult::TerminationRequest) => Ok(Some(true)),
        // The wait was interrupted (EINTR), which is not a stop by itself: a process stopped and
        // continued (SIGSTOP/SIGCONT: a debugger, Ctrl-Z and fg, a freezer cgroup) has its
        // epoll_wait return EINTR with no signal handled. SIGINT and SIGTERM are seen by
        // iceoryx2's handler, and the next wait returns TerminationRequest before it blocks.
        // (Treating Interrupt as a stop made a controller continued after 0.3 s exit 0 and took
        // the graph down.)
        Ok(WaitSetRunResult::Interrupt) => Ok(None),
        Ok(_) => Ok(None),
        Err(e) => Err(anyhow::Error::new(e).context("waitset failed")),
    }
}

/// How often a polling loop looks at its attachments that are not polled (the control plane,
/// timers, the beat, SIGINT/SIGTERM): one zero-timeout WaitSet round, a syscall.
pub const OTHERS_PERIOD: Duration = Duration::from_millis(1);

/// A polling loop reads the clock once per this many polls.
const CLOCK_EVERY: u32 = 8;

/// The polling lockstep loop ([`Process::drive_polling`]): an input has a sample → `step` with
/// its wake; idle for `spin` → block, with the doorbell protocol ([`crate::doorbell`]): clear the
/// wake-ups, say [`ASLEEP`] (fenced), look once more, and only then wait.
fn poll_loop<F>(
    waitset: &WaitSet<ipc::Service>,
    bell: &Doorbell,
    spin: Duration,
    inputs: &[(Wake, &dyn Polled)],
    step: &mut F,
) -> Result<bool>
where
    F: FnMut(WaitSetAttachmentId<ipc::Service>) -> Result<bool>,
{
    use std::time::Instant;
    for (_, rx) in inputs {
        rx.polled_by_loop();
    }
    let any_input = || -> Result<bool> {
        for (_, rx) in inputs {
            if rx.has_samples()? {
                return Ok(true);
            }
        }
        Ok(false)
    };
    bell.set(AWAKE);
    let mut idle_since = Instant::now();
    let mut others_due = idle_since + OTHERS_PERIOD;
    let mut sleeps = 0u64;
    let mut polls = 0u32;
    // Work came since the clock was last read: the idle time starts at the next reading.
    let mut worked_unclocked = false;
    let result = (|| loop {
        let mut worked = false;
        for (wake, rx) in inputs {
            if rx.has_samples()? {
                worked = true;
                if !inside(|| step(wake.clone()))? {
                    return Ok(false);
                }
            }
        }
        worked_unclocked |= worked;
        polls = polls.wrapping_add(1);
        // A clock read per poll was 5 % of a lockstep tick's CPU; every CLOCK_EVERY polls
        // (a few µs with the yields) is exact enough for a spin of hundreds of µs.
        if !polls.is_multiple_of(CLOCK_EVERY) {
            if !worked {
                std::thread::yield_now();
            }
            continue;
        }
        let now = Instant::now();
        if now >= others_due {
            others_due = now + OTHERS_PERIOD;
            if let Some(told_to_stop) = wait_once(waitset, Duration::ZERO, false, step)? {
                return Ok(told_to_stop);
            }
            // The inputs' wake-ups (from senders that saw a stale ASLEEP, or that notify every
            // sample) would fire this round again and again.
            for (_, rx) in inputs {
                rx.clear_wakeups()?;
            }
        }
        if worked_unclocked {
            worked_unclocked = false;
            idle_since = now;
            if !worked {
                std::thread::yield_now();
            }
            continue;
        }
        if now.duration_since(idle_since) < spin {
            std::thread::yield_now();
            continue;
        }
        for (_, rx) in inputs {
            rx.clear_wakeups()?;
        }
        bell.set(ASLEEP);
        sleeps += 1;
        if !any_input()? {
            let ended = wait_once(waitset, Duration::ZERO, true, step)?;
            if let Some(told_to_stop) = ended {
                return Ok(told_to_stop);
            }
        }
        bell.set(AWAKE);
        idle_since = Instant::now();
        others_due = idle_since + OTHERS_PERIOD;
    })();
    tracing::debug!(sleeps, "polling loop ended");
    result
}
