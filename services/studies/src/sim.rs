//! The whole simulated graph stepped in one process, with no IPC: the same plant, link and
//! controller implementations as the processes ([`PlantTask`], [`LinkTask`], [`Host`]), in the
//! lockstep protocol's order ([`lockstep`]). It is the reference the
//! multi-process graph must match sample for sample, and what `althold design` uses for its
//! closed-loop check.

use althold_config::config::GraphConfig;
use althold_controller_node::{Host, Refused};
use althold_link::task::LinkTask;
use althold_plant_sim::PlantTask;
use althold_runtime::lockstep::{self, Stepped};
use althold_wire::sample::{Command, Measurement};
use anyhow::{Context, Result};

#[derive(Debug, Clone, Default)]
pub struct SimRun {
    /// Drone-side measurements, seq 0..steps.
    pub measurements: Vec<Measurement>,
    /// Ground-side commands, in the order the controller produced them.
    pub commands: Vec<Command>,
}

/// Runs `steps` plant samples of `cfg`: the plant, link and controller implementations the
/// processes run, stepped in the lockstep protocol's order ([`lockstep::step`]).
pub fn simulate(cfg: &GraphConfig, steps: u64) -> Result<SimRun> {
    let ts = cfg.model.ts_ns();
    let mut plant = PlantTask::new(cfg)?;
    let mut link = LinkTask::new(cfg)?;
    let mut host = Host::new(cfg)?;
    host.set_sync_check(tuning_check);
    let mut run = SimRun::default();
    let mut answers = Vec::with_capacity(4);
    for k in 0..steps {
        let (p, l, h) = (&mut plant, &mut link, &mut host);
        lockstep::step(k, ts, p, l, h, &mut answers, &mut |s| match s {
            Stepped::Measurement(m) => run.measurements.push(m),
            Stepped::Command(c) => run.commands.push(c),
        });
    }
    Ok(run)
}

/// Noise-free step response 0 → y_r of the configured loop.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StepCheck {
    pub controller: String,
    pub loop_delay_samples: u64,
    pub steps: u64,
    pub peak_m: f64,
    pub peak_k: u64,
    pub final_m: f64,
    /// Final value within 2 % of the reference and the last 10 % of the run within ±0.01 m of it.
    pub settled: bool,
}

pub fn step_check(cfg: &GraphConfig, steps: u64) -> Result<StepCheck> {
    let mut quiet = cfg.clone();
    quiet.plant.noise = false;
    let run = simulate(&quiet, steps)?;
    let y: Vec<f64> = run.measurements.iter().map(|m| m.y_true_m).collect();
    let (peak_k, peak) =
        y.iter().enumerate().fold(
            (0, f64::MIN),
            |acc, (k, v)| if *v > acc.1 { (k, *v) } else { acc },
        );
    let final_m = *y.last().unwrap_or(&f64::NAN);
    let tail = &y[y.len() - y.len() / 10..];
    let settled_value = tail.iter().all(|v| (v - final_m).abs() < 0.01);
    let reference = cfg.controller.reference_m;
    Ok(StepCheck {
        controller: cfg.controller.kind.clone(),
        loop_delay_samples: cfg.link.loop_delay_samples(cfg.model.ts_ns()),
        steps,
        peak_m: peak,
        peak_k: peak_k as u64,
        final_m,
        settled: settled_value && (final_m - reference).abs() <= 0.02 * reference.abs().max(1e-9),
    })
}

