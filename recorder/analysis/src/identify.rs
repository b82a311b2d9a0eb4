//! `althold identify`: the thrust → altitude model of the drone that flew a recording, by the
//! paper's least squares (sec. 3.1, eq. 18–24) on the ground side's view — commands as sent,
//! measurements as received — so that the delay d counts the network, as the paper's ground
//! station saw it.
//!
//! The model: x(k) = A x(k−1) + B u(k−d) + Γ w(k−1), y(k) = x1(k) + v(k), with the measured
//! altitude X1 and vertical velocity X2 as the regressors' states (eq. 21–24).
//!
//! **Three passes.** The first is the paper's plain least squares (eq. 23–24). Its regressors
//! are measured with noise (σv ≈ 4 cm on an altitude that moves millimetres per sample, and the
//! velocity's own noise), so it is biased — errors in variables: on the paper's model it finds
//! a22 ≈ 0.07 for 0.18. The second pass is instrumental variables (two-stage least squares):
//! the same regressors, projected on instruments the measurement noise of x(k−1) does not touch
//! — X(k−2), X(k−3), u(k−d), u(k−d−1) (white measurement noise makes k−2 independent of k−1;
//! the command u(k−d) was computed from a measurement d samples older). It is consistent but
//! spends the flight's information on few instruments; the third pass (`pem`, the default)
//! starts from it and maximises the likelihood of the measured altitude and velocity through a
//! Kalman filter (the prediction-error method, as MATLAB's `ssest`). θ's standard errors are
//! the pass's own (the IV's: P of eq. 23 times each equation's residual variance; the third's:
//! the inverse Hessian of the likelihood). `--method iv` stops after the second.
//!
//! **Noises.** With measured states the IV's residual is ε(k) = V(k) − A V(k−1) + Γ w(k−1), V
//! the measurement noises: its lag-1 covariance is −A R (R = diag(σ²v, σ²vz)), which gives
//! σ̂²v; the rest of its covariance, cov(ε) − R − A R Aᵀ, is the process noise Γ Σw Γᵀ. These
//! moments start the third pass, which estimates R and the process noise's diagonal with θ.
//! Only Γ Σw Γᵀ is identifiable (not Γ and σ²w apart), and on a drone whose measurement noise
//! is much larger than its process noise (the paper's: σv 4 cm against Γw's 0.2 mm per sample)
//! it is not distinguishable from zero in a flight of minutes (the likelihood moves by less than
//! a unit from none to four times the paper's): then the prior's (the recording's config's) Γ
//! and σ²w are kept, and the JSON says so.
//!
//! **Fit.** NRMSE as the paper's Fig. 2 (and MATLAB's `compare`): a free-run simulation of
//! the identified model from the first sample's measured state, driven by the recorded u,
//! against the measured altitude, 100 (1 − ‖y − ŷ‖ / ‖y − ȳ‖). The one-step-ahead figure
//! (each prediction from the measured state before it) is given too.

use althold_config::config::ModelConfig;
use althold_recorder::mcap_io::Recording;
use althold_wire::sample::{Measurement, command_flags};
use anyhow::{Context, Result, bail};
use nalgebra::{DMatrix, Matrix2, Vector2};
use serde::Serialize;
use std::collections::BTreeMap;

mod pem;

/// Fewest usable rows (samples with every regressor) identification accepts.
pub const MIN_SAMPLES: usize = 200;
/// Longest run of lost measurements bridged (rows that need them are left out); a longer gap
/// (a failsafe, a dead link) is refused.
pub const MAX_GAP: u64 = 25;
/// Below this altitude (m) the drone is on or near the ground: the floor and ground effect are
/// not the model, so those samples are left out.
pub const GROUND_M: f64 = 0.1;
/// Delays `--d auto` tries.
pub const D_RANGE: std::ops::RangeInclusive<usize> = 1..=20;

/// What `identify` is asked.
#[derive(Debug, Clone)]
pub struct Options {
    /// The delay d, or None: chosen by the data.
    pub d: Option<usize>,
    /// Samples before this k are left out.
    pub from_k: u64,
    /// The drone whose flight is identified (None: the recording's only one).
    pub drone_id: Option<u32>,
    /// Estimate a constant term too (a thrust offset: a drone that needs a nonzero command to
    /// hover, a battery bias); the paper's model has none.
    pub offset: bool,
    /// How far to go: the third pass (maximum likelihood) or stop at the second (IV).
    pub method: Method,
}

/// The estimator of `identify --method`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// The prediction-error method (maximum likelihood, the third pass), from the IV's estimate.
    #[default]
    Pem,
    /// The instrumental variables of the second pass alone: seconds faster, less precise.
    Iv,
}

/// One flight as identification sees it: per k from `k0`, the measured altitude and velocity
/// (NaN where the measurement was lost or the drone was on the ground) and the thrust the
/// drone held (the last command sent at or before k).
#[derive(Debug, Clone)]
pub struct Flight {
    pub k0: u64,
    pub y: Vec<f64>,
    pub vz: Vec<f64>,
    pub u: Vec<f64>,
    pub excitation: Vec<f64>,
}

/// The identified model and what backs it (`identify --json`).
#[derive(Debug, Clone, Serialize)]
pub struct Identified {
    pub d: usize,
    /// θ̂1 = [a11 a12 b11 γ11 γ12], θ̂2 = [a21 a22 b21 γ21 γ22] (eq. 20).
    pub theta1: [f64; 5],
    pub theta2: [f64; 5],
    /// Standard errors of a, b (the γ are not regressed: 0).
    pub se1: [f64; 5],
    pub se2: [f64; 5],
    /// How θ̂ was found: "prediction error" (the third pass), or the second pass's
    /// "instrumental variables" with why the third failed.
    pub method: String,
    /// Likelihood evaluations the third pass took.
    pub evaluations: u64,
    /// The second pass alone (instrumental variables), where the third starts.
    pub iv_theta1: [f64; 3],
    pub iv_theta2: [f64; 3],
    pub iv_se1: [f64; 3],
    pub iv_se2: [f64; 3],
    /// The first pass alone (plain least squares on the noisy regressors), for comparison.
    pub naive_theta1: [f64; 3],
    pub naive_theta2: [f64; 3],
    pub naive_se1: [f64; 3],
    pub naive_se2: [f64; 3],
    /// `--offset`: the constant terms [c1, c2], and the thrust offset they amount to (c2 / b21:
    /// the drone flies as if every command had it added). Not part of `[model]` (GMVSS's
    /// integral action takes it up).
    pub offset: Option<[f64; 2]>,
    pub thrust_offset: Option<f64>,
    pub sigma2_w1: f64,
    pub sigma2_w2: f64,
    pub sigma2_v: f64,
    /// The velocity measurement's noise variance.
    pub sigma2_vz: f64,
    /// The process noise Γ Σw Γᵀ as identified ([11, 12, 22]) and the standard error of its
    /// diagonal; `process_noise` is "identified" or "prior" (not distinguishable from zero:
    /// Γ and σ²w are the config's).
    pub process_noise_cov: [f64; 3],
    pub process_noise_se: [f64; 2],
    pub process_noise: String,
    /// Free-run NRMSE (%) on the validation flight if given, else on the flight itself.
    pub nrmse_pct: f64,
    pub nrmse_one_step_pct: f64,
    /// The same figures on the identification flight (equal to the above without validation).
    pub nrmse_self_pct: f64,
    pub validated_on: Option<String>,
    /// Rows used.
    pub samples: usize,
    pub from_k: u64,
    pub ts_s: f64,
    /// `--d auto`: the velocity equation's residual variance for each d tried.
    pub d_curve: Vec<(usize, f64)>,
}

