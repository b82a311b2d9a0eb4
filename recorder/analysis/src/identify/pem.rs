//! The third pass of `identify`: the prediction-error method (maximum likelihood, as MATLAB's
//! `ssest`). The instrumental variables of the second pass are consistent but inefficient:
//! their few instruments use a small part of what the flight says, and on one seed in five of
//! the acceptance flights b11 landed 1.6 standard errors off, enough to make the free run drift
//! (NRMSE 82.6 % where the true model gives 93.2 %). This pass starts from the IV estimate and
//! maximises the likelihood of the measured altitude and velocity under the model with both
//! noises — x(k) = A x(k−1) + B u(k−d) + c + q(k−1), X(k) = x(k) + V(k), cov q = Q, cov V = R —
//! computed by a Kalman filter over the whole flight (a lost measurement is a prediction
//! without update). In closed loop this direct method stays consistent, u being known.
//!
//! The search is Nelder–Mead (argmin) on parameters scaled by the IV's standard errors, so one
//! unit is about one standard error in every direction; the noise variances are searched in
//! logarithms. The standard errors are those of the inverse Hessian of the negative
//! log-likelihood (central differences, in the same scaled space).

use super::Flight;
use argmin::core::{CostFunction, Executor, State};
use argmin::solver::neldermead::NelderMead;

/// Where the search starts and how far one unit of each model parameter goes.
pub(super) struct Start {
    /// [a11, a12, a21, a22, b11, b21] (and [c1, c2] with an offset).
    pub theta: Vec<f64>,
    /// The IV's standard errors of the same.
    pub se: Vec<f64>,
    /// R's diagonal (σ²v, σ²vz) and Q's (the process noise), from the IV's residuals.
    pub r: [f64; 2],
    pub q: [f64; 2],
    pub d: usize,
}

/// The prediction-error estimate.
pub(super) struct Estimate {
    pub theta: Vec<f64>,
    pub se: Vec<f64>,
    pub r: [f64; 2],
    /// Q as [11, 12, 22] (diagonal: a correlation the likelihood cannot tell either is not
    /// searched) and the standard errors of its diagonal (infinite where the likelihood does
    /// not tell).
    pub q: [f64; 3],
    pub q_se: [f64; 2],
    /// Likelihood evaluations the search and the Hessian took.
    pub evaluations: u64,
}

/// Process-noise variances are kept above this fraction of the measurement noise's: a zero
/// would put the logarithm at −∞, and below it the likelihood is flat.
const Q_FLOOR: f64 = 1e-9;

type M2 = [[f64; 2]; 2];

fn mul(a: &M2, b: &M2) -> M2 {
    [
        [
            a[0][0] * b[0][0] + a[0][1] * b[1][0],
            a[0][0] * b[0][1] + a[0][1] * b[1][1],
        ],
        [
            a[1][0] * b[0][0] + a[1][1] * b[1][0],
            a[1][0] * b[0][1] + a[1][1] * b[1][1],
        ],
    ]
}

fn transpose(a: &M2) -> M2 {
    [[a[0][0], a[1][0]], [a[0][1], a[1][1]]]
}

/// The model a point of the search stands for.
struct Model {
    a: M2,
    b: [f64; 2],
    c: [f64; 2],
    r: [f64; 2],
    q: M2,
}

struct Problem<'a> {
    f: &'a Flight,
    start: &'a Start,
    /// Where the filter runs: the first and last index with a measured state.
    first: usize,
    last: usize,
    evaluations: std::cell::Cell<u64>,
}

