//! The plant process. Publishes y(k) on `drone/<id>/measurement` and holds the latest command
//! received on `drone/<id>/command`.
//!
//! Time semantics (the plant's one-step hold): a command received at graph time t in [t(k), t(k+1))
//! drives x(k+1). Real time: tick k is at t0 + k·Ts on absolute deadlines (timerfd, no drift).
//! Lockstep: tick k is at k·Ts; after publishing y(k) the plant waits for the link's StepDone(k),
//! which says every consequence of y(k) due at t(k) has been delivered, then takes the next step.

use crate::state_file::StateFile;
use crate::{PlantTask, Snapshot};
use althold_runtime::clock::{DeadlineTimer, monotonic_ns};
use althold_runtime::control::{self, Answer, PlantOp, PlantResponse, PlantServer};
use althold_runtime::lockstep::DroneSide;
use althold_runtime::ports::{Rx, Tx};
use althold_runtime::runtime::{Beat, Detail, NodeArgs, Process, Task};
use althold_runtime::stats::{LatencyHistogram, LoopStats};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{
    Command, Measurement, PlantEvent, StepDone, SupervisionEvent, command_flags, origin, state,
    supervision_kind,
};
use anyhow::{Result, bail};
use core::time::Duration;

/// Real time: how long each command took from its measurement's publication to the plant.
/// Samples of the first [`WARMUP_SAMPLES`] periods are not counted: the figure describes the
/// running loop, not process start-up (caches cold, other processes of the graph still starting).
struct LoopMeter {
    overhead: LatencyHistogram,
    /// Graph time of this run's first sample: earlier commands answer a previous plant's samples.
    since_ns: u64,
    period_ns: u64,
    commands: u64,
    late: u64,
}

impl LoopMeter {
    fn take(&mut self, cmd: &Command, now: u64) {
        if cmd.flags & command_flags::NOOP != 0 || cmd.meas_time_ns < self.since_ns {
            return;
        }
        let took = now.saturating_sub(cmd.meas_time_ns);
        self.overhead.record_ns(took);
        self.commands += 1;
        if took > self.period_ns {
            self.late += 1;
        }
    }
}

/// Periods at the start of a real-time run that the loop statistics leave out (about 1 s).
const WARMUP_SAMPLES: u64 = 16;

/// Drains the command queue into the plant; `next_tick_ns` is the nominal time of the next tick.
/// Hands every queued command to the task; returns how many there were.
/// `on_receipt` (real time, a split graph): a command's time is when it arrived, by this host's
/// clock; its stamp is the ground host's clock, which this one does not share.
fn receive(
    task: &mut PlantTask,
    rx: &Rx<Command>,
    next_tick_ns: u64,
    mut meter: Option<&mut LoopMeter>,
    on_receipt: bool,
) -> Result<u64> {
    let now = monotonic_ns();
    let n = rx.drain(|stamp, cmd| {
        if let Some(meter) = meter.as_deref_mut() {
            meter.take(&cmd, now);
        }
        let sent = if on_receipt { now } else { stamp.sent_ns };
        task.on_command(sent, &cmd, next_tick_ns)
    })?;
    Ok(n as u64)
}

/// The plant's outputs besides the measurement: its supervision events and its changes in flight.
struct Events<'a> {
    supervision: &'a Tx<SupervisionEvent>,
    plant: &'a Tx<PlantEvent>,
}