/// The flight of `drone_id` (or the only one) in `rec` from `from_k`, refusing what cannot be
/// identified: no velocity, no flight, gaps too long.
pub fn flight(rec: &Recording, opts: &Options) -> Result<Flight> {
    let id = which_drone(rec, opts)?;
    let (meas, sent) = by_seq(rec, id);
    let first_air = first_airborne(&meas, opts)?;
    let Some(first_cmd) = sent
        .range(..=first_air)
        .next_back()
        .map(|(k, _)| *k)
        .or_else(|| sent.range(first_air..).next().map(|(k, _)| *k))
    else {
        bail!("the recording has no commands as sent by the ground");
    };
    let k0 = first_air.max(first_cmd);
    let last = *meas.keys().next_back().expect("not empty");
    if last <= k0 {
        bail!("the flight ends at k = {last}, before the first commanded sample in the air");
    }
    let n = (last - k0 + 1) as usize;
    fill(k0, n, &meas, &sent)
}

/// The drone to identify: `--drone-id`'s, or the only one recorded.
fn which_drone(rec: &Recording, opts: &Options) -> Result<u32> {
    let ids: std::collections::BTreeSet<u32> = rec
        .gnc_measurements
        .iter()
        .map(|(_, m)| m.drone_id)
        .collect();
    Ok(match (opts.drone_id, ids.len()) {
        (Some(id), _) if ids.contains(&id) => id,
        (Some(id), _) => bail!(
            "the recording has no measurements of drone {id} (it has {})",
            list(&ids)
        ),
        (None, 0) => bail!("the recording has no measurements as received by the ground"),
        (None, 1) => *ids.first().expect("one"),
        (None, _) => bail!(
            "the recording holds drones {}: say which with --drone-id",
            list(&ids)
        ),
    })
}

/// Measurements received, and commands sent (u and its excitation), of drone `id` by sequence
/// number: the first of each k.
type BySeq = (BTreeMap<u64, Measurement>, BTreeMap<u64, (f64, f64)>);

fn by_seq(rec: &Recording, id: u32) -> BySeq {
    let mut meas: BTreeMap<u64, Measurement> = BTreeMap::new();
    for (_, m) in rec
        .gnc_measurements
        .iter()
        .filter(|(_, m)| m.drone_id == id)
    {
        meas.entry(m.seq).or_insert(*m);
    }
    let mut sent: BTreeMap<u64, (f64, f64)> = BTreeMap::new();
    for (_, c) in rec
        .gnc_commands
        .iter()
        .filter(|(_, c)| c.drone_id == id && c.flags & command_flags::NOOP == 0 && c.u.is_finite())
    {
        sent.entry(c.seq).or_insert((c.u, c.excitation));
    }
    (meas, sent)
}

fn airborne(m: &Measurement) -> bool {
    m.y_m.is_finite() && m.y_m > GROUND_M
}

/// The first airborne k from `--from-k`, refusing a flight without one or without a measured
/// vertical velocity.
fn first_airborne(meas: &BTreeMap<u64, Measurement>, opts: &Options) -> Result<u64> {
    if let Some(last) = meas.keys().next_back()
        && *last < opts.from_k
    {
        bail!(
            "the recording ends at k = {last}, before --from-k {}",
            opts.from_k
        );
    }
    let Some(first_air) = meas
        .range(opts.from_k..)
        .find(|(_, m)| airborne(m))
        .map(|(k, _)| *k)
    else {
        bail!(
            "the drone is on the ground (altitude <= {GROUND_M} m) in every sample{}: there \
             is no flight to identify",
            if opts.from_k > 0 {
                format!(" from k = {}", opts.from_k)
            } else {
                String::new()
            }
        );
    };
    if meas
        .values()
        .filter(|m| airborne(m))
        .all(|m| !m.vz_m_s.is_finite())
    {
        bail!(
            "the recording has no vertical velocity (recorded before measurements carried it, \
             or the drone does not report one): the paper's regressors need it"
        );
    }
    if meas
        .values()
        .filter(|m| airborne(m))
        .all(|m| !m.vz_m_s.is_finite() || m.vz_m_s == 0.0)
    {
        bail!("the drone reported a vertical velocity of 0 throughout: its vz is not measured");
    }
    Ok(first_air)
}

/// The rows k0..k0+n: u held from the last command sent, y and vz where airborne; refuses a
/// gap of measurements longer than identification bridges.
fn fill(
    k0: u64,
    n: usize,
    meas: &BTreeMap<u64, Measurement>,
    sent: &BTreeMap<u64, (f64, f64)>,
) -> Result<Flight> {
    let mut f = Flight {
        k0,
        y: vec![f64::NAN; n],
        vz: vec![f64::NAN; n],
        u: vec![f64::NAN; n],
        excitation: vec![0.0; n],
    };
    let mut held = sent
        .range(..=k0)
        .next_back()
        .map(|(_, v)| *v)
        .unwrap_or((f64::NAN, 0.0));
    let mut gap_from: Option<u64> = None;
    for i in 0..n {
        let k = k0 + i as u64;
        if let Some(v) = sent.get(&k) {
            held = *v;
        }
        f.u[i] = held.0;
        f.excitation[i] = held.1;
        match meas.get(&k) {
            Some(m) => {
                if let Some(from) = gap_from.take()
                    && k - from > MAX_GAP
                {
                    bail!(
                        "measurements k = {from}..{} are missing ({} samples, more than the {MAX_GAP} \
                         identification bridges): identify the part before (a shorter recording) \
                         or after it (--from-k {k})",
                        k - 1,
                        k - from
                    );
                }
                if airborne(m) {
                    f.y[i] = m.y_m;
                    f.vz[i] = m.vz_m_s;
                }
            }
            None => {
                gap_from.get_or_insert(k);
            }
        }
    }
    Ok(f)
}

