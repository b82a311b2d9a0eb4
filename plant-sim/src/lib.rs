//! The drone side of the simulated graph: the identified AR.Drone 2.0 thrust → altitude model of the
//! paper (sec. 3.1) with seeded Gaussian process and measurement noise.
//!
//! - [`Plant`]: the pure model (no I/O), stepped once per sample period.
//! - [`node`]: the plant process: publishes y(k) at Ts on absolute deadlines (real time) or
//!   as fast as the graph acknowledges each tick (lockstep), and applies the commands it receives.
//! - [`Snapshot`] and [`state_file`]: everything the simulated drone is, written at every
//!   real-time tick, so that a restarted plant continues the flight instead of starting over.
//!
//! **Never**: I/O or clocks in [`Plant`] (the same model runs in `althold_studies::sim`); a command older
//! than one already applied.

pub mod node;
pub mod state_file;

use althold_config::config::{ModelConfig, PlantConfig};
use althold_runtime::lockstep::DroneSide;
use althold_wire::control::PlantChange;
use althold_wire::sample::{Command, Measurement, PlantEvent, supervision_kind};
use anyhow::Result;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// The thrust limits of the AR.Drone `gaz` command.
pub const U_MIN: f64 = -1.0;
pub const U_MAX: f64 = 1.0;

/// One output sample of the plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// y(k) = C x(k) + v(k).
    pub y_m: f64,
    /// C x(k), the noise-free altitude.
    pub y_true_m: f64,
    /// x2(k) + its measurement noise, the vertical velocity the drone reports (NaN for a
    /// first-order model).
    pub vz_m_s: f64,
}

/// x(k) = A x(k−1) + B u + Γ w(k−1), y(k) = C x(k) + v(k), with u the command held during
/// the last period (the plant's own one-step hold).
#[derive(Debug, Clone)]
pub struct Plant {
    n: usize,
    m: usize,
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    gamma: Vec<f64>,
    sd_w: Vec<f64>,
    sd_v: f64,
    /// σ of the published velocity's noise (0 without noise).
    sd_vz: f64,
    noise: bool,
    x: Vec<f64>,
    scratch: Vec<f64>,
    w: Vec<f64>,
    rng: ChaCha8Rng,
    u_held: f64,
    held_seq: u64,
    /// How the flown drone differs from the model ([`PlantConfig`]'s mismatch keys).
    mismatch: Mismatch,
    /// Periods advanced so far (the bias drift and turbulence are functions of time).
    ticks: u64,
    /// Commands on their way through the extra delay, oldest first.
    delayed: std::collections::VecDeque<f64>,
    /// The gust thrust now, and its own noise stream: the model's noise draws stay the same
    /// with gusts or without, so a scenario changes the drone and nothing else.
    gust: f64,
    gust_rng: ChaCha8Rng,
    /// The first state is the altitude (C = [1 0 …]): the drone cannot go below the floor.
    floored: bool,
    /// The thrust's effect relative to the drone as configured (gain / mass), changed in
    /// flight by `plant set` or `--at K:plant=…` (a payload, a sagging battery); 1 otherwise,
    /// which multiplies exactly (every flight without it is what it was).
    in_flight_gain: f64,
}

/// The gusts' stream is the seed's, apart from the model noise's.
const GUST_STREAM: u64 = 0x6775_7374;
/// The velocity measurement's noise: a stream of its own, positioned by the tick, so that it
/// changes nothing else and a restarted plant needs no state for it.
const VZ_STREAM: u64 = 0x767a;
/// Words of the velocity stream reserved per tick (a normal draw takes one or two u64s, rarely
/// more; the position is set at every tick, so a long draw cannot shift the next tick's).
const VZ_WORDS_PER_TICK: u128 = 64;

/// The scenario's part of the plant: all neutral for the identified model, and then the plant
/// computes exactly what it always did (no term is added, no factor applied).
#[derive(Debug, Clone, Default)]
struct Mismatch {
    ts_s: f64,
    extra_delay: usize,
    thrust_bias: f64,
    bias_drift_per_s: f64,
    ground_effect_m: f64,
    ground_effect_gain: f64,
    turbulence_every_s: f64,
    turbulence_s: f64,
    turbulence_gain: f64,
    /// Gusts g(k+1) = a g(k) + b n(k): a = exp(−Ts/τ), b = σ √(1 − a²) (0: none).
    gust_a: f64,
    gust_b: f64,
}

impl Mismatch {
    /// The thrust the model sees for command `u` at time `t_s` and altitude `y`.
    fn thrust(&self, u: f64, t_s: f64, y: f64) -> f64 {
        let mut total = u;
        if self.thrust_bias != 0.0 || self.bias_drift_per_s != 0.0 {
            total += self.thrust_bias + self.bias_drift_per_s * t_s;
        }
        if self.ground_effect_m > 0.0 && y < self.ground_effect_m {
            total += self.ground_effect_gain * (1.0 - y.max(0.0) / self.ground_effect_m);
        }
        total
    }

    /// The process noise's σ factor at time `t_s`.
    fn turbulence(&self, t_s: f64) -> Option<f64> {
        (self.turbulence_every_s > 0.0
            && self.turbulence_gain != 1.0
            && t_s.rem_euclid(self.turbulence_every_s) < self.turbulence_s)
            .then_some(self.turbulence_gain)
    }
}