/// Takes tick `k` at `t`; a failsafe transition is logged and published on `graph/supervision`,
/// a change of the drone's dynamics on `drone/<id>/plant/event`.
fn take_tick(
    task: &mut PlantTask,
    k: u64,
    t: u64,
    events: &Events,
    lockstep: bool,
) -> Result<Measurement> {
    let mut transition = None;
    let m = task.tick(k, t, &mut |kind| transition = Some(kind));
    if let Some(change) = task.take_change() {
        tracing::info!(
            k,
            gain = change.gain,
            mass = change.mass,
            extra_delay = change.extra_delay,
            "the drone changed (from the {})",
            origin::name(change.origin)
        );
        events.plant.send(&change, t)?;
    }
    let events_tx = events.supervision;
    if let Some(kind) = transition {
        if kind != supervision_kind::FAILSAFE_HOLD {
            tracing::warn!(k, "failsafe: {}", supervision_kind::name(kind));
        }
        events_tx.send(
            &SupervisionEvent {
                time_ns: t,
                k,
                kind,
                role: Role::Plant as u32,
                // Lockstep recordings must not depend on the pid.
                pid: if lockstep { 0 } else { std::process::id() },
                drone_id: m.drone_id,
                ..Default::default()
            },
            t,
        )?;
    }
    Ok(m)
}

/// `gain 0.7, mass 1, extra delay 1 sample`.
fn describe(d: &crate::Dynamics) -> String {
    format!(
        "gain {}, mass {}, extra delay {} sample{}",
        d.gain,
        d.mass,
        d.extra_delay,
        if d.extra_delay == 1 { "" } else { "s" }
    )
}

/// How the plant's ticks are clocked.
enum Clock {
    /// Tick k+1 when the link says tick k is done (`StepDone(k)`); `total` ticks in all;
    /// `started`: when tick 0 went out (the stepping time is the final status's detail).
    Lockstep {
        total: u64,
        started: std::time::Instant,
    },
    /// Tick k at t0 + k·Ts on an absolute deadline (timerfd).
    RealTime {
        t0: u64,
        first_k: u64,
        late_ticks: u64,
        meter: LoopMeter,
    },
}

/// The plant process's task: the plant, its clock and the ports it borrows.
struct PlantProcess<'a> {
    task: PlantTask,
    clock: Clock,
    /// The next tick to take (lockstep: the last one taken).
    k: u64,
    /// Lockstep: commands received so far, and the count StepDone(k) says the link had sent
    /// (the tick ends when both are here).
    commands_received: u64,
    step_done: Option<u64>,
    /// Real time, a split graph: commands are timed on arrival ([`receive`]).
    on_receipt: bool,
    ts_ns: u64,
    steps: Option<u64>,
    finished: bool,
    lockstep: bool,
    drone_id: u32,
    output: Option<&'a std::path::Path>,
    node: &'a iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    meas_tx: &'a Tx<Measurement>,
    events: Events<'a>,
    cmd_rx: &'a Rx<Command>,
    step_rx: &'a Rx<StepDone>,
    timer: &'a DeadlineTimer,
    server: &'a PlantServer,
    /// Real time: where the state goes at every tick ([`crate::state_file`]), and its buffer.
    state: Option<(StateFile, Snapshot)>,
}

impl PlantProcess<'_> {
    /// Saves the state after a tick. A file that cannot be written costs the ability to resume
    /// after a crash, never the flight: said once, then no more attempts.
    fn save(&mut self, t0: u64) {
        if let Some((file, snap)) = self.state.as_mut() {
            self.task.snapshot_into(snap);
            (snap.t0_ns, snap.ts_ns, snap.next_k) = (t0, self.ts_ns, self.k);
            if let Err(e) = file.write(snap) {
                tracing::warn!(
                    "{e:#}: a restarted plant will start the flight over at y0 instead of continuing it"
                );
                self.state = None;
            }
        }
    }
}