fn list(ids: &std::collections::BTreeSet<u32>) -> String {
    ids.iter()
        .map(|i| i.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The rows of `f` usable with delay d: index i where y, vz at i, i−1, i−2, i−3 are measured
/// and u at i−d, i−d−1 known.
fn rows(f: &Flight, d: usize) -> Vec<usize> {
    let ok = |i: usize| f.y[i].is_finite() && f.vz[i].is_finite();
    (d.max(3) + 1..f.y.len())
        .filter(|&i| {
            ok(i)
                && ok(i - 1)
                && ok(i - 2)
                && ok(i - 3)
                && f.u[i - d].is_finite()
                && f.u[i - d - 1].is_finite()
        })
        .collect()
}

/// One least-squares or IV solution: θ (3 × 2, columns the two equations), P, residuals.
struct Solution {
    theta: DMatrix<f64>,
    p: DMatrix<f64>,
    resid: DMatrix<f64>,
}

impl Solution {
    fn se(&self, eq: usize) -> [f64; 3] {
        let all = self.se_all(eq);
        [all[0], all[1], all[2]]
    }
    /// Standard errors of every regressor's coefficient in equation `eq` (the offset's too).
    fn se_all(&self, eq: usize) -> Vec<f64> {
        let n = self.resid.nrows() as f64;
        let s2 = self.resid.column(eq).norm_squared() / (n - self.theta.nrows() as f64);
        (0..self.theta.nrows())
            .map(|j| (self.p[(j, j)] * s2).sqrt())
            .collect()
    }
    fn theta(&self, eq: usize) -> [f64; 3] {
        [0, 1, 2].map(|j| self.theta[(j, eq)])
    }
    /// The constant term of equation `eq` (0 without `--offset`).
    fn offset(&self, eq: usize) -> f64 {
        if self.theta.nrows() > 3 {
            self.theta[(3, eq)]
        } else {
            0.0
        }
    }
}

/// Least squares of X on Φ (`z` None) or two-stage least squares with instruments Z.
fn solve(phi: &DMatrix<f64>, x: &DMatrix<f64>, z: Option<&DMatrix<f64>>) -> Result<Solution> {
    let fitted = match z {
        None => phi.clone(),
        Some(z) => z * lstsq(z, phi)?,
    };
    let info = fitted.transpose() * &fitted;
    let p = info
        .clone()
        .try_inverse()
        .ok_or_else(|| anyhow::anyhow!("the regressors are rank-deficient"))?;
    let theta = &p * fitted.transpose() * x;
    let resid = x - phi * &theta;
    Ok(Solution { theta, p, resid })
}

fn lstsq(a: &DMatrix<f64>, b: &DMatrix<f64>) -> Result<DMatrix<f64>> {
    a.clone()
        .svd(true, true)
        .solve(b, 1e-12)
        .map_err(anyhow::Error::msg)
        .context("least squares")
}

/// Φ, X and Z for delay d over `rows`; with `offset` a constant regressor (and instrument).
fn system(
    f: &Flight,
    d: usize,
    rows: &[usize],
    offset: bool,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let n = rows.len();
    let extra = usize::from(offset);
    let phi = DMatrix::from_fn(n, 3 + extra, |r, c| {
        let i = rows[r];
        [f.y[i - 1], f.vz[i - 1], f.u[i - d], 1.0][c]
    });
    let x = DMatrix::from_fn(n, 2, |r, c| {
        let i = rows[r];
        [f.y[i], f.vz[i]][c]
    });
    let z = DMatrix::from_fn(n, 6 + extra, |r, c| {
        let i = rows[r];
        [
            f.y[i - 2],
            f.vz[i - 2],
            f.u[i - d],
            f.y[i - 3],
            f.vz[i - 3],
            f.u[i - d - 1],
            1.0,
        ][c]
    });
    (phi, x, z)
}

/// Refuses regressors that carry no information, naming which.
fn check_excitation(phi: &DMatrix<f64>) -> Result<()> {
    let names = [
        "the altitude y(k-1)",
        "the vertical velocity vz(k-1)",
        "the thrust u(k-d)",
    ];
    for (j, name) in names.iter().enumerate() {
        let col = phi.column(j);
        let mean = col.mean();
        let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / col.len() as f64;
        // NaN (a lost sample would not be here) counts as no information too.
        if var.is_nan() || var <= 1e-12 {
            bail!(
                "no excitation: {name} is constant over the flight, so the regressors are \
                 rank-deficient (fly with --excite prbs:0.3:p=0.5, or move the reference)"
            );
        }
    }
    let cols: Vec<_> = (0..phi.ncols())
        .map(|j| {
            let c = phi.column(j);
            c / c.norm()
        })
        .collect();
    let scaled = DMatrix::from_columns(&cols);
    let sv = scaled.singular_values();
    let (max, min) = (sv.max(), sv.min());
    if (min / max).is_nan() || min / max <= 1e-6 {
        bail!(
            "no excitation: the regressors are rank-deficient (condition {:.1e}): the thrust \
             follows the altitude and velocity exactly; fly with --excite prbs:0.3:p=0.5",
            max / min
        );
    }
    Ok(())
}

/// The model as the free-run simulation and the config use it.
struct Abd {
    a: Matrix2<f64>,
    b: Vector2<f64>,
    /// The constant term (`--offset`; zero otherwise).
    c: Vector2<f64>,
    d: usize,
}

/// Per measured sample of `f` after the first with a state: (index, measured altitude, the
/// free-run simulation's, the one-step prediction's — NaN without the measured state before).
/// The free run starts from the first measured state and is driven by the recorded u alone.
fn free_run(m: &Abd, f: &Flight) -> Vec<(usize, f64, f64, f64)> {
    let d = m.d;
    let Some(start) = (d + 1..f.y.len()).find(|&i| {
        f.y[i].is_finite() && f.vz[i].is_finite() && (1..=d).all(|j| f.u[i - j].is_finite())
    }) else {
        return Vec::new();
    };
    let mut x = Vector2::new(f.y[start], f.vz[start]);
    let mut out = Vec::new();
    for i in start + 1..f.y.len() {
        let u = f.u[i - d];
        let prev = Vector2::new(f.y[i - 1], f.vz[i - 1]);
        x = m.a * x + m.b * u + m.c;
        if f.y[i].is_finite() {
            let pred = if prev[0].is_finite() && prev[1].is_finite() {
                (m.a * prev + m.b * u + m.c)[0]
            } else {
                f64::NAN
            };
            out.push((i, f.y[i], x[0], pred));
        }
    }
    out
}

/// Free-run and one-step NRMSE (%) of `m` on flight `f`: 100 (1 − ‖y − ŷ‖ / ‖y − ȳ‖).
fn nrmse(m: &Abd, f: &Flight) -> (f64, f64) {
    let run = free_run(m, f);
    let fit = |est: fn(&(usize, f64, f64, f64)) -> f64| {
        let pairs: Vec<(f64, f64)> = run
            .iter()
            .map(|r| (r.1, est(r)))
            .filter(|(_, e)| e.is_finite())
            .collect();
        let mean = pairs.iter().map(|p| p.0).sum::<f64>() / pairs.len() as f64;
        let err: f64 = pairs
            .iter()
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        let spread: f64 = pairs
            .iter()
            .map(|(a, _)| (a - mean).powi(2))
            .sum::<f64>()
            .sqrt();
        100.0 * (1.0 - err / spread)
    };
    (fit(|r| r.2), fit(|r| r.3))
}

/// The delay d: the one asked for (`--d`), or the one whose velocity equation fits best, with
/// the curve of its residual variance over d (`--d auto`).
fn choose_delay(
    f: &Flight,
    asked: Option<usize>,
    offset: bool,
) -> Result<(usize, Vec<(usize, f64)>)> {
    let max_d = (f.y.len() / 4).min(*D_RANGE.end());
    let mut d_curve = Vec::new();
    let d = match asked {
        Some(d) => {
            if !D_RANGE.contains(&d) {
                bail!(
                    "--d {d}: must be within {}..={}",
                    D_RANGE.start(),
                    D_RANGE.end()
                );
            }
            d
        }
        None => {
            for d in *D_RANGE.start()..=max_d {
                let r = rows(f, d);
                if r.len() < MIN_SAMPLES {
                    continue;
                }
                let (phi, x, z) = system(f, d, &r, offset);
                if check_excitation(&phi).is_err() {
                    continue;
                }
                if let Ok(s) = solve(&phi, &x, Some(&z)) {
                    let v = s.resid.column(1).norm_squared() / s.resid.nrows() as f64;
                    d_curve.push((d, v));
                }
            }
            match d_curve.iter().min_by(|a, b| a.1.total_cmp(&b.1)) {
                Some(best) => best.0,
                None => {
                    // Let the fixed-d path say what is wrong with the data.
                    6
                }
            }
        }
    };
    Ok((d, d_curve))
}

/// The noises from the residuals of consecutive rows: the residuals' covariance, the
/// measurement noises σ²v of altitude and velocity, and the process noise they leave.
fn residual_noises(
    iv: &Solution,
    r: &[usize],
    a: &Matrix2<f64>,
) -> Result<(Matrix2<f64>, f64, f64, Matrix2<f64>)> {
    let n = r.len();
    let e: Vec<Vector2<f64>> = (0..n)
        .map(|i| Vector2::new(iv.resid[(i, 0)], iv.resid[(i, 1)]))
        .collect();
    let mean = e.iter().sum::<Vector2<f64>>() / n as f64;
    let cov = e
        .iter()
        .map(|v| (v - mean) * (v - mean).transpose())
        .sum::<Matrix2<f64>>()
        / n as f64;
    let mut lag1 = Matrix2::zeros();
    let mut pairs = 0usize;
    for i in 1..n {
        if r[i] == r[i - 1] + 1 {
            lag1 += (e[i] - mean) * (e[i - 1] - mean).transpose();
            pairs += 1;
        }
    }
    if pairs < MIN_SAMPLES {
        bail!("too few consecutive samples ({pairs}) to estimate the noises");
    }
    lag1 /= pairs as f64;
    let a_inv = a
        .try_inverse()
        .ok_or_else(|| anyhow::anyhow!("the identified A is singular: {a}"))?;
    let r_full = -(a_inv * lag1);
    let (sigma2_v_iv, sigma2_vz_iv) = (r_full[(0, 0)], r_full[(1, 1)]);
    let rm = Matrix2::new(sigma2_v_iv.max(0.0), 0.0, 0.0, sigma2_vz_iv.max(0.0));
    let q_iv = cov - rm - a * rm * a.transpose();
    Ok((cov, sigma2_v_iv, sigma2_vz_iv, q_iv))
}

/// Γ and σ²w from the process noise Q, if Q is identified (each variance above three standard
/// errors, and positive definite); else the prior config's, kept.
fn process_noise(
    q: &Matrix2<f64>,
    se_q: &[f64; 2],
    prior: &ModelConfig,
) -> (bool, [[f64; 2]; 2], [f64; 2]) {
    let identified = q[(0, 0)] > 3.0 * se_q[0]
        && q[(1, 1)] > 3.0 * se_q[1]
        && q[(0, 0)] * q[(1, 1)] > q[(0, 1)] * q[(0, 1)];
    let (gamma, sigma2_w) = if identified {
        // Γ Σw Γᵀ = L Lᵀ (Cholesky), written as Γ = [[1, 0], [l21/l11, 1]], σ²w = [l11², l22²].
        let l11 = q[(0, 0)].sqrt();
        let l21 = q[(0, 1)] / l11;
        let l22 = (q[(1, 1)] - l21 * l21).sqrt();
        ([[1.0, 0.0], [l21 / l11, 1.0]], [l11 * l11, l22 * l22])
    } else {
        let g = |i: usize, j: usize| {
            prior
                .gamma
                .get(i)
                .and_then(|r| r.get(j))
                .copied()
                .unwrap_or(0.0)
        };
        (
            [[g(0, 0), g(0, 1)], [g(1, 0), g(1, 1)]],
            [
                prior.sigma2_w.first().copied().unwrap_or(0.0),
                prior.sigma2_w.get(1).copied().unwrap_or(0.0),
            ],
        )
    };
    (identified, gamma, sigma2_w)
}

/// The search's start from the second pass: its θ and standard errors, and its noises. A moment
/// estimate can come out negative (or zero) by chance: the search starts from a tenth of the
/// equation's residual variance then.
fn pem_start(
    iv: &Solution,
    (a, b, c): (&Matrix2<f64>, &Vector2<f64>, &Vector2<f64>),
    cov: &Matrix2<f64>,
    (sigma2_v_iv, sigma2_vz_iv): (f64, f64),
    q_iv: &Matrix2<f64>,
    offset: bool,
    d: usize,
) -> pem::Start {
    let (se_iv1, se_iv2) = (iv.se_all(0), iv.se_all(1));
    let mut theta0 = vec![a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)], b[0], b[1]];
    let mut se0 = vec![
        se_iv1[0], se_iv1[1], se_iv2[0], se_iv2[1], se_iv1[2], se_iv2[2],
    ];
    if offset {
        theta0.extend([c[0], c[1]]);
        se0.extend([se_iv1[3], se_iv2[3]]);
    }
    pem::Start {
        theta: theta0,
        se: se0,
        r: [
            if sigma2_v_iv > 0.0 {
                sigma2_v_iv
            } else {
                0.1 * cov[(0, 0)]
            },
            if sigma2_vz_iv > 0.0 {
                sigma2_vz_iv
            } else {
                0.1 * cov[(1, 1)]
            },
        ],
        q: [q_iv[(0, 0)], q_iv[(1, 1)]],
        d,
    }
}

