//! iceoryx2 nodes of a graph. Every graph has its own iceoryx2 file prefix derived from its name, so two
//! graphs (or two parallel tests) on one machine never see each other's services.

use anyhow::{Result, anyhow, bail};
use iceoryx2::prelude::*;

use crate::sample::Role;

/// Checks a graph name: it becomes part of file names in /dev/shm.
pub fn validate_graph_name(name: &str) -> Result<()> {
    if name.is_empty() || name.len() > 40 {
        bail!("graph name {name:?} must have 1 to 40 characters");
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        bail!("graph name {name:?} may only contain letters, digits, '_' and '-'");
    }
    Ok(())
}

/// The iceoryx2 file prefix of graph `name` (files are `/dev/shm/<prefix>…`, `/tmp/iceoryx2/…/<prefix>…`).
pub fn prefix(name: &str) -> String {
    format!("alth_{name}_")
}

/// The iceoryx2 config of graph `name`: defaults plus the graph's prefix. Built in code, so no
/// config file lookup (and no warning about a missing one) happens.
pub fn iceoryx_config(name: &str) -> Result<Config> {
    validate_graph_name(name)?;
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix(name).as_bytes())
        .map_err(|e| anyhow!("invalid iceoryx2 prefix for graph {name:?}: {e:?}"))?;
    // Room for the undelivered samples of publishers that went away, allocated per subscriber: a
    // data service has at most MAX_PUBLISHERS publishers (the default, 128, made a recorder of 100
    // drones hold 400 MB of it). The status readers get more ([`create_status_reader`]).
    config
        .defaults
        .publish_subscribe
        .subscriber_expired_connection_buffer = 2 * crate::ports::MAX_PUBLISHERS;
    Ok(config)
}

/// Creates the node a process reads the graph-wide status service on (launcher, recorder). A
/// subscriber keeps the undelivered samples of publishers that went away until it reads them;
/// on the status service, every process of the graph is a publisher and they all exit at the
/// end, so these subscribers need room for all of them. The room is allocated per subscriber
/// (iceoryx2 0.10), so only this node gets it, not every subscriber of the process.
pub fn create_status_reader(graph: &str, role: Role, drone_id: u32) -> Result<Node<ipc::Service>> {
    let mut config = iceoryx_config(graph)?;
    config
        .defaults
        .publish_subscribe
        .subscriber_expired_connection_buffer = crate::ports::STATUS_MAX_PUBLISHERS;
    build(
        &config,
        &format!("althold-{}-status-{drone_id}", role.name()),
        role,
    )
}

fn build(config: &Config, name: &str, role: Role) -> Result<Node<ipc::Service>> {
    set_iceoryx_log_level();
    let name: NodeName = name
        .try_into()
        .map_err(|e| anyhow!("invalid node name: {e:?}"))?;
    NodeBuilder::new()
        .name(&name)
        .config(config)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("cannot create iceoryx2 node for {}: {e:?}", role.name()))
}

/// iceoryx2 logs only warnings and errors unless `ALTHOLD_IOX_LOG` (or iceoryx2's own
/// `IOX2_LOG_LEVEL`) says otherwise.
pub fn set_iceoryx_log_level() {
    let level = match std::env::var("ALTHOLD_IOX_LOG").as_deref() {
        Ok("trace") => LogLevel::Trace,
        Ok("debug") => LogLevel::Debug,
        Ok("info") => LogLevel::Info,
        Ok("error") => LogLevel::Error,
        Ok("fatal") => LogLevel::Fatal,
        _ => LogLevel::Warn,
    };
    set_log_level_from_env_or(level);
}

/// Creates the node of `role` for drone `drone_id` in graph `graph`.
pub fn create(graph: &str, role: Role, drone_id: u32) -> Result<Node<ipc::Service>> {
    let config = iceoryx_config(graph)?;
    build(
        &config,
        &format!("althold-{}-{drone_id}", role.name()),
        role,
    )
}

/// Outcome of [`cleanup_dead_nodes`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Cleanup {
    pub alive: usize,
    pub removed: usize,
    pub failed: usize,
}

/// Removes the resources of every dead node (a process that was SIGKILLed) of graph `graph`.
pub fn cleanup_dead_nodes(graph: &str) -> Result<Cleanup> {
    let config = iceoryx_config(graph)?;
    let mut out = Cleanup::default();
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => out.alive += 1,
            NodeState::Dead(view) => dead.push(view),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => out.failed += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("cannot list iceoryx2 nodes of graph {graph:?}: {e:?}"))?;
    for view in dead {
        match view.try_remove_stale_resources() {
            Ok(()) => out.removed += 1,
            Err(_) => out.failed += 1,
        }
    }
    Ok(out)
}

/// Number of live nodes of graph `graph`.
pub fn alive_nodes(graph: &str) -> Result<usize> {
    Ok(cleanup_dead_nodes(graph)?.alive)
}

/// Removes what is left of graph `graph` in /dev/shm once none of its processes is alive: the
/// resources of dead nodes and iceoryx2's per-domain node counter (`…global_mgmt`), which
/// iceoryx2 keeps on purpose. Every graph is its own iceoryx2 domain (prefix), so when no node of
/// it is alive nobody else uses the counter. Returns false (and removes nothing more) while a
/// node of the graph is still alive.
pub fn remove_graph_resources(graph: &str) -> Result<bool> {
    let cleanup = cleanup_dead_nodes(graph)?;
    if cleanup.alive > 0 {
        return Ok(false);
    }
    let config = iceoryx_config(graph)?;
    // SAFETY: no process of this graph's iceoryx2 domain is alive (checked just above).
    unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) }
        .map_err(|e| anyhow!("cannot remove the node counter of graph {graph:?}: {e:?}"))?;
    Ok(true)
}