impl Problem<'_> {
    fn n_theta(&self) -> usize {
        self.start.theta.len()
    }

    fn model(&self, p: &[f64]) -> Model {
        let s = self.start;
        let t: Vec<f64> = (0..self.n_theta())
            .map(|i| s.theta[i] + s.se[i] * p[i])
            .collect();
        let n = self.n_theta();
        let r = [s.r[0] * p[n].exp(), s.r[1] * p[n + 1].exp()];
        let floor = [Q_FLOOR * s.r[0], Q_FLOOR * s.r[1]];
        let q11 = (s.q[0].max(floor[0]) * p[n + 2].exp()).max(floor[0]);
        let q22 = (s.q[1].max(floor[1]) * p[n + 3].exp()).max(floor[1]);
        Model {
            a: [[t[0], t[1]], [t[2], t[3]]],
            b: [t[4], t[5]],
            c: if n > 6 { [t[6], t[7]] } else { [0.0, 0.0] },
            r,
            q: [[q11, 0.0], [0.0, q22]],
        }
    }

    /// The negative log-likelihood (without its constant) of the flight under model `p`.
    fn nll(&self, p: &[f64]) -> f64 {
        self.evaluations.set(self.evaluations.get() + 1);
        let m = self.model(p);
        let f = self.f;
        let d = self.start.d;
        let at = transpose(&m.a);
        let mut x = [f.y[self.first], f.vz[self.first]];
        let mut pc: M2 = [[m.r[0], 0.0], [0.0, m.r[1]]];
        let mut sum = 0.0;
        for i in self.first + 1..=self.last {
            let u = f.u[i - d];
            if !u.is_finite() {
                return f64::INFINITY;
            }
            x = [
                m.a[0][0] * x[0] + m.a[0][1] * x[1] + m.b[0] * u + m.c[0],
                m.a[1][0] * x[0] + m.a[1][1] * x[1] + m.b[1] * u + m.c[1],
            ];
            let apa = mul(&mul(&m.a, &pc), &at);
            pc = [
                [apa[0][0] + m.q[0][0], apa[0][1] + m.q[0][1]],
                [apa[1][0] + m.q[1][0], apa[1][1] + m.q[1][1]],
            ];
            if !(f.y[i].is_finite() && f.vz[i].is_finite()) {
                continue;
            }
            let s = [[pc[0][0] + m.r[0], pc[0][1]], [pc[1][0], pc[1][1] + m.r[1]]];
            let det = s[0][0] * s[1][1] - s[0][1] * s[1][0];
            if det.is_nan() || det <= 0.0 {
                return f64::INFINITY;
            }
            let si = [
                [s[1][1] / det, -s[0][1] / det],
                [-s[1][0] / det, s[0][0] / det],
            ];
            let e = [f.y[i] - x[0], f.vz[i] - x[1]];
            let sie = [
                si[0][0] * e[0] + si[0][1] * e[1],
                si[1][0] * e[0] + si[1][1] * e[1],
            ];
            sum += det.ln() + e[0] * sie[0] + e[1] * sie[1];
            // K = P S⁻¹; x += K e; P = (I − K) P.
            let k = mul(&pc, &si);
            x = [
                x[0] + k[0][0] * e[0] + k[0][1] * e[1],
                x[1] + k[1][0] * e[0] + k[1][1] * e[1],
            ];
            let kp = mul(&k, &pc);
            pc = [
                [pc[0][0] - kp[0][0], pc[0][1] - kp[0][1]],
                [pc[1][0] - kp[1][0], pc[1][1] - kp[1][1]],
            ];
            // Keep P symmetric against rounding.
            let off = 0.5 * (pc[0][1] + pc[1][0]);
            pc[0][1] = off;
            pc[1][0] = off;
        }
        if sum.is_finite() {
            0.5 * sum
        } else {
            f64::INFINITY
        }
    }
}

/// The cost argmin sees: the problem, borrowed (argmin takes its problem by value).
struct Cost<'a>(&'a Problem<'a>);

impl CostFunction for Cost<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, p: &Vec<f64>) -> Result<f64, argmin::core::Error> {
        Ok(self.0.nll(p))
    }
}