/// The model and noises identification settles on, from the third pass or the second.
struct Estimate {
    a: Matrix2<f64>,
    b: Vector2<f64>,
    c: Vector2<f64>,
    se1: [f64; 3],
    se2: [f64; 3],
    sigma2_v: f64,
    sigma2_vz: f64,
    q: Matrix2<f64>,
    se_q: [f64; 2],
    method: String,
    evaluations: u64,
}

impl Estimate {
    /// The second pass's, when the third is not asked for or fails.
    fn of_iv(
        iv: &Solution,
        (a, b, c): (Matrix2<f64>, Vector2<f64>, Vector2<f64>),
        cov: &Matrix2<f64>,
        (sigma2_v, sigma2_vz): (f64, f64),
        q: Matrix2<f64>,
        n: usize,
    ) -> Self {
        // A variance estimate's standard error is about var · √(2/N); the subtraction of R
        // adds as much again.
        let se_q = [cov[(0, 0)], cov[(1, 1)]].map(|v| 2.0 * v * (2.0 / n as f64).sqrt());
        Estimate {
            a,
            b,
            c,
            se1: iv.se(0),
            se2: iv.se(1),
            sigma2_v,
            sigma2_vz,
            q,
            se_q,
            method: "instrumental variables".to_string(),
            evaluations: 0,
        }
    }

