//! A scripted thrust step u = u0 for k < step_at, u1 from then on: open loop, for identification
//! experiments and for measuring the loop delay.

use crate::{ControlOutput, Controller, Kind, saturate};

#[derive(Debug, Clone)]
pub struct OpenLoop {
    pub u0: f64,
    pub u1: f64,
    pub step_at: u64,
    u_prev: f64,
}

impl OpenLoop {
    pub fn new(u0: f64, u1: f64, step_at: u64) -> OpenLoop {
        OpenLoop {
            u0: saturate(u0),
            u1: saturate(u1),
            step_at,
            u_prev: saturate(u0),
        }
    }
}

impl Controller for OpenLoop {
    fn kind(&self) -> Kind {
        Kind::OpenLoop
    }

    fn step(&mut self, k: u64, _y: f64, _y_r: f64) -> ControlOutput {
        let u = if k >= self.step_at { self.u1 } else { self.u0 };
        let du = u - self.u_prev;
        self.u_prev = u;
        ControlOutput { u, du }
    }
}