/// What the closed-loop check of a tuning runs: GMVSS with the config's model, tuning and
/// reference, on the model itself (no scenario), over a link with only its base delays (no jitter, loss or duplicates: the check
/// is of the design, not of one random draw of the link), and no scheduled change or excitation.
pub fn check_config(cfg: &GraphConfig) -> Result<GraphConfig> {
    let mut g = cfg.clone();
    g.controller.kind = "gmvss".into();
    g.schedule.clear();
    g.excite = Default::default();
    // The design is checked as it is: no estimator redesigning it during its own check.
    g.controller.adaptive = Default::default();
    // The design is checked against the model it was designed for, not a scenario's drone.
    g.plant = althold_config::config::PlantConfig {
        y0_m: cfg.plant.y0_m,
        noise: cfg.plant.noise,
        ..Default::default()
    };
    g.link.uplink = format!("delay {}us", cfg.link.uplink_spec()?.delay_ns / 1000);
    g.link.downlink = format!("delay {}us", cfg.link.downlink_spec()?.delay_ns / 1000);
    Ok(g)
}

/// The closed-loop check of the GMVSS tuning in `cfg` (the one `althold design` prints): the
/// noise-free step response must settle on the reference. `Err` says why it does not.
pub fn tuning_check(cfg: &GraphConfig) -> Result<(), Refused> {
    let g = check_config(cfg).map_err(|e| Refused(format!("{e:#}")))?;
    let c = step_check(&g, 3000).map_err(|e| Refused(format!("{e:#}")))?;
    if c.settled {
        return Ok(());
    }
    Err(Refused(format!(
        "Ny = {}, lambda = {} fails the closed-loop check: the noise-free step 0 -> {} m with loop \
         delay d = {} does not settle (peak {:.3} m at k = {}, final {:.3} m; see `althold design`)",
        g.controller.gmvss.ny,
        althold_wire::number(g.controller.gmvss.lambda),
        g.controller.reference_m,
        c.loop_delay_samples,
        c.peak_m,
        c.peak_k,
        c.final_m
    )))
}

