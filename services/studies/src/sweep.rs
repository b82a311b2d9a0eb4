//! `althold sweep`: the studies the paper stops short of, as a grid of lockstep runs: seeds ×
//! controller (loss-aware GMVSS, naive GMVSS, P) × Ny × λ × link loss. One CSV row per run and
//! tuning, written as each finishes (an interrupted sweep keeps them; a rerun skips them), a
//! summary of the trade-off over λ with its sampling error, and the plots.
//!
//! Runs are lockstep graphs of the real processes (`up --lockstep`, as many at once as `--jobs`)
//! or, with `--in-process`, the same implementations stepped in one process ([`crate::sim`],
//! proven bit-identical to the graph): both give the same rows, byte for byte. A P run does not
//! depend on Ny or λ, so it runs once per seed and loss and is indexed with every Ny and λ.

use crate::sim;
use althold_analysis::indexes;
use althold_config::config::GraphConfig;
use althold_wire::sample::{Command, Measurement};
use anyhow::{Context, Result, bail};
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// The controllers a sweep compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Variant {
    /// GMVSS, loss-aware (the default).
    Gmvss,
    /// GMVSS without loss awareness (`--naive-loss`).
    GmvssNaive,
    /// The Development-Kit P controller.
    P,
}

impl Variant {
    pub const NAMES: [&'static str; 3] = ["gmvss", "gmvss-naive", "p"];

    pub fn name(self) -> &'static str {
        match self {
            Variant::Gmvss => "gmvss",
            Variant::GmvssNaive => "gmvss-naive",
            Variant::P => "p",
        }
    }

    pub fn parse(s: &str) -> Option<Variant> {
        match s {
            "gmvss" => Some(Variant::Gmvss),
            "gmvss-naive" | "naive" => Some(Variant::GmvssNaive),
            "p" => Some(Variant::P),
            _ => None,
        }
    }
}

/// What a sweep runs.
#[derive(Debug, Clone)]
pub struct Grid {
    pub base: GraphConfig,
    pub seeds: Vec<u64>,
    pub variants: Vec<Variant>,
    pub ny: Vec<usize>,
    pub lambda: Vec<f64>,
    /// Random loss on both directions, in percent.
    pub loss_pct: Vec<f64>,
    /// Drones that are not the model (`plant.scenario`; "" for the model itself).
    pub scenarios: Vec<String>,
    pub steps: u64,
    /// Indexes over k ≥ skip.
    pub skip: u64,
}

/// One run: what is simulated (a P run stands for every Ny and λ).
#[derive(Debug, Clone)]
struct Run {
    seed: u64,
    variant: Variant,
    /// GMVSS's tuning (None for P).
    tuning: Option<(usize, f64)>,
    loss_pct: f64,
    scenario: String,
}

/// One CSV row.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub seed: u64,
    pub controller: String,
    pub ny: usize,
    pub lambda: f64,
    pub loss_pct: f64,
    /// `plant.scenario` ("model" for the identified model itself).
    pub scenario: String,
    pub steps: u64,
    pub skip: u64,
    pub samples: u64,
    pub var_du: f64,
    pub var_e: f64,
    pub var_phi: f64,
    pub out_of_band: u64,
    /// Mean of y(k+Ny) − y_r(k): the steady-state error.
    pub mean_e: f64,
    /// GMVSS's tuning against `althold design`'s closed-loop check (the noise-free step over the
    /// link's base delays settles): `pass`, `fail`; `n/a` for P.
    pub check: String,
}

pub const HEADER: &str = "seed,controller,ny,lambda,loss_pct,scenario,steps,skip,samples,var_du,var_e,var_phi,out_of_band,out_of_band_frac,mean_e,closed_loop_check";

