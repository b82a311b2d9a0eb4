//! GMVSS: design (paper sec. 2, 2.1, 4.2) and the incremental control law (eq. 14, 17).
//!
//! The design works on the model augmented with an integrator (eq. 15), state x_a = [y; Δx]:
//! Aa = [[1, CA], [0, A]], Ba = [CB; B], Γa = [[1, CΓ], [0, Γ]], Ca = [1 0 … 0].

use nalgebra::{DMatrix, DVector};

use crate::model::{DesignError, MAX_NY, Model};
use crate::{ControlOutput, Controller, Kind, saturate};

/// Tuning and numerical settings of a design.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tuning {
    /// Virtual delay / horizon Ny.
    pub ny: usize,
    /// Control increment weight λ (eq. 7).
    pub lambda: f64,
    pub riccati_tol: f64,
    pub riccati_max_iter: usize,
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            ny: 25,
            lambda: 5.0,
            riccati_tol: 1e-12,
            riccati_max_iter: 100_000,
        }
    }
}

/// A finished GMVSS design: everything the control law needs, precomputed.
#[derive(Debug, Clone, PartialEq)]
pub struct Design {
    pub tuning: Tuning,
    /// Augmented model (eq. 15).
    pub aa: DMatrix<f64>,
    pub ba: DVector<f64>,
    /// Steady-state Kalman gain L (eq. 12).
    pub l: DVector<f64>,
    /// Minimum variance predictor gain F = Aa^(Ny−1) L (eq. 9).
    pub f: DVector<f64>,
    /// R(q⁻¹) coefficients r_j = Ca Aa^j Ba, j = 0..Ny−1 (eq. 14, 27).
    pub r: Vec<f64>,
    /// Ca Aa^Ny − (Ca F) Ca: the weight of x̄(k) in eq. 14.
    pub kx: Vec<f64>,
    /// Ca F: the weight of y(k) in eq. 14.
    pub cf: f64,
    /// Iterations the Riccati recursion took to converge.
    pub riccati_iterations: usize,
    /// Aa − L Ca, row-major: the filter's transition (eq. 10).
    a_lc: Vec<f64>,
}

impl Design {
    /// The largest |pole| of the law's own recursion in Δu: eq. 14 is
    /// (r0 + λ) Δu(k) = … − Σ_{j≥1} r_j Δu(k−j), so its poles are the roots of
    /// (r0 + λ) q^(Ny−1) + r1 q^(Ny−2) + … + r_(Ny−1). Above 1 the controller itself is unstable
    /// (the r_j grow with j on this integrating model: long horizons need a larger λ); the loop
    /// may still settle, as `althold design`'s closed-loop check shows, but with little margin.
    pub fn controller_pole_radius(&self) -> f64 {
        let n = self.r.len() - 1;
        if n == 0 {
            return 0.0;
        }
        let lead = self.r[0] + self.tuning.lambda;
        // The companion matrix of the monic polynomial: its eigenvalues are the roots.
        let mut c = DMatrix::<f64>::zeros(n, n);
        for j in 0..n {
            c[(0, j)] = -self.r[j + 1] / lead;
        }
        for i in 1..n {
            c[(i, i - 1)] = 1.0;
        }
        c.complex_eigenvalues()
            .iter()
            .map(|z| z.norm())
            .fold(0.0, f64::max)
    }
}

