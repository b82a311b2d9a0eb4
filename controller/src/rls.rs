//! Recursive identification in flight: the second pass of `althold identify` (instrumental
//! variables, paper eq. 18–24 with measured altitude X1 and velocity X2) made recursive, for the
//! self-tuning GMVSS.
//!
//! Regressors φ(k) = [X1(k−1), X2(k−1), u(k−d)], targets [X1(k), X2(k)], one θ per equation
//! (θ1 = [a11 a12 b11], θ2 = [a21 a22 b21]). Plain recursive least squares on these regressors is
//! biased by the measurement noise in X(k−1) (errors in variables: `identify`'s first pass finds
//! a22 0.07 for 0.18 at weak excitation); the instruments ζ(k) = [X1(k−2), X2(k−2), u(k−d)] are
//! not touched by the noise of k−1 and k. The update is the recursive IV (Ljung, System
//! Identification, sec. 11.2) with a forgetting factor λf:
//!
//!   e = X(k) − θᵀφ,  K = P ζ / (λf + φᵀ P ζ),  θ += K e,  P = (P − K φᵀ P) / λf.
//!
//! **Wind-up guard.** With poor excitation (a drone holding still, a stuck sensor) φ carries
//! nothing new and P grows by 1/λf per sample without bound; the next informative sample then
//! throws θ anywhere. P's trace is bounded (a constant-trace bound: P is scaled down when its
//! trace passes `trace_max`), which keeps the gain finite and the estimate where it was. Chosen
//! over directional forgetting because it is two lines, costs nothing per sample, and what it
//! trades (slower tracking after a long quiet spell) is what a controller flying a drone wants.
//!
//! **Uncertainty.** The standard error of θij is √(|Pjj| σ²i), σ²i the equation's residual
//! variance (exponentially weighted with the same λf): for the IV, P is an approximation of the
//! covariance's shape, good enough to say whether the data support an estimate (the adaptive
//! controller's gate), not a confidence interval.
//!
//! Fixed arrays, no allocation per update.

/// What the estimator keeps of the samples before k: the last `HISTORY` samples' measured state
/// and thrust, each stamped with its k (a lost sample leaves a hole the update checks for).
const HISTORY: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Past {
    k: u64,
    y: f64,
    vz: f64,
    u: f64,
}

/// The estimator's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RlsConfig {
    /// The loop delay d (samples from a command to the measurement it moves).
    pub d: usize,
    /// λf in (0, 1]: memory about 1 / (1 − λf) samples.
    pub forgetting: f64,
    /// P's starting diagonal (in the regressors' units) and the bound on its trace.
    pub p0: f64,
    pub trace_max: f64,
}

/// The recursive IV estimator.
#[derive(Debug, Clone)]
pub struct Rls {
    cfg: RlsConfig,
    /// θ by equation: [[a11, a12, b11], [a21, a22, b21]].
    theta: [[f64; 3]; 2],
    p: [[f64; 3]; 3],
    /// Exponentially weighted residual variance of each equation.
    s2: [f64; 2],
    /// The velocity equation's residual variance over the last [`RECENT`] samples or so: what
    /// a [`DelayBank`] chooses by (λf's memory is too long to see a delay change soon).
    recent_s2: f64,
    past: [Option<Past>; HISTORY],
    /// Updates made (samples with every regressor and instrument present).
    pub updates: u64,
    /// The last prediction error [X1, X2] (NaN before the first update).
    pub last_error: [f64; 2],
}

impl Rls {
    /// Starts from `theta` (the model flown: `[[a11, a12, b11], [a21, a22, b21]]`).
    pub fn new(cfg: RlsConfig, theta: [[f64; 3]; 2]) -> Rls {
        let mut p = [[0.0; 3]; 3];
        for (i, row) in p.iter_mut().enumerate() {
            row[i] = cfg.p0;
        }
        Rls {
            cfg,
            theta,
            p,
            s2: [0.0; 2],
            recent_s2: 0.0,
            past: [None; HISTORY],
            updates: 0,
            last_error: [f64::NAN; 2],
        }
    }

    pub fn config(&self) -> &RlsConfig {
        &self.cfg
    }

    /// θ: [[a11, a12, b11], [a21, a22, b21]].
    pub fn theta(&self) -> [[f64; 3]; 2] {
        self.theta
    }