impl PlantProcess<'_> {
    /// Answers `althold plant show|set`; a set takes effect at the next tick.
    fn serve(&mut self) -> Result<()> {
        // Lockstep: `k` is the last tick taken; real time: the next one to take.
        let next = self
            .task
            .change_tick(if self.lockstep { self.k + 1 } else { self.k });
        self.server.try_drain(|request| {
            let r = *request.payload();
            let (ok, text, d) = match PlantOp::from_u32(r.op) {
                Some(PlantOp::Show) => {
                    let d = self.task.dynamics();
                    (
                        true,
                        format!("drone {}: {}", self.drone_id, describe(&d)),
                        d,
                    )
                }
                Some(PlantOp::Set) => match r.change() {
                    Ok(change) => {
                        let d = self.task.request(&change, r.origin);
                        let text = format!(
                            "drone {}: {} from tick {next} on",
                            self.drone_id,
                            describe(&d)
                        );
                        tracing::info!(k = next, "plant set {}: {text}", change.text());
                        (true, text, d)
                    }
                    Err(e) => (false, format!("{e:#}"), self.task.dynamics()),
                },
                None => (
                    false,
                    format!("unknown plant request {}", r.op),
                    self.task.dynamics(),
                ),
            };
            let response = PlantResponse {
                k: next,
                gain: d.gain,
                mass: d.mass,
                extra_delay: d.extra_delay,
                ..PlantResponse::default()
            }
            .with_message(ok, &text);
            control::answer(request, response);
            anyhow::Ok(())
        })
    }

    fn lockstep_wake(&mut self, woke: Woke, total: u64) -> Result<()> {
        let ts_ns = self.ts_ns;
        let commands_may_be_here = match woke {
            Woke::Control => {
                self.serve()?;
                false
            }
            Woke::Step => {
                let k = self.k;
                self.step_rx.drain(|_, s| {
                    if s.tick == k {
                        self.step_done = Some(s.commands);
                    }
                })?;
                // On one host everything the link released at t(k) is queued once StepDone(k)
                // is here.
                self.step_done.is_some()
            }
            Woke::Command => true,
            Woke::Timer | Woke::Beat => false,
        };
        if commands_may_be_here {
            self.commands_received += receive(
                &mut self.task,
                self.cmd_rx,
                (self.k + 1) * ts_ns,
                None,
                false,
            )?;
        }
        // Tick k is done once StepDone(k) and every command the link sent before it are here
        // (through a tunnel, a command may come after the StepDone).
        if let Some(sent) = self.step_done
            && self.commands_received >= sent
        {
            self.step_done = None;
            self.k += 1;
            if self.k >= total {
                self.finished = true;
            } else {
                let t = self.k * ts_ns;
                let m = take_tick(&mut self.task, self.k, t, &self.events, self.lockstep)?;
                self.meas_tx.send(&m, t)?;
            }
        }
        Ok(())
    }

    fn real_time_wake(&mut self, woke: Woke) -> Result<bool> {
        match woke {
            Woke::Control => self.serve()?,
            Woke::Command => self.real_time_commands()?,
            Woke::Timer if self.timer.clear() => return self.real_time_tick(),
            Woke::Timer | Woke::Step | Woke::Beat => {}
        }
        Ok(true)
    }

    /// Real time: the commands the link released, each driving the period it arrived in.
    fn real_time_commands(&mut self) -> Result<()> {
        let Clock::RealTime { t0, meter, .. } = &mut self.clock else {
            return Ok(());
        };
        receive(
            &mut self.task,
            self.cmd_rx,
            *t0 + self.k * self.ts_ns,
            Some(meter),
            self.on_receipt,
        )?;
        Ok(())
    }

    /// Real time: tick k is due. `Ok(false)`: told to stop, no more ticks.
    fn real_time_tick(&mut self) -> Result<bool> {
        let ts_ns = self.ts_ns;
        let Clock::RealTime {
            t0,
            first_k,
            late_ticks,
            meter,
        } = &mut self.clock
        else {
            return Ok(true);
        };
        // Told to stop (the launcher signals every plant at once): no more ticks. With a hundred
        // processes exiting together a tick here would be late for nothing.
        if self.node.wait(Duration::ZERO).is_err() {
            return Ok(false);
        }
        let deadline = *t0 + self.k * ts_ns;
        // Commands released before t(k) drive this period; later ones wait.
        receive(
            &mut self.task,
            self.cmd_rx,
            deadline,
            Some(meter),
            self.on_receipt,
        )?;
        let now = monotonic_ns();
        if now > deadline + ts_ns / 2 && self.k >= *first_k + WARMUP_SAMPLES {
            *late_ticks += 1;
            // Said for the first few only: a machine that cannot keep up would flood the log.
            if *late_ticks <= 3 {
                tracing::warn!(
                    k = self.k,
                    late_ms = (now - deadline) as f64 / 1e6,
                    "tick taken more than half a period late"
                );
            }
        }
        let m = take_tick(&mut self.task, self.k, now, &self.events, self.lockstep)?;
        self.meas_tx.send(&m, now)?;
        self.k += 1;
        let t0 = *t0;
        if self.steps.is_some_and(|n| self.k >= n) {
            self.finished = true;
        } else {
            self.timer.arm_at(t0 + self.k * ts_ns)?;
        }
        self.save(t0);
        Ok(true)
    }
}

