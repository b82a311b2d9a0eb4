//! `althold graph`: the wire spec of a graph ([`althold_wire::graph::wire_spec`]), for a
//! process in another language that joins it.

use crate::cli::GraphArgs;
use althold_wire::graph::{self, Pattern};
use anyhow::Result;

pub fn run(a: GraphArgs) -> Result<i32> {
    let (name, id) = (&a.target.name, a.target.drone_id);
    if a.loop_only && !(a.mermaid || a.dot) {
        anyhow::bail!("--loop draws a picture: give it with --mermaid or --dot");
    }
    if a.mermaid || a.dot {
        print!(
            "{}",
            graph::picture(
                if a.mermaid {
                    graph::Picture::Mermaid
                } else {
                    graph::Picture::Dot
                },
                a.loop_only
            )
        );
        return Ok(0);
    }
    if a.json {
        let config = match &a.config {
            Some(path) => althold_config::config::GraphConfig::from_file(path)?,
            None => althold_config::config::GraphConfig::default(),
        };
        println!(
            "{}",
            serde_json::to_string_pretty(&{
                let mut spec = althold_wire::wire_spec::of(name, id)?;
                spec["node_protocol"] = config.node_protocol();
                spec
            })?
        );
        return Ok(0);
    }
    althold_wire::iceoryx::validate_graph_name(name)?;
    println!(
        "graph {name:?}, drone {id}: iceoryx2 0.10 prefix {:?} (the full spec: --json)",
        althold_wire::iceoryx::prefix(name)
    );
    println!(
        "  a node of its own follows docs/node-protocol.md (version {}); check one with \
         `althold node check -- COMMAND`",
        graph::NODE_PROTOCOL_VERSION
    );
    let roles =
        |r: &[althold_wire::graph::Role]| r.iter().map(|r| r.name()).collect::<Vec<_>>().join(",");
    for s in graph::SERVICES {
        let types = match s.pattern {
            Pattern::PublishSubscribe { payload } => {
                format!("{} ({} B)", payload.type_name, payload.size)
            }
            Pattern::RequestResponse { request, response } => {
                format!("{} -> {}", request.type_name, response.type_name)
            }
        };
        println!(
            "  {:<22} {:<44} {} -> {}",
            s.name(id),
            types,
            roles(s.publishers),
            roles(s.subscribers)
        );
    }
    Ok(0)
}