impl Row {
    /// What identifies it: a rerun skips a key already in the file.
    pub fn key(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{}",
            self.seed,
            self.controller,
            self.ny,
            self.lambda,
            self.loss_pct,
            self.scenario,
            self.steps,
            self.skip
        )
    }

    pub fn csv(&self) -> String {
        format!(
            "{},{},{},{},{},{}",
            self.key(),
            self.samples,
            self.var_du,
            self.var_e,
            self.var_phi,
            self.out_of_band
        ) + &format!(
            ",{},{},{}",
            self.out_of_band_frac(),
            self.mean_e,
            self.check
        )
    }

    pub fn out_of_band_frac(&self) -> f64 {
        if self.samples == 0 {
            0.0
        } else {
            self.out_of_band as f64 / self.samples as f64
        }
    }

    fn parse(line: &str) -> Option<Row> {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 16 {
            return None;
        }
        Some(Row {
            seed: f[0].parse().ok()?,
            controller: f[1].to_string(),
            ny: f[2].parse().ok()?,
            lambda: f[3].parse().ok()?,
            loss_pct: f[4].parse().ok()?,
            scenario: f[5].to_string(),
            steps: f[6].parse().ok()?,
            skip: f[7].parse().ok()?,
            samples: f[8].parse().ok()?,
            var_du: f[9].parse().ok()?,
            var_e: f[10].parse().ok()?,
            var_phi: f[11].parse().ok()?,
            out_of_band: f[12].parse().ok()?,
            mean_e: f[14].parse().ok()?,
            check: f[15].to_string(),
        })
    }
}

/// A scenario as the CSV names it.
fn scenario_name(s: &str) -> String {
    if s.is_empty() {
        "model".into()
    } else {
        s.into()
    }
}

