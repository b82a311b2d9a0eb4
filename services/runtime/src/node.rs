//! iceoryx2 nodes of a graph. Every graph has its own iceoryx2 file prefix derived from its name, so two
//! graphs (or two parallel tests) on one machine never see each other's services.

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use std::collections::BTreeSet;

use althold_wire::graph::Role;
use althold_wire::iceoryx::{config as iceoryx_config, prefix, validate_graph_name};

/// Creates the node a process reads the graph-wide status service on (launcher, recorder). A
/// subscriber keeps the undelivered samples of publishers that went away until it reads them;
/// on the status service, every process of the graph is a publisher and they all exit at the
/// end, so these subscribers need room for all of them. The room is allocated per subscriber
/// (iceoryx2 0.10), so only this node gets it, not every subscriber of the process.
pub fn create_status_reader(graph: &str, role: Role, drone_id: u32) -> Result<Node<ipc::Service>> {
    let mut config = iceoryx_config(graph)?;
    remove_abandoned_segments(graph);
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

/// Shared-memory files of graph `graph` that a process was killed while creating: still empty
/// (size 0) a second after they were made. iceoryx2 0.10 waits for such a segment to be sized
/// without a timeout when it opens it (`posix_shared_memory::open_impl`, the
/// `MappingSizeIsZero` case), and it opens every connection of a dead node to clean it up: in
/// every node creation (a restarted process, a new `up`) and every node drop (the launcher at the
/// end of a run). Found: a recorder killed while it created a connection left one, and the
/// launcher hung in its last node drop. Removed first, these are only ever garbage: a live
/// creator sizes its segment right after it makes it. Returns how many were removed.
pub fn remove_abandoned_segments(graph: &str) -> usize {
    let prefix = prefix(graph);
    let old = std::time::SystemTime::now() - std::time::Duration::from_secs(1);
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return 0;
    };
    let mut removed = 0;
    for e in dir.flatten() {
        let name = e.file_name();
        if !name.to_string_lossy().starts_with(&prefix) {
            continue;
        }
        let Ok(meta) = e.metadata() else { continue };
        let abandoned = meta.len() == 0 && meta.modified().is_ok_and(|t| t < old);
        if abandoned && std::fs::remove_file(e.path()).is_ok() {
            tracing::warn!(
                "removed {}: an empty shared-memory segment whose creator died making it",
                name.to_string_lossy()
            );
            removed += 1;
        }
    }
    removed
}

fn build(config: &Config, name: &str, role: Role) -> Result<Node<ipc::Service>> {
    set_iceoryx_log_level();
    let name: NodeName = name.try_into().context("invalid node name")?;
    NodeBuilder::new()
        .name(&name)
        .config(config)
        .create::<ipc::Service>()
        .with_context(|| format!("cannot create iceoryx2 node for {}", role.name()))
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
    remove_abandoned_segments(graph);
    build(
        &config,
        &format!("althold-{}-{drone_id}", role.name()),
        role,
    )
}

/// Outcome of [`cleanup_dead_nodes`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Cleanup {
    /// Live nodes found.
    pub alive: usize,
    /// Dead nodes whose resources were removed.
    pub removed: usize,
    /// Nodes that could not be read or removed.
    pub failed: usize,
}

/// Removes the resources of every dead node (a process that was SIGKILLed) of graph `graph`.
pub fn cleanup_dead_nodes(graph: &str) -> Result<Cleanup> {
    let config = iceoryx_config(graph)?;
    remove_abandoned_segments(graph);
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
    .with_context(|| format!("cannot list iceoryx2 nodes of graph {graph:?}"))?;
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
    remove_leftovers(graph)?;
    Ok(true)
}

