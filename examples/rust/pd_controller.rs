//! A PD controller on altitude, in the loop of an althold graph as external controller `pd`.
//!
//! Build it, then hand the launcher the binary (a node runs without a shell, and `cargo run`
//! as a node would build while the graph waits for it to be ready):
//!
//! ```sh
//! cargo build --release -p althold && cargo build --release --example pd_controller
//! target/release/althold up --name demo --node pd=target/release/examples/pd_controller
//! target/release/althold switch ext:pd --name demo   # in another terminal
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