impl Plant {
    pub fn new(model: &ModelConfig, plant: &PlantConfig, seed: u64) -> Result<Plant> {
        model.validate()?;
        let plant = &plant.effective()?;
        let n = model.order();
        let m = model.sigma2_w.len();
        let mut x = vec![0.0; n];
        x[0] = plant.y0_m;
        let mut a: Vec<f64> = model.a.iter().flatten().copied().collect();
        let mut b = model.b.clone();
        // A slower (or faster) velocity loop: its pole a → a^(1/f), its input keeping the
        // loop's static gain b / (1 − a). Computed only when asked, so the model stays exact.
        if plant.time_constant != 1.0 {
            let i = n - 1;
            let pole = a[i * n + i];
            if !(pole > 0.0 && pole < 1.0) {
                anyhow::bail!(
                    "plant.time_constant needs the model's last pole in (0, 1); it is {pole}"
                );
            }
            let slower = pole.powf(1.0 / plant.time_constant);
            b[i] *= (1.0 - slower) / (1.0 - pole);
            a[i * n + i] = slower;
        }
        if plant.gain != 1.0 {
            b.iter_mut().for_each(|v| *v *= plant.gain);
        }
        let mut mismatch = Mismatch {
            ts_s: model.ts_s,
            extra_delay: plant.extra_delay_samples as usize,
            thrust_bias: plant.thrust_bias,
            bias_drift_per_s: plant.bias_drift_per_s,
            ground_effect_m: plant.ground_effect_m,
            ground_effect_gain: plant.ground_effect_gain,
            turbulence_every_s: plant.turbulence_every_s,
            turbulence_s: plant.turbulence_s,
            turbulence_gain: plant.turbulence_gain,
            gust_a: 0.0,
            gust_b: 0.0,
        };
        if plant.gust_sigma > 0.0 {
            let a = (-model.ts_s / plant.gust_tau_s).exp();
            mismatch.gust_a = a;
            mismatch.gust_b = plant.gust_sigma * (1.0 - a * a).sqrt();
        }
        let delayed = std::iter::repeat_n(0.0, mismatch.extra_delay).collect();
        let mut gust_rng = ChaCha8Rng::seed_from_u64(seed);
        gust_rng.set_stream(GUST_STREAM);
        Ok(Plant {
            n,
            m,
            a,
            b,
            c: model.c.clone(),
            gamma: model.gamma.iter().flatten().copied().collect(),
            sd_w: model.sigma2_w.iter().map(|v| v.sqrt()).collect(),
            sd_v: model.sigma2_v.sqrt(),
            sd_vz: if plant.noise {
                plant.velocity_noise_sd
            } else {
                0.0
            },
            noise: plant.noise,
            x,
            scratch: vec![0.0; n],
            w: vec![0.0; m],
            rng: ChaCha8Rng::seed_from_u64(seed),
            u_held: 0.0,
            held_seq: althold_wire::sample::NO_COMMAND,
            mismatch,
            ticks: 0,
            delayed,
            gust: 0.0,
            gust_rng,
            floored: model.c.first() == Some(&1.0) && model.c[1..].iter().all(|c| *c == 0.0),
            in_flight_gain: 1.0,
        })
    }