    fn of_pem(e: &pem::Estimate, offset: bool) -> Self {
        let t = &e.theta;
        let s = &e.se;
        Estimate {
            a: Matrix2::new(t[0], t[1], t[2], t[3]),
            b: Vector2::new(t[4], t[5]),
            c: if offset {
                Vector2::new(t[6], t[7])
            } else {
                Vector2::zeros()
            },
            se1: [s[0], s[1], s[4]],
            se2: [s[2], s[3], s[5]],
            sigma2_v: e.r[0],
            sigma2_vz: e.r[1],
            q: Matrix2::new(e.q[0], e.q[1], e.q[1], e.q[2]),
            se_q: e.q_se,
            method: "prediction error".to_string(),
            evaluations: e.evaluations,
        }
    }
}

/// Identifies the drone of flight `f` (sampled at `ts_s`; `prior` is the model the flight's
/// config held: its Γ and σ²w stand where the data cannot tell them), validated on `validate`
/// if given.
pub fn identify(
    f: &Flight,
    opts: &Options,
    ts_s: f64,
    prior: &ModelConfig,
    validate: Option<(&str, &Flight)>,
) -> Result<Identified> {
    let (d, offset) = (opts.d, opts.offset);
    let (d, d_curve) = choose_delay(f, d, offset)?;
    let r = rows(f, d);
    if r.len() < MIN_SAMPLES {
        bail!(
            "too few samples: {} usable (in the air, with every regressor measured) for d = {d}; \
             identification needs at least {MIN_SAMPLES}",
            r.len()
        );
    }
    let (phi, x, z) = system(f, d, &r, offset);
    check_excitation(&phi)?;
    let naive = solve(&phi, &x, None)?;
    let iv = solve(&phi, &x, Some(&z))?;
    let a = Matrix2::new(
        iv.theta[(0, 0)],
        iv.theta[(1, 0)],
        iv.theta[(0, 1)],
        iv.theta[(1, 1)],
    );
    let b = Vector2::new(iv.theta[(2, 0)], iv.theta[(2, 1)]);
    let c = Vector2::new(iv.offset(0), iv.offset(1));
    let n = r.len();
    let (cov, sigma2_v_iv, sigma2_vz_iv, q_iv) = residual_noises(&iv, &r, &a)?;

    // The third pass: maximum likelihood from the second's estimate.
    let start = pem_start(
        &iv,
        (&a, &b, &c),
        &cov,
        (sigma2_v_iv, sigma2_vz_iv),
        &q_iv,
        offset,
        d,
    );
    let third = match opts.method {
        Method::Pem => pem::estimate(f, &start),
        Method::Iv => Err(anyhow::anyhow!("not asked: --method iv")),
    };
    let Estimate {
        a,
        b,
        c,
        se1,
        se2,
        sigma2_v,
        sigma2_vz,
        q,
        se_q,
        method,
        evaluations,
    } = match third {
        Ok(e) => Estimate::of_pem(&e, offset),
        Err(err) => Estimate {
            method: if opts.method == Method::Iv {
                "instrumental variables".to_string()
            } else {
                format!("instrumental variables (the prediction-error pass failed: {err})")
            },
            ..Estimate::of_iv(&iv, (a, b, c), &cov, (sigma2_v_iv, sigma2_vz_iv), q_iv, n)
        },
    };
    let (identified, gamma, sigma2_w) = process_noise(&q, &se_q, prior);
    let model = Abd { a, b, c, d };
    let (nrmse_self, one_step_self) = nrmse(&model, f);
    let (nrmse_pct, nrmse_one_step_pct, validated_on) = match validate {
        Some((name, v)) => {
            let (a, b) = nrmse(&model, v);
            (a, b, Some(name.to_string()))
        }
        None => (nrmse_self, one_step_self, None),
    };
    let (t1, t2) = ([a[(0, 0)], a[(0, 1)], b[0]], [a[(1, 0)], a[(1, 1)], b[1]]);
    let (iv1, iv2) = (iv.theta(0), iv.theta(1));
    Ok(Identified {
        d,
        theta1: [t1[0], t1[1], t1[2], gamma[0][0], gamma[0][1]],
        theta2: [t2[0], t2[1], t2[2], gamma[1][0], gamma[1][1]],
        se1: [se1[0], se1[1], se1[2], 0.0, 0.0],
        se2: [se2[0], se2[1], se2[2], 0.0, 0.0],
        iv_theta1: iv1,
        iv_theta2: iv2,
        iv_se1: iv.se(0),
        iv_se2: iv.se(1),
        method,
        evaluations,
        naive_theta1: naive.theta(0),
        naive_theta2: naive.theta(1),
        naive_se1: naive.se(0),
        naive_se2: naive.se(1),
        offset: offset.then_some([c[0], c[1]]),
        thrust_offset: offset.then_some(c[1] / b[1]),
        sigma2_w1: sigma2_w[0],
        sigma2_w2: sigma2_w[1],
        sigma2_v,
        sigma2_vz,
        process_noise_cov: [q[(0, 0)], q[(0, 1)], q[(1, 1)]],
        process_noise_se: se_q,
        process_noise: if identified { "identified" } else { "prior" }.into(),
        nrmse_pct,
        nrmse_one_step_pct,
        nrmse_self_pct: nrmse_self,
        validated_on,
        samples: n,
        from_k: f.k0,
        ts_s,
        d_curve,
    })
}