/// What wakes the plant.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Woke {
    /// `althold plant set|show`.
    Control,
    /// The link's commands.
    Command,
    /// Real time: tick k is due.
    Timer,
    /// Lockstep: the link says tick k is done.
    Step,
    /// Time to beat.
    Beat,
}

impl Task for PlantProcess<'_> {
    type Input = Woke;

    fn on_wake(&mut self, woke: Woke) -> Result<bool> {
        match self.clock {
            Clock::Lockstep { total, .. } => self.lockstep_wake(woke, total)?,
            Clock::RealTime { .. } => {
                if !self.real_time_wake(woke)? {
                    return Ok(false);
                }
            }
        }
        Ok(!self.finished)
    }

    fn beat(&self) -> Beat {
        Beat {
            state: state::RUNNING,
            processed: self.k,
            rejected: self.task.hold().rejected,
            fault: 0,
        }
    }

    /// Real time: the loop's round trip p99 and p50 so far (`up`'s live line, `althold top`);
    /// the histogram is scanned only when a beat is due. Lockstep: µs since tick 0 went out (the
    /// last one: the run's stepping time, what `bench lockstep` divides by).
    fn detail(&self) -> Detail {
        let us = |q: f64, meter: &LoopMeter| {
            meter.overhead.quantile_us(q).min(f64::from(u32::MAX)) as u32
        };
        let failsafe = self.task.failsafe_code();
        match &self.clock {
            Clock::Lockstep { started, .. } => Detail {
                figure: started.elapsed().as_micros().min(u128::from(u32::MAX)) as u32,
                failsafe,
                ..Detail::default()
            },
            Clock::RealTime { meter, .. } if meter.overhead.count() > 0 => Detail {
                figure: us(0.99, meter),
                loop_p50_us: us(0.5, meter),
                failsafe,
            },
            _ => Detail {
                failsafe,
                ..Detail::default()
            },
        }
    }

    fn stop(self, _done: bool) -> Result<Beat> {
        let (k, hold) = (self.k, self.task.hold());
        let mut late = 0;
        if let (
            Clock::RealTime {
                meter, late_ticks, ..
            },
            Some(path),
        ) = (&self.clock, self.output)
        {
            late = *late_ticks;
            let stats = LoopStats {
                drone_id: self.drone_id,
                samples: k,
                warmup_samples: WARMUP_SAMPLES,
                late_ticks: *late_ticks,
                commands: meter.commands,
                late_commands: meter.late,
                round_trip: meter.overhead.summary(),
            };
            stats.write_or_warn(path);
        }
        tracing::info!(
            samples = k,
            commands = hold.applied,
            rejected = hold.rejected,
            late_ticks = late,
            "plant {}",
            if self.finished { "finished" } else { "stopped" }
        );
        Ok(Beat {
            state: if self.finished {
                state::FINISHED
            } else {
                state::STOPPING
            },
            processed: k,
            rejected: hold.rejected,
            fault: 0,
        })
    }
}