    /// The standard errors of θ, in θ's layout.
    pub fn se(&self) -> [[f64; 3]; 2] {
        let mut se = [[0.0; 3]; 2];
        for (i, row) in se.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (self.p[j][j].abs() * self.s2[i]).sqrt();
            }
        }
        se
    }

    /// The exponentially weighted residual variance of each equation [X1, X2].
    pub fn residual_variance(&self) -> [f64; 2] {
        self.s2
    }

    /// P's trace (the wind-up guard keeps it at or below `trace_max`).
    pub fn trace(&self) -> f64 {
        self.p[0][0] + self.p[1][1] + self.p[2][2]
    }

    fn at(&self, k: u64) -> Option<Past> {
        self.past[(k % HISTORY as u64) as usize].filter(|p| p.k == k)
    }

    /// Takes in sample k: the measured altitude and velocity y(k), vz(k) (NaN if lost), and the
    /// thrust u(k) commanded in answer to it. Updates θ when every regressor is present; true if
    /// it did.
    pub fn update(&mut self, k: u64, y: f64, vz: f64, u: f64) -> bool {
        let d = self.cfg.d as u64;
        let updated = match (
            k.checked_sub(1).and_then(|j| self.at(j)),
            k.checked_sub(2).and_then(|j| self.at(j)),
            k.checked_sub(d).and_then(|j| self.at(j)),
        ) {
            (Some(p1), Some(p2), Some(pd))
                if y.is_finite()
                    && vz.is_finite()
                    && [p1.y, p1.vz, p2.y, p2.vz].iter().all(|v| v.is_finite())
                    && pd.u.is_finite() =>
            {
                self.step([p1.y, p1.vz, pd.u], [p2.y, p2.vz, pd.u], [y, vz])
            }
            _ => false,
        };
        self.past[(k % HISTORY as u64) as usize] = Some(Past { k, y, vz, u });
        updated
    }

    fn step(&mut self, phi: [f64; 3], zeta: [f64; 3], x: [f64; 2]) -> bool {
        let lf = self.cfg.forgetting;
        let pz = mul_v(&self.p, &zeta);
        let denom = lf + dot(&phi, &pz);
        if !(denom.is_finite() && denom.abs() > 1e-12) {
            return false;
        }
        let gain = pz.map(|v| v / denom);
        let e = [0, 1].map(|i| x[i] - dot(&self.theta[i], &phi));
        // The plain mean until the memory is full, then the forgetting's weights: a variance
        // that started at 0 would make the first estimates look certain.
        let w = (1.0 / (self.updates + 1) as f64).max(1.0 - lf);
        for ((theta, s2), ei) in self.theta.iter_mut().zip(&mut self.s2).zip(e) {
            for (t, g) in theta.iter_mut().zip(gain) {
                *t += g * ei;
            }
            *s2 = (1.0 - w) * *s2 + w * ei * ei;
        }
        let w = (1.0 / (self.updates + 1) as f64).max(1.0 / RECENT);
        self.recent_s2 = (1.0 - w) * self.recent_s2 + w * e[1] * e[1];
        // φᵀ P (a row).
        let phi_p = [0, 1, 2].map(|c| (0..3).map(|r| phi[r] * self.p[r][c]).sum::<f64>());
        for (row, g) in self.p.iter_mut().zip(gain) {
            for (v, pc) in row.iter_mut().zip(phi_p) {
                *v = (*v - g * pc) / lf;
            }
        }
        let trace = self.trace();
        if trace > self.cfg.trace_max {
            let scale = self.cfg.trace_max / trace;
            self.p.iter_mut().flatten().for_each(|v| *v *= scale);
        }
        self.updates += 1;
        self.last_error = e;
        true
    }
}

/// The memory, in samples, of the residual variance a [`DelayBank`] chooses by.
const RECENT: f64 = 150.0;

/// Most delays a [`DelayBank`] tries beyond its first.
pub const MAX_DELAY_SEARCH: usize = 8;

/// Updates every estimator of a bank has made before the bank may leave its first delay.
const SEARCH_AFTER: u64 = 200;

/// A delay of the bank is chosen over the one in use when its velocity equation's residual
/// variance is below this share of the other's: the choice does not flap between two delays
/// that predict alike.
const SWITCH_BELOW: f64 = 0.95;

/// Estimators for the delays d, d + 1, …, d + search side by side, on the same samples; the
/// estimate is the one whose velocity equation predicts best (the least residual variance of
/// X2, the equation b21 is in). The loop delay the config gives is the link's; a drone, or a
/// network, slower by a sample leaves u(k − d) nearly uncorrelated with what it moved, and the
/// estimate of b21 at that d is small and uncertain (measured on the `real-flight` drone:
/// b21 0.05–0.07 ± 0.02 at d = 6, where d = 7 gives 0.44). The cost is that of search + 1
/// estimators.
#[derive(Debug, Clone)]
pub struct DelayBank {
    /// Index i estimates with d = first d + i; allocated once.
    bank: Vec<Rls>,
    chosen: usize,
}