    fn gauss(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    /// The drone as changed in flight, from the next period on: the thrust's effect (B) scaled
    /// by `d.factor()` relative to the drone as configured, and commands delayed
    /// `d.extra_delay` samples. A longer delay repeats the oldest command on its way (the drone
    /// holds what it had); a shorter one drops the oldest (they act sooner).
    pub fn set_dynamics(&mut self, d: &Dynamics) {
        let extra_delay = d.extra_delay as usize;
        self.in_flight_gain = d.factor();
        while self.delayed.len() < extra_delay {
            let oldest = self.delayed.front().copied().unwrap_or(self.u_held);
            self.delayed.push_front(oldest);
        }
        while self.delayed.len() > extra_delay {
            self.delayed.pop_front();
        }
        self.mismatch.extra_delay = extra_delay;
    }

    /// Advances one period: x(k) = A x(k−1) + B u + Γ w(k−1), u the command held (after the
    /// scenario's extra delay, bias and ground effect).
    pub fn advance(&mut self) {
        let t_s = self.ticks as f64 * self.mismatch.ts_s;
        self.ticks += 1;
        let burst = self.mismatch.turbulence(t_s);
        for j in 0..self.m {
            self.w[j] = if self.noise {
                let w = self.sd_w[j] * self.gauss();
                burst.map_or(w, |g| w * g)
            } else {
                0.0
            };
        }
        let mut u = self.u_held;
        if self.mismatch.extra_delay > 0 {
            self.delayed.push_back(u);
            u = self.delayed.pop_front().unwrap_or(0.0);
        }
        let mut u = self.mismatch.thrust(u, t_s, self.x[0]);
        if self.mismatch.gust_b > 0.0 {
            let n: f64 = StandardNormal.sample(&mut self.gust_rng);
            self.gust = self.mismatch.gust_a * self.gust + self.mismatch.gust_b * n;
            u += self.gust;
        }
        for i in 0..self.n {
            let mut v = self.b[i] * self.in_flight_gain * u;
            for j in 0..self.n {
                v += self.a[i * self.n + j] * self.x[j];
            }
            for j in 0..self.m {
                v += self.gamma[i * self.m + j] * self.w[j];
            }
            self.scratch[i] = v;
        }
        std::mem::swap(&mut self.x, &mut self.scratch);
        // The floor: a drone pushed below the ground sits on it (the model alone would fly
        // it underground with `ref 0`). Never reached at the altitudes the loop holds, so the
        // samples of every flight above the floor are the same as without it.
        if self.floored && self.x[0] < 0.0 {
            self.x[0] = 0.0;
            if self.n > 1 && self.x[1] < 0.0 {
                self.x[1] = 0.0;
            }
        }
    }

    /// Samples y(k) = C x(k) + v(k).
    pub fn sample(&mut self) -> Output {
        let y_true: f64 = self.c.iter().zip(&self.x).map(|(c, x)| c * x).sum();
        let v = if self.noise {
            self.sd_v * self.gauss()
        } else {
            0.0
        };
        let vz = match self.x.get(1) {
            Some(x2) if self.sd_vz > 0.0 => {
                let mut rng = self.rng.clone();
                rng.set_stream(VZ_STREAM);
                rng.set_word_pos(u128::from(self.ticks) * VZ_WORDS_PER_TICK);
                let n: f64 = StandardNormal.sample(&mut rng);
                x2 + self.sd_vz * n
            }
            Some(x2) => *x2,
            None => f64::NAN,
        };
        Output {
            y_m: y_true + v,
            y_true_m: y_true,
            vz_m_s: vz,
        }
    }

    /// Holds command `seq` with thrust `u` (saturated to [−1, 1]) from now on. A non-finite thrust
    /// is refused and the previous command stays in force.
    pub fn apply(&mut self, seq: u64, u: f64) -> Result<f64, f64> {
        if !u.is_finite() {
            return Err(u);
        }
        self.u_held = u.clamp(U_MIN, U_MAX);
        self.held_seq = seq;
        Ok(self.u_held)
    }

    /// The thrust currently held and the seq of its command.
    pub fn held(&self) -> (f64, u64) {
        (self.u_held, self.held_seq)
    }

    /// Applies the failsafe for the coming period: hover holds gaz 0, landing descends until the
    /// ground, where the model rests.
    pub fn failsafe(&mut self, mode: FailsafeMode) {
        match mode {
            FailsafeMode::Normal | FailsafeMode::Hold => {}
            FailsafeMode::Hover => self.u_held = 0.0,
            FailsafeMode::Land => {
                if self.x[0] <= 0.0 {
                    self.x.iter_mut().for_each(|v| *v = 0.0);
                    self.u_held = 0.0;
                } else {
                    self.u_held = LAND_THRUST;
                }
            }
        }
    }

    /// Samples y(k) and packs it with the command that drove x(k).
    pub fn measurement(&mut self, k: u64, time_ns: u64, drone_id: u32) -> Measurement {
        let out = self.sample();
        Measurement {
            seq: k,
            time_ns,
            y_m: out.y_m,
            y_true_m: out.y_true_m,
            vz_m_s: out.vz_m_s,
            applied_u: self.u_held,
            applied_cmd_seq: self.held_seq,
            drone_id,
            flags: 0,
        }
    }

    pub fn state(&self) -> &[f64] {
        &self.x
    }

    /// Continues from `s`: the state vector, the command held and the noise stream's position
    /// (the stream itself comes from the seed).
    fn restore(&mut self, s: &Snapshot) -> Result<()> {
        if s.x.len() != self.n || s.x.iter().any(|v| !v.is_finite()) {
            anyhow::bail!(
                "the saved state has {} entries, the model {} (or one is not finite)",
                s.x.len(),
                self.n
            );
        }
        self.x.copy_from_slice(&s.x);
        self.u_held = s.u_held;
        self.held_seq = s.held_seq;
        if s.delayed.len() != self.mismatch.extra_delay {
            anyhow::bail!(
                "the saved state delays commands by {} samples, this plant by {}",
                s.delayed.len(),
                self.mismatch.extra_delay
            );
        }
        self.delayed = s.delayed.iter().copied().collect();
        self.ticks = s.ticks;
        self.rng
            .set_word_pos((u128::from(s.noise_pos[0]) << 64) | u128::from(s.noise_pos[1]));
        self.gust = s.gust;
        self.gust_rng
            .set_word_pos((u128::from(s.gust_pos[0]) << 64) | u128::from(s.gust_pos[1]));
        Ok(())
    }
}

/// Everything the simulated drone is between two ticks: the model's state, the command it
/// holds (and one deferred to the next period), the failsafe, where the noise stream is, and
/// the real-time schedule (tick k at `t0_ns` + k·`ts_ns`). A plant restarted from it flies on
/// as the dead one would have: the same noise, the same failsafe count.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Snapshot {
    /// Whose it is: a snapshot of another drone or seed is refused.
    pub drone_id: u32,
    pub seed: u64,
    /// x(k) after the last tick taken.
    pub x: Vec<f64>,
    pub u_held: f64,
    pub held_seq: u64,
    /// The noise stream's word position (ChaCha8), high and low 64 bits.
    pub noise_pos: [u64; 2],
    pub deferred: Option<(u64, f64)>,
    pub newest: Option<u64>,
    pub applied: u64,
    pub rejected: u64,
    pub stale: u64,
    pub failsafe_armed: bool,
    pub failsafe_quiet: u64,
    /// 0 normal, 1 hold, 2 hover, 3 land.
    pub failsafe_mode: u8,
    pub applied_before: u64,
    pub started: bool,
    pub t0_ns: u64,
    pub ts_ns: u64,
    /// The next tick to take.
    pub next_k: u64,
    /// Periods the model advanced (the scenario's drift and turbulence follow it).
    #[serde(default)]
    pub ticks: u64,
    /// Commands inside the scenario's extra delay, oldest first.
    #[serde(default)]
    pub delayed: Vec<f64>,
    /// The gust thrust and its noise stream's word position (high, low).
    #[serde(default)]
    pub gust: f64,
    #[serde(default)]
    pub gust_pos: [u64; 2],
    /// The dynamics changed in flight (`plant set`, `--at K:plant=…`); None: as configured.
    #[serde(default)]
    pub dynamics: Option<Dynamics>,
}

/// The simulated drone's dynamics in flight, relative to the drone as configured.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Dynamics {
    /// The factor on B.
    pub gain: f64,
    /// The mass relative to the configured one (B is divided by it).
    pub mass: f64,
    /// Samples of extra delay before a command acts.
    pub extra_delay: u32,
}

impl Dynamics {
    /// The keys `c` gives, the others kept.
    pub fn with(self, c: &PlantChange) -> Dynamics {
        Dynamics {
            gain: c.gain.unwrap_or(self.gain),
            mass: c.mass.unwrap_or(self.mass),
            extra_delay: c.extra_delay.unwrap_or(self.extra_delay),
        }
    }

