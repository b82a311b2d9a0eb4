//! A graph's own iceoryx2 config. Every graph has its own iceoryx2 file prefix derived from its
//! name, so two graphs (or two parallel tests) on one machine never see each other's services.

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;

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

/// Where iceoryx2 keeps the static files of graph `name`'s services (`<prefix>….service`), from
/// its config, not from a copy of iceoryx2's default folder.
pub fn service_dir(name: &str) -> Result<std::path::PathBuf> {
    let dir = config(name)?.global.service_dir();
    Ok(String::from_utf8_lossy(dir.as_bytes()).into_owned().into())
}

/// The iceoryx2 config of graph `name`: defaults plus the graph's prefix. Built in code, so no
/// config file lookup (and no warning about a missing one) happens.
pub fn config(name: &str) -> Result<Config> {
    validate_graph_name(name)?;
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix(name).as_bytes())
        .with_context(|| format!("invalid iceoryx2 prefix for graph {name:?}"))?;
    // Room for the undelivered samples of publishers that went away, allocated per subscriber: a
    // data service has at most MAX_PUBLISHERS publishers (the default, 128, made a recorder of 100
    // drones hold 400 MB of it). The status readers get more (`althold_runtime::node::create_status_reader`).
    config
        .defaults
        .publish_subscribe
        .subscriber_expired_connection_buffer = 2 * crate::graph::MAX_PUBLISHERS;
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_graphs_service_files_are_in_iceoryx2s_service_folder() {
        let dir = service_dir("g1").unwrap();
        assert_eq!(dir, std::path::PathBuf::from("/tmp/iceoryx2/services"));
        assert!(service_dir("not a name").is_err());
    }
}