impl DelayBank {
    /// `cfg.d` and the `search` delays after it (at most [`MAX_DELAY_SEARCH`]), each starting
    /// from `theta`.
    pub fn new(cfg: RlsConfig, search: usize, theta: [[f64; 3]; 2]) -> DelayBank {
        let bank = (0..=search.min(MAX_DELAY_SEARCH))
            .map(|i| {
                Rls::new(
                    RlsConfig {
                        d: cfg.d + i,
                        ..cfg
                    },
                    theta,
                )
            })
            .collect();
        DelayBank { bank, chosen: 0 }
    }

    /// The estimator in use.
    pub fn chosen(&self) -> &Rls {
        &self.bank[self.chosen]
    }

    /// Its delay.
    pub fn d(&self) -> usize {
        self.chosen().cfg.d
    }

    /// Takes in sample k in every estimator (see [`Rls::update`]) and chooses again; true if
    /// the estimator in use (after the choice) updated.
    pub fn update(&mut self, k: u64, y: f64, vz: f64, u: f64) -> bool {
        let mut updated = [false; MAX_DELAY_SEARCH + 1];
        for (r, up) in self.bank.iter_mut().zip(&mut updated) {
            *up = r.update(k, y, vz, u);
        }
        if self.bank.iter().all(|r| r.updates >= SEARCH_AFTER) {
            let s2 = |r: &Rls| r.recent_s2;
            let best = (0..self.bank.len())
                .min_by(|&a, &b| s2(&self.bank[a]).total_cmp(&s2(&self.bank[b])))
                .unwrap_or(0);
            if s2(&self.bank[best]) < SWITCH_BELOW * s2(&self.bank[self.chosen]) {
                self.chosen = best;
            }
        }
        updated[self.chosen]
    }
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn mul_v(m: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [dot(&m[0], v), dot(&m[1], v), dot(&m[2], v)]
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER: [[f64; 3]; 2] = [[0.9995, 0.0119, 0.0370], [-0.0080, 0.1823, 0.5699]];

    fn cfg() -> RlsConfig {
        RlsConfig {
            d: 6,
            forgetting: 0.9995,
            p0: 10.0,
            trace_max: 30.0,
        }
    }

    /// A closed loop of `theta` under P plus a ±0.3 PRBS, measured with the paper's altitude
    /// noise and 5 cm/s on the velocity; the estimator starts from `start`.
    fn fly(theta: [[f64; 3]; 2], start: [[f64; 3]; 2], n: u64, seed: u64) -> Rls {
        let mut est = Rls::new(cfg(), start);
        fly_into(theta, 6, n, seed, |k, y, vz, u| {
            est.update(k, y, vz, u);
        });
        est
    }

    /// The closed loop of [`fly`] with a plant whose commands act after `delay` samples, each
    /// sample handed to `take` as (k, y, vz, u).
    fn fly_into(
        theta: [[f64; 3]; 2],
        delay: u64,
        n: u64,
        seed: u64,
        mut take: impl FnMut(u64, f64, f64, f64),
    ) {
        let mut rng = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut gauss = move || {
            let mut uni = || {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                ((rng >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (u1, u2) = (uni(), uni());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        };
        let (mut x, mut us, mut sign) = ([1.0, 0.0], vec![0.0; n as usize], 1.0);
        for k in 0..n {
            if k >= delay {
                let u = us[(k - delay) as usize];
                x = [
                    theta[0][0] * x[0] + theta[0][1] * x[1] + theta[0][2] * u,
                    theta[1][0] * x[0] + theta[1][1] * x[1] + theta[1][2] * u + 0.003 * gauss(),
                ];
            }
            let (y, vz) = (x[0] + 0.04 * gauss(), x[1] + 0.05 * gauss());
            if gauss() > 0.674 {
                sign = -sign;
            }
            let u = (0.8 * (1.0 - y) + 0.3 * sign).clamp(-1.0, 1.0);
            us[k as usize] = u;
            take(k, y, vz, u);
        }
    }

    /// A drone one sample slower than the config's d: the bank settles on its delay and its
    /// gain, where the estimator at the config's d alone is far off; on a drone at d it stays.
    #[test]
    fn the_bank_finds_a_drone_slower_than_its_delay() {
        for seed in 1..=3 {
            for (delay, want) in [(7, 7), (6, 6)] {
                let mut bank = DelayBank::new(cfg(), 2, PAPER);
                let mut alone = Rls::new(cfg(), PAPER);
                fly_into(PAPER, delay, 6000, seed, |k, y, vz, u| {
                    bank.update(k, y, vz, u);
                    alone.update(k, y, vz, u);
                });
                assert_eq!(bank.d(), want, "seed {seed}, drone at d = {delay}");
                let b21 = bank.chosen().theta()[1][2];
                assert!(
                    (b21 / PAPER[1][2] - 1.0).abs() < 0.05,
                    "seed {seed}, d = {delay}: b21 {b21}"
                );
                if delay == 7 {
                    let b21 = alone.theta()[1][2];
                    assert!(
                        (b21 / PAPER[1][2] - 1.0).abs() > 0.3,
                        "seed {seed}: at d = 6 alone b21 {b21} (the bank is not needed?)"
                    );
                }
            }
        }
    }

    #[test]
    fn it_finds_the_paper_model_from_a_wrong_start_and_its_errors_cover_it() {
        let wrong = [[0.999, 0.02, 0.02], [0.0, 0.1, 0.4]];
        for seed in 1..=3 {
            let est = fly(PAPER, wrong, 6000, seed);
            let (t, se) = (est.theta(), est.se());
            for i in 0..2 {
                for j in 0..3 {
                    assert!(
                        (t[i][j] - PAPER[i][j]).abs() <= 4.0 * se[i][j] + 1e-4,
                        "seed {seed}: theta[{i}][{j}] {} vs {} (se {})",
                        t[i][j],
                        PAPER[i][j],
                        se[i][j]
                    );
                }
            }
            assert!(
                (t[1][2] / PAPER[1][2] - 1.0).abs() < 0.05,
                "seed {seed}: b21 {t:?}"
            );
            assert!(
                (t[1][1] / PAPER[1][1] - 1.0).abs() < 0.15,
                "seed {seed}: a22 {t:?}"
            );
        }
    }

    #[test]
    fn it_follows_a_payload_that_lowers_the_gain() {
        let lighter = [
            [PAPER[0][0], PAPER[0][1], 0.7 * PAPER[0][2]],
            [PAPER[1][0], PAPER[1][1], 0.7 * PAPER[1][2]],
        ];
        let est = fly(lighter, PAPER, 6000, 7);
        let b21 = est.theta()[1][2];
        assert!((b21 / lighter[1][2] - 1.0).abs() < 0.05, "b21 {b21}");
    }

    /// A sensor stuck at one altitude with the thrust constant: nothing new in φ, and P grows
    /// by 1/λf per sample in every other direction (×e¹⁰ over 20 000 samples, past the bound).
    /// The trace stays bounded, θ finite.
    #[test]
    fn no_excitation_winds_nothing_up() {
        let mut est = fly(PAPER, PAPER, 3000, 3);
        let before = est.theta();
        let mut peak: f64 = 0.0;
        for k in 3000..23000 {
            est.update(k, 1.2, 0.0, 0.1);
            assert!(est.trace() <= cfg().trace_max * (1.0 + 1e-9));
            peak = peak.max(est.trace());
        }
        assert!(
            peak > 0.5 * cfg().trace_max,
            "the bound was never reached: {peak}"
        );
        let after = est.theta();
        assert!(after.iter().flatten().all(|v| v.is_finite()), "{after:?}");
        // The stuck sensor pulls θ toward explaining a constant (not identifiable), but the
        // bounded gain keeps it from flying off: b21 within a factor of 2.
        assert!(
            (after[1][2] / before[1][2]).abs() < 2.0 && after[1][2] > 0.0,
            "{before:?} -> {after:?}"
        );
    }

    #[test]
    fn lost_samples_leave_holes_the_update_skips() {
        let mut est = Rls::new(cfg(), PAPER);
        for k in 0..100 {
            let lost = k % 10 == 5;
            let y = if lost { f64::NAN } else { 1.0 };
            est.update(k, y, 0.0, 0.0);
        }
        // Rows need y(k), y(k−1), y(k−2) and u(k−6): each lost sample removes three.
        assert!(est.updates < 94 - 27 + 1, "{}", est.updates);
        assert!(est.theta().iter().flatten().all(|v| v.is_finite()));
    }
}