    /// B's factor: gain / mass (exactly the gain when the mass is 1).
    pub fn factor(&self) -> f64 {
        if self.mass == 1.0 {
            self.gain
        } else {
            self.gain / self.mass
        }
    }
}

/// What the drone side does when commands stop (controller or link dead, or total loss): hold the
/// last command, then hover (gaz 0), then land, as the AR.Drone does; resume when commands return.
/// Counted in samples, so lockstep stays exact. Armed by the first command (before it, the loop is
/// still filling its delay).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailsafeMode {
    Normal,
    Hold,
    Hover,
    Land,
}

#[derive(Debug, Clone)]
pub struct Failsafe {
    hold_samples: u64,
    land_after_samples: u64,
    armed: bool,
    quiet: u64,
    mode: FailsafeMode,
}

impl Failsafe {
    pub fn new(hold_samples: u32, land_after_s: f64, ts_s: f64) -> Failsafe {
        Failsafe {
            hold_samples: hold_samples as u64,
            land_after_samples: (land_after_s / ts_s).ceil().max(1.0) as u64,
            armed: false,
            quiet: 0,
            mode: FailsafeMode::Normal,
        }
    }

    pub fn mode(&self) -> FailsafeMode {
        self.mode
    }

    /// One sample: whether a command arrived since the last one. Returns the new mode on a change.
    pub fn tick(&mut self, got_command: bool) -> Option<FailsafeMode> {
        if got_command {
            self.armed = true;
            self.quiet = 0;
        } else if self.armed {
            self.quiet += 1;
        }
        let next = if !self.armed || self.quiet == 0 {
            FailsafeMode::Normal
        } else if self.quiet >= self.land_after_samples {
            FailsafeMode::Land
        } else if self.quiet > self.hold_samples {
            FailsafeMode::Hover
        } else {
            FailsafeMode::Hold
        };
        (next != self.mode).then(|| {
            self.mode = next;
            next
        })
    }
}

/// Thrust while landing: a gentle descent.
pub const LAND_THRUST: f64 = -0.3;

/// Applies commands by graph time, not by arrival order: a command released (stamped) at
/// t in [t(k), t(k+1)) drives x(k+1). In real time a command released just after t(k) can reach the
/// plant before the plant got round to its own (slightly late) tick k; it is then deferred until
/// that tick has been taken, so the loop delay never depends on scheduling.
#[derive(Debug, Default, Clone)]
pub struct CommandHold {
    deferred: Option<(u64, f64)>,
    newest: Option<u64>,
    pub applied: u64,
    pub rejected: u64,
    /// Commands not newer than one already taken (duplicated or overtaken on the link): ignored,
    /// as the AR.Drone ignores AT commands whose seq is not above the last one.
    pub stale: u64,
}

impl CommandHold {
    /// Takes a command stamped `sent_ns`; `next_tick_ns` is the nominal time of the tick the plant
    /// has not taken yet.
    pub fn receive(
        &mut self,
        plant: &mut Plant,
        sent_ns: u64,
        seq: u64,
        u: f64,
        next_tick_ns: u64,
    ) {
        if !u.is_finite() {
            self.rejected += 1;
            return;
        }
        if self.newest.is_some_and(|n| seq <= n) {
            self.stale += 1;
            return;
        }
        self.newest = Some(seq);
        if sent_ns < next_tick_ns {
            self.apply(plant, seq, u);
        } else {
            // A later command for the same period replaces an earlier one.
            self.deferred = Some((seq, u));
        }
    }

    /// Call right after tick k was taken: what was deferred for the period starting at t(k) applies.
    pub fn tick_taken(&mut self, plant: &mut Plant) {
        if let Some((seq, u)) = self.deferred.take() {
            self.apply(plant, seq, u);
        }
    }

    fn apply(&mut self, plant: &mut Plant, seq: u64, u: f64) {
        match plant.apply(seq, u) {
            Ok(_) => self.applied += 1,
            Err(_) => self.rejected += 1,
        }
    }
}

/// The plant as a node of the graph, in graph time: the model, its one-step command hold and
/// its failsafe. The plant process drives it from its WaitSet in real time and lockstep, and
/// `althold_studies::sim` steps the same implementation in one process ([`DroneSide`]).
#[derive(Debug, Clone)]
pub struct PlantTask {
    plant: Plant,
    hold: CommandHold,
    failsafe: Failsafe,
    /// `hold.applied` at the last tick: has a command come since?
    applied_before: u64,
    drone_id: u32,
    seed: u64,
    /// A tick was taken: the next one advances the model.
    started: bool,
    /// The failsafe mode the next tick flies, whatever this plant's own failsafe says (for
    /// `althold replay`'s twin, which follows the flight's).
    forced_failsafe: Option<FailsafeMode>,
    /// The schedule's `plant=…` changes, by k, and how many have been applied: each applies at
    /// the first tick at or after its k.
    scheduled: Vec<(u64, PlantChange)>,
    next_scheduled: usize,
    /// A `plant set` received, for the next tick (with who asked).
    requested: Option<(PlantChange, u32)>,
    /// The dynamics in force, and as configured.
    dynamics: Dynamics,
    configured: Dynamics,
    /// A change that took effect at the last tick, for the process to publish.
    changed: Option<PlantEvent>,
}

