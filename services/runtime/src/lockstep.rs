//! The lockstep protocol, in one place, and the node interfaces it steps.
//!
//! Tick k is at graph time t(k) = k·Ts. The drone side takes tick k (failsafe, one model step)
//! and publishes y(k) stamped t(k). The link takes it in and releases what is due at t(k); the
//! controller answers every released measurement with exactly one command (a NOOP for a stale
//! one); once every one is answered, the link releases the commands due at t(k) and publishes
//! `StepDone(k)` on `sim/<id>/step` ([`Barrier`]); the drone side applies what it received and
//! takes tick k+1. Publishers block instead of dropping, so nothing is lost.
//!
//! The nodes are the pure implementations behind the processes ([`DroneSide`]: the plant,
//! [`Relay`]: the link, [`Ground`]: the controller host): the processes drive them from their
//! WaitSets, and [`step`] drives the same implementations in one process, in the same order,
//! with no IPC: `althold_studies::sim`, the reference the processes must match bit for bit.

use althold_wire::sample::{Command, Measurement, command_flags};

/// The drone side of a graph as a node: takes ticks, holds commands.
pub trait DroneSide {
    /// A command arrived, published at graph time `sent_ns`; `next_tick_ns` is the nominal time
    /// of the next tick (a command sent before it drives the next period, a later one the one
    /// after).
    fn on_command(&mut self, sent_ns: u64, command: &Command, next_tick_ns: u64);
    /// Takes tick `k` at graph time `t_ns` and returns y(k). The first tick taken samples the
    /// initial state; every later one first runs the failsafe (a transition is handed to
    /// `failsafe` as its `supervision_kind`) and advances the model one period.
    fn tick(&mut self, k: u64, t_ns: u64, failsafe: &mut dyn FnMut(u32)) -> Measurement;
}

/// The link as a node: both directions' impairments, in graph time.
pub trait Relay {
    /// A measurement from the drone side, published at `t_ns`.
    fn on_measurement(&mut self, t_ns: u64, m: Measurement);
    /// A command from the ground, published at `t_ns` (a NOOP answer is counted by the caller,
    /// never forwarded).
    fn on_command(&mut self, t_ns: u64, c: Command);
    /// The next measurement due at `t_ns`, if any (in release order).
    fn due_measurement(&mut self, t_ns: u64) -> Option<Measurement>;
    /// The next command due at `t_ns`, if any (in release order).
    fn due_command(&mut self, t_ns: u64) -> Option<Command>;
}

/// The ground side as a node: one command per measurement.
pub trait Ground {
    /// The command answering `m` (flag NOOP for a stale or duplicate one).
    fn answer(&mut self, m: &Measurement) -> Command;
}

/// What one in-process step produced, for a caller that keeps the run.
#[derive(Debug, Clone, Copy)]
pub enum Stepped {
    /// y(k) as the drone side published it.
    Measurement(Measurement),
    /// A command the ground sent (NOOP answers are not sent).
    Command(Command),
}

/// Tick `k` of the whole loop in one process, in the protocol's order. `answers` is scratch
/// room for the tick's commands, kept by the caller so that a run allocates it once.
pub fn step(
    k: u64,
    ts_ns: u64,
    drone: &mut impl DroneSide,
    link: &mut impl Relay,
    ground: &mut impl Ground,
    answers: &mut Vec<Command>,
    out: &mut impl FnMut(Stepped),
) {
    let t = k * ts_ns;
    // Lockstep recordings carry no failsafe event from here; the processes publish them.
    let m = drone.tick(k, t, &mut |_| {});
    out(Stepped::Measurement(m));
    link.on_measurement(t, m);
    answers.clear();
    while let Some(m) = link.due_measurement(t) {
        answers.push(ground.answer(&m));
    }
    for c in answers.drain(..) {
        if c.flags & command_flags::NOOP == 0 {
            out(Stepped::Command(c));
            link.on_command(t, c);
        }
    }
    while let Some(c) = link.due_command(t) {
        drone.on_command(t, &c, t + ts_ns);
    }
}

/// The link's side of the barrier in the processes: tick k opens with the drone side's y(k),
/// and closes (`StepDone(k)` may go out) once every measurement released at t(k) is answered.
///
/// ```
/// use althold_runtime::lockstep::Barrier;
/// let mut b = Barrier::default();
/// b.open(3, 195_000_000);
/// b.released(2);
/// b.answered(1);
/// assert_eq!(b.close(), None); // one answer still missing
/// b.answered(1);
/// assert_eq!(b.close(), Some((3, 195_000_000)));
/// assert_eq!(b.close(), None); // closed once
/// ```
#[derive(Debug, Clone, Copy, Default)]
pub struct Barrier {
    k: u64,
    t_ns: u64,
    /// Released this tick, not answered yet.
    awaiting: u64,
    open: bool,
}

impl Barrier {
    /// Tick `k` at `t_ns` opened (y(k) arrived).
    pub fn open(&mut self, k: u64, t_ns: u64) {
        *self = Barrier {
            k,
            t_ns,
            awaiting: 0,
            open: true,
        };
    }
    /// `n` more measurements were released this tick.
    pub fn released(&mut self, n: u64) {
        self.awaiting += n;
    }
    /// `n` answers came.
    pub fn answered(&mut self, n: u64) {
        self.awaiting = self.awaiting.saturating_sub(n);
    }
    /// The graph time of the current tick.
    pub fn now(&self) -> u64 {
        self.t_ns
    }
    /// If the tick is complete: closes it and returns (k, t(k)) for `StepDone`.
    pub fn close(&mut self) -> Option<(u64, u64)> {
        (self.open && self.awaiting == 0).then(|| {
            self.open = false;
            (self.k, self.t_ns)
        })
    }
}