/// A restarted plant continues the flight its predecessor saved in `path`: the same schedule
/// (tick k at t0 + k·Ts), and the ticks that passed while no plant ran are flown unseen (the
/// model advances with the command it held, the failsafe counts them, the noise stream moves
/// on; nothing is published for them). Returns the next tick to publish, the schedule's t0
/// and the snapshot's generation; None (with a warning: the flight starts over at y0) when
/// nothing usable was saved.
fn resume(
    task: &mut PlantTask,
    path: &std::path::Path,
    ts_ns: u64,
    events: &Events,
) -> Result<Option<(u64, u64, u64)>> {
    let saved = match StateFile::read(path) {
        Ok(Some((s, generation))) if s.ts_ns == ts_ns => Some((s, generation)),
        Ok(Some((s, _))) => {
            tracing::warn!(
                "the saved state has Ts = {} ns, the config {ts_ns} ns",
                s.ts_ns
            );
            None
        }
        Ok(None) => None,
        Err(e) => {
            tracing::warn!("{e:#}");
            None
        }
    };
    let Some((s, generation)) = saved else {
        tracing::warn!(
            "no saved plant state in {}: the simulated drone starts over at y0",
            path.display()
        );
        return Ok(None);
    };
    if let Err(e) = task.restore(&s) {
        tracing::warn!("{e:#}: the simulated drone starts over at y0");
        return Ok(None);
    }
    // The first tick at least half a period from now: time to get to the loop.
    let now = monotonic_ns();
    let due = (now + ts_ns / 2).saturating_sub(s.t0_ns).div_ceil(ts_ns);
    let next = due.max(s.next_k);
    for k in s.next_k..next {
        take_tick(task, k, s.t0_ns + k * ts_ns, events, false)?;
    }
    let unseen = next - s.next_k;
    tracing::warn!(
        k = next,
        unseen,
        "resumed the flight from the saved state of tick {} ({unseen} ticks flown unseen while no plant ran)",
        s.next_k.saturating_sub(1)
    );
    events.supervision.send(
        &SupervisionEvent {
            time_ns: now,
            k: next,
            kind: supervision_kind::RESUMED,
            role: Role::Plant as u32,
            pid: std::process::id(),
            count: unseen.min(u64::from(u32::MAX)) as u32,
            drone_id: s.drone_id,
            ..Default::default()
        },
        now,
    )?;
    Ok(Some((next, s.t0_ns, generation)))
}

/// Where a real-time plant saves its state at every tick ([`crate::state_file`]), and its buffer.
type Saving = (StateFile, Snapshot);

/// A real-time plant's clock: its first tick one period from now (or on the common schedule of
/// `up --drones N`), or, restarted, where its state file says; the timer armed for it.
fn real_time_clock(
    args: &NodeArgs,
    task: &mut PlantTask,
    timer: &DeadlineTimer,
    events: &Events,
) -> Result<(Clock, u64, Option<Saving>)> {
    let cfg = &args.config;
    let ts_ns = cfg.model.ts_ns();
    tracing::info!(ts_ms = cfg.model.ts_s * 1e3, "plant running in real time");
    // First tick one period from now, so every subscriber sees the whole run. A restarted
    // plant continues the sample numbering it is given (the controller ignores seqs it has
    // seen).
    let mut k = args.start_seq.unwrap_or(0);
    let mut state = None;
    let now = monotonic_ns();
    let first_tick = match args.start_at {
        // A common start (`up --drones N`): the first period boundary of the graph's
        // schedule from now on, so the plants of a many-drone graph tick in fixed phases.
        Some(at) if at > 0 => at + (now.saturating_sub(at)).div_ceil(ts_ns) * ts_ns,
        _ => now + ts_ns,
    };
    let mut t0 = first_tick.saturating_sub(k * ts_ns);
    let saved = match (&args.state, args.restarted) {
        (Some(path), true) => resume(task, path, ts_ns, events)?,
        _ => None,
    };
    let after = match saved {
        Some((next_k, origin, generation)) => {
            (k, t0) = (next_k, origin);
            generation
        }
        None => 0,
    };
    if let Some(path) = &args.state {
        state = Some((StateFile::open(path, after)?, Snapshot::default()));
    }
    timer.arm_at(t0 + k * ts_ns)?;
    let clock = Clock::RealTime {
        t0,
        first_k: k,
        late_ticks: 0,
        meter: LoopMeter {
            overhead: LatencyHistogram::new(),
            since_ns: t0 + (k + WARMUP_SAMPLES) * ts_ns,
            period_ns: ts_ns,
            commands: 0,
            late: 0,
        },
    };
    Ok((clock, k, state))
}