/// Nelder–Mead from `p0` with a simplex of `step` units, restarted from its best point until a
/// restart no longer improves the likelihood (a simplex can collapse before the optimum).
fn search(problem: &Problem, p0: Vec<f64>, step: f64) -> anyhow::Result<Vec<f64>> {
    let mut best = p0;
    let mut best_cost = problem.nll(&best);
    for _ in 0..6 {
        let simplex: Vec<Vec<f64>> = std::iter::once(best.clone())
            .chain((0..best.len()).map(|i| {
                let mut v = best.clone();
                v[i] += step;
                v
            }))
            .collect();
        let solver = NelderMead::new(simplex).with_sd_tolerance(1e-7)?;
        let res = Executor::new(Cost(problem), solver)
            .configure(|s| s.max_iters(4000))
            .run()?;
        let state = res.state();
        let (Some(p), cost) = (state.get_best_param(), state.get_best_cost()) else {
            break;
        };
        let improved = best_cost - cost;
        if cost < best_cost {
            best = p.clone();
            best_cost = cost;
        }
        if improved < 1e-4 {
            break;
        }
    }
    Ok(best)
}

/// The Hessian of the negative log-likelihood at `p` by central differences, each parameter
/// stepped by a tenth of the standard error its own curvature gives (a parameter the
/// likelihood pins to a thousandth of the IV's standard error needs a step as small).
fn hessian(problem: &Problem, p: &[f64]) -> nalgebra::DMatrix<f64> {
    let n = p.len();
    let f0 = problem.nll(p);
    let steps: Vec<f64> = (0..n)
        .map(|i| {
            let (mut hi, mut lo) = (p.to_vec(), p.to_vec());
            hi[i] += HESSIAN_STEP;
            lo[i] -= HESSIAN_STEP;
            let curvature = (problem.nll(&hi) - 2.0 * f0 + problem.nll(&lo)) / HESSIAN_STEP.powi(2);
            if curvature > 0.0 {
                (0.1 / curvature.sqrt()).clamp(1e-6, HESSIAN_STEP)
            } else {
                HESSIAN_STEP
            }
        })
        .collect();
    hessian_with(problem, p, f0, &steps)
}

fn hessian_with(problem: &Problem, p: &[f64], f0: f64, steps: &[f64]) -> nalgebra::DMatrix<f64> {
    let n = p.len();
    let at = |di: &[(usize, f64)]| {
        let mut v = p.to_vec();
        for &(i, s) in di {
            v[i] += s;
        }
        problem.nll(&v)
    };
    let mut hm = nalgebra::DMatrix::zeros(n, n);
    for i in 0..n {
        let hi = steps[i];
        hm[(i, i)] = (at(&[(i, hi)]) - 2.0 * f0 + at(&[(i, -hi)])) / (hi * hi);
        for j in 0..i {
            let hj = steps[j];
            let v = (at(&[(i, hi), (j, hj)]) - at(&[(i, hi), (j, -hj)]) - at(&[(i, -hi), (j, hj)])
                + at(&[(i, -hi), (j, -hj)]))
                / (4.0 * hi * hj);
            hm[(i, j)] = v;
            hm[(j, i)] = v;
        }
    }
    hm
}

/// The gradient of the negative log-likelihood at `p` by central differences, each parameter
/// stepped by a tenth of the standard error the Hessian `h` gives it.
fn gradient(problem: &Problem, p: &[f64], h: &nalgebra::DMatrix<f64>) -> nalgebra::DVector<f64> {
    nalgebra::DVector::from_fn(p.len(), |i, _| {
        let step = if h[(i, i)] > 0.0 {
            (0.1 / h[(i, i)].sqrt()).clamp(1e-6, HESSIAN_STEP)
        } else {
            HESSIAN_STEP
        };
        let mut hi = p.to_vec();
        let mut lo = p.to_vec();
        hi[i] += step;
        lo[i] -= step;
        (problem.nll(&hi) - problem.nll(&lo)) / (2.0 * step)
    })
}

