//! `althold paper`: the paper's results in one folder with a Markdown report, each next to the
//! paper's own figure: the design (L, F, R against eq. 26/27), Table 1 (lockstep graphs, seeds
//! 1..5), Figs 3–4, and a Table 2 analogue with Figs 5–6 from "real flights": the `real-flight`
//! drone (not its model) flown by `althold emulate-drone` in real time, through the gateway over
//! UDP and the Wi-Fi link delays, by P and by GMVSS on the same reference profile (Fig. 5's
//! steps). Every difference's direction is checked against the paper's.

use crate::sweep::{self, Grid, Variant};
use althold_analysis::{indexes, plot, report};
use althold_config::config::GraphConfig;
use anyhow::{Context, Result, bail};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The paper's Table 1 (simulation) and Table 2 (real flights): (σ²Δu, σ²e, σ²φ) for P, GMVSS.
pub const TABLE_1: [[f64; 3]; 2] = [[0.00373, 0.00364, 0.09449], [0.00009, 0.00356, 0.00454]];
pub const TABLE_2: [[f64; 3]; 2] = [[0.00178, 0.00876, 0.04945], [0.00024, 0.00470, 0.00708]];
/// Eq. 26.
pub const PAPER_L: [f64; 3] = [0.6229, 0.0030, 0.0];
pub const PAPER_F: [f64; 3] = [0.6946, 0.0030, 0.0];

/// What `paper` measured, for `--json` and the test.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Paper {
    pub out: PathBuf,
    pub l: Vec<f64>,
    pub f: Vec<f64>,
    pub r_degree: usize,
    /// Means over the seeds: [P, GMVSS] × (σ²Δu, σ²e, σ²φ).
    pub table_1: [[f64; 3]; 2],
    /// Table 1 within ±30 % of the paper on σ²Δu and σ²φ, for both controllers.
    pub table_1_within_30pct: bool,
    /// Variances (about the mean): [P, GMVSS] × (σ²Δu, σ²e, σ²φ); empty without the flights.
    pub table_2: Option<[[f64; 3]; 2]>,
    /// The same as powers (E\[x²\] about zero), the reading the paper's words give σ²e.
    pub table_2_power: Option<[[f64; 3]; 2]>,
    /// GMVSS lower than P on all three Table 2 indexes as powers, as in the paper.
    pub table_2_direction: bool,
    /// … and as variances.
    pub table_2_direction_variance: bool,
    /// Steady-state error |mean(y − y_r)| over the second half of each reference step: P, GMVSS.
    pub steady_state_error_m: Option<[f64; 2]>,
    /// P's is more than twice GMVSS's.
    pub p_error_over_2x_gmvss: bool,
    /// The `real-flight` drone identified from an excited flight, and GMVSS designed on it.
    pub identification: Option<Identification>,
    pub figures: Vec<PathBuf>,
    pub seconds: f64,
}

fn step(what: &str, started: Instant) {
    eprintln!("paper: [{:>5.1} s] {what}", started.elapsed().as_secs_f64());
}

/// A child `althold` with its output in `log`.
fn althold(args: &[&str], log: &Path) -> Result<std::process::Child> {
    let log = std::fs::File::create(log)?;
    Ok(std::process::Command::new(std::env::current_exe()?)
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()?)
}