impl PlantTask {
    /// Fills `s` with the state after the last tick (no allocation once `s.x` has its size);
    /// the schedule fields are the caller's.
    pub fn snapshot_into(&self, s: &mut Snapshot) {
        s.drone_id = self.drone_id;
        s.seed = self.seed;
        s.x.clear();
        s.x.extend_from_slice(&self.plant.x);
        s.ticks = self.plant.ticks;
        s.delayed.clear();
        s.delayed.extend(self.plant.delayed.iter().copied());
        (s.u_held, s.held_seq) = self.plant.held();
        let pos = self.plant.rng.get_word_pos();
        s.noise_pos = [(pos >> 64) as u64, pos as u64];
        s.gust = self.plant.gust;
        let pos = self.plant.gust_rng.get_word_pos();
        s.gust_pos = [(pos >> 64) as u64, pos as u64];
        s.deferred = self.hold.deferred;
        s.newest = self.hold.newest;
        (s.applied, s.rejected, s.stale) = (self.hold.applied, self.hold.rejected, self.hold.stale);
        s.failsafe_armed = self.failsafe.armed;
        s.failsafe_quiet = self.failsafe.quiet;
        s.failsafe_mode = match self.failsafe.mode {
            FailsafeMode::Normal => 0,
            FailsafeMode::Hold => 1,
            FailsafeMode::Hover => 2,
            FailsafeMode::Land => 3,
        };
        s.applied_before = self.applied_before;
        s.started = self.started;
        s.dynamics = (self.dynamics != self.configured).then_some(self.dynamics);
    }

    /// The command held now: (thrust, seq).
    pub fn held(&self) -> (f64, u64) {
        self.plant.held()
    }

    /// Holds command `seq` with thrust `u` from now on, whatever was received: for `althold
    /// replay`, whose lockstep twin of a real-time flight follows the command the real plant
    /// applied where timing made it differ. Returns the command held before.
    pub fn force_hold(&mut self, seq: u64, u: f64) -> (f64, u64) {
        let before = self.plant.held();
        let _ = self.plant.apply(seq, u);
        before
    }

    /// Flies the next tick in failsafe mode `mode` (its code: 0 normal, 1 hold, 2 hover,
    /// 3 land), whatever commands this plant received: for `althold replay`, whose twin follows
    /// the recorded failsafe (its commands came at other times than the flight's).
    pub fn force_failsafe(&mut self, mode: u32) {
        self.forced_failsafe = Some(match mode {
            1 => FailsafeMode::Hold,
            2 => FailsafeMode::Hover,
            3 => FailsafeMode::Land,
            _ => FailsafeMode::Normal,
        });
    }

    /// Continues from snapshot `s` of this drone (same id and seed, same model order).
    pub fn restore(&mut self, s: &Snapshot) -> Result<()> {
        if s.drone_id != self.drone_id || s.seed != self.seed {
            anyhow::bail!(
                "the saved state is drone {} seed {}, this plant drone {} seed {}",
                s.drone_id,
                s.seed,
                self.drone_id,
                self.seed
            );
        }
        // The dynamics first: the saved commands in flight are as many as its extra delay.
        self.dynamics = s.dynamics.unwrap_or(self.configured);
        self.plant.set_dynamics(&self.dynamics);
        self.next_scheduled = self.scheduled.partition_point(|(at, _)| *at < s.next_k);
        self.plant.restore(s)?;
        self.hold.deferred = s.deferred;
        self.hold.newest = s.newest;
        (self.hold.applied, self.hold.rejected, self.hold.stale) = (s.applied, s.rejected, s.stale);
        self.failsafe.armed = s.failsafe_armed;
        self.failsafe.quiet = s.failsafe_quiet;
        self.failsafe.mode = match s.failsafe_mode {
            0 => FailsafeMode::Normal,
            1 => FailsafeMode::Hold,
            2 => FailsafeMode::Hover,
            3 => FailsafeMode::Land,
            m => anyhow::bail!("the saved failsafe mode {m} is not one"),
        };
        self.applied_before = s.applied_before;
        self.started = s.started;
        Ok(())
    }

    /// Drone `cfg.graph.drone_id` of `cfg`, seeded with `cfg.graph.seed`.
    pub fn new(cfg: &althold_config::GraphConfig) -> Result<Self> {
        let sv = &cfg.supervision;
        let configured = Dynamics {
            gain: 1.0,
            mass: 1.0,
            extra_delay: cfg.plant.effective()?.extra_delay_samples,
        };
        Ok(PlantTask {
            plant: Plant::new(cfg.plant_model(), &cfg.plant, cfg.graph.seed)?,
            hold: CommandHold::default(),
            failsafe: Failsafe::new(
                sv.failsafe_hold_samples,
                sv.failsafe_land_after_s,
                cfg.model.ts_s,
            ),
            applied_before: 0,
            drone_id: cfg.graph.drone_id,
            seed: cfg.graph.seed,
            started: false,
            forced_failsafe: None,
            scheduled: {
                let mut changes: Vec<(u64, PlantChange)> = cfg
                    .schedule
                    .iter()
                    .filter_map(|a| match althold_config::config::Action::parse(&a.action) {
                        Ok(althold_config::config::Action::Plant(c)) => Some((a.at, c)),
                        _ => None,
                    })
                    .collect();
                // Stable: two changes at one k apply in the schedule's order.
                changes.sort_by_key(|(at, _)| *at);
                changes
            },
            next_scheduled: 0,
            requested: None,
            dynamics: configured,
            configured,
            changed: None,
        })
    }

    /// Changes the drone from the next tick on (`althold plant set`), as `origin` asked; a
    /// second request before that tick adds its keys to the first's. Returns the dynamics it
    /// will fly.
    pub fn request(&mut self, change: &PlantChange, origin: u32) -> Dynamics {
        let merged = match self.requested.take() {
            Some((before, _)) => PlantChange {
                gain: change.gain.or(before.gain),
                mass: change.mass.or(before.mass),
                extra_delay: change.extra_delay.or(before.extra_delay),
            },
            None => *change,
        };
        self.requested = Some((merged, origin));
        self.dynamics.with(&merged)
    }

