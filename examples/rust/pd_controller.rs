//! A PD controller on altitude, in the loop of an althold graph as external controller `pd`.
//!
//! ```sh
//! cargo run --release -p althold -- up --name demo \
//!     --node pd="cargo run -q --release -p althold-node --example pd_controller"
//! cargo run --release -p althold -- switch ext:pd --name demo   # in another terminal
//! ```

use althold_node::{Controller, Measurement};

/// u(k) = u_hover + kp e(k) + kd (e(k) − e(k−1)) / Ts, with e = y_r − y.
struct Pd {
    kp: f64,
    kd: f64,
    ts_s: f64,
    u_hover: f64,
    last_error: Option<f64>,
}

impl Controller for Pd {
    fn step(&mut self, y: &Measurement, y_r: f64) -> f64 {
        let error = y_r - y.y_m;
        // No derivative kick on the first sample.
        let rate = self.last_error.map_or(0.0, |e| (error - e) / self.ts_s);
        self.last_error = Some(error);
        (self.u_hover + self.kp * error + self.kd * rate).clamp(-1.0, 1.0)
    }
}

fn main() -> anyhow::Result<()> {
    let pd = Pd {
        kp: 0.8,
        kd: 0.02,
        ts_s: 0.065,
        u_hover: 0.0,
        last_error: None,
    };
    althold_node::run_controller("pd", pd)
}