impl Grid {
    fn runs(&self) -> Vec<Run> {
        let mut out = Vec::new();
        for scenario in &self.scenarios {
            for &seed in &self.seeds {
                for &loss_pct in &self.loss_pct {
                    for &variant in &self.variants {
                        let run = |tuning| Run {
                            seed,
                            variant,
                            tuning,
                            loss_pct,
                            scenario: scenario.clone(),
                        };
                        if variant == Variant::P {
                            out.push(run(None));
                            continue;
                        }
                        for &ny in &self.ny {
                            for &lambda in &self.lambda {
                                out.push(run(Some((ny, lambda))));
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// The rows `run` gives (one, or one per Ny and λ for P).
    fn keys_of(&self, run: &Run) -> Vec<String> {
        self.tunings_of(run)
            .into_iter()
            .map(|(ny, lambda)| self.row(run, ny, lambda).key())
            .collect()
    }

    /// The row of `run` indexed at (`ny`, `lambda`), its figures not measured yet.
    fn row(&self, run: &Run, ny: usize, lambda: f64) -> Row {
        Row {
            seed: run.seed,
            controller: run.variant.name().into(),
            ny,
            lambda,
            loss_pct: run.loss_pct,
            scenario: scenario_name(&run.scenario),
            steps: self.steps,
            skip: self.skip,
            samples: 0,
            var_du: f64::NAN,
            var_e: f64::NAN,
            var_phi: f64::NAN,
            out_of_band: 0,
            mean_e: f64::NAN,
            check: String::new(),
        }
    }

    fn tunings_of(&self, run: &Run) -> Vec<(usize, f64)> {
        match run.tuning {
            Some(t) => vec![t],
            None => self
                .ny
                .iter()
                .flat_map(|&ny| self.lambda.iter().map(move |&l| (ny, l)))
                .collect(),
        }
    }

    /// The graph config of `run`.
    fn config(&self, run: &Run) -> GraphConfig {
        let mut cfg = self.base.clone();
        cfg.graph.seed = run.seed;
        cfg.plant.scenario = run.scenario.clone();
        // The base config's reference moves (its profile, expanded) stay; its switches and
        // retunes would undo the grid's controller and tuning.
        cfg.schedule.retain(|a| a.action.starts_with("ref="));
        cfg.node.clear();
        cfg.controller.kind = match run.variant {
            Variant::P => "p",
            _ => "gmvss",
        }
        .into();
        cfg.controller.loss_aware = run.variant != Variant::GmvssNaive;
        if let Some((ny, lambda)) = run.tuning {
            cfg.controller.gmvss.ny = ny;
            cfg.controller.gmvss.lambda = lambda;
        }
        let with_loss = |spec: &str| {
            if run.loss_pct > 0.0 {
                format!("{spec} loss random {}%", run.loss_pct)
            } else {
                spec.to_string()
            }
        };
        let down = cfg.link.downlink.clone();
        let up = cfg.link.uplink.clone();
        cfg.link.downlink = with_loss(&down);
        cfg.link.uplink = with_loss(&up);
        cfg
    }

    /// Checks the grid before anything runs: every config valid, every GMVSS tuning designable.
    pub fn validate(&self) -> Result<()> {
        if self.seeds.is_empty()
            || self.variants.is_empty()
            || self.loss_pct.is_empty()
            || self.scenarios.is_empty()
        {
            bail!("the grid is empty: give at least one seed, controller and loss rate");
        }
        if self.variants.iter().any(|v| *v != Variant::P)
            && (self.ny.is_empty() || self.lambda.is_empty())
        {
            bail!("GMVSS needs at least one Ny and one lambda");
        }
        if self.steps <= self.skip {
            bail!(
                "--steps ({}) must be more than --skip ({})",
                self.steps,
                self.skip
            );
        }
        if let Some(l) = self.loss_pct.iter().find(|l| !(0.0..100.0).contains(*l)) {
            bail!("--loss {l}: a loss rate in percent, 0 to below 100");
        }
        for run in self.runs() {
            let cfg = self.config(&run);
            cfg.validate().with_context(|| format!("{run:?}"))?;
            althold_controller_node::build(&cfg, cfg.plant.y0_m)
                .with_context(|| format!("cannot design {run:?}"))?;
        }
        Ok(())
    }
}

/// Whether each GMVSS tuning of the grid passes the closed-loop check, by (controller, Ny, λ's
/// bits). The check depends on the tuning and the base config only (noise off, the model, the
/// link's base delays), not on the seed, the loss or the scenario: it is run once per tuning,
/// not once per run.
type Checks = BTreeMap<(Variant, usize, u64), bool>;

fn closed_loop_checks(grid: &Grid, runs: &[Run]) -> Checks {
    let mut checks = Checks::new();
    for run in runs {
        if let Some((ny, lambda)) = run.tuning {
            checks
                .entry((run.variant, ny, lambda.to_bits()))
                .or_insert_with(|| sim::tuning_check(&grid.config(run)).is_ok());
        }
    }
    checks
}

/// The rows of one run from what the plant saw and the controller sent: the same function for
/// the graph's recording and the in-process run, so equal samples give equal rows.
fn rows_of(
    grid: &Grid,
    checks: &Checks,
    run: &Run,
    measurements: &[Measurement],
    commands: &[Command],
) -> Vec<Row> {
    let check = match run.tuning {
        None => "n/a",
        Some((ny, lambda)) => {
            let pass = checks
                .get(&(run.variant, ny, lambda.to_bits()))
                .copied()
                .unwrap_or_else(|| sim::tuning_check(&grid.config(run)).is_ok());
            if pass { "pass" } else { "fail" }
        }
    };
    grid.tunings_of(run)
        .into_iter()
        .map(|(ny, lambda)| {
            let segs = indexes::segments(measurements, commands, &[], ny, lambda, grid.skip);
            let blank = Row {
                check: check.into(),
                ..grid.row(run, ny, lambda)
            };
            // One controller, no change: one segment (none if the run is too short).
            match segs.first() {
                Some(s) => Row {
                    samples: s.samples,
                    var_du: s.var_du,
                    var_e: s.var_e,
                    var_phi: s.var_phi,
                    out_of_band: s.out_of_band,
                    mean_e: s.mean_e,
                    ..blank
                },
                None => blank,
            }
        })
        .collect()
}

fn run_in_process(grid: &Grid, checks: &Checks, run: &Run) -> Result<Vec<Row>> {
    let s = sim::simulate(&grid.config(run), grid.steps)?;
    Ok(rows_of(grid, checks, run, &s.measurements, &s.commands))
}

/// Set by Ctrl-C: no new run starts, running graphs are stopped.
static STOP: AtomicBool = AtomicBool::new(false);

fn run_graph(
    grid: &Grid,
    checks: &Checks,
    run: &Run,
    scratch: &Path,
    n: usize,
) -> Result<Option<Vec<Row>>> {
    let dir = scratch.join(format!("run-{n}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let cfg_path = dir.join("sweep.toml");
    let mut cfg = grid.config(run);
    cfg.graph.name = format!("sweep{}-{n}", std::process::id());
    std::fs::write(&cfg_path, cfg.to_toml())?;
    let log = std::fs::File::create(dir.join("up.log"))?;
    let record = dir.join("run");
    let mut child = std::process::Command::new(std::env::current_exe()?)
        .arg("up")
        .arg("--lockstep")
        .args(["--steps", &grid.steps.to_string()])
        .arg("--config")
        .arg(&cfg_path)
        .arg("--record")
        .arg(&record)
        .arg("--force")
        .stdin(std::process::Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("cannot start `althold up`")?;
    let status = loop {
        if let Some(s) = child.try_wait()? {
            break s;
        }
        if STOP.load(Ordering::Relaxed) {
            althold_runtime::sys::signal_or_log(
                child.id(),
                althold_runtime::sys::Signal::TERM,
                "a sweep run",
            );
            let _ = child.wait();
            // `up` removes its graph's resources as it ends; one stopped while it was still
            // starting may not have got that far.
            let _ = althold_runtime::node::remove_graph_resources(&cfg.graph.name);
            let _ = std::fs::remove_dir_all(&dir);
            return Ok(None);
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    if !status.success() {
        let log = std::fs::read_to_string(dir.join("up.log")).unwrap_or_default();
        bail!("the lockstep graph of {run:?} failed ({status}):\n{log}");
    }
    let rec = althold_recorder::mcap_io::read(&record)?;
    let meas: Vec<Measurement> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
    let cmds: Vec<Command> = rec.gnc_commands.iter().map(|(_, c)| *c).collect();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(Some(rows_of(grid, checks, run, &meas, &cmds)))
}

/// What a sweep did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Outcome {
    pub csv: PathBuf,
    pub runs_done: usize,
    pub runs_skipped: usize,
    pub rows: usize,
    pub interrupted: bool,
    pub seconds: f64,
}

/// Rows already in `csv` (a malformed line, the last of an interrupted write, is dropped and
/// the file rewritten without it).
pub fn existing_rows(csv: &Path) -> Result<Vec<Row>> {
    let Some(bytes) = althold_config::files::read_if_exists(csv, althold_config::files::OUTPUT)?
    else {
        return Ok(Vec::new());
    };
    let text = String::from_utf8(bytes)
        .with_context(|| format!("{} is not a sweep table (not UTF-8)", csv.display()))?;
    let mut lines = text.lines();
    if let Some(h) = lines.next()
        && h != HEADER
    {
        bail!(
            "{} is not a sweep table of this version (its header differs); choose another --out",
            csv.display()
        );
    }
    let all: Vec<&str> = lines.collect();
    let rows: Vec<Row> = all.iter().filter_map(|l| Row::parse(l)).collect();
    if rows.len() != all.len() {
        let mut f = std::fs::File::create(csv)?;
        writeln!(f, "{HEADER}")?;
        for r in &rows {
            writeln!(f, "{}", r.csv())?;
        }
    }
    Ok(rows)
}

/// A whole grid: its rows in the grid's order (a rerun gives the same file byte for byte), the
/// summary and the plots.
fn finish(grid: &Grid, mut all: Vec<Row>, csv: &Path, out: &Path) -> Result<()> {
    // Rows were written as runs finished, in whatever order the jobs took; once the grid is
    // whole, they are put in the grid's order, so a rerun gives the same file byte for byte.
    let mut order: BTreeMap<String, usize> = BTreeMap::new();
    for run in grid.runs() {
        for key in grid.keys_of(&run) {
            let next = order.len();
            order.entry(key).or_insert(next);
        }
    }
    all.sort_by_key(|r| order.get(&r.key()).copied().unwrap_or(usize::MAX));
    let tmp = out.join("sweep.csv.sorting");
    let mut text = format!("{HEADER}\n");
    for r in &all {
        text += &r.csv();
        text.push('\n');
    }
    std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, csv))
        .with_context(|| format!("cannot rewrite {}", csv.display()))?;
    write_summary(grid, &all, out)?;
    plots(grid, &all, out)?;
    Ok(())
}

/// The sweep's CSV, for appending rows (its header first, if it is new).
fn open_rows(csv: &Path) -> Result<std::fs::File> {
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(csv)
        .with_context(|| format!("cannot write {}", csv.display()))?;
    if file.metadata()?.len() == 0 {
        writeln!(file, "{HEADER}")?;
    }
    Ok(file)
}

/// Ctrl-C stops the sweep after the runs under way (their rows are kept); twice, at once.
fn stop_on_ctrl_c() {
    let _ = ctrlc::set_handler(|| {
        if STOP.swap(true, Ordering::Relaxed) {
            std::process::exit(130);
        }
        eprintln!("\nsweep: stopping (finished rows are kept; Ctrl-C again to quit at once)");
    });
}

/// Runs `grid` into `out/sweep.csv`, `jobs` at a time, in process or as graphs.
pub fn sweep(grid: &Grid, out: &Path, jobs: usize, in_process: bool) -> Result<Outcome> {
    grid.validate()?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let csv = out.join("sweep.csv");
    let done: BTreeSet<String> = existing_rows(&csv)?.iter().map(Row::key).collect();
    let runs: Vec<Run> = grid
        .runs()
        .into_iter()
        .filter(|r| !grid.keys_of(r).iter().all(|k| done.contains(k)))
        .collect();
    let skipped = grid.runs().len() - runs.len();
    let checks = &closed_loop_checks(grid, &runs);
    let mut file = open_rows(&csv)?;
    stop_on_ctrl_c();
    let started = std::time::Instant::now();
    let scratch = std::env::temp_dir().join(format!("althold-sweep-{}", std::process::id()));
    if skipped > 0 {
        eprintln!(
            "sweep: {skipped} run(s) already in {}, skipped",
            csv.display()
        );
    }
    let total = runs.len();
    let next = AtomicUsize::new(0);
    let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<Option<Vec<Row>>>)>();
    let mut rows_written = 0;
    let mut failure = None;
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1).min(total.max(1)) {
            let tx = tx.clone();
            let (runs, next, scratch) = (&runs, &next, &scratch);
            scope.spawn(move || {
                loop {
                    if STOP.load(Ordering::Relaxed) {
                        break;
                    }
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(run) = runs.get(i) else { break };
                    let result = if in_process {
                        run_in_process(grid, checks, run).map(Some)
                    } else {
                        run_graph(grid, checks, run, scratch, i)
                    };
                    let failed = result.is_err();
                    if tx.send((i, result)).is_err() || failed {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut finished = 0;
        for (i, result) in rx {
            match result {
                Ok(Some(rows)) => {
                    finished += 1;
                    // A run redone for its missing rows (a P run indexed at several tunings,
                    // cut in the middle) writes only those.
                    let rows: Vec<Row> = rows
                        .into_iter()
                        .filter(|r| !done.contains(&r.key()))
                        .collect();
                    let mut text = String::new();
                    for r in &rows {
                        text += &r.csv();
                        text.push('\n');
                    }
                    // One write per run: a kill leaves whole rows (or one cut line, dropped on
                    // the next start).
                    if let Err(e) = file.write_all(text.as_bytes()).and_then(|()| file.flush()) {
                        failure.get_or_insert(anyhow::Error::from(e));
                        STOP.store(true, Ordering::Relaxed);
                        continue;
                    }
                    rows_written += rows.len();
                    let run = &runs[i];
                    let el = started.elapsed().as_secs_f64();
                    eprintln!(
                        "sweep: [{finished}/{total}] seed {} {} {} loss {} %  ({:.0} s, about {:.0} s left)",
                        run.seed,
                        run.variant.name(),
                        run.tuning
                            .map_or("(every Ny, lambda)".to_string(), |(n, l)| format!(
                                "Ny {n} lambda {l}"
                            )),
                        run.loss_pct,
                        el,
                        el / finished as f64 * (total - finished) as f64
                    );
                }
                Ok(None) => {}
                Err(e) => {
                    failure.get_or_insert(e);
                    STOP.store(true, Ordering::Relaxed);
                }
            }
        }
    });
    let _ = std::fs::remove_dir_all(&scratch);
    if let Some(e) = failure {
        return Err(e.context(format!(
            "the sweep stopped; the rows finished before are in {}",
            csv.display()
        )));
    }
    let interrupted = STOP.load(Ordering::Relaxed);
    let all = existing_rows(&csv)?;
    if !interrupted {
        finish(grid, all, &csv, out)?;
    }
    Ok(Outcome {
        csv,
        runs_done: if interrupted { 0 } else { total },
        runs_skipped: skipped,
        rows: rows_written,
        interrupted,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Mean and standard error of the mean.
fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// Per (controller, Ny, λ, loss) of the grid: means over the seeds.
struct Cell {
    du: (f64, f64),
    e: (f64, f64),
    oob_frac: f64,
    n: usize,
    /// The tuning passes the closed-loop check (P: always).
    stable: bool,
}

/// (controller, Ny, λ, loss, scenario), λ and loss formatted to sort as numbers.
type CellKey = (String, usize, String, String, String);

fn cells(grid: &Grid, rows: &[Row]) -> BTreeMap<CellKey, Cell> {
    let mut groups: BTreeMap<CellKey, Vec<&Row>> = BTreeMap::new();
    for r in rows.iter().filter(|r| {
        r.steps == grid.steps
            && r.skip == grid.skip
            && grid.seeds.contains(&r.seed)
            && grid.ny.contains(&r.ny)
            && grid.lambda.contains(&r.lambda)
            && grid.loss_pct.contains(&r.loss_pct)
            && grid
                .scenarios
                .iter()
                .any(|s| scenario_name(s) == r.scenario)
    }) {
        groups
            .entry((
                r.controller.clone(),
                r.ny,
                format!("{:020.6}", r.lambda),
                format!("{:08.3}", r.loss_pct),
                r.scenario.clone(),
            ))
            .or_default()
            .push(r);
    }
    groups
        .into_iter()
        .map(|(k, rs)| {
            let du: Vec<f64> = rs.iter().map(|r| r.var_du).collect();
            let e: Vec<f64> = rs.iter().map(|r| r.var_e).collect();
            let oob = rs.iter().map(|r| r.out_of_band_frac()).sum::<f64>() / rs.len() as f64;
            (
                k,
                Cell {
                    du: mean_se(&du),
                    e: mean_se(&e),
                    oob_frac: oob,
                    n: rs.len(),
                    stable: rs.iter().all(|r| r.check != "fail"),
                },
            )
        })
        .collect()
}

/// The verdict per GMVSS curve (Ny, loss) of `summary` (summary.csv's text): monotone in λ
/// within sampling error, or where not, and where the check fails.
fn say_verdicts(grid: &Grid, summary: &str) {
    let text = summary;
    // The verdict: per GMVSS curve (Ny, loss), monotone or where not.
    /// Per GMVSS curve: the lambdas that fail the check, the steps between stable tunings, those
    /// that break monotony, and the steps involving an unstable tuning that break it.
    #[derive(Default)]
    struct Curve(Vec<String>, usize, Vec<String>, Vec<String>);
    let mut verdicts: BTreeMap<(String, String), Curve> = BTreeMap::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f[0] != "gmvss" {
            continue;
        }
        let v = verdicts
            .entry((f[1].to_string(), format!("{} %, {}", f[3], f[4])))
            .or_default();
        if f[11] == "fail" {
            v.0.push(f[2].to_string());
        }
        let monotone = f[12] == "true" && f[13] == "true";
        match f[15] {
            "true" => {
                v.1 += 1;
                if !monotone {
                    v.2.push(format!("lambda {}", f[2]));
                }
            }
            "false" if !monotone => v.3.push(f[2].to_string()),
            _ => {}
        }
    }
    if grid.lambda.len() < 2 {
        return;
    }
    for ((ny, loss), Curve(unstable, compared, bad, bad_unstable)) in verdicts {
        let unstable = if unstable.is_empty() {
            String::new()
        } else {
            format!(
                "; fails the closed-loop check (unstable) at lambda {} (summary.csv: the law's own poles lie outside the unit circle there){}",
                unstable.join(", "),
                if bad_unstable.is_empty() {
                    String::new()
                } else {
                    format!(
                        ", where the curve is not monotone (steps up to lambda {})",
                        bad_unstable.join(", ")
                    )
                }
            )
        };
        let verdict = if compared == 0 {
            "fewer than two stable lambdas: no trade-off to check".to_string()
        } else if bad.is_empty() {
            format!(
                "monotone in lambda over its {} stable step(s) (var du falls, var e rises) within 2 standard errors",
                compared
            )
        } else {
            format!(
                "NOT monotone within 2 standard errors at {}",
                bad.join(", ")
            )
        };
        eprintln!("sweep: GMVSS Ny {ny}, loss {loss}: {verdict}{unstable}");
    }
}

/// `summary.csv`: means over the seeds with standard errors, and for GMVSS whether each step
/// up in λ lowers σ²Δu and raises σ²e within sampling error (2 standard errors of the
/// difference), between tunings that pass the closed-loop check (below that λ the loop is
/// unstable and saturates: no trade-off to speak of, and it is said). Prints the verdict per Ny.
fn write_summary(grid: &Grid, rows: &[Row], out: &Path) -> Result<()> {
    let cells = cells(grid, rows);
    let mut text = String::from(
        "controller,ny,lambda,loss_pct,scenario,seeds,var_du_mean,var_du_se,var_e_mean,var_e_se,out_of_band_frac,closed_loop_check,du_falls_with_lambda,e_rises_with_lambda,controller_pole_radius,step_between_stable_tunings\n",
    );
    let mut prev: Option<(&CellKey, &Cell)> = None;
    for (k, c) in &cells {
        let same_curve =
            prev.is_some_and(|(pk, _)| pk.0 == k.0 && pk.1 == k.1 && pk.3 == k.3 && pk.4 == k.4);
        // Every step up in λ of a GMVSS curve is judged, and marked whether both tunings
        // pass the closed-loop check: the verdict is over those; the others are shown too.
        let (falls, rises, between_stable) = match prev {
            Some((_, p)) if same_curve && k.0 != "p" => {
                let tol = |a: (f64, f64), b: (f64, f64)| 2.0 * (a.1 * a.1 + b.1 * b.1).sqrt();
                (
                    (c.du.0 <= p.du.0 + tol(c.du, p.du)).to_string(),
                    (c.e.0 >= p.e.0 - tol(c.e, p.e)).to_string(),
                    (p.stable && c.stable).to_string(),
                )
            }
            _ => (String::new(), String::new(), String::new()),
        };
        // Why a tuning fails: the law's own largest |pole| (above 1: the controller is unstable).
        let radius = if k.0 == "p" {
            String::new()
        } else {
            let mut cfg = grid.base.clone();
            cfg.controller.gmvss.ny = k.1;
            cfg.controller.gmvss.lambda = k.2.parse::<f64>().unwrap_or(0.0);
            althold_controller_node::gmvss_design(&cfg).map_or(String::new(), |d| {
                format!("{:.4}", d.controller_pole_radius())
            })
        };
        text += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            k.0,
            k.1,
            k.2.parse::<f64>().unwrap_or(0.0),
            k.3.parse::<f64>().unwrap_or(0.0),
            k.4,
            c.n,
            c.du.0,
            c.du.1,
            c.e.0,
            c.e.1,
            c.oob_frac,
            if k.0 == "p" {
                "n/a"
            } else if c.stable {
                "pass"
            } else {
                "fail"
            },
            falls,
            rises,
            radius,
            between_stable
        );
        prev = Some((k, c));
    }
    std::fs::write(out.join("summary.csv"), &text)?;
    say_verdicts(grid, &text);
    Ok(())
}

/// `tradeoff.png` (σ²Δu against σ²e over λ, one line per Ny; P as points) and `loss.png`
/// (out-of-band fraction against loss per controller), where the grid has what they need.
fn plots(grid: &Grid, rows: &[Row], out: &Path) -> Result<()> {
    use althold_analysis::plot::{XySeries, xy_chart};
    let cells = cells(grid, rows);
    let lowest_loss = grid.loss_pct.iter().copied().fold(f64::INFINITY, f64::min);
    let loss_key = format!("{lowest_loss:08.3}");
    let scenario = scenario_name(grid.scenarios.first().map_or("", String::as_str));
    if grid.lambda.len() >= 2 {
        let mut series = Vec::new();
        for &ny in &grid.ny {
            let points: Vec<(f64, f64)> = cells
                .iter()
                .filter(|(k, c)| {
                    k.0 == "gmvss" && k.1 == ny && k.3 == loss_key && k.4 == scenario && c.stable
                })
                .map(|(_, c)| (c.e.0, c.du.0))
                .collect();
            if !points.is_empty() {
                series.push(XySeries {
                    name: format!("GMVSS Ny = {ny} (the lambdas that pass the closed-loop check)"),
                    points,
                    line: true,
                });
            }
        }
        let p: Vec<(f64, f64)> = grid
            .ny
            .iter()
            .filter_map(|&ny| {
                cells
                    .iter()
                    .find(|(k, _)| k.0 == "p" && k.1 == ny && k.3 == loss_key && k.4 == scenario)
                    .map(|(_, c)| (c.e.0, c.du.0))
            })
            .collect();
        if !p.is_empty() {
            series.push(XySeries {
                name: "P (its e over each Ny)".into(),
                points: p,
                line: false,
            });
        }
        if !series.is_empty() {
            xy_chart(
                &out.join("tradeoff.png"),
                &format!(
                    "chattering vs tracking over lambda (loss {lowest_loss} %, means over {} seeds)",
                    grid.seeds.len()
                ),
                "var[y(k+Ny) - y_r(k)]  [m^2]",
                "var(du)",
                &series,
                true,
            )?;
        }
    }
    if grid.loss_pct.len() >= 2 {
        let (ny, lambda) = (
            grid.base.controller.gmvss.ny,
            grid.base.controller.gmvss.lambda,
        );
        let (ny, lambda) = if grid.ny.contains(&ny) && grid.lambda.contains(&lambda) {
            (ny, lambda)
        } else {
            (
                grid.ny.first().copied().unwrap_or(ny),
                grid.lambda.first().copied().unwrap_or(lambda),
            )
        };
        let lambda_key = format!("{lambda:020.6}");
        let mut series = Vec::new();
        for (name, label) in [
            ("gmvss", "GMVSS, loss-aware"),
            ("gmvss-naive", "GMVSS, naive"),
            ("p", "P"),
        ] {
            let points: Vec<(f64, f64)> = cells
                .iter()
                .filter(|(k, _)| k.0 == name && k.1 == ny && k.2 == lambda_key && k.4 == scenario)
                .map(|(k, c)| (k.3.parse::<f64>().unwrap_or(0.0), c.oob_frac))
                .collect();
            if !points.is_empty() {
                series.push(XySeries {
                    name: label.into(),
                    points,
                    line: true,
                });
            }
        }
        if !series.is_empty() {
            xy_chart(
                &out.join("loss.png"),
                &format!(
                    "out of band vs loss (Ny = {ny}, lambda = {lambda}, k >= {}, means over {} seeds)",
                    grid.skip,
                    grid.seeds.len()
                ),
                "random loss on both directions [%]",
                "fraction of samples outside +-0.2 m",
                &series,
                false,
            )?;
        }
    }
    Ok(())
}