/// Called by a process of graph `graph` after it dropped its iceoryx2 node: if no launcher
/// runs the graph (nobody holds its [`GraphLock`]) and no process of it is alive, removes what
/// iceoryx2 keeps of it (dead nodes' resources, its node counter `…global_mgmt`). A launcher
/// does this at the end of its run; this is for the processes that outlive it (its children
/// after a SIGKILL of it, `top` left open while the graph ended): the last one out cleans up.
/// Of several leaving at once, the one holding the lock waits up to 1 s (`LEAVE_WAIT`) for the others
/// to be gone, then removes what is left; the others wait for the lock and look again, so
/// that the last one out looks last, however slowly each leaves.
pub fn leave(graph: &str) {
    if validate_graph_name(graph).is_err() || !lock_path(graph).parent().is_some_and(|d| d.is_dir())
    {
        return;
    }
    // A launcher holds the lock while its graph runs (it cleans up itself): leave it to it. A
    // leaver holds it while it looks: wait for it. Given up at once (as it was), the last one
    // out could find the lock taken by a leaver whose wait ended before it dropped its node,
    // and the graph's files stayed (seen in CI under load, at 54a56cd).
    let asked = std::time::Instant::now();
    let lock = loop {
        match GraphLock::acquire_as(graph, LEAVING) {
            Ok(lock) => break lock,
            Err(_) if !held_by_a_leaver(graph) => return,
            Err(_) if asked.elapsed() < LEAVE_WAIT * 10 => {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            Err(e) => {
                // Said, not kept quiet: what the graph leaves in /dev/shm is then nobody's.
                tracing::warn!(
                    "graph {graph:?}: gave up waiting {:.1} s for the process cleaning up after \
                     it ({e:#}); what it leaves in /dev/shm stays until the next `up --name \
                     {graph}`",
                    asked.elapsed().as_secs_f64()
                );
                return;
            }
        }
    };
    remove_abandoned_segments(graph);
    // The others leaving at the same moment (the children of a killed launcher) cannot take the
    // lock while this one holds it, so this one waits for them a little: given up at once, a
    // leaver that saw another still alive and one that found the lock taken both left the
    // graph's node counter behind (seen in CI). Only a graph without its launcher waits.
    let until = std::time::Instant::now() + LEAVE_WAIT;
    loop {
        match remove_graph_resources(graph) {
            Ok(false) if std::time::Instant::now() < until => {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            Ok(_) => break,
            Err(e) => {
                tracing::warn!("graph {graph:?}: cannot clean up after it on leaving: {e:#}");
                break;
            }
        }
    }
    drop(lock);
}

/// How long [`leave`] waits for the others of a launcher-less graph to be gone.
const LEAVE_WAIT: std::time::Duration = std::time::Duration::from_secs(1);

/// What a leaver writes after its pid in the graph's lock file; a launcher writes its pid alone.
const LEAVING: &str = "leaving";

/// Whether graph `graph`'s lock is held by a leaver, or its holder has not yet said who it is
/// (it writes right after it takes the lock).
fn held_by_a_leaver(graph: &str) -> bool {
    let holder = std::fs::read_to_string(lock_path(graph)).unwrap_or_default();
    let holder = holder.trim();
    holder.is_empty() || holder.ends_with(LEAVING)
}

/// The part of [`remove_graph_resources`] after the dead nodes: iceoryx2's node counter and
/// orphaned node files. Only for a caller that has just seen no node of the graph alive (with
/// [`cleanup_dead_nodes`]) and keeps others from starting one (the launcher, holding the
/// [`GraphLock`]).
pub fn remove_leftovers(graph: &str) -> Result<()> {
    let config = iceoryx_config(graph)?;
    remove_orphan_node_files(&config);
    // SAFETY: no process of this graph's iceoryx2 domain is alive (the caller checked).
    unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) }
        .map(|_existed| ())
        .with_context(|| format!("cannot remove the node counter of graph {graph:?}"))
}