pub fn run(args: &NodeArgs) -> Result<()> {
    let cfg = &args.config;
    let id = cfg.graph.drone_id;
    let mut task = PlantTask::new(cfg)?;
    let p = Process::new(args, Role::Plant)?;
    let meas_tx = p.publisher(graph::DRONE_MEASUREMENT)?;
    let cmd_rx = p.subscriber(graph::DRONE_COMMAND)?;
    let step_rx = p.subscriber(graph::SIM_STEP)?;
    p.heartbeat.publish(state::STARTING, 0, 0)?;

    if !p.wait_for_roles(&args.wait_for, cfg.connect_patience())? {
        return Ok(()); // stopped before the graph connected
    }
    p.heartbeat.publish(state::RUNNING, 0, 0)?;
    let ts_ns = cfg.model.ts_ns();
    let events_tx = p.publisher(graph::SUPERVISION)?;
    let plant_tx = p.publisher(graph::PLANT_EVENT)?;
    let events = Events {
        supervision: &events_tx,
        plant: &plant_tx,
    };
    let server = PlantServer::new(&p.node, graph::PLANT_CONTROL, id)?;
    let timer = DeadlineTimer::new()?;
    let mut inputs = p.inputs();
    inputs.on(server.listener(), Woke::Control)?;
    inputs.on(cmd_rx.listener()?, Woke::Command)?;
    inputs.every_beat(Woke::Beat)?;
    inputs.on(&timer, Woke::Timer)?;
    inputs.on(step_rx.listener()?, Woke::Step)?;
    inputs.poll(&step_rx, Woke::Step)?;
    inputs.poll(&cmd_rx, Woke::Command)?;

    let mut k = 0;
    let mut finished = false;
    let mut state = None;
    let clock = if args.lockstep {
        tracing::info!(steps = ?args.steps, "plant running in lockstep");
        let Some(total) = args.steps else {
            bail!("lockstep needs --steps N");
        };
        // Tick 0 is published before the loop; each StepDone(k) triggers tick k+1.
        if total > 0 {
            meas_tx.send(&take_tick(&mut task, 0, 0, &events, true)?, 0)?;
        } else {
            finished = true;
        }
        Clock::Lockstep {
            total,
            started: std::time::Instant::now(),
        }
    } else {
        let (clock, first_k, saved_state) = real_time_clock(args, &mut task, &timer, &events)?;
        (k, state) = (first_k, saved_state);
        clock
    };
    let process = PlantProcess {
        task,
        clock,
        k,
        commands_received: 0,
        step_done: None,
        on_receipt: args.config.tunnel.times_on_arrival(args.lockstep),
        ts_ns,
        steps: args.steps,
        finished,
        lockstep: args.lockstep,
        drone_id: id,
        output: args.output.as_deref(),
        node: &p.node,
        meas_tx: &meas_tx,
        events,
        cmd_rx: &cmd_rx,
        step_rx: &step_rx,
        timer: &timer,
        server: &server,
        state,
    };
    if finished {
        // Nothing to run (`--steps 0`): the final status only.
        let last = process.stop(true)?;
        return p
            .heartbeat
            .publish(last.state, last.processed, last.rejected);
    }
    p.drive(process, inputs)
}
