//! The linear model a controller is designed from (paper eq. 1–2) and design errors.

use nalgebra::{DMatrix, DVector};

/// x(k) = A x(k−1) + B u(k−d) + Γ w(k−1), y(k) = C x(k) + v(k); w ~ N(0, diag σ²w), v ~ N(0, σ²v).
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    pub a: DMatrix<f64>,
    pub b: DVector<f64>,
    pub c: DVector<f64>,
    pub gamma: DMatrix<f64>,
    pub sigma2_w: DVector<f64>,
    pub sigma2_v: f64,
}

/// Longest horizon a design may have; the GMVSS controller keeps its Δu history this long so
/// that a retune to a longer horizon starts with a full history.
pub const MAX_NY: usize = 1000;

/// Why a design was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum DesignError {
    BadDimensions(String),
    NonFinite(&'static str),
    NegativeVariance,
    ZeroHorizon,
    HorizonTooLong(usize),
    NegativeLambda(f64),
    /// The Riccati iteration (eq. 11) did not settle within the cap.
    NotConverged {
        iterations: usize,
        residual: f64,
    },
    /// A division by (C S Cᵀ + R) or (r0 + λ) would be by zero.
    Singular(&'static str),
}

impl std::fmt::Display for DesignError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DesignError::BadDimensions(s) => write!(f, "bad model dimensions: {s}"),
            DesignError::NonFinite(what) => write!(f, "{what} has a NaN or infinite entry"),
            DesignError::NegativeVariance => write!(f, "noise variances must be >= 0"),
            DesignError::ZeroHorizon => write!(f, "Ny must be >= 1 (Ny = 0 has no horizon)"),
            DesignError::HorizonTooLong(n) => write!(
                f,
                "Ny = {n} is longer than the {} samples the controller keeps",
                MAX_NY
            ),
            DesignError::NegativeLambda(l) => write!(f, "lambda = {l} must be >= 0"),
            DesignError::NotConverged {
                iterations,
                residual,
            } => write!(
                f,
                "the Riccati iteration (eq. 11) did not converge in {iterations} iterations \
                 (last change {residual:.3e}); raise riccati_max_iter or riccati_tol, or check that \
                 the model is detectable"
            ),
            DesignError::Singular(what) => write!(f, "singular design: {what} is zero"),
        }
    }
}

impl std::error::Error for DesignError {}

impl Model {
    /// Builds a model from row-major data, checking every dimension and entry.
    pub fn from_rows(
        a: &[Vec<f64>],
        b: &[f64],
        c: &[f64],
        gamma: &[Vec<f64>],
        sigma2_w: &[f64],
        sigma2_v: f64,
    ) -> Result<Model, DesignError> {
        let n = a.len();
        if n == 0 {
            return Err(DesignError::BadDimensions("A is empty".into()));
        }
        if a.iter().any(|r| r.len() != n) {
            return Err(DesignError::BadDimensions(format!("A must be {n}x{n}")));
        }
        if b.len() != n || c.len() != n {
            return Err(DesignError::BadDimensions(format!(
                "B and C must have {n} entries, have {} and {}",
                b.len(),
                c.len()
            )));
        }
        let m = sigma2_w.len();
        if gamma.len() != n || gamma.iter().any(|r| r.len() != m) {
            return Err(DesignError::BadDimensions(format!(
                "Gamma must be {n}x{m} (states x noise inputs)"
            )));
        }
        let model = Model {
            a: DMatrix::from_fn(n, n, |i, j| a[i][j]),
            b: DVector::from_column_slice(b),
            c: DVector::from_column_slice(c),
            gamma: DMatrix::from_fn(n, m, |i, j| gamma[i][j]),
            sigma2_w: DVector::from_column_slice(sigma2_w),
            sigma2_v,
        };
        model.check()?;
        Ok(model)
    }

    pub fn check(&self) -> Result<(), DesignError> {
        let finite = |m: &[f64]| m.iter().all(|v| v.is_finite());
        if !finite(self.a.as_slice()) {
            return Err(DesignError::NonFinite("A"));
        }
        if !finite(self.b.as_slice()) {
            return Err(DesignError::NonFinite("B"));
        }
        if !finite(self.c.as_slice()) {
            return Err(DesignError::NonFinite("C"));
        }
        if !finite(self.gamma.as_slice()) {
            return Err(DesignError::NonFinite("Gamma"));
        }
        if !finite(self.sigma2_w.as_slice()) || !self.sigma2_v.is_finite() {
            return Err(DesignError::NonFinite("the noise variances"));
        }
        if self.sigma2_w.iter().any(|v| *v < 0.0) || self.sigma2_v < 0.0 {
            return Err(DesignError::NegativeVariance);
        }
        Ok(())
    }

    pub fn order(&self) -> usize {
        self.a.nrows()
    }

    /// The paper's identified AR.Drone 2.0 model (sec. 3.1).
    pub fn paper() -> Model {
        Model::from_rows(
            &[vec![0.9995, 0.0119], vec![-0.0080, 0.1823]],
            &[0.0370, 0.5699],
            &[1.0, 0.0],
            &[vec![0.0014, 0.0012], vec![0.0214, 0.0182]],
            &[0.0016, 0.0210],
            0.0016,
        )
        .unwrap_or_else(|e| unreachable!("the paper's model is valid: {e}"))
    }
}