/// Designs GMVSS for `model` with `tuning`.
pub fn design(model: &Model, tuning: Tuning) -> Result<Design, DesignError> {
    model.check()?;
    check_tuning(&tuning)?;
    let na = model.order() + 1;
    let Augmented { aa, ba, gamma_a } = augment(model);

    // Eq. 25: Q_KF = Γa diag(σ²v, σ²w…) Γaᵀ, R_KF = σ²v.
    let m = model.gamma.ncols();
    let mut noise = DVector::zeros(1 + m);
    noise[0] = model.sigma2_v;
    for j in 0..m {
        noise[1 + j] = model.sigma2_w[j];
    }
    let q = &gamma_a * DMatrix::from_diagonal(&noise) * gamma_a.transpose();
    let r_kf = model.sigma2_v;
    let (s, iterations) = steady_riccati(&aa, &q, r_kf, &tuning)?;

    // Eq. 12: L = Aa S∞ Caᵀ (Ca S∞ Caᵀ + R)⁻¹.
    let innovation = s[(0, 0)] + r_kf;
    if innovation.abs() < f64::MIN_POSITIVE {
        return Err(DesignError::Singular("C S Cᵀ + R_KF"));
    }
    let l = &aa * s.column(0) / innovation;

    // Powers Aa^j for j = 0..=Ny.
    let mut powers = Vec::with_capacity(tuning.ny + 1);
    powers.push(DMatrix::<f64>::identity(na, na));
    for j in 1..=tuning.ny {
        let next = &powers[j - 1] * &aa;
        powers.push(next);
    }
    // Eq. 9: F = Aa^(Ny−1) L.
    let f = &powers[tuning.ny - 1] * &l;
    // Eq. 27: r_j = Ca Aa^j Ba.
    let r: Vec<f64> = (0..tuning.ny)
        .map(|j| (powers[j].row(0) * &ba)[(0, 0)])
        .collect();
    let cf = f[0];
    let kx: Vec<f64> = (0..na)
        .map(|j| powers[tuning.ny][(0, j)] - if j == 0 { cf } else { 0.0 })
        .collect();
    if (r[0] + tuning.lambda).abs() < f64::MIN_POSITIVE {
        return Err(DesignError::Singular("r0 + lambda"));
    }
    let mut a_lc = Vec::with_capacity(na * na);
    for i in 0..na {
        for j in 0..na {
            a_lc.push(aa[(i, j)] - if j == 0 { l[i] } else { 0.0 });
        }
    }
    let all_finite = l
        .iter()
        .chain(f.iter())
        .chain(&r)
        .chain(&kx)
        .all(|v| v.is_finite());
    if !all_finite {
        return Err(DesignError::NonFinite("the design (L, F or R)"));
    }
    Ok(Design {
        tuning,
        aa,
        ba,
        l,
        f,
        r,
        kx,
        cf,
        riccati_iterations: iterations,
        a_lc,
    })
}

fn check_tuning(tuning: &Tuning) -> Result<(), DesignError> {
    if tuning.ny == 0 {
        return Err(DesignError::ZeroHorizon);
    }
    if tuning.ny > MAX_NY {
        return Err(DesignError::HorizonTooLong(tuning.ny));
    }
    if !tuning.lambda.is_finite() {
        return Err(DesignError::NonFinite("lambda"));
    }
    if tuning.lambda < 0.0 {
        return Err(DesignError::NegativeLambda(tuning.lambda));
    }
    Ok(())
}

/// The model with the integrator of eq. 15: Aa, Ba and Γa.
struct Augmented {
    aa: DMatrix<f64>,
    ba: DVector<f64>,
    gamma_a: DMatrix<f64>,
}

fn augment(model: &Model) -> Augmented {
    let n = model.order();
    let na = n + 1;
    let m = model.gamma.ncols();

    // Eq. 15: integrator augmentation.
    let ca_a = model.c.transpose() * &model.a; // 1×n
    let c_b = model.c.dot(&model.b);
    let c_gamma = model.c.transpose() * &model.gamma; // 1×m
    let mut aa = DMatrix::zeros(na, na);
    aa[(0, 0)] = 1.0;
    for j in 0..n {
        aa[(0, 1 + j)] = ca_a[(0, j)];
        for i in 0..n {
            aa[(1 + i, 1 + j)] = model.a[(i, j)];
        }
    }
    let mut ba = DVector::zeros(na);
    ba[0] = c_b;
    for i in 0..n {
        ba[1 + i] = model.b[i];
    }
    let mut gamma_a = DMatrix::zeros(na, 1 + m);
    gamma_a[(0, 0)] = 1.0;
    for j in 0..m {
        gamma_a[(0, 1 + j)] = c_gamma[(0, j)];
        for i in 0..n {
            gamma_a[(1 + i, 1 + j)] = model.gamma[(i, j)];
        }
    }
    Augmented { aa, ba, gamma_a }
}

