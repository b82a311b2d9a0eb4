//! The baseline P controller of the AR Drone Simulink Development-Kit (paper sec. 4.2).

use crate::{ControlOutput, Controller, Kind, saturate};

#[derive(Debug, Clone)]
pub struct P {
    pub kp: f64,
    u_prev: f64,
}

impl P {
    pub fn new(kp: f64, u_prev: f64) -> P {
        P {
            kp,
            u_prev: saturate(u_prev),
        }
    }
}

impl Controller for P {
    fn kind(&self) -> Kind {
        Kind::P
    }

    /// u(k) = sat±1(kp (y_r(k) − y(k))).
    fn step(&mut self, _k: u64, y: f64, y_r: f64) -> ControlOutput {
        let u = saturate(self.kp * (y_r - y));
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
}