impl Identified {
    /// The `[model]` section `--config` takes as it is.
    pub fn model(&self) -> ModelConfig {
        ModelConfig {
            ts_s: self.ts_s,
            a: vec![
                vec![self.theta1[0], self.theta1[1]],
                vec![self.theta2[0], self.theta2[1]],
            ],
            b: vec![self.theta1[2], self.theta2[2]],
            gamma: vec![
                vec![self.theta1[3], self.theta1[4]],
                vec![self.theta2[3], self.theta2[4]],
            ],
            c: vec![1.0, 0.0],
            sigma2_w: vec![self.sigma2_w1, self.sigma2_w2],
            sigma2_v: self.sigma2_v,
        }
    }

    /// A config file holding the identified `[model]` (and nothing else: the rest defaults or
    /// comes from the user's own file).
    pub fn model_toml(&self, source: &str) -> Result<String> {
        #[derive(Serialize)]
        struct Only {
            model: ModelConfig,
        }
        let body = toml::to_string(&Only {
            model: self.model(),
        })?;
        Ok(format!(
            "# Identified by `althold identify` from {source}: {} samples from k = {}, loop delay \
             d = {} samples ({:.0} ms; the link's delays and the drone's hold, not part of [model]),\n\
             # free-run NRMSE {:.1} %{}. Gamma and sigma2_w: {}.{}\n{body}",
            self.samples,
            self.from_k,
            self.d,
            self.d as f64 * self.ts_s * 1000.0,
            self.nrmse_pct,
            self.validated_on
                .as_ref()
                .map(|v| format!(" on {v}"))
                .unwrap_or_default(),
            if self.process_noise == "identified" {
                "identified (Gamma Sigma_w Gamma' as a Cholesky factor)"
            } else {
                "the recording's config's (the process noise is not distinguishable from zero in this flight)"
            },
            self.thrust_offset
                .map(|u0| format!(
                    "\n# A thrust offset of {u0:+.4} was identified too; [model] has no place for it \
                     (GMVSS's integral action takes it up)."
                ))
                .unwrap_or_default()
        ))
    }

