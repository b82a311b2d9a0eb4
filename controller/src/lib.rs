//! Pure controllers for althold: no I/O, no clocks, no allocation per step.
//!
//! - [`gmvss`]: Generalized Minimum Variance control in the State Space (paper sec. 2, 4.2):
//!   design from the model ([`gmvss::design`]) and the incremental control law ([`gmvss::Gmvss`]).
//! - [`p`]: the AR Drone Simulink Development-Kit baseline, u = sat(kp (y_r − y)).
//! - [`openloop`]: a scripted thrust step, for identification and delay measurements.
//! - [`excite`]: the excitation added to any of them for identification (`up --excite`).
//! - [`rls`]: recursive identification in flight (recursive instrumental variables), for the
//!   self-tuning GMVSS.
//!
//! - [`bank`]: all of them observing every sample, so any can take over bumplessly.
//! - [`transfer`]: the decaying bias that makes a non-incremental controller (P, an external one)
//!   take over without a thrust step.
//!
//! Every controller implements [`Controller`]; the controller process hosts a [`bank::Bank`].
//!
//! [`Kind`] and [`excite`] are `althold-controller-spec`'s, re-exported: the wire and the config
//! name a controller and parse an excitation through that crate, without this one's nalgebra.
//!
//! **Never**: I/O, clocks, allocation per step, or a dependency on iceoryx2 or any althold crate
//! but `althold-controller-spec`.

pub mod bank;
pub mod gmvss;
pub mod model;
pub mod openloop;
pub mod p;
pub mod rls;
pub mod transfer;

pub use althold_controller_spec::{Kind, excite};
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

/// A discrete-time altitude controller, stepped once per measurement.
pub trait Controller: Send {
    fn kind(&self) -> Kind;
    /// Computes u(k) from measurement y(k) (sample index `k`) and reference y_r(k).
    fn step(&mut self, k: u64, y: f64, y_r: f64) -> ControlOutput;
}