/// Eq. 11: the Riccati difference equation iterated to its steady state S∞, and the
/// iterations it took.
fn steady_riccati(
    aa: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r_kf: f64,
    tuning: &Tuning,
) -> Result<(DMatrix<f64>, usize), DesignError> {
    let mut s = q.clone();
    let mut iterations = 0;
    let mut residual = f64::INFINITY;
    while iterations < tuning.riccati_max_iter {
        iterations += 1;
        let s_ct = s.column(0).into_owned(); // S Caᵀ, since Ca = e0ᵀ
        let innovation = s[(0, 0)] + r_kf; // Ca S Caᵀ + R
        if innovation.abs() < f64::MIN_POSITIVE {
            return Err(DesignError::Singular("C S Cᵀ + R_KF"));
        }
        let a_s_ct = aa * &s_ct;
        let next = aa * &s * aa.transpose() - &a_s_ct * a_s_ct.transpose() / innovation + q;
        if next.iter().any(|v| !v.is_finite()) {
            return Err(DesignError::NonFinite("the Riccati iterate S(k)"));
        }
        residual = (&next - &s).amax();
        s = next;
        if residual < tuning.riccati_tol {
            break;
        }
    }
    if residual >= tuning.riccati_tol {
        return Err(DesignError::NotConverged {
            iterations,
            residual,
        });
    }
    Ok((s, iterations))
}

/// The running GMVSS controller: filter state x̄(k), the Δu history and u(k−1).
#[derive(Debug, Clone)]
pub struct Gmvss {
    design: Design,
    /// x̄(k): one-step prediction of the augmented state (eq. 10).
    xbar: Vec<f64>,
    scratch: Vec<f64>,
    /// Ring of Δu(k−1), Δu(k−2), …; `head` is Δu(k−1).
    du_hist: Vec<f64>,
    /// Parallel ring: whether that step had no measurement (a pure prediction step).
    predicted: Vec<bool>,
    head: usize,
    u_prev: f64,
    correction: Vec<f64>,
}

impl Gmvss {
    /// Starts from rest: x̄ = [y0; 0 …], no past increments, u(−1) = `u_prev`.
    pub fn new(design: Design, y0: f64, u_prev: f64) -> Gmvss {
        let na = design.ba.len();
        let mut xbar = vec![0.0; na];
        xbar[0] = y0;
        Gmvss {
            design,
            xbar,
            scratch: vec![0.0; na],
            du_hist: vec![0.0; MAX_NY],
            predicted: vec![false; MAX_NY],
            head: 0,
            u_prev: saturate(u_prev),
            correction: vec![0.0; na],
        }
    }

    pub fn design(&self) -> &Design {
        &self.design
    }

    /// x̄(k), the filter's current one-step prediction.
    pub fn state(&self) -> &[f64] {
        &self.xbar
    }

    /// u(k−1), the last applied thrust.
    pub fn last_u(&self) -> f64 {
        self.u_prev
    }

    /// The increment the filter took in `lag` samples ago (lag 1 = Δu(k−1)); 0 beyond the history.
    pub fn increment(&self, lag: usize) -> f64 {
        if lag == 0 || lag > self.du_hist.len() {
            return 0.0;
        }
        self.hist(lag)
    }

    fn hist(&self, lag: usize) -> f64 {
        // lag 1 = Δu(k−1)
        let len = self.du_hist.len();
        self.du_hist[(self.head + lag - 1) % len]
    }

    fn push_hist(&mut self, du: f64, predicted: bool) {
        let len = self.du_hist.len();
        self.head = (self.head + len - 1) % len;
        self.du_hist[self.head] = du;
        self.predicted[self.head] = predicted;
    }

    /// The increment the control law (eq. 14) asks for at y(k), before saturation.
    pub fn propose(&self, y: f64, y_r: f64) -> f64 {
        let d = &self.design;
        let mut past = 0.0;
        for j in 1..d.tuning.ny {
            past += d.r[j] * self.hist(j);
        }
        let kx_xbar: f64 = d.kx.iter().zip(&self.xbar).map(|(a, b)| a * b).sum();
        (y_r - kx_xbar - d.cf * y - past) / (d.r[0] + d.tuning.lambda)
    }

