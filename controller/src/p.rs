//! The baseline P controller of the AR Drone Simulink Development-Kit (paper sec. 4.2), with an
//! optional bumpless-transfer bias.
//!
//! Bumpless transfer to P: P is not incremental, so taking over from another controller would jump
//! from the last applied thrust to kp (y_r − y). On activation P adds a bias b that starts at exactly
//! that gap, so its first command equals the last applied thrust, and decays as b·exp(−n/τ) over
//! the n samples since the switch (τ = `bumpless_tau_s` / Ts). τ = 0 disables the bias (a hard
//! switch). The bias is [`crate::transfer::Transfer`], shared with external controllers.

use crate::transfer::Transfer;
use crate::{ControlOutput, Controller, Kind, saturate};

#[derive(Debug, Clone)]
pub struct P {
    pub kp: f64,
    u_prev: f64,
    transfer: Transfer,
}

impl P {
    pub fn new(kp: f64, u_prev: f64) -> P {
        P {
            kp,
            u_prev: saturate(u_prev),
            transfer: Transfer::new(0.0),
        }
    }

    /// With a transfer bias decaying over `tau_samples` samples after each activation.
    pub fn with_bumpless(mut self, tau_samples: f64) -> P {
        self.transfer = Transfer::new(tau_samples);
        self
    }

    /// P takes over at the next sample: its bias will start at the gap to the last applied thrust.
    pub fn activate(&mut self) {
        self.transfer.arm();
    }

    /// The current transfer bias (0 once decayed or when disabled).
    pub fn bias(&self) -> f64 {
        self.transfer.bias()
    }

    /// u(k) = sat(kp (y_r − y) + b(k)).
    pub fn law(&mut self, y: f64, y_r: f64) -> f64 {
        self.transfer.apply(self.kp * (y_r - y), self.u_prev)
    }

    /// The thrust applied this sample, whoever computed it.
    pub fn observe(&mut self, u_applied: f64) {
        self.u_prev = u_applied;
    }
}

impl Controller for P {
    fn kind(&self) -> Kind {
        Kind::P
    }

    fn step(&mut self, _k: u64, y: f64, y_r: f64) -> ControlOutput {
        let u = self.law(y, y_r);
        let du = u - self.u_prev;
        self.u_prev = u;
        ControlOutput { u, du }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proportional_and_saturated() {
        let mut p = P::new(1.0, 0.0);
        let o = p.step(0, 0.8, 1.0);
        assert!((o.u - 0.2).abs() < 1e-15 && (o.du - 0.2).abs() < 1e-15);
        let o = p.step(1, -5.0, 1.0);
        assert_eq!(o.u, 1.0);
        assert!((o.du - 0.8).abs() < 1e-15);
        let o = p.step(2, 10.0, 1.0);
        assert_eq!(o.u, -1.0);
        assert_eq!(
            p.step(3, f64::NAN, 1.0).u,
            0.0,
            "NaN never reaches the thrust"
        );
    }

    #[test]
    fn transfer_bias_starts_at_the_gap_and_decays() {
        let mut p = P::new(1.0, 0.0).with_bumpless(10.0);
        p.observe(0.3); // the outgoing controller applied 0.3
        p.activate();
        let u0 = p.law(0.9, 1.0); // raw 0.1, bias 0.2
        assert!(
            (u0 - 0.3).abs() < 1e-15,
            "first command continues from the last thrust"
        );
        let u1 = p.law(0.9, 1.0);
        assert!((u1 - (0.1 + 0.2 * (-0.1f64).exp())).abs() < 1e-15);
        for _ in 0..200 {
            p.law(0.9, 1.0);
        }
        assert!(p.bias().abs() < 1e-9, "the bias decays to nothing");
        let mut hard = P::new(1.0, 0.0);
        hard.observe(0.3);
        hard.activate();
        assert!((hard.law(0.9, 1.0) - 0.1).abs() < 1e-15, "tau = 0: plain P");
    }
}