/// Damped Newton steps from where Nelder–Mead stopped: a simplex converges slowly along the
/// likelihood's flat directions (the process noise), and a few Newton steps settle the rest
/// exactly. Returns the point and the Hessian there.
fn polish(problem: &Problem, mut p: Vec<f64>) -> (Vec<f64>, nalgebra::DMatrix<f64>) {
    let n = p.len();
    let mut cost = problem.nll(&p);
    let mut h = hessian(problem, &p);
    for _ in 0..8 {
        let g = gradient(problem, &p, &h);
        let scale = (0..n).map(|i| h[(i, i)].abs()).fold(0.0, f64::max).max(1.0);
        let mut mu = 1e-6 * scale;
        let mut moved = false;
        while mu < 1e3 * scale {
            let damped = &h + nalgebra::DMatrix::identity(n, n) * mu;
            if let Some(step) = damped.cholesky().map(|c| c.solve(&g)) {
                let trial: Vec<f64> = (0..n).map(|i| p[i] - step[i]).collect();
                let c = problem.nll(&trial);
                if c < cost {
                    let gain = cost - c;
                    p = trial;
                    cost = c;
                    moved = gain > 1e-6;
                    break;
                }
            }
            mu *= 10.0;
        }
        if !moved {
            break;
        }
        h = hessian(problem, &p);
    }
    (p, h)
}

/// The largest step (in standard errors of the second pass) of the Hessian's differences.
const HESSIAN_STEP: f64 = 0.05;

/// The covariance (inverse Hessian) if the Hessian is positive definite.
fn covariance(h: &nalgebra::DMatrix<f64>) -> Option<nalgebra::DMatrix<f64>> {
    h.clone().cholesky().map(|c| c.inverse())
}

/// The prediction-error estimate of flight `f` from `start`.
pub(super) fn estimate(f: &Flight, start: &Start) -> anyhow::Result<Estimate> {
    let measured = |i: usize| f.y[i].is_finite() && f.vz[i].is_finite();
    let d = start.d;
    let first = (d + 1..f.y.len())
        .find(|&i| measured(i) && (i..f.y.len()).all(|j| f.u[j - d].is_finite()))
        .ok_or_else(|| anyhow::anyhow!("no measured state with every later thrust known"))?;
    let last = (first..f.y.len())
        .rev()
        .find(|&i| measured(i))
        .unwrap_or(first);
    let problem = Problem {
        f,
        start,
        first,
        last,
        evaluations: std::cell::Cell::new(0),
    };
    let n = start.theta.len();
    let dims = n + 4;
    let p0 = vec![0.0; dims];
    if !problem.nll(&p0).is_finite() {
        anyhow::bail!("the second pass's model has no finite likelihood on this flight");
    }
    let p = search(&problem, p0, 1.0)?;
    let (p, h) = polish(&problem, p);
    // The process noise is often not told by the likelihood (flat in its direction, or
    // pressed on its floor): then the model's standard errors come from the Hessian of the
    // rest, and Q's are infinite.
    let (se, q_se) = match covariance(&h) {
        Some(cov) => {
            let se = (0..n).map(|i| start.se[i] * cov[(i, i)].sqrt()).collect();
            let m = problem.model(&p);
            let q_se = [0, 1].map(|j| m.q[j][j] * cov[(n + 2 + j, n + 2 + j)].sqrt());
            (se, q_se)
        }
        None => {
            let keep: Vec<usize> = (0..n + 2).collect();
            let sub = h.select_rows(&keep).select_columns(&keep);
            let cov = covariance(&sub).ok_or_else(|| {
                anyhow::anyhow!("the likelihood is not curved at its optimum: no standard errors")
            })?;
            let se = (0..n).map(|i| start.se[i] * cov[(i, i)].sqrt()).collect();
            (se, [f64::INFINITY; 2])
        }
    };
    let m = problem.model(&p);
    let theta = (0..n)
        .map(|i| start.theta[i] + start.se[i] * p[i])
        .collect();
    Ok(Estimate {
        theta,
        se,
        r: m.r,
        q: [m.q[0][0], m.q[0][1], m.q[1][1]],
        q_se,
        evaluations: problem.evaluations.get(),
    })
}
