//! `althold top`'s figures: one snapshot of a running graph, from what the graph already
//! publishes (heartbeats, the launcher's supervisor, the controller's and the link's control
//! planes) plus each process's CPU time and resident memory from `/proc` (the graph runs on this
//! host). Rates and CPU shares are differences between two snapshots.

use crate::ctl::{LinkView, ProcessHealth, StatusReport, Watch};
use anyhow::Result;
use serde::Serialize;
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// One process of the graph.
#[derive(Debug, Serialize)]
pub struct ProcessRow {
    #[serde(flatten)]
    pub health: ProcessHealth,
    /// Share of one CPU since the previous snapshot (%).
    pub cpu_percent: Option<f64>,
    /// Resident memory (MiB).
    pub rss_mib: Option<f64>,
    /// Samples handled per second since the previous snapshot.
    pub rate_per_s: Option<f64>,
}

/// One drone: what `althold status --json` says of it, and its link.
#[derive(Debug, Serialize)]
pub struct DroneRow {
    #[serde(flatten)]
    pub status: StatusReport,
    /// The controller answered this time (it may be restarting: its figures are then zero).
    pub controller_answered: bool,
    pub link: Option<LinkView>,
    /// The self-tuning GMVSS (`althold adapt status`), in a graph that runs its estimator.
    pub adaptive: Option<String>,
}

/// How long a snapshot waits for a controller or a link: a restarting one must not freeze the
/// screen (`status` waits longer).
const CALL_TIMEOUT: Duration = Duration::from_millis(300);

/// One screen's worth.
#[derive(Debug, Serialize)]
pub struct Snapshot {
    pub graph: String,
    pub launcher_pid: u32,
    pub run_dir: String,
    pub first_drone: u32,
    pub drones_in_graph: u32,
    /// Its launcher runs (`top` runs on the graph's host): a graph that stopped says so
    /// instead of showing its processes as stale.
    pub running: bool,
    pub processes: Vec<ProcessRow>,
    pub drones: Vec<DroneRow>,
}

/// A watched graph and what the previous snapshot saw (for rates).
pub struct Top {
    watch: Watch,
    cpu: HashMap<u32, Window>,
    processed: HashMap<(String, u32, u32), Window>,
    ticks_per_s: f64,
}

/// A counter's readings of the last [`WINDOW`]: rates over it, not over one refresh (CPU time
/// moves in 10 ms ticks; a process using 1 % of a core gains 0 or 1 tick per half second).
#[derive(Default)]
struct Window(std::collections::VecDeque<(u64, Instant)>);

const WINDOW: Duration = Duration::from_secs(2);

impl Window {
    /// Takes reading `n` at `now`; the rate per second since the oldest reading kept.
    fn rate(&mut self, n: u64, now: Instant) -> Option<f64> {
        self.0.push_back((n, now));
        while self.0.len() > 2 && now.duration_since(self.0[1].1) >= WINDOW {
            self.0.pop_front();
        }
        let (n0, at) = *self.0.front()?;
        let dt = now.duration_since(at).as_secs_f64();
        (dt > 0.0).then(|| n.saturating_sub(n0) as f64 / dt)
    }
}

impl Top {
    /// Connects to graph `graph` (drone `id` must be one of its drones).
    pub fn connect(graph: &str, id: u32) -> Result<Top> {
        Ok(Top {
            watch: Watch::connect(graph, id)?,
            cpu: HashMap::new(),
            processed: HashMap::new(),
            ticks_per_s: crate::procfs::ticks_per_second(),
        })
    }

    /// The drones of the graph, first to last.
    pub fn drone_ids(&self) -> std::ops::Range<u32> {
        let i = &self.watch.info;
        i.first_drone..i.first_drone + i.drones.max(1)
    }

    /// Takes the heartbeats that came (between snapshots, so that none is dropped for a full
    /// buffer).
    pub fn drain(&mut self) -> Result<()> {
        self.watch.listen(Duration::ZERO)
    }

    /// Takes the heartbeats for `listen`, then a snapshot of drones `ids`.
    pub fn snapshot(&mut self, ids: &[u32], listen: Duration) -> Result<Snapshot> {
        self.watch.listen(listen)?;
        // A graph that stopped answers nothing: asking would only wait out the timeouts.
        let running = process_runs(self.watch.info.launcher_pid);
        let mut drones = Vec::new();
        let mut processes = Vec::new();
        for (n, &id) in ids.iter().enumerate() {
            let controller = if running {
                self.watch.controller_within(id, CALL_TIMEOUT)
            } else {
                Err(anyhow::anyhow!("the graph has stopped"))
            };
            let controller_answered = controller.is_ok();
            let controller = controller.unwrap_or_default();
            let mut status = self.watch.report(id, &controller)?;
            if n == 0 {
                processes = std::mem::take(&mut status.processes);
            } else {
                status.processes.clear();
            }
            let link = if running {
                self.watch.link(id, CALL_TIMEOUT).ok()
            } else {
                None
            };
            let adaptive = if running && controller_answered {
                self.watch.adapt_status(id, CALL_TIMEOUT)
            } else {
                None
            };
            drones.push(DroneRow {
                status,
                controller_answered,
                link,
                adaptive,
            });
        }
        if ids.is_empty() {
            let id = self.watch.info.first_drone;
            let controller = self.watch.controller_within(id, CALL_TIMEOUT);
            processes = self
                .watch
                .report(id, &controller.unwrap_or_default())?
                .processes;
        }
        let now = Instant::now();
        let rows = processes
            .into_iter()
            .map(|health| {
                let pid = health.pid;
                let tps = self.ticks_per_s;
                let cpu_percent = crate::procfs::stat(pid).and_then(|s| {
                    let ticks = s.cpu_ticks;
                    let w = self.cpu.entry(pid).or_default();
                    w.rate(ticks, now).map(|t| t / tps * 100.0)
                });
                let key = (health.role.clone(), health.drone_id, pid);
                let rate_per_s = self
                    .processed
                    .entry(key)
                    .or_default()
                    .rate(health.processed, now);
                ProcessRow {
                    cpu_percent,
                    rss_mib: crate::procfs::rss_kib(pid).map(|k| k as f64 / 1024.0),
                    rate_per_s,
                    health,
                }
            })
            .collect();
        let info = &self.watch.info;
        Ok(Snapshot {
            graph: info.graph.clone(),
            launcher_pid: info.launcher_pid,
            run_dir: info.run_dir.clone(),
            first_drone: info.first_drone,
            drones_in_graph: info.drones.max(1),
            running,
            processes: rows,
            drones,
        })
    }
}

/// Whether process `pid` runs (exists and is not a zombie).
fn process_runs(pid: u32) -> bool {
    crate::procfs::stat(pid).is_some_and(|s| s.runs())
}