/// Kills and reaps on drop: nothing of `paper` outlives it.
struct Reaped(std::process::Child);
impl Drop for Reaped {
    fn drop(&mut self) {
        // Already reaped (std keeps its status): its pid may be someone else's now.
        if let Ok(Some(_)) = self.0.try_wait() {
            return;
        }
        // Not reaped yet, so the pid is still ours; SIGTERM lets it clean up.
        althold_runtime::sys::signal_or_log(
            self.0.id(),
            althold_runtime::sys::Signal::TERM,
            "a paper run",
        );
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn wait_for(log: &Path, text: &str, timeout: Duration) -> Result<()> {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if std::fs::read_to_string(log).is_ok_and(|l| l.contains(text)) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    bail!(
        "no {text:?} within {:.0} s; the log {} says:\n{}",
        timeout.as_secs_f64(),
        log.display(),
        std::fs::read_to_string(log).unwrap_or_default()
    )
}

/// |mean(y − y_r)| over the second half of each reference step, averaged over the steps.
fn steady_state_error(rec: &althold_recorder::mcap_io::Recording) -> f64 {
    let y_r: std::collections::HashMap<u64, f64> = rec
        .gnc_commands
        .iter()
        .map(|(_, c)| (c.seq, c.y_r_m))
        .collect();
    let mut meas: Vec<(u64, f64, f64)> = rec
        .drone_measurements
        .iter()
        .filter_map(|(_, m)| y_r.get(&m.seq).map(|r| (m.seq, m.y_m, *r)))
        .collect();
    meas.sort_by_key(|m| m.0);
    let mut steps: Vec<Vec<f64>> = Vec::new();
    let mut last = f64::NAN;
    for (_, y, r) in meas {
        if r != last {
            steps.push(Vec::new());
            last = r;
        }
        if let Some(s) = steps.last_mut() {
            s.push(y - r);
        }
    }
    let means: Vec<f64> = steps
        .iter()
        .filter(|s| s.len() >= 20)
        .map(|s| {
            let half = &s[s.len() / 2..];
            (half.iter().sum::<f64>() / half.len() as f64).abs()
        })
        .collect();
    means.iter().sum::<f64>() / means.len().max(1) as f64
}

/// One real flight: the emulator flying `real-flight`, the graph through the gateway.
fn real_flight(
    controller: &str,
    dir: &Path,
    seconds: u64,
    started: Instant,
) -> Result<althold_recorder::mcap_io::Recording> {
    let mut cfg = real_flight_config();
    cfg.controller.kind = controller.into();
    fly_real_flight(controller, &cfg, dir, seconds, started)
}

/// The `real-flight` drone on Fig. 5's reference profile, P's config (the emulator flies
/// `plant_model()` with the scenario).
fn real_flight_config() -> GraphConfig {
    let mut cfg = GraphConfig::default();
    cfg.plant.scenario = "real-flight".into();
    cfg.controller.profile = GraphConfig::FIG5_PROFILE.into();
    cfg
}

/// One real flight of `cfg`, named `controller` in its files.
fn fly_real_flight(
    controller: &str,
    cfg: &GraphConfig,
    dir: &Path,
    seconds: u64,
    started: Instant,
) -> Result<althold_recorder::mcap_io::Recording> {
    let (at, nav, video) = althold_drone_gateway::emulator::free_local_ports()?;
    let name = format!("paper{}{controller}", std::process::id());
    let cfg_path = dir.join(format!("real-flight-{controller}.toml"));
    std::fs::write(&cfg_path, cfg.to_toml())?;
    let cfg_arg = cfg_path.to_string_lossy().into_owned();
    let emu_log = dir.join(format!("emulator-{controller}.log"));
    let _emulator = Reaped(althold(
        &[
            "emulate-drone",
            "--config",
            &cfg_arg,
            "--bind",
            "127.0.0.1",
            "--at-port",
            &at.to_string(),
            "--navdata-port",
            &nav.to_string(),
            "--video-port",
            &video.to_string(),
        ],
        &emu_log,
    )?);
    wait_for(&emu_log, "emulator on", Duration::from_secs(20))?;
    let run = dir.join(format!("real-flight-{controller}"));
    let up_log = dir.join(format!("up-{controller}.log"));
    let duration = format!("{seconds}s");
    let mut up = Reaped(althold(
        &[
            "up",
            "--config",
            &cfg_arg,
            "--name",
            &name,
            "--drone",
            "127.0.0.1",
            "--at-port",
            &at.to_string(),
            "--navdata-port",
            &nav.to_string(),
            "--record",
            &run.to_string_lossy(),
            "--duration",
            &duration,
        ],
        &up_log,
    )?);
    wait_for(&up_log, "graph connected", Duration::from_secs(60))?;
    let takeoff = std::process::Command::new(std::env::current_exe()?)
        .args(["drone", "takeoff", "--name", &name])
        .output()?;
    if !takeoff.status.success() {
        bail!(
            "takeoff failed: {}",
            String::from_utf8_lossy(&takeoff.stderr)
        );
    }
    step(
        &format!("real flight with {controller}: flying for {seconds} s (real time)"),
        started,
    );
    let deadline = Instant::now() + Duration::from_secs(seconds + 60);
    let status = loop {
        if let Some(s) = up.0.try_wait()? {
            break s;
        }
        if Instant::now() > deadline {
            bail!(
                "the {controller} flight did not end; see {}",
                up_log.display()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    if !status.success() {
        bail!(
            "the {controller} flight failed ({status}):\n{}",
            std::fs::read_to_string(&up_log).unwrap_or_default()
        );
    }
    althold_recorder::mcap_io::read(&run)
}

/// (variances, powers) of (Δu, e, φ) over the flight.
fn table_indexes(
    rec: &althold_recorder::mcap_io::Recording,
    skip: u64,
) -> Result<([f64; 3], [f64; 3])> {
    let cfg = rec.config()?;
    let meas: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
    let cmds: Vec<_> = rec.gnc_commands.iter().map(|(_, c)| *c).collect();
    // The whole flight as one segment, its reference steps included: the paper's Table 2 is
    // "computed based on the registered flight data".
    let segs = indexes::segments(
        &meas,
        &cmds,
        &[],
        cfg.controller.gmvss.ny,
        cfg.controller.gmvss.lambda,
        skip,
    );
    let s = segs.first().context("the flight has no sample to index")?;
    Ok(([s.var_du, s.var_e, s.var_phi], [s.ms_du, s.ms_e, s.ms_phi]))
}

/// One figure per window of `rec`, `fig<n>-<controller>.png` in `out`: (n, end of the window
/// in s or the whole flight, what it shows).
fn draw(
    rec: &althold_recorder::mcap_io::Recording,
    out: &Path,
    controller: &str,
    windows: [(u32, Option<f64>, &str); 2],
    figures: &mut Vec<PathBuf>,
) -> Result<()> {
    for (fig, to_s, what) in windows {
        let path = out.join(format!("fig{fig}-{controller}.png"));
        let window = plot::Window { from_s: 0.0, to_s };
        let title = format!("Fig. {fig} ({controller}): {what}");
        plot::plot(rec, &path, window, &title, (1400, 1000))?;
        figures.push(path);
    }
    Ok(())
}

const VARIANCES: [&str; 3] = ["σ²Δu", "σ²[y(k+Ny) − y_r(k)]", "σ²φ"];
const POWERS: [&str; 3] = ["E[Δu²]", "E[(y(k+Ny) − y_r(k))²]", "E[φ²]"];

/// A table of ours next to the paper's: rows `names`, columns P and GMVSS.
fn table(md: &mut String, names: [&str; 3], ours: &[[f64; 3]; 2], paper: &[[f64; 3]; 2]) {
    let _ = writeln!(
        md,
        "| index | P | paper P | | GMVSS | paper GMVSS | |\n|---|---|---|---|---|---|---|"
    );
    for j in 0..3 {
        let _ = writeln!(
            md,
            "| {} | {:.5} | {:.5} | {} | {:.5} | {:.5} | {} |",
            names[j],
            ours[0][j],
            paper[0][j],
            rel(ours[0][j], paper[0][j]),
            ours[1][j],
            paper[1][j],
            rel(ours[1][j], paper[1][j])
        );
    }
}

fn rel(ours: f64, paper: f64) -> String {
    format!("{:+.0} %", (ours / paper - 1.0) * 100.0)
}

/// The report's folder, new (a report is never overwritten), and its title.
fn start_report(out: &Path) -> Result<String> {
    if out.join("REPORT.md").exists() {
        bail!(
            "{} already holds a report; choose another --out",
            out.display()
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut md = String::from("# The paper, reproduced by althold\n\n");
    let _ = writeln!(
        md,
        "Silveira et al., *Predictive Minimum Variance Control: a Case Study on Wireless Altitude \
         Hold Autopilot*. Made by `althold paper` ({}, git {}).\n",
        env!("CARGO_PKG_VERSION"),
        althold_recorder::GIT_COMMIT
    );
    Ok(md)
}

/// Table 1: lockstep graphs of P and GMVSS, seeds 1..5, against the paper's; whether σ²Δu and
/// σ²φ are within ±30 % of it for both.
fn table_1_section(
    md: &mut String,
    cfg: &GraphConfig,
    out: &Path,
) -> Result<([[f64; 3]; 2], bool)> {
    let grid = Grid {
        base: cfg.clone(),
        seeds: (1..=5).collect(),
        variants: vec![Variant::P, Variant::Gmvss],
        ny: vec![25],
        lambda: vec![5.0],
        loss_pct: vec![0.0],
        scenarios: vec![String::new()],
        steps: 3000,
        skip: 500,
    };
    let jobs = std::thread::available_parallelism().map_or(1, |n| n.get());
    let t1_dir = out.join("table1");
    sweep::sweep(&grid, &t1_dir, jobs, false)?;
    let rows = sweep::existing_rows(&t1_dir.join("sweep.csv"))?;
    let mut table_1 = [[0.0; 3]; 2];
    for (i, name) in ["p", "gmvss"].iter().enumerate() {
        let rs: Vec<_> = rows.iter().filter(|r| r.controller == *name).collect();
        if rs.len() != 5 {
            bail!("Table 1: {} runs of {name}, expected 5", rs.len());
        }
        let n = rs.len() as f64;
        table_1[i] = [
            rs.iter().map(|r| r.var_du).sum::<f64>() / n,
            rs.iter().map(|r| r.var_e).sum::<f64>() / n,
            rs.iter().map(|r| r.var_phi).sum::<f64>() / n,
        ];
    }
    let within = |ours: f64, paper: f64| (ours / paper - 1.0).abs() <= 0.3;
    let table_1_within_30pct = (0..2)
        .all(|i| within(table_1[i][0], TABLE_1[i][0]) && within(table_1[i][2], TABLE_1[i][2]));
    let _ = writeln!(
        md,
        "## Table 1: simulation (lockstep graphs of the real processes, seeds 1..5, 3000 samples, k ≥ 500, means)\n"
    );
    table(md, VARIANCES, &table_1, &TABLE_1);
    let _ = writeln!(
        md,
        "\nσ²Δu and σ²φ within ±30 % of the paper for both controllers: **{}**.\n",
        if table_1_within_30pct { "yes" } else { "NO" }
    );
    Ok((table_1, table_1_within_30pct))
}

/// The design's section: L, F and R against eq. 26/27, and the law's own poles.
fn design_section(md: &mut String, d: &althold_controller::gmvss::Design, l: &[f64], f: &[f64]) {
    let _ = writeln!(md, "## Design (Ny = 25, λ = 5)\n");
    let _ = writeln!(md, "| | althold | paper (eq. 26/27) |\n|---|---|---|");
    let v = |x: &[f64]| {
        x.iter()
            .map(|v| format!("{v:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let _ = writeln!(md, "| L | {} | {} |", v(l), v(&PAPER_L));
    let _ = writeln!(md, "| F | {} | {} |", v(f), v(&PAPER_F));
    let _ = writeln!(
        md,
        "| R(q⁻¹) | degree {} | degree 24 (values omitted in the paper) |\n",
        d.r.len() - 1
    );
    let _ = writeln!(
        md,
        "The law's own poles (roots of (r0 + λ) q^(Ny−1) + r1 q^(Ny−2) + …): largest |pole| \
         {:.4}{}\n",
        d.controller_pole_radius(),
        if d.controller_pole_radius() > 1.0 {
            ", outside the unit circle: the controller alone is unstable, the loop is not \
             (Table 1); smaller λ or longer Ny go further (`althold sweep`)"
        } else {
            ""
        }
    );
}

/// Runs everything into `out` (created; it must not hold an earlier report); without the
/// real-time flights when `flight_s` is `None` (the lockstep parts only, which a rerun
/// reproduces byte for byte).
pub fn paper(out: &Path, flight_s: Option<u64>) -> Result<Paper> {
    let started = Instant::now();
    let mut md = start_report(out)?;
    let cfg = GraphConfig::default();

    // The design.
    step("the GMVSS design (eq. 11-14)", started);
    let d = althold_controller_node::gmvss_design(&cfg)?;
    let (l, f) = (d.l.as_slice().to_vec(), d.f.as_slice().to_vec());
    design_section(&mut md, &d, &l, &f);

    // Table 1 and Figs 3-4: lockstep graphs.
    step("Table 1: lockstep graphs, P and GMVSS, seeds 1..5", started);
    let (table_1, table_1_within_30pct) = table_1_section(&mut md, &cfg, out)?;
    step(
        "Figs 3-4: lockstep flights of P and GMVSS (seed 1)",
        started,
    );
    let mut figures = Vec::new();
    // The graph's name is in its recording: a fixed one keeps a rerun's recordings the same
    // bytes. The lock makes two `paper`s on one machine take turns with it.
    let lock = std::fs::File::create(std::env::temp_dir().join("althold-paper-sim.lock"))?;
    lock.lock()
        .context("cannot lock the lockstep flights' graph name")?;
    for controller in ["gmvss", "p"] {
        let run = out.join(format!("sim-{controller}"));
        let log = out.join(format!("sim-{controller}.log"));
        let status = althold(
            &[
                "up",
                "--lockstep",
                "--steps",
                "3000",
                "--seed",
                "1",
                "--controller",
                controller,
                "--name",
                &format!("paper-sim-{controller}"),
                "--record",
                &run.to_string_lossy(),
            ],
            &log,
        )?
        .wait()?;
        if !status.success() {
            bail!(
                "the lockstep {controller} flight failed; see {}",
                log.display()
            );
        }
        let rec = althold_recorder::mcap_io::read(&run)?;
        let windows = [
            (3, None, "altitude hold, simulation"),
            (4, Some(20.0), "the transient, simulation"),
        ];
        draw(&rec, out, controller, windows, &mut figures)?;
    }
    drop(lock);
    let _ = writeln!(
        md,
        "Fig. 3 (whole flight) and Fig. 4 (first 20 s): `fig3-gmvss.png`, `fig3-p.png`, `fig4-gmvss.png`, `fig4-p.png`.\n"
    );

    // Table 2 and Figs 5-6: real flights.
    let t2 = match flight_s {
        Some(flight_s) => Some(table_2(
            out,
            flight_s,
            &cfg,
            &mut md,
            &mut figures,
            started,
        )?),
        None => {
            let _ = writeln!(
                md,
                "## Table 2 analogue: \"real flights\"\n\nNot flown (`--no-flights`).\n"
            );
            None
        }
    };
    let seconds = started.elapsed().as_secs_f64();
    let _ = writeln!(md, "Made in {seconds:.0} s.");
    std::fs::write(out.join("REPORT.md"), &md)?;
    step(
        &format!("done: {}", out.join("REPORT.md").display()),
        started,
    );
    Ok(Paper {
        out: out.to_path_buf(),
        l,
        f,
        r_degree: d.r.len() - 1,
        table_1,
        table_1_within_30pct,
        table_2: t2.as_ref().map(|t| t.variance),
        table_2_power: t2.as_ref().map(|t| t.power),
        table_2_direction: t2.as_ref().is_some_and(|t| t.direction_power),
        table_2_direction_variance: t2.as_ref().is_some_and(|t| t.direction_variance),
        steady_state_error_m: t2.as_ref().map(|t| t.steady_state_error_m),
        p_error_over_2x_gmvss: t2.as_ref().is_some_and(|t| t.p_error_over_2x_gmvss),
        identification: t2.as_ref().and_then(|t| t.identification.clone()),
        figures,
        seconds,
    })
}

/// The identification of the `real-flight` drone and GMVSS designed on what was found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Identification {
    /// The loop delay found (the scenario's: 7, one sample more than the model's 6).
    pub d: usize,
    /// b21 and the velocity loop's static gain b21 / (1 − a22) found, and the scenario's own.
    pub b21: f64,
    pub b21_true: f64,
    pub static_gain: f64,
    pub static_gain_true: f64,
    /// The thrust offset found (the scenario's is −0.05 draining by 0.0002/s).
    pub thrust_offset: f64,
    pub nrmse_pct: f64,
    pub nrmse_one_step_pct: f64,
    /// Why GMVSS on the identified model was not flown (its design failed the closed-loop
    /// check); None when it flew.
    pub refused: Option<String>,
    /// GMVSS on the identified model: variances and powers of (Δu, e, φ).
    pub variance: Option<[f64; 3]>,
    pub power: Option<[f64; 3]>,
    /// Lower than P on all three as variances; as powers.
    pub below_p_variance: bool,
    pub below_p_power: bool,
    /// u's oscillation in each flight (P, GMVSS on the paper's model, on the identified one):
    /// the spectral peak between 0.2 and 3 Hz and the share of that band within ±0.1 Hz of it.
    pub u_peak_hz: Vec<f64>,
    pub u_peak_share: Vec<f64>,
}

/// The excitation of the identification flight (±0.3 keeps the paper's drone within 0.17 m of
/// its reference under P) and its reference: steps wide enough for a free-run fit.
const ID_EXCITE: &str = "prbs:0.3:p=0.5";
const ID_PROFILE: &str = "steps:1,2,0.8,1.6@30s";

/// The spectral peak of `u` (mean removed) between 0.2 and 3 Hz — above the reference profile's
/// steps (20–30 s apart), where a limit cycle of a few seconds sits — and the share of that
/// band's periodogram within ±0.1 Hz of it: about 0.07 for white noise, large for a cycle.
fn oscillation(u: &[f64], ts_s: f64) -> (f64, f64) {
    let mean = u.iter().sum::<f64>() / u.len().max(1) as f64;
    let freqs: Vec<f64> = (20..=300).map(|i| i as f64 / 100.0).collect();
    let power: Vec<f64> = freqs
        .iter()
        .map(|f| {
            let w = std::f64::consts::TAU * f * ts_s;
            let (mut re, mut im) = (0.0, 0.0);
            for (k, x) in u.iter().enumerate() {
                let (sin, cos) = (w * k as f64).sin_cos();
                re += (x - mean) * cos;
                im -= (x - mean) * sin;
            }
            re * re + im * im
        })
        .collect();
    let (peak, _) =
        power.iter().enumerate().fold(
            (0, f64::MIN),
            |b, (i, p)| if *p > b.1 { (i, *p) } else { b },
        );
    let total: f64 = power.iter().sum();
    let near: f64 = freqs
        .iter()
        .zip(&power)
        .filter(|(f, _)| (**f - freqs[peak]).abs() <= 0.1 + 1e-9)
        .map(|(_, p)| p)
        .sum();
    (freqs[peak], near / total)
}

/// u as commanded over `rec` from sample `skip` on.
fn commanded_u(rec: &althold_recorder::mcap_io::Recording, skip: u64) -> Vec<f64> {
    rec.gnc_commands
        .iter()
        .filter(|(_, c)| c.seq >= skip && c.flags & althold_wire::sample::command_flags::NOOP == 0)
        .map(|(_, c)| c.u)
        .collect()
}

/// The identification flight of the `real-flight` drone, `althold identify` on it, Fig. 2, and
/// GMVSS designed on the model found, flown on the same drone and profile as P and GMVSS.
fn identification(
    out: &Path,
    flight_s: u64,
    skip: u64,
    p_variance: &[f64; 3],
    p_power: &[f64; 3],
    figures: &mut Vec<PathBuf>,
    started: Instant,
) -> Result<(Identification, Option<althold_recorder::mcap_io::Recording>)> {
    use althold_analysis::identify;
    let mut cfg = real_flight_config();
    cfg.controller.kind = "p".into();
    cfg.controller.profile = ID_PROFILE.into();
    cfg.excite.signal = ID_EXCITE.into();
    // Twice a flight: identification wants samples more than the indexes do.
    let rec = fly_real_flight("identification", &cfg, out, 2 * flight_s, started)?;
    step(
        "identifying the real-flight drone (althold identify)",
        started,
    );
    let opts = identify::Options {
        d: None,
        from_k: skip,
        drone_id: None,
        offset: true,
        method: identify::Method::Pem,
    };
    let f = identify::flight(&rec, &opts)?;
    let id = identify::identify(&f, &opts, cfg.model.ts_s, &cfg.model, None)?;
    std::fs::write(out.join("identified.txt"), id.render())?;
    std::fs::write(
        out.join("identified.toml"),
        id.model_toml("the identification flight")?,
    )?;
    let fig2 = out.join("fig2-identified.png");
    identify::draw_fig2(
        &id,
        &f,
        &fig2,
        "Fig. 2: vertical thrust to altitude model validation (real-flight drone)",
    )?;
    figures.push(fig2);
    // The scenario's own velocity loop (plant-sim: the pole a → a^(1/f), b keeping the static
    // gain b / (1 − a), times the gain).
    let plant = cfg.plant.effective()?;
    let a22 = cfg.model.a[1][1];
    let a22_true = a22.powf(1.0 / plant.time_constant);
    let static_true = plant.gain * cfg.model.b[1] / (1.0 - a22);
    let b21_true = static_true * (1.0 - a22_true);
    let mut fly = real_flight_config();
    fly.controller.kind = "gmvss".into();
    fly.model = id.model();
    fly.plant.model = Some(cfg.model.clone());
    let refused = crate::sim::tuning_check(&fly).err().map(|r| r.0);
    let (variance, power, rec_id) = match &refused {
        Some(why) => {
            step(
                &format!("GMVSS on the identified model refused: {why}"),
                started,
            );
            (None, None, None)
        }
        None => {
            let r = fly_real_flight("gmvss-identified", &fly, out, flight_s, started)?;
            let (v, p) = table_indexes(&r, skip)?;
            (Some(v), Some(p), Some(r))
        }
    };
    let below =
        |ours: Option<[f64; 3]>, p: &[f64; 3]| ours.is_some_and(|o| (0..3).all(|j| o[j] < p[j]));
    let ident = Identification {
        d: id.d,
        b21: id.theta2[2],
        b21_true,
        static_gain: id.theta2[2] / (1.0 - id.theta2[1]),
        static_gain_true: static_true,
        thrust_offset: id.thrust_offset.unwrap_or(0.0),
        nrmse_pct: id.nrmse_pct,
        nrmse_one_step_pct: id.nrmse_one_step_pct,
        refused,
        variance,
        power,
        below_p_variance: below(variance, p_variance),
        below_p_power: below(power, p_power),
        u_peak_hz: Vec::new(),
        u_peak_share: Vec::new(),
    };
    Ok((ident, rec_id))
}

/// The report's section on identify → design → fly.
fn identification_section(
    md: &mut String,
    id: &Identification,
    variance: &[[f64; 3]; 2],
    power: &[[f64; 3]; 2],
) {
    let pct = |a: f64, b: f64| format!("{:+.1} %", (a / b - 1.0) * 100.0);
    let _ = writeln!(
        md,
        "## Identify, design, fly (sec. 3.1, Fig. 2)\n\nThe `real-flight` drone flown by P with \
         `--excite {ID_EXCITE}` on the profile `{ID_PROFILE}` (twice a flight's length), then \
         `althold identify --offset` on it (`identified.txt`, `identified.toml`): loop delay \
         d = **{}** (the model's 6 plus the scenario's extra sample), b21 {:.4} against the \
         scenario's {:.4} ({}), the velocity loop's static gain {:.4} against {:.4} ({}), a \
         thrust offset of {:+.4} (the scenario's: −0.05, draining by 0.0002/s). Fig. 2 \
         (`fig2-identified.png`): free-run NRMSE {:.1} %, one step ahead {:.1} %.\n",
        id.d,
        id.b21,
        id.b21_true,
        pct(id.b21, id.b21_true),
        id.static_gain,
        id.static_gain_true,
        pct(id.static_gain, id.static_gain_true),
        id.thrust_offset,
        id.nrmse_pct,
        id.nrmse_one_step_pct
    );
    let Some((v, p)) = id.variance.zip(id.power) else {
        let _ = writeln!(
            md,
            "GMVSS designed on the identified model was **not flown**: {}\n",
            id.refused.as_deref().unwrap_or("no result")
        );
        return;
    };
    let _ = writeln!(
        md,
        "GMVSS designed on the identified model (Ny = 25, λ = 5), flown on the same drone and \
         profile:\n\n| index | P | GMVSS, paper's model | GMVSS, identified model |\n\
         |---|---|---|---|"
    );
    for (names, t, ours) in [(VARIANCES, variance, v), (POWERS, power, p)] {
        for j in 0..3 {
            let _ = writeln!(
                md,
                "| {} | {:.5} | {:.5} | {:.5} |",
                names[j], t[0][j], t[1][j], ours[j]
            );
        }
    }
    let yes = |b: bool| if b { "yes" } else { "NO" };
    let _ = writeln!(
        md,
        "\nGMVSS on the identified model lower than P on all three: as variances **{}**, as \
         powers {}.\n\nu's oscillation (its spectral peak between 0.2 and 3 Hz, above the \
         profile's steps, and the share of that band's power within ±0.1 Hz of it; white noise \
         gives about 0.07, a limit cycle much more):\n\n| flight | peak | share |\n|---|---|---|",
        yes(id.below_p_variance),
        yes(id.below_p_power)
    );
    for (i, name) in ["P", "GMVSS, paper's model", "GMVSS, identified model"]
        .iter()
        .enumerate()
    {
        if let (Some(hz), Some(share)) = (id.u_peak_hz.get(i), id.u_peak_share.get(i)) {
            let _ = writeln!(md, "| {name} | {hz:.2} Hz | {share:.2} |");
        }
    }
    let _ = writeln!(
        md,
        "\nFigs. 5 and 6 for it: `fig5-gmvss-identified.png`, `fig6-gmvss-identified.png`.\n"
    );
}

/// What the two real flights measured.
struct Table2 {
    identification: Option<Identification>,
    variance: [[f64; 3]; 2],
    power: [[f64; 3]; 2],
    direction_power: bool,
    direction_variance: bool,
    steady_state_error_m: [f64; 2],
    p_error_over_2x_gmvss: bool,
}

/// Table 2 and Figs 5-6: P, then GMVSS, flown in real time; their section of the report.
fn table_2(
    out: &Path,
    flight_s: u64,
    cfg: &GraphConfig,
    md: &mut String,
    figures: &mut Vec<PathBuf>,
    started: Instant,
) -> Result<Table2> {
    step(
        "Table 2: real-time flights through the gateway and the emulator",
        started,
    );
    let mut variance = [[0.0; 3]; 2];
    let mut power = [[0.0; 3]; 2];
    let mut ss = [0.0; 2];
    // The takeoff and first climb left out: 10 s.
    let skip = (10.0 / cfg.model.ts_s) as u64;
    let mut u_flown = Vec::new();
    for (i, controller) in ["p", "gmvss"].iter().enumerate() {
        let rec = real_flight(controller, out, flight_s, started)?;
        u_flown.push(commanded_u(&rec, skip));
        (variance[i], power[i]) = table_indexes(&rec, skip)?;
        ss[i] = steady_state_error(&rec);
        let windows = [
            (5, None, "altitude hold, real flight"),
            (6, Some(25.0), "the transient, real flight"),
        ];
        draw(&rec, out, controller, windows, figures)?;
        let r = report::build(&rec, skip)?;
        std::fs::write(
            out.join(format!("real-flight-{controller}.txt")),
            report::render(&r),
        )?;
    }
    let (mut ident, rec_id) = identification(
        out,
        flight_s,
        skip,
        &variance[0],
        &power[0],
        figures,
        started,
    )?;
    if let Some(rec) = &rec_id {
        u_flown.push(commanded_u(rec, skip));
        let windows = [
            (
                5,
                None,
                "altitude hold, GMVSS designed on the identified model",
            ),
            (
                6,
                Some(25.0),
                "the transient, GMVSS on the identified model",
            ),
        ];
        draw(rec, out, "gmvss-identified", windows, figures)?;
    }
    for u in &u_flown {
        let (hz, share) = oscillation(u, cfg.model.ts_s);
        ident.u_peak_hz.push(hz);
        ident.u_peak_share.push(share);
    }
    let lower = |t: &[[f64; 3]; 2]| (0..3).all(|j| t[1][j] < t[0][j]);
    let (direction_power, direction_variance) = (lower(&power), lower(&variance));
    let p_error_over_2x_gmvss = ss[0] > 2.0 * ss[1];
    let _ = writeln!(
        md,
        "## Table 2 analogue: \"real flights\"\n\nThe drone is `plant.scenario = \"real-flight\"` \
         (not its model: 15 % less thrust gain, a 30 % slower velocity loop, one more sample of \
         delay, a thrust offset of −0.05 draining by 0.0002/s, ground effect below 0.3 m), flown \
         by `althold emulate-drone` in real time; the graph flies it through the gateway over UDP \
         and the Wi-Fi delays (130 ms down, 195 ms up), P and GMVSS on the same reference profile \
         (`fig5`: 1, 1.5, 0.7, 1.2, 1 m, 20 s each), {flight_s} s each, indexes over the flight \
         after its first 10 s.\n\n\
         **How σ² is read.** The paper calls σ²[y(k+Ny) − y_r(k)] \"the power of the error\" \
         (sec. 4.2) and says P's lack of asymptotic tracking \"becomes clear\" in the real \
         flights. A power, E[x²] about zero, counts a steady-state offset; a variance, about the \
         mean, does not. Its Table 2 reads as a power: P's σ²e grew from 0.00364 (Table 1) to \
         0.00876, what an offset of √(0.00876 − 0.00364) = 0.072 m adds; P's offset here is \
         {:.3} m. Both readings are below (they differ only by the squared means; σ²Δu's mean is \
         ~0); the paper's direction is checked on the powers, and on the variances for \
         comparison.\n",
        ss[0]
    );
    table(md, VARIANCES, &variance, &TABLE_2);
    let _ = writeln!(md, "\nAs powers (E[x²]):\n");
    table(md, POWERS, &power, &TABLE_2);
    let yes = |b: bool| if b { "yes" } else { "NO" };
    let _ = writeln!(
        md,
        "\nGMVSS lower than P on all three, as in the paper: as powers **{}**; as variances {}.\n\n\
         Steady-state error (|mean(y − y_r)| over the second half of each step): P {:.4} m, \
         GMVSS {:.4} m; P's more than twice GMVSS's (the paper: P \"can not guarantee asymptotic \
         reference tracking\"): **{}**.\n\nFig. 5 (whole flight) and Fig. 6 (first 25 s): \
         `fig5-p.png`, `fig5-gmvss.png`, `fig6-p.png`, `fig6-gmvss.png`; each flight's `althold \
         report` is in `real-flight-<controller>.txt`.\n",
        yes(direction_power),
        yes(direction_variance),
        ss[0],
        ss[1],
        yes(p_error_over_2x_gmvss)
    );
    identification_section(md, &ident, &variance, &power);
    Ok(Table2 {
        identification: Some(ident),
        variance,
        power,
        direction_power,
        direction_variance,
        steady_state_error_m: ss,
        p_error_over_2x_gmvss,
    })
}