    /// Takes in y(k) and the increment Δu(k) that was actually applied (by this controller after
    /// saturation, or by whichever controller was active): the filter update (eq. 10) with the
    /// controller's own one-step model delay, the Δu history, and u(k) = u(k−1) + Δu(k) (eq. 17).
    /// Called every sample whether this controller is active or not, so it is always warm.
    pub fn commit(&mut self, y: f64, du_applied: f64) {
        // x̄(k+1) = (Aa − L Ca) x̄(k) + Ba Δu(k) + L y(k)
        let na = self.xbar.len();
        for i in 0..na {
            let row = &self.design.a_lc[i * na..(i + 1) * na];
            let ax: f64 = row.iter().zip(&self.xbar).map(|(a, b)| a * b).sum();
            self.scratch[i] = ax + self.design.ba[i] * du_applied + self.design.l[i] * y;
        }
        std::mem::swap(&mut self.xbar, &mut self.scratch);
        self.push_hist(du_applied, false);
        self.u_prev = saturate(self.u_prev + du_applied);
    }

    /// A sample whose measurement never arrived: a pure prediction step of the filter,
    /// x̄(k+1) = Aa x̄(k) (no innovation), with Δu(k) = 0 since no command was issued for it.
    pub fn predict_missing(&mut self) {
        let na = self.xbar.len();
        for i in 0..na {
            let mut v = 0.0;
            for j in 0..na {
                v += self.design.aa[(i, j)] * self.xbar[j];
            }
            self.scratch[i] = v;
        }
        std::mem::swap(&mut self.xbar, &mut self.scratch);
        self.push_hist(0.0, true);
    }

    /// The increment applied `lag` samples ago (lag ≥ 1) was `delta` more than the filter took in
    /// (e.g. the command was lost and the plant held the previous thrust). Corrects the Δu history
    /// and x̄ exactly: the filter is linear, so the error is Ba·delta carried through each step
    /// since, by (Aa − L Ca) for a filtered step or Aa for a prediction step. u(k−1), the last
    /// *commanded* thrust, is not touched: commands are absolute.
    pub fn correct(&mut self, lag: usize, delta: f64) {
        let len = self.du_hist.len();
        if lag == 0 || lag > len || delta == 0.0 || !delta.is_finite() {
            return;
        }
        let na = self.xbar.len();
        let idx = (self.head + lag - 1) % len;
        self.du_hist[idx] += delta;
        for i in 0..na {
            self.correction[i] = self.design.ba[i] * delta;
        }
        // Steps lag−1 … 1 ago, oldest first.
        for step in (1..lag).rev() {
            let was_predicted = self.predicted[(self.head + step - 1) % len];
            for i in 0..na {
                let mut v = 0.0;
                for j in 0..na {
                    let a = if was_predicted {
                        self.design.aa[(i, j)]
                    } else {
                        self.design.a_lc[i * na + j]
                    };
                    v += a * self.correction[j];
                }
                self.scratch[i] = v;
            }
            self.correction.copy_from_slice(&self.scratch);
        }
        for i in 0..na {
            self.xbar[i] += self.correction[i];
        }
    }

    /// Control law and filter update in one: u(k) = sat(u(k−1) + Δu(k)), then [`Gmvss::commit`].
    pub fn step_law(&mut self, y: f64, y_r: f64) -> ControlOutput {
        let du_raw = self.propose(y, y_r);
        let u = saturate(self.u_prev + du_raw);
        let du = u - self.u_prev;
        self.commit(y, du);
        ControlOutput { u, du }
    }

    /// Restarts the filter at altitude `y` (rest: no velocity), no past increments, and u(k−1) = `u`:
    /// where a restarted controller picks up a flight in progress.
    pub fn reset(&mut self, y: f64, u: f64) {
        self.xbar.iter_mut().for_each(|v| *v = 0.0);
        self.xbar[0] = y;
        self.du_hist.iter_mut().for_each(|v| *v = 0.0);
        self.predicted.iter_mut().for_each(|v| *v = false);
        self.u_prev = saturate(u);
    }

    /// Replaces the design and keeps x̄ and the Δu history: L depends only on the model, so the
    /// filter state stays valid; the new Ny and λ act from the next sample.
    pub fn retune(&mut self, design: Design) -> Result<(), DesignError> {
        if design.ba.len() != self.xbar.len() {
            return Err(DesignError::BadDimensions(format!(
                "the new design has {} augmented states, the running filter {}",
                design.ba.len(),
                self.xbar.len()
            )));
        }
        self.design = design;
        Ok(())
    }
}