    /// The tick a change requested now takes effect at, `next` the next tick to take: that one,
    /// or the one after when it is the first (tick 0 measures the drone as it starts; a change
    /// acts on the periods flown after it).
    pub fn change_tick(&self, next: u64) -> u64 {
        if self.started { next } else { next + 1 }
    }

    /// The dynamics in force.
    pub fn dynamics(&self) -> Dynamics {
        self.dynamics
    }

    /// The change that took effect at the last tick, once.
    pub fn take_change(&mut self) -> Option<PlantEvent> {
        self.changed.take()
    }

    /// Applies the schedule's changes due at tick `k` and the one requested, before the tick's
    /// period is flown.
    fn change_dynamics(&mut self, k: u64, t_ns: u64) {
        let mut origin = None;
        while let Some((at, c)) = self.scheduled.get(self.next_scheduled)
            && *at <= k
        {
            self.dynamics = self.dynamics.with(c);
            origin = Some(althold_wire::sample::origin::SCHEDULE);
            self.next_scheduled += 1;
        }
        if let Some((c, who)) = self.requested.take() {
            self.dynamics = self.dynamics.with(&c);
            origin = Some(who);
        }
        if let Some(origin) = origin {
            let d = self.dynamics;
            self.plant.set_dynamics(&d);
            self.changed = Some(PlantEvent {
                time_ns: t_ns,
                k,
                gain: d.gain,
                mass: d.mass,
                extra_delay: d.extra_delay,
                drone_id: self.drone_id,
                origin,
                _reserved: 0,
            });
        }
    }

    /// The command hold's counts (applied, rejected, stale).
    pub fn hold(&self) -> &CommandHold {
        &self.hold
    }

    /// The failsafe's state as a heartbeat carries it ([`althold_wire::sample::Status::failsafe`]).
    pub fn failsafe_code(&self) -> u32 {
        match self.failsafe.mode() {
            FailsafeMode::Normal => 0,
            FailsafeMode::Hold => supervision_kind::FAILSAFE_HOLD,
            FailsafeMode::Hover => supervision_kind::FAILSAFE_HOVER,
            FailsafeMode::Land => supervision_kind::FAILSAFE_LAND,
        }
    }
}

impl DroneSide for PlantTask {
    fn on_command(&mut self, sent_ns: u64, c: &Command, next_tick_ns: u64) {
        self.hold
            .receive(&mut self.plant, sent_ns, c.seq, c.u, next_tick_ns);
    }

