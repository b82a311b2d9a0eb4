//! Bumpless transfer for a controller that is not incremental (P, an external controller): on
//! activation a bias b starts at exactly the gap between the last applied thrust and the new
//! controller's first raw output, so that first command equals the last applied thrust, and
//! decays as b·exp(−n/τ) over the n samples since the switch. τ = 0 disables it (a hard switch).

use crate::saturate;

/// The decaying transfer bias of one controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transfer {
    /// Decay time constant, in samples (0: no bias).
    tau_samples: f64,
    bias0: f64,
    since: u64,
    pending: bool,
}

impl Transfer {
    /// A transfer decaying over `tau_samples` samples (not finite or negative: 0).
    pub fn new(tau_samples: f64) -> Transfer {
        Transfer {
            tau_samples: if tau_samples.is_finite() {
                tau_samples.max(0.0)
            } else {
                0.0
            },
            bias0: 0.0,
            since: 0,
            pending: false,
        }
    }

    /// The controller takes over at the next sample: the bias will start at the gap.
    pub fn arm(&mut self) {
        self.pending = self.tau_samples > 0.0;
        self.bias0 = 0.0;
    }

    /// The current bias (0 once decayed or when disabled).
    pub fn bias(&self) -> f64 {
        if self.tau_samples > 0.0 {
            self.bias0 * (-(self.since as f64) / self.tau_samples).exp()
        } else {
            0.0
        }
    }

    /// u(k) = sat(raw + b(k)), where `u_prev` is the last applied thrust (used on the first
    /// sample after [`Self::arm`]).
    pub fn apply(&mut self, raw: f64, u_prev: f64) -> f64 {
        if self.pending {
            self.pending = false;
            self.bias0 = u_prev - raw;
            self.since = 0;
        }
        let u = saturate(raw + self.bias());
        self.since = self.since.saturating_add(1);
        u
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_at_the_gap_and_decays() {
        let mut t = Transfer::new(10.0);
        t.arm();
        assert!((t.apply(0.1, 0.3) - 0.3).abs() < 1e-15);
        assert!((t.apply(0.1, 0.3) - (0.1 + 0.2 * (-0.1f64).exp())).abs() < 1e-15);
        let mut hard = Transfer::new(0.0);
        hard.arm();
        assert_eq!(hard.apply(0.1, 0.3), 0.1);
        assert_eq!(Transfer::new(f64::NAN).apply(2.0, 0.0), 1.0, "saturated");
    }
}
