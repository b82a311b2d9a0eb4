//! Pure controllers for althold: no I/O, no clocks, no allocation per step.
//!
//! - [`gmvss`]: Generalized Minimum Variance control in the State Space (paper sec. 2, 4.2):
//!   design from the model ([`gmvss::design`]) and the incremental control law ([`gmvss::Gmvss`]).
//! - [`p`]: the AR Drone Simulink Development-Kit baseline, u = sat(kp (y_r − y)).
//! - [`openloop`]: a scripted thrust step, for identification and delay measurements.
//!
//! - [`bank`]: all of them observing every sample, so any can take over bumplessly.
//!
//! Every controller implements [`Controller`]; the controller process hosts a [`bank::Bank`].

pub mod bank;
pub mod gmvss;
pub mod model;
pub mod openloop;
pub mod p;

pub use model::{DesignError, Model};

/// Thrust limits of the AR.Drone `gaz` command.
pub const U_MIN: f64 = -1.0;
pub const U_MAX: f64 = 1.0;

/// Saturates a thrust command to [−1, 1]; NaN maps to 0 (hover) rather than propagating.
pub fn saturate(u: f64) -> f64 {
    if u.is_nan() {
        0.0
    } else {
        u.clamp(U_MIN, U_MAX)
    }
}

/// One control decision for sample k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// u(k) after saturation.
    pub u: f64,
    /// Δu(k) = u(k) − u(k−1) after saturation.
    pub du: f64,
}

/// The controllers a host can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    P,
    Gmvss,
    OpenLoop,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::P => "p",
            Kind::Gmvss => "gmvss",
            Kind::OpenLoop => "openloop",
        }
    }

    pub fn parse(s: &str) -> Option<Kind> {
        match s {
            "p" => Some(Kind::P),
            "gmvss" => Some(Kind::Gmvss),
            "openloop" => Some(Kind::OpenLoop),
            _ => None,
        }
    }
}

/// A discrete-time altitude controller, stepped once per measurement.
pub trait Controller: Send {
    fn kind(&self) -> Kind;
    /// Computes u(k) from measurement y(k) (sample index `k`) and reference y_r(k).
    fn step(&mut self, k: u64, y: f64, y_r: f64) -> ControlOutput;
}