    /// The report a person reads.
    pub fn render(&self) -> String {
        let row = |name: &str, t: &[f64], se: &[f64]| {
            format!(
                "  {name:<7} {}\n",
                t.iter()
                    .zip(se)
                    .map(|(t, s)| format!("{t:>9.5} ±{s:<8.5}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            )
        };
        let mut s = format!(
            "identified from {} samples (k >= {}), Ts = {} s, loop delay d = {}{}\n",
            self.samples,
            self.from_k,
            self.ts_s,
            self.d,
            if self.d_curve.is_empty() {
                " (given)".to_string()
            } else {
                " (chosen by the data: least velocity residual)".to_string()
            }
        );
        s += "              a_i1                a_i2                b_i1     (± one standard error)\n";
        s += &row("theta1", &self.theta1[..3], &self.se1[..3]);
        s += &row("theta2", &self.theta2[..3], &self.se2[..3]);
        if self.method == "prediction error" {
            s += &format!(
                "  by maximum likelihood (prediction error, {} evaluations), from the second pass \
                 (instrumental variables):\n",
                self.evaluations
            );
            s += &row("theta1", &self.iv_theta1, &self.iv_se1);
            s += &row("theta2", &self.iv_theta2, &self.iv_se2);
        } else {
            s += &format!("  by {}\n", self.method);
        }
        s += "  first pass alone (plain least squares, biased by the measurement noise):\n";
        s += &row("theta1", &self.naive_theta1, &self.naive_se1);
        s += &row("theta2", &self.naive_theta2, &self.naive_se2);
        s += &format!(
            "noise: sigma2_v = {:.5} (altitude), {:.5} (velocity); process noise Gamma Sw Gamma' = \
             [{:.2e} {:.2e}; {:.2e}] (± {:.1e}, {:.1e}): {}\n",
            self.sigma2_v,
            self.sigma2_vz,
            self.process_noise_cov[0],
            self.process_noise_cov[1],
            self.process_noise_cov[2],
            self.process_noise_se[0],
            self.process_noise_se[1],
            if self.process_noise == "identified" {
                "identified".to_string()
            } else {
                format!(
                    "not distinguishable from zero, Gamma and sigma2_w = [{}, {}] kept from the config",
                    self.sigma2_w1, self.sigma2_w2
                )
            }
        );
        if let (Some(c), Some(u0)) = (self.offset, self.thrust_offset) {
            s += &format!(
                "offset: c = [{:.5}, {:.5}] per sample, as if {u0:+.4} were added to every thrust \
                 command (not part of [model]: GMVSS's integral action takes it up)\n",
                c[0], c[1]
            );
        }
        s += &format!(
            "fit: NRMSE {:.1} % free run, {:.1} % one step ahead{}\n",
            self.nrmse_pct,
            self.nrmse_one_step_pct,
            match &self.validated_on {
                Some(v) => format!(
                    " on {v} (on the flight itself: {:.1} %)",
                    self.nrmse_self_pct
                ),
                None => " on the flight itself".into(),
            }
        );
        s
    }
}

/// Draws the paper's Fig. 2 for `id` on flight `f` (PNG or SVG): the measured altitude and the
/// identified model's free-run simulation against time, the fit in the title after `title`.
pub fn draw_fig2(id: &Identified, f: &Flight, out: &std::path::Path, title: &str) -> Result<()> {
    let model = id.model();
    let m = Abd {
        a: Matrix2::new(model.a[0][0], model.a[0][1], model.a[1][0], model.a[1][1]),
        b: Vector2::new(model.b[0], model.b[1]),
        c: Vector2::from(id.offset.unwrap_or([0.0, 0.0])),
        d: id.d,
    };
    let t = |i: usize| (f.k0 + i as u64) as f64 * id.ts_s;
    let run = free_run(&m, f);
    let series = |name: String, pick: fn(&(usize, f64, f64, f64)) -> f64| crate::plot::XySeries {
        name,
        points: run.iter().map(|r| (t(r.0), pick(r))).collect(),
        line: true,
    };
    crate::plot::xy_chart(
        out,
        &format!("{title}: NRMSE {:.1} %", id.nrmse_pct),
        "time [s]",
        "altitude [m]",
        &[
            series("measured".into(), |r| r.1),
            series(format!("identified model, d = {}", id.d), |r| r.2),
        ],
        false,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Identification with delay `d` that stops at the second pass (the IV), which most tests
    /// here are about: the third takes seconds per flight in a debug build.
    fn how(d: Option<usize>) -> Options {
        Options {
            d,
            from_k: 0,
            drone_id: None,
            offset: false,
            method: Method::Iv,
        }
    }

    /// A flight of the paper's model (or `a`, `b`) whose generator this test controls: P
    /// feedback plus a PRBS on the thrust, the command acting d samples later, altitude and
    /// velocity measured with white noise.
    fn fly(seed: u64, n: usize, d: usize, sd_v: f64, sd_vz: f64) -> Flight {
        fly_excited(seed, n, d, sd_v, sd_vz, 0.3)
    }

    fn fly_excited(seed: u64, n: usize, d: usize, sd_v: f64, sd_vz: f64, amp: f64) -> Flight {
        let a = Matrix2::new(0.9995, 0.0119, -0.0080, 0.1823);
        let b = Vector2::new(0.0370, 0.5699);
        let mut rng = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut gauss = move || {
            // Box–Muller on a xorshift: enough for a test's noise.
            let mut uni = || {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                ((rng >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (u1, u2) = (uni(), uni());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        };
        let mut x = Vector2::new(1.0, 0.0);
        let mut f = Flight {
            k0: 0,
            y: vec![0.0; n],
            vz: vec![0.0; n],
            u: vec![0.0; n],
            excitation: vec![0.0; n],
        };
        let mut sign = 1.0;
        for k in 0..n {
            if k >= d {
                x = a * x + b * f.u[k - d];
            }
            x[1] += 0.003 * gauss();
            f.y[k] = x[0] + sd_v * gauss();
            f.vz[k] = x[1] + sd_vz * gauss();
            if gauss() > 0.674 {
                // |N(0,1)| > 0.674 half the time: a sign change with probability 1/4.
                sign = -sign;
            }
            f.excitation[k] = amp * sign;
            f.u[k] = (0.8 * (1.0 - f.y[k]) + f.excitation[k]).clamp(-1.0, 1.0);
        }
        f
    }

    #[test]
    fn noise_free_regressors_give_the_model_back() {
        let f = fly(1, 3000, 6, 0.0, 0.0);
        let id = identify(&f, &how(None), 0.065, &ModelConfig::default(), None).unwrap();
        assert_eq!(id.d, 6, "{:?}", id.d_curve);
        for (got, want) in id.naive_theta1.iter().zip([0.9995, 0.0119, 0.0370]) {
            assert!((got - want).abs() < 2e-3, "{:?}", id.naive_theta1);
        }
        for (got, want) in id.theta2[..3].iter().zip([-0.0080, 0.1823, 0.5699]) {
            assert!((got - want).abs() < 5e-3, "{:?}", id.theta2);
        }
    }

    /// Errors in variables: with the paper's altitude noise, a noisy velocity and a weak
    /// excitation (±0.1) the first pass is far off (a22 by more than 3 of its standard
    /// errors), the second is not.
    #[test]
    fn instrumental_variables_remove_the_noise_bias_the_first_pass_has() {
        let (mut naive_off, mut iv_off) = (0, 0);
        for seed in 1..=5 {
            let f = fly_excited(seed, 3000, 6, 0.04, 0.05, 0.1);
            let id = identify(&f, &how(Some(6)), 0.065, &ModelConfig::default(), None).unwrap();
            let (a22, se) = (id.theta2[1], id.se2[1]);
            if (a22 - 0.1823).abs() > 3.0 * se {
                iv_off += 1;
            }
            if (id.naive_theta2[1] - 0.1823).abs() > 3.0 * id.naive_se2[1] {
                naive_off += 1;
            }
            assert!(
                (id.sigma2_v - 0.0016).abs() < 0.3 * 0.0016,
                "seed {seed}: sigma2_v {}",
                id.sigma2_v
            );
            assert!(
                (id.sigma2_vz - 0.0025).abs() < 0.3 * 0.0025,
                "seed {seed}: sigma2_vz {}",
                id.sigma2_vz
            );
        }
        assert!(
            iv_off <= 1,
            "a22 off by 3 standard errors in {iv_off} seeds of 5"
        );
        assert!(
            naive_off >= 4,
            "the first pass is biased in {naive_off} seeds only"
        );
    }

    /// The third pass on the flights of the test above with the identification flights'
    /// excitation (±0.3): it uses what the IV's few instruments leave out, so its standard
    /// errors are smaller, the true model stays within 3 of them, and the free run on another
    /// flight fits at least as well.
    #[test]
    fn the_prediction_error_pass_is_more_precise_than_the_iv_and_stays_true() {
        let truth = [0.9995, 0.0119, 0.0370, -0.0080, 0.1823, 0.5699];
        let validation = fly(100, 3000, 6, 0.04, 0.05);
        for seed in 1..=3 {
            let f = fly(seed, 3000, 6, 0.04, 0.05);
            let pem = Options {
                method: Method::Pem,
                ..how(Some(6))
            };
            let id = identify(
                &f,
                &pem,
                0.065,
                &ModelConfig::default(),
                Some(("v", &validation)),
            )
            .unwrap();
            let iv = identify(
                &f,
                &how(Some(6)),
                0.065,
                &ModelConfig::default(),
                Some(("v", &validation)),
            )
            .unwrap();
            assert_eq!(id.method, "prediction error", "seed {seed}");
            let got = [
                id.theta1[0],
                id.theta1[1],
                id.theta1[2],
                id.theta2[0],
                id.theta2[1],
                id.theta2[2],
            ];
            let se = [
                id.se1[0], id.se1[1], id.se1[2], id.se2[0], id.se2[1], id.se2[2],
            ];
            let iv_se = [
                iv.se1[0], iv.se1[1], iv.se1[2], iv.se2[0], iv.se2[1], iv.se2[2],
            ];
            eprintln!(
                "seed {seed}: pem {got:?} se {se:?} nrmse {:.1}; iv {:?} {:?} se {iv_se:?} nrmse {:.1}; sigma2 {} {}",
                id.nrmse_pct, iv.theta1, iv.theta2, iv.nrmse_pct, id.sigma2_v, id.sigma2_vz
            );
            for i in 0..6 {
                assert!(
                    (got[i] - truth[i]).abs() <= 3.0 * se[i],
                    "seed {seed}: parameter {i} {} vs {} (se {})",
                    got[i],
                    truth[i],
                    se[i]
                );
            }
            for i in [1, 2, 4, 5] {
                assert!(
                    se[i] < iv_se[i],
                    "seed {seed}: se[{i}] {} vs the IV's {}",
                    se[i],
                    iv_se[i]
                );
            }
            assert!(
                id.nrmse_pct >= iv.nrmse_pct - 0.5,
                "seed {seed}: NRMSE {:.1} vs the IV's {:.1}",
                id.nrmse_pct,
                iv.nrmse_pct
            );
        }
    }

    /// A recording of `n` samples of a flight at 1 m (y, vz from `fly`), with measurement k
    /// missing where `lost(k)` and the altitude replaced where `on_ground(k)`.
    fn recording(n: usize, lost: impl Fn(u64) -> bool, ground: impl Fn(u64) -> bool) -> Recording {
        let f = fly(2, n, 6, 0.04, 0.05);
        let mut rec = Recording::default();
        for k in 0..n as u64 {
            let i = k as usize;
            if !lost(k) {
                rec.gnc_measurements.push((
                    k,
                    Measurement {
                        seq: k,
                        y_m: if ground(k) { 0.0 } else { f.y[i] },
                        vz_m_s: if ground(k) { 0.0 } else { f.vz[i] },
                        y_true_m: f64::NAN,
                        ..Default::default()
                    },
                ));
                rec.gnc_commands.push((
                    k,
                    althold_wire::sample::Command {
                        seq: k,
                        u: f.u[i],
                        ..Default::default()
                    },
                ));
            }
        }
        rec
    }

    fn opts() -> Options {
        how(None)
    }

    #[test]
    fn a_flight_is_read_as_the_ground_saw_it_and_what_it_lacks_is_refused() {
        // Short gaps are bridged: the thrust held, the rows that need the lost samples left out.
        let rec = recording(2000, |k| (500..510).contains(&k), |_| false);
        let f = flight(&rec, &opts()).unwrap();
        assert_eq!(f.k0, 0);
        assert!(f.y[505].is_nan() && f.u[505] == f.u[499]);
        let id = identify(&f, &how(Some(6)), 0.065, &ModelConfig::default(), None).unwrap();
        assert!(id.samples < 2000 - 10 - 4);
        // A longer one is refused, saying where.
        let rec = recording(2000, |k| (500..600).contains(&k), |_| false);
        let e = format!("{:#}", flight(&rec, &opts()).unwrap_err());
        assert!(e.contains("k = 500..599 are missing (100 samples"), "{e}");
        assert!(e.contains("--from-k 600"), "{e}");
        // On the ground throughout: no flight; before the takeoff: left out.
        let rec = recording(2000, |_| false, |_| true);
        let e = format!("{:#}", flight(&rec, &opts()).unwrap_err());
        assert!(e.contains("on the ground"), "{e}");
        let rec = recording(2000, |_| false, |k| k < 300);
        assert_eq!(flight(&rec, &opts()).unwrap().k0, 300);
        // No velocity (a recording made before it was measured), or a drone reporting 0.
        let mut rec = recording(2000, |_| false, |_| false);
        rec.gnc_measurements
            .iter_mut()
            .for_each(|(_, m)| m.vz_m_s = f64::NAN);
        let e = format!("{:#}", flight(&rec, &opts()).unwrap_err());
        assert!(e.contains("no vertical velocity"), "{e}");
        rec.gnc_measurements
            .iter_mut()
            .for_each(|(_, m)| m.vz_m_s = 0.0);
        let e = format!("{:#}", flight(&rec, &opts()).unwrap_err());
        assert!(e.contains("vertical velocity of 0 throughout"), "{e}");
        // Two drones: which one must be said.
        let mut rec = recording(500, |_| false, |_| false);
        let other: Vec<_> = rec
            .gnc_measurements
            .iter()
            .map(|(t, m)| (*t, Measurement { drone_id: 1, ..*m }))
            .collect();
        rec.gnc_measurements.extend(other);
        let e = format!("{:#}", flight(&rec, &opts()).unwrap_err());
        assert!(e.contains("drones 0, 1: say which with --drone-id"), "{e}");
    }

    #[test]
    fn refusals_say_why() {
        let prior = ModelConfig::default();
        let short = fly(1, 150, 6, 0.04, 0.05);
        let e = identify(&short, &how(Some(6)), 0.065, &prior, None).unwrap_err();
        assert!(format!("{e}").contains("too few samples"), "{e}");
        let mut flat = fly(1, 3000, 6, 0.04, 0.05);
        flat.u.iter_mut().for_each(|u| *u = 0.1);
        let e = identify(&flat, &how(Some(6)), 0.065, &prior, None).unwrap_err();
        assert!(
            format!("{e}").contains("the thrust u(k-d) is constant"),
            "{e}"
        );
        let e = identify(&flat, &how(None), 0.065, &prior, None).unwrap_err();
        assert!(format!("{e}").contains("no excitation"), "{e}");
        let e = identify(
            &fly(1, 3000, 6, 0.04, 0.05),
            &how(Some(40)),
            0.065,
            &prior,
            None,
        )
        .unwrap_err();
        assert!(format!("{e}").contains("must be within"), "{e}");
    }
}
