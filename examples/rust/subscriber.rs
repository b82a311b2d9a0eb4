//! Prints every altitude sample of drone 0 of a graph: one subscriber of a graph service.
//!
//! ```sh
//! cargo run --release -p althold -- up --name demo          # a graph to listen to
//! cargo run -p althold-runtime --example subscriber -- demo
//! ```

use althold_runtime::{node, ports};
use althold_wire::graph::{self, Role};
use iceoryx2::prelude::*;

fn main() -> anyhow::Result<()> {
    let name = std::env::args().nth(1).unwrap_or_else(|| "demo".into());
    // The graph's own iceoryx2 prefix: other graphs on the machine stay invisible.
    let node = node::create(&name, Role::Tool, 0)?;
    // Name, payload type and QoS all come from the graph table.
    let rx = ports::open(&node, graph::DRONE_MEASUREMENT, 0)?.subscriber()?;

    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _guard = waitset.attach_notification(rx.listener()?)?;
    println!(
        "listening to {} of graph {name:?}",
        graph::DRONE_MEASUREMENT.name(0)
    );
    waitset.wait_and_process(|_| {
        let drained = rx.drain(|stamp, m| {
            println!(
                "k = {:5}  y = {:+.3} m  u = {:+.3}  (published at {} ns)",
                m.seq, m.y_m, m.applied_u, stamp.sent_ns
            );
        });
        match drained {
            Ok(_) => CallbackProgression::Continue,
            Err(_) => CallbackProgression::Stop,
        }
    })?;
    Ok(())
}
