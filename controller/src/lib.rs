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
//! **Never**: I/O, clocks, allocation per step, or a dependency on iceoryx2 or the contract crate
//! (the contract depends on this crate for [`Kind`], not the other way round).

pub mod bank;
pub mod excite;
pub mod gmvss;
pub mod model;
pub mod openloop;
pub mod p;
pub mod rls;
pub mod transfer;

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

/// The controllers a host can run: the one table of their wire ids (`Command::controller`,
/// `ControlEvent::controller`) and names (config, CLI, reports).
///
/// ```
/// use althold_controller::Kind;
/// assert_eq!(Kind::parse("gmvss"), Some(Kind::Gmvss));
/// assert_eq!(Kind::Gmvss as u32, 2);
/// assert_eq!(Kind::name_of(1), "p");
/// assert_eq!(Kind::name_of(99), "unknown");
/// ```
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// The Development-Kit baseline.
    P = 1,
    /// GMVSS (the paper's controller).
    Gmvss = 2,
    /// A scripted thrust step.
    OpenLoop = 3,
}

impl Kind {
    /// Every kind, in the order help texts list them.
    pub const ALL: [Kind; 3] = [Kind::Gmvss, Kind::P, Kind::OpenLoop];

    /// Their names, in [`Kind::ALL`] order.
    pub const NAMES: [&'static str; 3] = {
        let mut names = [""; 3];
        let mut i = 0;
        while i < Self::ALL.len() {
            names[i] = Self::ALL[i].name();
            i += 1;
        }
        names
    };

    /// Its name (`p`, `gmvss`, `openloop`).
    pub const fn name(self) -> &'static str {
        match self {
            Kind::P => "p",
            Kind::Gmvss => "gmvss",
            Kind::OpenLoop => "openloop",
        }
    }

    /// The kind called `s`.
    pub fn parse(s: &str) -> Option<Kind> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// The kind with wire id `id`.
    pub fn from_u32(id: u32) -> Option<Kind> {
        Self::ALL.into_iter().find(|k| *k as u32 == id)
    }

    /// The name of wire id `id`, `unknown` for none.
    pub fn name_of(id: u32) -> &'static str {
        Self::from_u32(id).map_or("unknown", Kind::name)
    }
}

/// A discrete-time altitude controller, stepped once per measurement.
pub trait Controller: Send {
    fn kind(&self) -> Kind;
    /// Computes u(k) from measurement y(k) (sample index `k`) and reference y_r(k).
    fn step(&mut self, k: u64, y: f64, y_r: f64) -> ControlOutput;
}