/// Removes node files of this graph's prefix that belong to no node iceoryx2 can list: a process
/// killed while it created or dropped its node leaves `nodes/<id>/<prefix>node.details` (and tags)
/// without the monitor files next to `nodes/<id>/` that `Node::list` goes by, so no dead-node
/// cleanup ever finds them. Called only while no node of the graph is alive.
fn remove_orphan_node_files(config: &Config) {
    let prefix = config.global.prefix.as_bytes().to_vec();
    let prefix = String::from_utf8_lossy(&prefix).into_owned();
    let nodes = std::path::PathBuf::from(
        String::from_utf8_lossy(config.global.node_dir().as_bytes()).into_owned(),
    );
    let Ok(entries) = std::fs::read_dir(&nodes) else {
        return;
    };
    let mut monitored = BTreeSet::new();
    let mut dirs = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if e.path().is_dir() {
            dirs.push(e.path());
        } else if let Some(rest) = name.strip_prefix(&prefix) {
            // `<prefix><node id>.node_monitor_…`
            if let Some((id, _)) = rest.split_once('.') {
                monitored.insert(id.to_string());
            }
        }
    }
    for dir in dirs {
        let id = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if monitored.contains(&id) {
            continue;
        }
        let Ok(files) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut ours = false;
        for f in files.flatten() {
            if f.file_name().to_string_lossy().starts_with(&prefix) {
                ours = true;
                let _ = std::fs::remove_file(f.path());
            }
        }
        // A node's folder is its own: remove it only if it was this graph's (an empty folder may
        // be another graph's node being created right now), and only once it is empty.
        if ours {
            let _ = std::fs::remove_dir(&dir);
        }
    }
}

/// Where graph locks live: one file per graph name, shared by everyone on the machine.
pub fn lock_dir() -> std::path::PathBuf {
    std::env::temp_dir().join("althold-graphs")
}

/// The lock file of graph `name`.
pub fn lock_path(name: &str) -> std::path::PathBuf {
    lock_dir().join(format!("{name}.lock"))
}

/// An exclusive `flock` on graph `name`'s lock file, held by `althold up` for the graph's whole
/// lifetime. The kernel releases it when the holder dies however it dies, so a crashed launcher
/// never blocks the next one, and two launchers started at the same instant cannot both hold it.
/// The file holds the holder's pid (for the refusal message) and is removed on drop.
#[derive(Debug)]
pub struct GraphLock {
    file: std::fs::File,
    path: std::path::PathBuf,
}

impl GraphLock {
    /// Takes the lock or fails at once naming the process that holds it.
    pub fn acquire(name: &str) -> Result<GraphLock> {
        Self::acquire_as(name, "")
    }

    /// Like [`GraphLock::acquire`], saying after its pid in the file what it holds it for
    /// (empty: a launcher).
    fn acquire_as(name: &str, what: &str) -> Result<GraphLock> {
        use std::io::{Read, Seek, Write};
        use std::os::unix::fs::MetadataExt;
        validate_graph_name(name)?;
        let dir = lock_dir();
        if !dir.is_dir() {
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create the lock folder {}", dir.display()))?;
            // Shared by every user of the machine, like /tmp itself (sticky: each removes only
            // their own locks).
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o1777));
        }
        let path = lock_path(name);
        // A holder removes its file before it unlocks, so a lock taken on a file that is no
        // longer at `path` was taken on a removed file: try again on the new one.
        for _ in 0..100 {
            let mut file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .with_context(|| format!("cannot open the graph lock {}", path.display()))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    let mut holder = String::new();
                    let _ = file.read_to_string(&mut holder);
                    let holder = holder.trim();
                    if let Some(pid) = holder.strip_suffix(LEAVING) {
                        bail!(
                            "the last process of a graph named {name:?} (pid {}) is cleaning up \
                             after it; try again in a second",
                            pid.trim()
                        );
                    }
                    bail!(
                        "a graph named {name:?} is already running{}; stop it first or pick \
                         another name with --name",
                        if holder.is_empty() {
                            String::new()
                        } else {
                            format!(" (launcher pid {holder})")
                        }
                    );
                }
                Err(std::fs::TryLockError::Error(e)) => {
                    bail!("cannot lock {}: {e}", path.display())
                }
            }
            let same = match (file.metadata(), std::fs::metadata(&path)) {
                (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
                _ => false,
            };
            if !same {
                continue;
            }
            file.set_len(0)
                .and_then(|()| file.rewind())
                .and_then(|()| writeln!(file, "{} {what}", std::process::id()))
                .with_context(|| format!("cannot write {}", path.display()))?;
            return Ok(GraphLock { file, path });
        }
        bail!(
            "cannot take the lock {}: it keeps being replaced",
            path.display()
        )
    }
}