impl Controller for Gmvss {
    fn kind(&self) -> Kind {
        Kind::Gmvss
    }

    fn step(&mut self, _k: u64, y: f64, y_r: f64) -> ControlOutput {
        self.step_law(y, y_r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_design() -> Design {
        design(&Model::paper(), Tuning::default()).unwrap()
    }

    /// The law's own poles against numpy's `roots` of (r0 + λ, r1, …) from `althold design
    /// --json` (computed apart, 2026-12-16): the controller is unstable below λ ≈ 5 at Ny = 25
    /// and below λ = 20 at Ny = 40, where the sweep's closed-loop check fails.
    #[test]
    fn controller_poles_match_an_independent_root_finder() {
        for (ny, lambda, numpy) in [
            (10, 0.5, 1.0930),
            (10, 5.0, 0.8418),
            (25, 2.0, 1.0573),
            (25, 5.0, 1.0188),
            (25, 20.0, 0.9559),
            (40, 5.0, 1.0366),
            (40, 20.0, 0.9994),
        ] {
            let tuning = Tuning {
                ny,
                lambda,
                ..Tuning::default()
            };
            let d = design(&Model::paper(), tuning).unwrap();
            let radius = d.controller_pole_radius();
            assert!(
                (radius - numpy).abs() < 1e-3,
                "Ny {ny} lambda {lambda}: {radius} against {numpy}"
            );
        }
    }

    #[test]
    fn kalman_and_predictor_gains_match_the_paper() {
        let d = paper_design();
        // DESIGN.md: L ≈ [0.6230, 0.0031, 0], F ≈ [0.6963, 0.0030, 0] (paper eq. 26 prints values
        // computed from a rounded L: 0.6229/0.0030 and 0.6946/0.0030).
        let l_expected = [0.6230, 0.0031, 0.0];
        let f_expected = [0.6963, 0.0030, 0.0];
        for i in 0..3 {
            assert!(
                (d.l[i] - l_expected[i]).abs() < 1e-3,
                "L = {:?}",
                d.l.as_slice()
            );
            assert!(
                (d.f[i] - f_expected[i]).abs() < 3e-3,
                "F = {:?}",
                d.f.as_slice()
            );
        }
        assert!((d.l[0] - 0.6229).abs() < 2e-3 && (d.f[0] - 0.6946).abs() < 3e-3);
    }

    #[test]
    fn r_polynomial_has_ny_coefficients() {
        let d = paper_design();
        assert_eq!(d.r.len(), 25);
        assert!((d.r[0] - 0.0370).abs() < 1e-12, "r0 = C B");
        assert!((d.r[24] - 1.114).abs() < 2e-3, "r24 = {}", d.r[24]);
        assert!(
            d.r.windows(2).all(|w| w[1] > w[0]),
            "step response of a stable climb"
        );
    }

    #[test]
    fn design_errors_are_errors() {
        let m = Model::paper();
        let t = Tuning::default();
        assert_eq!(
            design(&m, Tuning { ny: 0, ..t }),
            Err(DesignError::ZeroHorizon)
        );
        assert_eq!(
            design(&m, Tuning { lambda: -1.0, ..t }),
            Err(DesignError::NegativeLambda(-1.0))
        );
        assert!(matches!(
            design(
                &m,
                Tuning {
                    lambda: f64::NAN,
                    ..t
                }
            ),
            Err(DesignError::NonFinite(_))
        ));
        assert!(matches!(
            design(
                &m,
                Tuning {
                    riccati_max_iter: 3,
                    ..t
                }
            ),
            Err(DesignError::NotConverged { iterations: 3, .. })
        ));
        let mut bad = m.clone();
        bad.a[(0, 1)] = f64::NAN;
        assert!(matches!(design(&bad, t), Err(DesignError::NonFinite("A"))));
        assert!(matches!(
            Model::from_rows(&[vec![1.0, 0.0]], &[1.0], &[1.0], &[vec![1.0]], &[1.0], 1.0),
            Err(DesignError::BadDimensions(_))
        ));
        let unstable =
            Model::from_rows(&[vec![2.0]], &[1.0], &[0.0], &[vec![1.0]], &[1.0], 1.0).unwrap();
        assert!(
            design(&unstable, t).is_err(),
            "an undetectable unstable model has no S∞"
        );
    }

    #[test]
    fn control_law_matches_eq_14_by_hand() {
        let d = paper_design();
        let mut c = Gmvss::new(d.clone(), 0.0, 0.0);
        // First step from rest: x̄ = 0, no history, so Δu = (y_r − Ca F y) / (r0 + λ).
        let out = c.step_law(0.2, 1.0);
        let expected = (1.0 - d.cf * 0.2) / (d.r[0] + 5.0);
        assert!((out.du - expected).abs() < 1e-15 && (out.u - expected).abs() < 1e-15);
        // Filter: x̄(1) = (Aa − L Ca)·0 + Ba Δu + L y.
        for i in 0..3 {
            let x = d.ba[i] * out.du + d.l[i] * 0.2;
            assert!((c.state()[i] - x).abs() < 1e-15);
        }
        // Second step uses r1 Δu(0) and Kx x̄(1).
        let out2 = c.step_law(0.25, 1.0);
        let kx_x: f64 = (0..3)
            .map(|i| d.kx[i] * c_state_before(&d, out.du, 0.2)[i])
            .sum();
        let expected2 = (1.0 - kx_x - d.cf * 0.25 - d.r[1] * out.du) / (d.r[0] + 5.0);
        assert!((out2.du - expected2).abs() < 1e-15);
    }

    fn c_state_before(d: &Design, du: f64, y: f64) -> Vec<f64> {
        (0..3).map(|i| d.ba[i] * du + d.l[i] * y).collect()
    }

    #[test]
    fn retune_keeps_the_filter_and_history() {
        let m = Model::paper();
        let mut a = Gmvss::new(design(&m, Tuning::default()).unwrap(), 0.0, 0.0);
        for k in 0..50 {
            a.step_law(0.01 * k as f64, 1.0);
        }
        let x = a.state().to_vec();
        let t = Tuning {
            ny: 40,
            lambda: 2.0,
            ..Tuning::default()
        };
        a.retune(design(&m, t).unwrap()).unwrap();
        assert_eq!(a.state(), &x[..]);
        assert_eq!(a.design().tuning.ny, 40);
        assert!(matches!(
            design(
                &m,
                Tuning {
                    ny: MAX_NY + 1,
                    ..t
                }
            ),
            Err(DesignError::HorizonTooLong(_))
        ));
    }

    #[test]
    fn correction_equals_having_known_the_applied_increment() {
        // Filter A is told a wrong increment 4 steps ago and corrected; filter B knew it all along.
        let d = design(&Model::paper(), Tuning::default()).unwrap();
        let mut a = Gmvss::new(d.clone(), 0.0, 0.0);
        let mut b = Gmvss::new(d, 0.0, 0.0);
        let ys = [0.1, 0.12, 0.15, 0.2, 0.22, 0.21, 0.25];
        let dus = [0.01, 0.02, -0.01, 0.03, 0.0, 0.01, 0.02];
        for (i, (y, du)) in ys.iter().zip(dus).enumerate() {
            if i == 4 {
                a.predict_missing();
                b.predict_missing();
                continue;
            }
            let told = if i == 2 { du + 0.05 } else { du };
            a.commit(*y, told);
            b.commit(*y, du);
        }
        // Index 2 is 5 steps back (indices 3, 4, 5, 6 came after it).
        a.correct(5, -0.05);
        for i in 0..3 {
            assert!(
                (a.state()[i] - b.state()[i]).abs() < 1e-15,
                "{:?} vs {:?}",
                a.state(),
                b.state()
            );
        }
        assert!((a.hist(5) - b.hist(5)).abs() < 1e-15);
        assert!(
            a.predicted[(a.head + 2) % MAX_NY],
            "index 4 was a prediction step"
        );
    }

    #[test]
    fn saturation_feeds_the_applied_increment_back() {
        let d = paper_design();
        let mut c = Gmvss::new(d, 0.0, 0.95);
        let out = c.step_law(0.0, 3.0); // wants a big positive Δu
        assert_eq!(out.u, 1.0);
        assert!(
            (out.du - 0.05).abs() < 1e-12,
            "applied Δu is what saturation let through"
        );
        assert_eq!(c.hist(1), out.du);
    }
}