    fn tick(&mut self, k: u64, t_ns: u64, failsafe: &mut dyn FnMut(u32)) -> Measurement {
        if self.started {
            // Has a command arrived in the last period? The failsafe acts on the answer.
            let got = self.hold.applied > self.applied_before;
            self.applied_before = self.hold.applied;
            if let Some(mode) = self.failsafe.tick(got) {
                failsafe(match mode {
                    FailsafeMode::Normal => supervision_kind::FAILSAFE_RESUME,
                    FailsafeMode::Hold => supervision_kind::FAILSAFE_HOLD,
                    FailsafeMode::Hover => supervision_kind::FAILSAFE_HOVER,
                    FailsafeMode::Land => supervision_kind::FAILSAFE_LAND,
                });
            }
            if let Some(mode) = self.forced_failsafe.take() {
                self.failsafe.mode = mode;
            }
            self.plant.failsafe(self.failsafe.mode());
            self.change_dynamics(k, t_ns);
            self.plant.advance();
        }
        self.started = true;
        let m = self.plant.measurement(k, t_ns, self.drone_id);
        // A command deferred for the period that starts now applies (real time only: in
        // lockstep every command comes before the next tick's time).
        self.hold.tick_taken(&mut self.plant);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet() -> Plant {
        let plant = PlantConfig {
            noise: false,
            ..PlantConfig::default()
        };
        Plant::new(&ModelConfig::default(), &plant, 1).unwrap()
    }

    /// Issue 29, defect 12: full thrust down from 0.2 m lands the drone on the floor and keeps
    /// it there (the model alone flew it below the ground).
    #[test]
    fn the_drone_sits_on_the_floor() {
        let mut p = quiet();
        p.x[0] = 0.2;
        p.apply(0, -1.0).unwrap();
        let mut lowest = f64::MAX;
        for _ in 0..200 {
            p.advance();
            lowest = lowest.min(p.sample().y_true_m);
        }
        assert_eq!(lowest, 0.0);
        assert_eq!(p.state()[..2], [0.0, 0.0]);
        p.apply(1, 0.5).unwrap();
        p.advance();
        assert!(p.state()[0] > 0.0, "it takes off again");
    }

    #[test]
    fn one_step_hold_and_model() {
        let mut p = quiet();
        assert_eq!(p.sample().y_m, 0.0);
        p.apply(0, 0.5).unwrap();
        p.advance();
        // x(1) = A·0 + B·0.5
        assert!((p.state()[0] - 0.0370 * 0.5).abs() < 1e-15);
        assert!((p.state()[1] - 0.5699 * 0.5).abs() < 1e-15);
        assert_eq!(p.held(), (0.5, 0));
    }

    #[test]
    fn commands_apply_by_graph_time_not_arrival_order() {
        let mut p = quiet();
        let mut hold = CommandHold::default();
        // Released before the next tick (at 1000): drives the coming period.
        hold.receive(&mut p, 900, 1, 0.1, 1000);
        assert_eq!(p.held(), (0.1, 1));
        // Released at/after 1000 but the plant has not taken tick 1000 yet: deferred.
        hold.receive(&mut p, 1000, 2, 0.2, 1000);
        hold.receive(&mut p, 1010, 3, 0.3, 1000);
        assert_eq!(p.held(), (0.1, 1), "the tick at 1000 still uses command 1");
        hold.tick_taken(&mut p);
        assert_eq!(
            p.held(),
            (0.3, 3),
            "the latest deferred command drives the next period"
        );
        hold.receive(&mut p, 1020, 4, f64::INFINITY, 2000);
        assert_eq!((hold.applied, hold.rejected), (2, 1));
        // A duplicate or an overtaken command is ignored.
        hold.receive(&mut p, 1030, 3, 0.9, 2000);
        hold.receive(&mut p, 1030, 2, 0.9, 2000);
        assert_eq!((p.held(), hold.stale), ((0.3, 3), 2));
    }

    #[test]
    fn failsafe_holds_then_hovers_then_lands_and_resumes() {
        let mut f = Failsafe::new(3, 0.65, 0.065); // land after 10 samples
        assert_eq!(f.tick(false), None, "not armed before the first command");
        assert_eq!(f.tick(true), None);
        let modes: Vec<_> = (0..12).map(|_| f.tick(false)).collect();
        assert_eq!(modes[0], Some(FailsafeMode::Hold));
        assert_eq!(modes[3], Some(FailsafeMode::Hover), "after 3 held samples");
        assert_eq!(
            modes[9],
            Some(FailsafeMode::Land),
            "after 10 samples without commands"
        );
        assert_eq!(modes.iter().flatten().count(), 3);
        assert_eq!(f.tick(true), Some(FailsafeMode::Normal));
        let mut p = quiet();
        p.apply(0, 0.4).unwrap();
        p.failsafe(FailsafeMode::Hover);
        assert_eq!(p.held().0, 0.0);
        p.failsafe(FailsafeMode::Land);
        assert_eq!(p.held().0, 0.0, "already on the ground: rests");
    }

    #[test]
    fn thrust_saturates_and_nan_is_refused() {
        let mut p = quiet();
        assert_eq!(p.apply(1, 7.0), Ok(1.0));
        assert_eq!(p.apply(2, -7.0), Ok(-1.0));
        assert!(p.apply(3, f64::NAN).is_err());
        assert_eq!(p.held(), (-1.0, 2));
    }

    #[test]
    fn noise_is_seeded() {
        let mk = |seed| {
            let mut p = Plant::new(&ModelConfig::default(), &PlantConfig::default(), seed).unwrap();
            (0..50)
                .map(|_| {
                    p.advance();
                    p.sample().y_m
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(mk(7), mk(7));
        assert_ne!(mk(7), mk(8));
    }

    #[test]
    fn noise_has_the_configured_variance() {
        let mut p = Plant::new(&ModelConfig::default(), &PlantConfig::default(), 3).unwrap();
        let n = 200_000;
        let v: Vec<f64> = (0..n)
            .map(|_| {
                let o = p.sample();
                o.y_m - o.y_true_m
            })
            .collect();
        let var = v.iter().map(|x| x * x).sum::<f64>() / n as f64;
        // σ²v = 0.0016; the standard error of a variance estimate is σ² sqrt(2/n).
        assert!(
            (var - 0.0016).abs() < 4.0 * 0.0016 * (2.0 / n as f64).sqrt(),
            "{var}"
        );
    }

    /// Gusts are a Gauss–Markov thrust disturbance of the configured σ and correlation time,
    /// drawn from their own stream: the model's noise is the same with them or without.
    #[test]
    fn gusts_have_their_sigma_and_correlation_and_leave_the_noise_alone() {
        let model = ModelConfig::default();
        let gusty = PlantConfig {
            gust_sigma: 0.1,
            gust_tau_s: 2.0,
            ..PlantConfig::default()
        };
        let (mut calm, mut p) = (
            Plant::new(&model, &PlantConfig::default(), 5).unwrap(),
            Plant::new(&model, &gusty, 5).unwrap(),
        );
        let n = 200_000;
        let mut g = Vec::with_capacity(n);
        for _ in 0..n {
            calm.advance();
            p.advance();
            g.push(p.gust);
            calm.sample();
            p.sample();
            // The same process-noise draws, and the model's stream at the same place.
            assert_eq!(calm.w, p.w);
            assert_eq!(calm.rng.get_word_pos(), p.rng.get_word_pos());
        }
        let var = g.iter().map(|x| x * x).sum::<f64>() / n as f64;
        let lag1 = g.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / (n - 1) as f64 / var;
        let a = (-model.ts_s / 2.0f64).exp();
        // Correlated samples: the variance estimate's error is larger than for white noise
        // (about sqrt(2 τ / (n Ts)) relative); 10 % is several of it.
        assert!((var.sqrt() - 0.1).abs() < 0.01, "sigma {}", var.sqrt());
        assert!(
            (lag1 - a).abs() < 0.005,
            "lag-1 correlation {lag1}, expected {a}"
        );
        // Gusts change the flight.
        assert_ne!(calm.state(), p.state());
        // A sigma without a correlation time is refused.
        let bad = PlantConfig {
            gust_sigma: 0.1,
            ..PlantConfig::default()
        };
        assert!(bad.validate().is_err());
    }

    /// A plant restored from a snapshot taken after tick 20 flies on exactly as the one that
    /// was never interrupted: the same state, command hold, failsafe count and noise (also for
    /// a drone that is not its model: its delayed commands and gusts).
    #[test]
    fn a_restored_plant_continues_bit_for_bit() {
        let mut unlike = althold_config::GraphConfig::default();
        unlike.plant.scenario = "real-flight".into();
        unlike.plant.gust_sigma = 0.05;
        unlike.plant.gust_tau_s = 1.5;
        for cfg in [althold_config::GraphConfig::default(), unlike] {
            restored_continues(&cfg, None);
        }
        // A drone changed in flight (`plant set`) stays changed: its gain, mass and the
        // commands inside its new extra delay.
        let live = PlantChange::parse("gain=0.7,mass=1.2,extra_delay=3").unwrap();
        restored_continues(&althold_config::GraphConfig::default(), Some(live));
    }

    /// `set_dynamics`: B scaled by the factor from the next period on; a longer extra delay
    /// makes a new command act that many periods later (the drone holds what it had), a
    /// shorter one drops the oldest commands on their way.
    #[test]
    fn a_change_in_flight_scales_b_and_moves_the_delay() {
        let dynamics = |gain, extra_delay| Dynamics {
            gain,
            mass: 1.0,
            extra_delay,
        };
        let mut p = quiet();
        p.set_dynamics(&dynamics(0.5, 0));
        p.apply(0, 0.5).unwrap();
        p.advance();
        assert!((p.state()[0] - 0.0370 * 0.5 * 0.5).abs() < 1e-15);
        let mut p = quiet();
        p.apply(0, 0.2).unwrap();
        p.set_dynamics(&dynamics(1.0, 2));
        p.apply(1, 0.4).unwrap();
        let mut used = Vec::new();
        for _ in 0..3 {
            let before = p.state()[1];
            p.advance();
            // x2(k) = a21 x1(k−1) + a22 x2(k−1) + b21 u: the u this period used (a21 x1 is
            // below 1e-4 of it at these altitudes).
            used.push((p.state()[1] - 0.1823 * before) / 0.5699);
        }
        let close = |a: f64, b: f64| (a - b).abs() < 1e-3;
        assert!(close(used[0], 0.2) && close(used[1], 0.2), "{used:?}");
        assert!(close(used[2], 0.4), "{used:?}");
        p.set_dynamics(&dynamics(1.0, 0));
        p.apply(2, -0.3).unwrap();
        let before = p.state()[1];
        p.advance();
        assert!(
            close((p.state()[1] - 0.1823 * before) / 0.5699, -0.3),
            "no delay left: the held command acts at once"
        );
    }

    /// The schedule's and a request's changes take effect at their tick, once each, with who
    /// asked; two requests before a tick add up; x(k) is the first state to follow them.
    #[test]
    fn changes_take_effect_at_their_tick_with_who_asked() {
        let mut cfg = althold_config::GraphConfig::default();
        cfg.plant.noise = false;
        cfg.schedule
            .push(althold_config::config::ScheduledAction::parse_at("5:plant=gain=0.5").unwrap());
        let mut t = PlantTask::new(&cfg).unwrap();
        let mut events = |_: u32| {};
        let mut changes = Vec::new();
        // Tick 0 measures the drone as it starts: a change asked before it acts from tick 1.
        assert_eq!(t.change_tick(0), 1);
        for k in 0..12 {
            if k == 1 {
                assert_eq!(t.change_tick(1), 1);
            }
            if k == 8 {
                t.request(&PlantChange::parse("mass=2").unwrap(), 0);
                let d = t.request(&PlantChange::parse("extra_delay=1").unwrap(), 1);
                assert_eq!((d.gain, d.mass, d.extra_delay), (0.5, 2.0, 1));
            }
            t.tick(k, k * 1000, &mut events);
            changes.extend(t.take_change());
        }
        let seen: Vec<_> = changes
            .iter()
            .map(|e| (e.k, e.gain, e.mass, e.extra_delay, e.origin))
            .collect();
        assert_eq!(
            seen,
            [
                (5, 0.5, 1.0, 0, althold_wire::sample::origin::SCHEDULE),
                (8, 0.5, 2.0, 1, 1)
            ]
        );
        assert_eq!(t.dynamics().factor(), 0.25);
    }

    fn restored_continues(cfg: &althold_config::GraphConfig, live: Option<PlantChange>) {
        let mut a = PlantTask::new(cfg).unwrap();
        let command = |k: u64| Command {
            seq: k,
            u: 0.01 * (k as f64 * 0.7).sin(),
            ..Default::default()
        };
        let ts = cfg.model.ts_ns();
        let mut events = |_: u32| {};
        let mut snap = Snapshot::default();
        for k in 0..=20 {
            if k == 10
                && let Some(c) = &live
            {
                a.request(c, 0);
            }
            a.tick(k, k * ts, &mut events);
            // Commands stop for 12 ticks: the failsafe is counting when the snapshot is taken.
            if !(8..20).contains(&k) {
                a.on_command(k * ts + 1, &command(k), (k + 1) * ts);
            }
        }
        a.snapshot_into(&mut snap);
        let dir = std::env::temp_dir().join(format!("althold-restore-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("plant.state");
        state_file::StateFile::open(&path, 0)
            .unwrap()
            .write(&snap)
            .unwrap();
        let (read, _) = state_file::StateFile::read(&path).unwrap().unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(read, snap);
        assert_eq!(read.dynamics.is_some(), live.is_some());
        let mut b = PlantTask::new(cfg).unwrap();
        b.restore(&read).unwrap();
        for k in 21..60 {
            let (ma, mb) = (
                a.tick(k, k * ts, &mut events),
                b.tick(k, k * ts, &mut events),
            );
            assert_eq!(ma.y_m.to_bits(), mb.y_m.to_bits(), "k {k}");
            assert_eq!(ma, mb, "k {k}");
            if k % 3 != 0 {
                a.on_command(k * ts + 1, &command(k), (k + 1) * ts);
                b.on_command(k * ts + 1, &command(k), (k + 1) * ts);
            }
        }
        assert_eq!(a.failsafe_code(), b.failsafe_code());
        // Another drone's or seed's state is refused.
        let other = althold_config::GraphConfig {
            graph: althold_config::config::GraphSection {
                seed: 9,
                ..cfg.graph.clone()
            },
            ..cfg.clone()
        };
        assert!(PlantTask::new(&other).unwrap().restore(&read).is_err());
    }
}