impl Drop for GraphLock {
    fn drop(&mut self) {
        // Remove first, unlock second (closing the file): see `acquire`.
        let _ = std::fs::remove_file(&self.path);
        let _ = self.file.unlock();
    }
}

#[cfg(test)]
mod lock_tests {
    use super::GraphLock;

    #[test]
    fn one_holder_at_a_time_and_released_on_drop() {
        let name = format!("locktest{}", std::process::id());
        let a = GraphLock::acquire(&name).expect("first lock");
        let e = GraphLock::acquire(&name).expect_err("second lock must fail");
        assert!(
            e.to_string()
                .contains(&format!("launcher pid {}", std::process::id())),
            "{e}"
        );
        drop(a);
        assert!(!super::lock_path(&name).exists());
        let b = GraphLock::acquire(&name).expect("lock after release");
        drop(b);
    }

    /// Files of graph `graph` in /dev/shm.
    fn shm_of(graph: &str) -> Vec<String> {
        let prefix = althold_wire::iceoryx::prefix(graph);
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&prefix))
            .collect()
    }

    /// The last one out of a graph whose launcher is gone cleans up even when another leaver
    /// holds the lock (it waits for it, then looks itself); while a launcher holds it, it leaves
    /// the graph to the launcher at once.
    #[test]
    fn the_last_one_out_waits_for_another_leaver_not_for_a_launcher() {
        use std::sync::atomic::{AtomicBool, Ordering};
        let graph = format!("leavetest{}", std::process::id());
        // A node made and dropped leaves iceoryx2's node counter, which `leave` removes.
        let joined = || drop(super::create(&graph, althold_wire::graph::Role::Tool, 0).unwrap());
        for (what, leaver) in [("a leaver", true), ("a launcher", false)] {
            joined();
            assert!(!shm_of(&graph).is_empty(), "{what}");
            let held =
                GraphLock::acquire_as(&graph, if leaver { super::LEAVING } else { "" }).unwrap();
            let released = AtomicBool::new(false);
            std::thread::scope(|s| {
                s.spawn(|| {
                    std::thread::sleep(std::time::Duration::from_millis(300));
                    released.store(true, Ordering::SeqCst);
                    drop(held);
                });
                super::leave(&graph);
                assert_eq!(released.load(Ordering::SeqCst), leaver, "{what}");
            });
            if leaver {
                assert!(shm_of(&graph).is_empty(), "{what}: {:?}", shm_of(&graph));
            } else {
                assert!(!shm_of(&graph).is_empty(), "{what}");
                assert!(super::remove_graph_resources(&graph).unwrap());
            }
        }
    }

    /// An empty segment of the graph older than a second is removed; a fresh empty one (its
    /// creator may be sizing it now), a sized one and another graph's are left.
    #[test]
    fn only_abandoned_empty_segments_are_removed() {
        let graph = format!("abandon{}", std::process::id());
        let shm = std::path::Path::new("/dev/shm");
        let file = |name: &str, bytes: usize| {
            let p = shm.join(format!("{}{name}", althold_wire::iceoryx::prefix(&graph)));
            std::fs::write(&p, vec![0u8; bytes]).unwrap();
            p
        };
        let old_empty = file("old.connection", 0);
        let sized = file("sized.connection", 16);
        let other = shm.join(format!(
            "{}x.connection",
            althold_wire::iceoryx::prefix("someoneelse")
        ));
        std::fs::write(&other, b"").unwrap();
        let past = std::time::SystemTime::now() - std::time::Duration::from_secs(5);
        for p in [&old_empty, &sized, &other] {
            std::fs::File::options()
                .write(true)
                .open(p)
                .unwrap()
                .set_modified(past)
                .unwrap();
        }
        let fresh_empty = file("fresh.connection", 0);
        assert_eq!(super::remove_abandoned_segments(&graph), 1);
        assert!(!old_empty.exists());
        assert!(sized.exists() && fresh_empty.exists() && other.exists());
        for p in [sized, fresh_empty, other] {
            std::fs::remove_file(p).unwrap();
        }
    }
}