/// Every GMVSS tuning a run would fly: the config's own, then each scheduled retune in sample
/// order (a retune that leaves out Ny or λ keeps the one in force). Each must pass
/// [`tuning_check`].
pub fn check_tunings(cfg: &GraphConfig) -> anyhow::Result<()> {
    use althold_config::config::Action;
    tuning_check(cfg).context("controller.gmvss")?;
    let mut schedule: Vec<_> = cfg.schedule.iter().collect();
    schedule.sort_by_key(|a| a.at);
    let mut g = cfg.clone();
    for a in schedule {
        if let Ok(Action::Tune { ny, lambda }) = Action::parse(&a.action) {
            g.controller.gmvss.ny = ny.unwrap_or(g.controller.gmvss.ny);
            g.controller.gmvss.lambda = lambda.unwrap_or(g.controller.gmvss.lambda);
            tuning_check(&g).with_context(|| format!("scheduled tune at k = {}", a.at))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use althold_analysis::indexes;

    fn with(kind: &str, seed: u64) -> GraphConfig {
        let mut c = GraphConfig::default();
        c.controller.kind = kind.into();
        c.graph.seed = seed;
        c
    }

    #[test]
    fn unsettled_tunings_are_refused_and_the_paper_tuning_passes() {
        let mut c = with("gmvss", 1);
        assert!(tuning_check(&c).is_ok());
        c.controller.gmvss.ny = 2;
        c.controller.gmvss.lambda = 0.0;
        let e = tuning_check(&c).unwrap_err();
        assert!(e.0.contains("does not settle"), "{e}");
        let mut s = with("gmvss", 1);
        s.schedule.push(
            althold_config::config::ScheduledAction::parse_at("100:tune=ny=1,lambda=0").unwrap(),
        );
        let e = check_tunings(&s).unwrap_err().to_string();
        assert!(e.contains("k = 100"), "{e}");
    }

    /// A step in the command reaches y exactly d = 6 samples later (default config, lockstep order).
    #[test]
    fn command_step_reaches_y_after_the_loop_delay() {
        let mut cfg = with("openloop", 1);
        cfg.plant.noise = false;
        cfg.controller.openloop = althold_config::config::OpenLoopConfig {
            u0: 0.0,
            u1: 0.5,
            step_at: 30,
        };
        let d = cfg.link.loop_delay_samples(cfg.model.ts_ns());
        assert_eq!(d, 6);
        let run = simulate(&cfg, 60).unwrap();
        let first_moved = run
            .measurements
            .iter()
            .position(|m| m.y_true_m != 0.0)
            .unwrap() as u64;
        assert_eq!(first_moved, 30 + d, "u(30) must first show in y(36)");
        // And the other way: with 10 ms more on the uplink the command misses a tick: d = 7.
        cfg.link.uplink = "delay 205ms".into();
        let run = simulate(&cfg, 60).unwrap();
        let first_moved = run
            .measurements
            .iter()
            .position(|m| m.y_true_m != 0.0)
            .unwrap();
        assert_eq!(first_moved, 37);
    }

    #[test]
    fn noise_free_step_responses_match_design_md() {
        let g = step_check(&with("gmvss", 1), 3000).unwrap();
        // DESIGN.md: GMVSS peaks ≈ 1.14 m near k ≈ 105 and tracks 1 m.
        assert!((g.peak_m - 1.14).abs() < 0.02, "{g:?}");
        assert!((g.peak_k as i64 - 105).abs() <= 10, "{g:?}");
        assert!(g.settled && (g.final_m - 1.0).abs() < 1e-3, "{g:?}");
        // P settles ≈ 0.987 m (steady-state error of a type-0 loop).
        let p = step_check(&with("p", 1), 3000).unwrap();
        assert!((p.final_m - 0.987).abs() < 0.002, "{p:?}");
    }

    fn std_dev(v: &[f64]) -> f64 {
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
    }

    /// Issue 4, acceptance 1 in one process: at each switch |u(k) − u(k−1)| is within 3σ of the
    /// outgoing controller's Δu over the 100 samples before.
    #[test]
    fn switches_are_bumpless_within_three_sigma() {
        for seed in 1..=5 {
            let mut cfg = with("gmvss", seed);
            for (at, action) in [(1500, "switch=p"), (2200, "switch=gmvss")] {
                cfg.schedule.push(althold_config::config::ScheduledAction {
                    at,
                    action: action.into(),
                });
            }
            let run = simulate(&cfg, 3000).unwrap();
            let u: Vec<f64> = run.commands.iter().map(|c| c.u).collect();
            for k in [1500usize, 2200] {
                assert_ne!(run.commands[k].controller, run.commands[k - 1].controller);
                let du: Vec<f64> = (k - 100..k).map(|j| u[j] - u[j - 1]).collect();
                let bound = 3.0 * std_dev(&du);
                let jump = (u[k] - u[k - 1]).abs();
                assert!(
                    jump <= bound,
                    "seed {seed}, k {k}: |du| {jump:.4} > 3 sigma {bound:.4}"
                );
            }
        }
    }

    /// Without the transfer bias, switching to P jumps (the bound above is not trivially met).
    #[test]
    fn a_hard_switch_to_p_would_bump() {
        let mut cfg = with("gmvss", 1);
        cfg.controller.p.bumpless_tau_s = 0.0;
        cfg.controller.reference_m = 1.0;
        cfg.schedule.push(althold_config::config::ScheduledAction {
            at: 60,
            action: "switch=p".into(),
        });
        let run = simulate(&cfg, 100).unwrap();
        let u: Vec<f64> = run.commands.iter().map(|c| c.u).collect();
        let du: Vec<f64> = (20..60).map(|j| u[j] - u[j - 1]).collect();
        assert!(
            (u[60] - u[59]).abs() > 3.0 * std_dev(&du),
            "mid-transient, P's raw command differs"
        );
    }

    /// Issue 4, acceptance 3: retuning at runtime gives, after a settling window, the indexes of a
    /// run started with that tuning (same noise: same seed).
    #[test]
    fn retune_at_runtime_matches_a_fresh_run_after_settling() {
        let mut retuned = with("gmvss", 2);
        retuned
            .schedule
            .push(althold_config::config::ScheduledAction {
                at: 1000,
                action: "tune=ny=30,lambda=10".into(),
            });
        let mut fresh = with("gmvss", 2);
        fresh.controller.gmvss.ny = 30;
        fresh.controller.gmvss.lambda = 10.0;
        let a = simulate(&retuned, 4000).unwrap();
        let b = simulate(&fresh, 4000).unwrap();
        let events = [althold_wire::sample::ControlEvent {
            k: 1000,
            kind: althold_wire::sample::event_kind::RETUNE,
            ny: 30,
            lambda: 10.0,
            ..Default::default()
        }];
        let sa = indexes::segments(&a.measurements, &a.commands, &events, 25, 5.0, 1500);
        let sb = indexes::segments(&b.measurements, &b.commands, &[], 30, 10.0, 1500);
        assert_eq!((sa.len(), sb.len()), (1, 1));
        assert_eq!((sa[0].ny, sa[0].lambda), (30, 10.0));
        for (x, y) in [
            (sa[0].var_du, sb[0].var_du),
            (sa[0].var_e, sb[0].var_e),
            (sa[0].var_phi, sb[0].var_phi),
        ] {
            assert!((x / y - 1.0).abs() < 0.01, "{x:.4e} vs {y:.4e}");
        }
        // And the retune did change the loop: the old tuning gives other indexes.
        let old = simulate(&with("gmvss", 2), 4000).unwrap();
        let so = indexes::segments(&old.measurements, &old.commands, &[], 25, 5.0, 1500);
        assert!((so[0].var_du / sb[0].var_du - 1.0).abs() > 0.1);
    }

    /// Table 1 of DESIGN.md (mean of seeds 1..5, k ≥ 500, 3000 samples), ±30 %.
    #[test]
    fn table_1_in_process() {
        let expected = [
            ("gmvss", [1.0e-4, 1.8e-3, 4.3e-3]),
            ("p", [3.4e-3, 1.7e-3, 8.5e-2]),
        ];
        let mut du = [0.0; 2];
        for (i, (kind, want)) in expected.iter().enumerate() {
            let mut sum = [0.0; 3];
            for seed in 1..=5 {
                let run = simulate(&with(kind, seed), 3000).unwrap();
                let seg = indexes::segments(&run.measurements, &run.commands, &[], 25, 5.0, 500);
                assert_eq!(seg.len(), 1);
                sum[0] += seg[0].var_du / 5.0;
                sum[1] += seg[0].var_e / 5.0;
                sum[2] += seg[0].var_phi / 5.0;
            }
            for j in 0..3 {
                let ratio = sum[j] / want[j];
                assert!(
                    (0.7..=1.3).contains(&ratio),
                    "{kind} index {j}: {} vs {}",
                    sum[j],
                    want[j]
                );
            }
            du[i] = sum[0];
        }
        assert!(
            du[1] >= 20.0 * du[0],
            "GMVSS var(du) at least 20x below P's"
        );
    }
}

#[cfg(test)]
mod loss_tests {
    use super::*;

    /// (plant samples with k ≥ 500 outside ±0.2 m, max |y − 1|) under `spec` on both directions.
    fn out_of_band(loss_aware: bool, seed: u64, spec: &str) -> (usize, f64) {
        let mut cfg = GraphConfig::default();
        cfg.graph.seed = seed;
        // A spec with its own delay replaces the paper's (a repeated word is refused).
        let base = |d: &str| {
            if spec.contains("delay") {
                spec.to_string()
            } else {
                format!("delay {d} {spec}")
            }
        };
        cfg.link.uplink = base("195ms");
        cfg.link.downlink = base("130ms");
        cfg.controller.loss_aware = loss_aware;
        let run = simulate(&cfg, 3000).unwrap();
        let after = run.measurements.iter().filter(|m| m.seq >= 500);
        let dev: Vec<f64> = after.map(|m| (m.y_m - 1.0).abs()).collect();
        (
            dev.iter().filter(|d| **d > 0.2).count(),
            dev.iter().cloned().fold(0.0, f64::max),
        )
    }

    /// Issue 3, acceptance 4 in one process: 30 % loss both ways.
    #[test]
    fn loss_aware_gmvss_holds_the_band_where_naive_does_not() {
        for seed in 1..=3 {
            let (aware, max) = out_of_band(true, seed, "loss random 30%");
            assert_eq!(
                aware, 0,
                "seed {seed}: loss-aware left the band (max {max:.3} m)"
            );
            let (naive, _) = out_of_band(false, seed, "loss random 30%");
            assert!(
                naive > 2500 / 50,
                "seed {seed}: naive left the band only {naive} times"
            );
        }
    }

    /// Jitter makes the loop delay vary (6 or 7 samples); the loss-aware bookkeeping must not take
    /// that for loss (an earlier version assumed a fixed delay and left the band 700+ times here).
    #[test]
    fn jitter_is_not_mistaken_for_loss() {
        for spec in ["delay 195ms 2ms", "delay 195ms 20ms distribution normal"] {
            let mut cfg = GraphConfig::default();
            cfg.graph.seed = 4;
            cfg.link.uplink = spec.into();
            let run = simulate(&cfg, 3000).unwrap();
            let oob = run
                .measurements
                .iter()
                .filter(|m| m.seq >= 500 && (m.y_m - 1.0).abs() > 0.2)
                .count();
            assert_eq!(oob, 0, "{spec}");
        }
    }

    /// Duplicated and reordered samples are ignored by seq; the loop keeps working.
    #[test]
    fn duplicates_and_reordering_do_not_upset_the_loop() {
        let (oob, max) = out_of_band(true, 4, "delay 5ms 2ms duplicate 10% reorder 10%");
        assert_eq!(oob, 0, "max {max}");
    }
}

#[cfg(test)]
mod adaptive_tests {
    //! The self-tuning GMVSS's safety (issue 32), in process: samples that make the estimator
    //! wrong never fly a design that fails the closed-loop check, and the loop holds as well
    //! as it does without adaptation.
    use super::*;
    use althold_config::config::ScheduledAction;
    use althold_wire::sample::event_kind;

    /// The host behind a fault: from `from` for `len` samples the controller sees what a stuck
    /// sensor reports (the altitude it had when it stuck, zero velocity).
    struct Faulty {
        host: Host,
        stuck: Option<(u64, u64)>,
        held: Option<f64>,
        /// Every design the host flew after an `adapted` event, as the checks saw it.
        adapted: Vec<GraphConfig>,
        refused: Vec<String>,
        base: GraphConfig,
    }

    impl lockstep::Ground for Faulty {
        fn answer(&mut self, m: &Measurement) -> Command {
            let mut seen = *m;
            if let Some((from, len)) = self.stuck
                && (from..from + len).contains(&m.seq)
            {
                let y = *self.held.get_or_insert(m.y_m);
                seen.y_m = y;
                seen.vz_m_s = 0.0;
            }
            let c = self.host.answer(&seen);
            // The events of this sample come out with the next command: look at them now.
            let events = self.host.take_events();
            for e in &events {
                match e.kind {
                    event_kind::ADAPTED => {
                        let m = self.host.design_inputs();
                        let mut g = self.base.clone();
                        g.model.a = (0..2).map(|i| vec![m.a[(i, 0)], m.a[(i, 1)]]).collect();
                        g.model.b = vec![m.b[0], m.b[1]];
                        self.adapted.push(g);
                    }
                    event_kind::ADAPT_REFUSED => {
                        // The event says why in a code, the log in words.
                        assert_ne!(e.reason, 0, "a refusal without its reason");
                        self.refused.push(
                            self.host
                                .adaptive
                                .as_ref()
                                .map(|a| a.last_reason.clone())
                                .unwrap_or_default(),
                        )
                    }
                    _ => {}
                }
            }
            c
        }
    }

    /// Runs `cfg` for `steps` with the fault; (samples out of band by the true altitude outside
    /// the fault, the host's adapted designs, its refusals).
    fn fly(
        cfg: &GraphConfig,
        steps: u64,
        stuck: Option<(u64, u64)>,
    ) -> (usize, Vec<GraphConfig>, Vec<String>) {
        let ts = cfg.model.ts_ns();
        let mut plant = PlantTask::new(cfg).unwrap();
        let mut link = LinkTask::new(cfg).unwrap();
        let mut host = Host::new(cfg).unwrap();
        host.set_sync_check(tuning_check);
        let mut ground = Faulty {
            host,
            stuck,
            held: None,
            adapted: Vec::new(),
            refused: Vec::new(),
            base: cfg.clone(),
        };
        let mut answers = Vec::new();
        let mut out_of_band = 0;
        let mut y_r = cfg.controller.reference_m;
        for k in 0..steps {
            let mut ms = Vec::new();
            let mut cs = Vec::new();
            lockstep::step(
                k,
                ts,
                &mut plant,
                &mut link,
                &mut ground,
                &mut answers,
                &mut |s| match s {
                    Stepped::Measurement(m) => ms.push(m),
                    Stepped::Command(c) => cs.push(c),
                },
            );
            if let Some(c) = cs.last() {
                y_r = c.y_r_m;
            }
            let in_fault = stuck.is_some_and(|(f, l)| (f..f + 2 * l).contains(&k));
            for m in ms {
                if k >= 300 && !in_fault && (m.y_true_m - y_r).abs() > 0.2 {
                    out_of_band += 1;
                }
            }
        }
        (out_of_band, ground.adapted, ground.refused)
    }

    fn adaptive(seed: u64) -> GraphConfig {
        let mut c = GraphConfig::default();
        c.graph.seed = seed;
        c.controller.adaptive.enabled = true;
        c.controller.adaptive.excite = "prbs:0.2:p=0.5".into();
        c.controller.adaptive.period_s = 5.0;
        c.schedule
            .push(ScheduledAction::parse_at("800:plant=gain=0.7").unwrap());
        c
    }

    #[test]
    fn a_stuck_sensor_or_a_grounded_drone_never_flies_an_unchecked_design() {
        for (case, seed) in [("stuck", 1), ("stuck", 2), ("ground", 3)] {
            let mut cfg = adaptive(seed);
            let stuck = if case == "stuck" {
                Some((1500, 200))
            } else {
                // Landed on the floor (reference 0) for 300 samples, then back up.
                cfg.schedule
                    .push(ScheduledAction::parse_at("1500:ref=0").unwrap());
                cfg.schedule
                    .push(ScheduledAction::parse_at("1800:ref=1").unwrap());
                None
            };
            let (oob, adapted, refused) = fly(&cfg, 3500, stuck);
            let mut plain = cfg.clone();
            plain.controller.adaptive = Default::default();
            let (oob_plain, ..) = fly(&plain, 3500, stuck);
            eprintln!(
                "{case} seed {seed}: {} adapted, {} refused {refused:?}; out of band {oob} \
                 (without adaptation {oob_plain})",
                adapted.len(),
                refused.len()
            );
            for g in &adapted {
                // What flew passed the check: checked again, apart.
                tuning_check(g).unwrap_or_else(|e| panic!("{case}: an adapted design fails: {e}"));
                assert!(
                    (g.model.b[1] / 0.5699 - 0.7).abs() < 0.25,
                    "{case}: an adapted gain far from the drone's: {:?}",
                    g.model.b
                );
            }
            assert!(refused.iter().all(|r| !r.is_empty()), "{refused:?}");
            assert!(
                oob <= oob_plain + 10,
                "{case} seed {seed}: adaptation took the drone out of band: {oob} vs {oob_plain}"
            );
        }
    }
}
