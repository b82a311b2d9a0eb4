//! A drone side in a few lines: publishes a made-up altitude y(k) on `drone/0/measurement` at
//! the paper's Ts = 65 ms. One publisher of a graph service; run `subscriber` to see it.
//!
//! ```sh
//! cargo run -p althold-runtime --example subscriber -- demo   # in one terminal
//! cargo run -p althold-runtime --example publisher -- demo    # in another
//! ```

use althold_runtime::{clock, node, ports};
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{Measurement, NO_COMMAND};
use core::time::Duration;

fn main() -> anyhow::Result<()> {
    let name = std::env::args().nth(1).unwrap_or_else(|| "demo".into());
    let node = node::create(&name, Role::Plant, 0)?;
    // Real time: never block on a slow subscriber (lockstep graphs use Delivery::Lossless).
    let tx = ports::open(&node, graph::DRONE_MEASUREMENT, 0)?
        .publisher(Role::Plant, ports::Delivery::NeverBlock)?;

    let ts = Duration::from_millis(65);
    for k in 0..200u64 {
        let t = clock::monotonic_ns();
        let y = 1.0 - (-(k as f64) * 0.05).exp(); // a first-order climb to 1 m
        let m = Measurement {
            seq: k,
            time_ns: t,
            y_m: y,
            y_true_m: y,
            vz_m_s: 0.05 * (-(k as f64) * 0.05).exp() / 0.065, // its derivative
            applied_u: 0.0,
            applied_cmd_seq: NO_COMMAND,
            drone_id: 0,
            flags: 0,
        };
        tx.send(&m, t)?;
        // `node.wait` sleeps and returns an error on Ctrl-C (iceoryx2's signal handling).
        if node.wait(ts).is_err() {
            break;
        }
    }
    println!("published {} samples", tx.sent());
    Ok(())
}
