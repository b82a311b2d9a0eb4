//! `althold report`: the paper's Table 1 per controller segment, band violations, the plant's period
//! jitter and what each channel carried, from one recording.

use crate::indexes::{self, SegmentIndexes};
use althold_recorder::mcap_io::Recording;
use althold_wire::graph::Role;
use althold_wire::sample::{
    ControlEvent, LinkEvent, Measurement, SupervisionEvent, command_flags, direction, event_kind,
    link_cause, origin, supervision_kind,
};
use anyhow::Result;
use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Serialize)]
pub struct Jitter {
    /// Sample periods measured (consecutive plant samples).
    pub periods: u64,
    pub mean_period_ms: f64,
    pub p50_abs_us: f64,
    pub p99_abs_us: f64,
    pub max_abs_us: f64,
    /// Periods longer than 1.5 Ts (a tick came late).
    pub missed: u64,
}

/// What one external controller (`[[node]]`) did, from the recording.
#[derive(Debug, Clone, Serialize)]
pub struct ExternalLine {
    /// `ext:NAME`.
    pub controller: String,
    /// Proposals it published (any sample).
    pub proposals: u64,
    /// Samples it was the active controller for.
    pub active_samples: u64,
    /// Of those, samples the fallback answered (its proposal late, missing or not finite).
    pub fallback_samples: u64,
    /// Of those, samples whose proposal was outside [-1, 1] and clamped.
    pub clamped: u64,
    /// Proposals that were not finite (refused).
    pub not_finite: u64,
    /// Real time: the hop request → proposal (its stamp minus the request's), µs.
    pub hop_p50_us: Option<f64>,
    pub hop_p99_us: Option<f64>,
    pub hop_max_us: Option<f64>,
}

/// Per external controller: its proposals, the samples it answered, and the hop to it.
fn external_lines(rec: &Recording, cfg: &althold_config::config::GraphConfig) -> Vec<ExternalLine> {
    let asked: BTreeMap<u64, u64> = rec.ext_requests.iter().map(|(t, r)| (r.seq, *t)).collect();
    let real_time = rec.meta.get("mode").is_some_and(|m| m != "lockstep");
    cfg.external_controllers()
        .enumerate()
        .map(|(i, n)| {
            let id = althold_wire::sample::EXTERNAL_CONTROLLER_BASE + i as u32;
            let mine: Vec<&(u64, althold_wire::sample::Proposal)> = rec
                .proposals
                .iter()
                .filter(|(_, p)| p.node.as_str() == n.name)
                .collect();
            let mut hops: Vec<f64> = mine
                .iter()
                .filter_map(|(t, p)| {
                    let asked_at = asked.get(&p.seq)?;
                    Some(t.saturating_sub(*asked_at) as f64 / 1e3)
                })
                .collect();
            hops.sort_by(f64::total_cmp);
            let active: Vec<&althold_wire::sample::Command> = rec
                .gnc_commands
                .iter()
                .map(|(_, c)| c)
                .filter(|c| c.controller == id && c.flags & command_flags::NOOP == 0)
                .collect();
            let hop = |p: f64| (real_time && !hops.is_empty()).then(|| percentile(&hops, p));
            ExternalLine {
                controller: format!("ext:{}", n.name),
                proposals: mine.len() as u64,
                active_samples: active.len() as u64,
                fallback_samples: active
                    .iter()
                    .filter(|c| c.flags & command_flags::FALLBACK != 0)
                    .count() as u64,
                clamped: active
                    .iter()
                    .filter(|c| c.flags & command_flags::CLAMPED != 0)
                    .count() as u64,
                not_finite: mine.iter().filter(|(_, p)| !p.u.is_finite()).count() as u64,
                hop_p50_us: hop(0.5),
                hop_p99_us: hop(0.99),
                hop_max_us: hop(1.0),
            }
        })
        .collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct EventLine {
    pub k: u64,
    pub kind: String,
    pub what: String,
    /// Who asked for a change: `cli` (the CLI, or the graph itself) or `web` (the
    /// mission-control page); empty for faults.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub by: String,
}

/// What one link direction did to the samples, from the recording: sent (entered the link),
/// delivered (distinct samples that came out), lost, duplicated, and the delay each delivered
/// sample saw (its stamp on leaving the link minus its stamp on entering).
#[derive(Debug, Clone, Serialize, Default)]
pub struct LinkStats {
    pub spec: String,
    pub sent: u64,
    pub delivered: u64,
    pub lost: u64,
    /// Entered after the last delivered sample: still in the link when the run ended.
    pub in_flight: u64,
    pub duplicated: u64,
    pub delay_mean_ms: f64,
    pub delay_p50_ms: f64,
    pub delay_p99_ms: f64,
    pub delay_max_ms: f64,
}

fn link_stats(sent: &[(u64, u64)], delivered: &[(u64, u64)], spec: String) -> LinkStats {
    use std::collections::HashMap;
    // (seq, time it entered the link) and (seq, time it left)
    let entered: HashMap<u64, u64> = sent.iter().copied().collect();
    let mut seen = std::collections::HashSet::new();
    let mut delays = Vec::new();
    let mut duplicated = 0;
    for (seq, left) in delivered {
        if !seen.insert(*seq) {
            duplicated += 1;
            continue;
        }
        if let Some(t) = entered.get(seq) {
            delays.push(left.saturating_sub(*t) as f64 / 1e6);
        }
    }
    delays.sort_by(f64::total_cmp);
    let pick = |q: f64| {
        if delays.is_empty() {
            f64::NAN
        } else {
            delays[((delays.len() - 1) as f64 * q).round() as usize]
        }
    };
    let n = delays.len().max(1) as f64;
    let last_delivered_entry = seen.iter().filter_map(|s| entered.get(s)).max().copied();
    let missing: Vec<u64> = entered
        .iter()
        .filter(|(seq, _)| !seen.contains(*seq))
        .map(|(_, t)| *t)
        .collect();
    let in_flight = missing
        .iter()
        .filter(|t| last_delivered_entry.is_none_or(|last| **t > last))
        .count() as u64;
    LinkStats {
        spec,
        sent: entered.len() as u64,
        delivered: seen.len() as u64,
        lost: missing.len() as u64 - in_flight,
        in_flight,
        duplicated,
        delay_mean_ms: delays.iter().sum::<f64>() / n,
        delay_p50_ms: pick(0.5),
        delay_p99_ms: pick(0.99),
        delay_max_ms: delays.last().copied().unwrap_or(f64::NAN),
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ChannelCount {
    pub published: u64,
    pub recorded: u64,
}

/// The response to the first reference, up to the first change (uses the true altitude where the
/// recording has it, the measured one otherwise).
#[derive(Debug, Clone, Serialize)]
pub struct Transient {
    pub y0_m: f64,
    pub reference_m: f64,
    pub peak_m: f64,
    pub peak_time_s: f64,
    /// (peak − y_r) / (y_r − y0), in percent (0 if the response never passes the reference).
    pub overshoot_pct: f64,
    /// From the first sample until the altitude stays within ±5 % of the step of the reference.
    pub settling_time_s: Option<f64>,
    /// Whether the true (noise-free) altitude was used.
    pub true_altitude: bool,
}

fn transient(
    meas: &[Measurement],
    cmds: &[althold_wire::sample::Command],
    first_change: Option<u64>,
    ts_s: f64,
) -> Option<Transient> {
    let mut meas: Vec<&Measurement> = meas.iter().collect();
    meas.sort_by_key(|m| m.seq);
    let end = first_change.unwrap_or(u64::MAX);
    let window: Vec<&&Measurement> = meas.iter().filter(|m| m.seq < end).collect();
    let first = window.first()?;
    let reference = cmds.iter().min_by_key(|c| c.seq)?.y_r_m;
    let use_true = window.iter().all(|m| m.y_true_m.is_finite());
    let y = |m: &Measurement| if use_true { m.y_true_m } else { m.y_m };
    let y0 = y(first);
    let step = reference - y0;
    if step.abs() < 1e-9 {
        return None;
    }
    let (peak_m, peak_seq) = window
        .iter()
        .map(|m| (y(m) * step.signum(), m.seq))
        .fold((f64::MIN, 0), |a, b| if b.0 > a.0 { b } else { a });
    let peak_m = peak_m * step.signum();
    let tol = 0.05 * step.abs();
    let last_out = window
        .iter()
        .rev()
        .find(|m| (y(m) - reference).abs() > tol)
        .map(|m| m.seq);
    let settling_time_s = match last_out {
        None => Some(0.0),
        Some(k) if k == window.last()?.seq => None,
        Some(k) => Some((k + 1 - first.seq) as f64 * ts_s),
    };
    Some(Transient {
        y0_m: y0,
        reference_m: reference,
        peak_m,
        peak_time_s: (peak_seq - first.seq) as f64 * ts_s,
        overshoot_pct: ((peak_m - reference) / step * 100.0).max(0.0),
        settling_time_s,
        true_altitude: use_true,
    })
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub mode: String,
    /// The build that recorded it: version and git commit (the recording's metadata).
    pub recorded_by: String,
    pub seed: String,
    pub ny: usize,
    pub lambda: f64,
    pub skip: u64,
    pub loop_delay_samples: u64,
    pub segments: Vec<SegmentIndexes>,
    /// The external controllers of the config (`[[node]]`).
    pub externals: Vec<ExternalLine>,
    /// Switches, retunes and reference changes, as they took effect.
    pub events: Vec<EventLine>,
    /// The simulated drone's changes in flight (`plant set`, `--at K:plant=…`), as they took
    /// effect.
    pub plant_changes: Vec<EventLine>,
    /// A lockstep run that did not run its steps (its launcher was killed, or a signal stopped
    /// it): why, in words.
    pub aborted: Option<String>,
    pub downlink: LinkStats,
    pub uplink: LinkStats,
    /// Plant samples published (max seq + 1) and recorded.
    pub plant_samples_published: u64,
    pub plant_samples_recorded: u64,
    /// Sample numbers passed while a real drone was on the ground after a commanded land (the
    /// gateway publishes only in the air): not published, so not lost.
    pub plant_samples_on_ground: u64,
    /// Published but not recorded: published − recorded − on the ground.
    pub plant_samples_lost: u64,
    pub jitter: Option<Jitter>,
    /// The first reference step, up to the first change: overshoot and settling.
    pub transient: Option<Transient>,
    pub channels: BTreeMap<String, ChannelCount>,
    /// The last file ended without its summary (the recorder was killed, or its disk filled):
    /// data up to its last chunk. Earlier segments cut short are counted apart: a restarted
    /// recorder begins with what its predecessor had not flushed.
    pub truncated: bool,
    /// Segments before the last one that were cut short (recorders killed and restarted).
    pub segments_cut_short: usize,
    /// The recording's files (more than one when the recorder was restarted) and the gaps between.
    pub recording_segments: usize,
    pub gaps_s: Vec<f64>,
    /// Failsafe transitions and supervisor actions, in order.
    pub faults: Vec<EventLine>,
    /// Takeoffs, landings and emergencies the user commanded (`althold drone …`).
    pub drone_commands: Vec<EventLine>,
}

/// Why a lockstep recording is not a whole run: stopped before its steps (the recorder says so
/// at the end; an older recording by its plant samples against `steps`).
fn aborted(rec: &Recording, published: u64) -> Option<String> {
    if rec.meta.get("mode").map(String::as_str) != Some("lockstep") {
        return None;
    }
    let steps: Option<u64> = rec.meta.get("steps").and_then(|s| s.parse().ok());
    let stopped = rec.recorder_meta.get("run_end").map(String::as_str) == Some("stopped");
    let short = steps.is_some_and(|n| published < n);
    (stopped || short).then(|| {
        format!(
            "the run was stopped before its end (a signal, or its launcher was killed): {} of {} \
             steps were flown",
            published,
            steps.map_or("?".to_string(), |n| n.to_string())
        )
    })
}

/// Sample numbers skipped over a commanded land: the gap between two consecutive measurements
/// that has a commanded land inside it (the drone was on the ground until the next takeoff).
fn samples_on_ground(meas: &[Measurement], supervision: &[(u64, SupervisionEvent)]) -> u64 {
    let at = |kinds: &[u32]| -> Vec<u64> {
        supervision
            .iter()
            .filter(|(_, e)| kinds.contains(&e.kind))
            .map(|(_, e)| e.time_ns)
            .collect()
    };
    let downs = at(&[
        supervision_kind::COMMANDED_LAND,
        supervision_kind::COMMANDED_EMERGENCY,
    ]);
    let takeoffs = at(&[supervision_kind::COMMANDED_TAKEOFF]);
    if downs.is_empty() {
        return 0;
    }
    let mut sorted: Vec<&Measurement> = meas.iter().collect();
    sorted.sort_by_key(|m| m.seq);
    // A gap is time on the ground when a commanded land (or motor cut) came before its end and
    // after the last takeoff before its start. The land is requested while the drone still
    // flies, so it may come before the last measurement of the flight, or after it.
    sorted
        .windows(2)
        .filter(|w| {
            let last_down = downs.iter().filter(|&&t| t < w[1].time_ns).max();
            let last_up = takeoffs.iter().filter(|&&t| t <= w[0].time_ns).max();
            last_down.is_some_and(|d| last_up.is_none_or(|u| d > u))
        })
        .map(|w| w[1].seq.saturating_sub(w[0].seq + 1))
        .sum()
}

/// An external node's name by pid, from its proposals (real time: lockstep ones carry pid 0).
fn node_names(rec: &Recording) -> BTreeMap<u32, String> {
    rec.proposals
        .iter()
        .filter(|(_, p)| p.pid != 0)
        .map(|(_, p)| (p.pid, p.node.as_str().to_string()))
        .collect()
}

fn supervision_line(
    e: &SupervisionEvent,
    nodes: &BTreeMap<u32, String>,
    meas: &[Measurement],
) -> EventLine {
    let who = match (Role::from_u32(e.role), nodes.get(&e.pid)) {
        (Some(Role::External), Some(name)) => format!("external {name}"),
        (role, _) => role.map_or("?", Role::name).to_string(),
    };
    // The launcher's events (deaths, restarts) carry no sample: the plant's newest by then.
    let by_launcher = matches!(
        e.kind,
        supervision_kind::DIED
            | supervision_kind::RESTARTED
            | supervision_kind::HUNG
            | supervision_kind::GAVE_UP
    );
    let k = if e.k == 0 && by_launcher {
        meas.iter()
            .filter(|m| m.time_ns <= e.time_ns)
            .map(|m| m.seq)
            .max()
            .unwrap_or(0)
    } else {
        e.k
    };
    EventLine {
        k,
        by: String::new(),
        kind: supervision_kind::name(e.kind).to_string(),
        what: format!(
            "{who} {}{}",
            supervision_kind::name(e.kind),
            if e.kind == supervision_kind::RESTARTED {
                format!(" (restart {})", e.count)
            } else {
                String::new()
            }
        ),
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let idx = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[idx.min(sorted.len() - 1)]
}

/// Period jitter of the plant: |t(k) − t(k−1) − Ts| over consecutive samples.
pub fn jitter(measurements: &[Measurement], ts_ns: u64) -> Option<Jitter> {
    let mut by_seq: Vec<(u64, u64)> = measurements.iter().map(|m| (m.seq, m.time_ns)).collect();
    by_seq.sort_unstable();
    let mut abs = Vec::new();
    let mut sum = 0.0;
    let mut missed = 0;
    for w in by_seq.windows(2) {
        if w[1].0 != w[0].0 + 1 {
            continue;
        }
        let period = w[1].1 as f64 - w[0].1 as f64;
        sum += period;
        if period > 1.5 * ts_ns as f64 {
            missed += 1;
        }
        abs.push((period - ts_ns as f64).abs() / 1e3);
    }
    if abs.is_empty() {
        return None;
    }
    let n = abs.len();
    abs.sort_by(f64::total_cmp);
    Some(Jitter {
        periods: n as u64,
        mean_period_ms: sum / n as f64 / 1e6,
        p50_abs_us: percentile(&abs, 0.5),
        p99_abs_us: percentile(&abs, 0.99),
        max_abs_us: abs[n - 1],
        missed,
    })
}

pub fn build(rec: &Recording, skip: u64) -> Result<Report> {
    let cfg = rec.config()?;
    let ny = cfg.controller.gmvss.ny;
    let lambda = cfg.controller.gmvss.lambda;
    let meas: Vec<Measurement> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
    let cmds: Vec<_> = rec
        .gnc_commands
        .iter()
        .filter(|(_, c)| c.flags & command_flags::NOOP == 0)
        .map(|(_, c)| *c)
        .collect();
    let events: Vec<_> = rec.events.iter().map(|(_, e)| *e).collect();
    let mut sorted_events = events.clone();
    sorted_events.sort_by_key(|e| e.k);
    let mut segments = indexes::segments(&meas, &cmds, &events, ny, lambda, skip);
    indexes::name_segments(&mut segments, &cfg);
    let externals = external_lines(rec, &cfg);
    let nodes = node_names(rec);
    let published = meas.iter().map(|m| m.seq + 1).max().unwrap_or(0);
    let on_ground = samples_on_ground(&meas, &rec.supervision);
    let downlink = link_stats(
        &rec.drone_measurements
            .iter()
            .map(|(t, m)| (m.seq, *t))
            .collect::<Vec<_>>(),
        &rec.gnc_measurements
            .iter()
            .map(|(t, m)| (m.seq, *t))
            .collect::<Vec<_>>(),
        link_spec_words(rec, direction::DOWNLINK),
    );
    let real_commands: Vec<(u64, u64)> = rec
        .gnc_commands
        .iter()
        .filter(|(_, c)| c.flags & command_flags::NOOP == 0)
        .map(|(t, c)| (c.seq, *t))
        .collect();
    let uplink = link_stats(
        &real_commands,
        &rec.drone_commands
            .iter()
            .map(|(t, c)| (c.seq, *t))
            .collect::<Vec<_>>(),
        link_spec_words(rec, direction::UPLINK),
    );
    Ok(Report {
        mode: rec.meta.get("mode").cloned().unwrap_or_default(),
        recorded_by: format!(
            "althold {} (commit {})",
            rec.meta.get("althold_version").map_or("?", |v| v.as_str()),
            rec.meta.get("git_commit").map_or("unknown", |v| v.as_str())
        ),
        seed: rec.meta.get("seed").cloned().unwrap_or_default(),
        ny,
        lambda,
        skip,
        loop_delay_samples: cfg.link.loop_delay_samples(cfg.model.ts_ns()),
        segments,
        externals,
        events: event_lines(&sorted_events, &cfg),
        plant_changes: plant_lines(rec),
        aborted: aborted(rec, published),
        downlink,
        uplink,
        plant_samples_published: published,
        plant_samples_recorded: meas.len() as u64,
        plant_samples_on_ground: on_ground,
        plant_samples_lost: published.saturating_sub(meas.len() as u64 + on_ground),
        jitter: jitter(&meas, cfg.model.ts_ns()),
        transient: transient(
            &meas,
            &cmds,
            events.iter().map(|e| e.k).min(),
            cfg.model.ts_s,
        ),
        channels: channel_counts(rec),
        truncated: rec.segments.last().map_or(rec.truncated, |seg| seg.3),
        segments_cut_short: rec
            .segments
            .iter()
            .rev()
            .skip(1)
            .filter(|seg| seg.3)
            .count(),
        recording_segments: rec.segments.len(),
        // Between segments that hold messages: an empty one (first = MAX, last = 0) has no time.
        gaps_s: rec
            .segments
            .iter()
            .filter(|s| s.1 <= s.2)
            .collect::<Vec<_>>()
            .windows(2)
            .map(|w| (w[1].1.saturating_sub(w[0].2)) as f64 / 1e9)
            .collect(),
        faults: rec
            .supervision
            .iter()
            .filter(|(_, e)| !supervision_kind::is_command(e.kind))
            .map(|(_, e)| supervision_line(e, &nodes, &meas))
            .collect(),
        drone_commands: rec
            .supervision
            .iter()
            .filter(|(_, e)| supervision_kind::is_command(e.kind))
            .map(|(_, e)| EventLine {
                by: origin::name(e.code as u32).to_string(),
                ..supervision_line(e, &nodes, &meas)
            })
            .collect(),
    })
}

/// The simulated drone's changes in flight.
fn plant_lines(rec: &Recording) -> Vec<EventLine> {
    rec.plant_events
        .iter()
        .map(|(_, e)| EventLine {
            k: e.k,
            kind: "plant".to_string(),
            what: format!(
                "gain {}, mass {}, extra delay {} sample{}",
                e.gain,
                e.mass,
                e.extra_delay,
                if e.extra_delay == 1 { "" } else { "s" }
            ),
            by: origin::name(e.origin).to_string(),
        })
        .collect()
}

/// Per channel: what its publishers numbered and what the file holds.
fn channel_counts(rec: &Recording) -> std::collections::BTreeMap<String, ChannelCount> {
    rec.counts
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                ChannelCount {
                    published: rec.published.get(k).copied().unwrap_or(0),
                    recorded: *v,
                },
            )
        })
        .collect()
}

/// The spec direction `dir` started with, the operator's changes, a restarted link's restored
/// spec, and what the changes dropped in flight.
fn link_spec_words(rec: &Recording, dir: u32) -> String {
    let of_dir: Vec<&LinkEvent> = rec
        .link_events
        .iter()
        .filter(|(_, e)| e.direction == dir)
        .map(|(_, e)| e)
        .collect();
    let words = |e: &LinkEvent| match e.spec.as_str() {
        "" => "clean".to_string(),
        spec => spec.to_string(),
    };
    let Some(first) = of_dir.first() else {
        return String::new();
    };
    // The first is the start's (in a recording older than the cause field, too).
    let changes: Vec<&&LinkEvent> = of_dir[1..]
        .iter()
        .filter(|e| link_cause::is_change(e.cause))
        .collect();
    let restored = of_dir
        .iter()
        .filter(|e| e.cause == link_cause::RESTORED)
        .count();
    let early: u64 = of_dir.iter().map(|e| e.released_early).sum();
    let mut text = words(first);
    if let Some(last) = changes.last() {
        let n = changes.len();
        text += &format!(
            " (changed {n} time{}; last: {}{})",
            if n == 1 { "" } else { "s" },
            words(last),
            if early > 0 {
                format!("; {early} in flight released early by the changes")
            } else {
                String::new()
            }
        );
    }
    if restored > 0 {
        text += &format!(
            " (the link restarted {restored} time{} and kept its spec)",
            if restored == 1 { "" } else { "s" }
        );
    }
    text
}

/// The control events, a ramp's or one sample's changes folded into one line each.
fn event_lines(
    sorted_events: &[ControlEvent],
    cfg: &althold_config::GraphConfig,
) -> Vec<EventLine> {
    let folded = indexes::fold_same_sample(sorted_events);
    let only: Vec<ControlEvent> = folded.iter().map(|f| f.0).collect();
    indexes::group_events(&only)
        .into_iter()
        .map(|g| {
            // Every change applied counts (late ones come several at one sample).
            let changes: usize = folded[g.clone()].iter().map(|f| f.1).sum();
            (&only[g.start], &only[g.end - 1], g.len(), changes)
        })
        .map(|(e, last, n, changes)| EventLine {
            k: e.k,
            by: althold_wire::sample::origin::name(e.origin).to_string(),
            kind: if n > 1 {
                "ramp"
            } else {
                event_kind::name(e.kind)
            }
            .to_string(),
            what: match e.kind {
                event_kind::REFERENCE if n > 1 => format!(
                    "reference ramp {:.3} -> {:.3} m over k {}..{} ({changes} changes)",
                    e.y_r_m, last.y_r_m, e.k, last.k
                ),
                event_kind::REFERENCE if changes > 1 => format!(
                    "reference {} m ({changes} changes took effect at this sample: the \
                             last one holds)",
                    e.y_r_m
                ),
                event_kind::SWITCH => format!(
                    "switch {} -> {}",
                    cfg.controller_name(e.previous),
                    cfg.controller_name(e.controller)
                ),
                event_kind::FALLBACK => format!(
                    "fallback {} -> {} (missed deadlines or the node died)",
                    cfg.controller_name(e.previous),
                    cfg.controller_name(e.controller)
                ),
                event_kind::RETUNE => {
                    format!("retune GMVSS to Ny = {}, lambda = {}", e.ny, e.lambda)
                }
                event_kind::RESTORED => format!(
                    "the controller restarted and took over what was set: {}, Ny = {}, \
                             lambda = {}, reference {} m",
                    cfg.controller_name(e.controller),
                    e.ny,
                    e.lambda,
                    e.y_r_m
                ),
                event_kind::RESTARTED => format!(
                    "the controller restarted with the config's settings (nothing to \
                             restore): {}, Ny = {}, lambda = {}, reference {} m",
                    cfg.controller_name(e.controller),
                    e.ny,
                    e.lambda,
                    e.y_r_m
                ),
                event_kind::ADAPT_ON => "self-tuning GMVSS on".to_string(),
                event_kind::ADAPT_OFF => {
                    "self-tuning GMVSS off (the design flying stays)".to_string()
                }
                event_kind::ADAPTED => format!(
                    "GMVSS redesigned from the in-flight estimate (Ny = {}, lambda = {})",
                    e.ny, e.lambda
                ),
                event_kind::ADAPT_REFUSED => format!(
                    "an in-flight estimate or its design refused: {} (the controller's \
                             log has the figures)",
                    althold_wire::sample::refusal::name(e.reason)
                ),
                _ => format!("reference {} m", e.y_r_m),
            },
        })
        .collect()
}

/// An index in the table: 5 significant digits, or `n/a` where there is none (a segment of
/// fewer than two samples, or none that its horizon reaches).
fn sci(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.5e}")
    } else {
        "n/a".to_string()
    }
}

pub fn render(r: &Report) -> String {
    let mut s = String::new();
    render_header(&mut s, r);
    render_segments(&mut s, r);
    render_changes(&mut s, r);
    render_link_and_timing(&mut s, r);
    render_channels(&mut s, r);
    s
}

/// The header: mode, build, seed, and what cut the recording short.
fn render_header(s: &mut String, r: &Report) {
    use std::fmt::Write;
    let _ = writeln!(
        s,
        "run: {} mode, seed {}, Ny = {}, lambda = {}, loop delay d = {} samples, indexes over k >= {}; recorded by {}",
        r.mode, r.seed, r.ny, r.lambda, r.loop_delay_samples, r.skip, r.recorded_by
    );
    if let Some(why) = &r.aborted {
        let _ = writeln!(s, "WARNING: {why}");
    }
    if r.truncated {
        let _ = writeln!(
            s,
            "WARNING: the recording was cut short (its recorder was killed, or its disk filled): read up to its last complete chunk"
        );
    }
    if r.recording_segments > 1 {
        let missing: u64 = r
            .channels
            .values()
            .map(|c| c.published.saturating_sub(c.recorded))
            .sum();
        let _ = writeln!(
            s,
            "the recorder was restarted: {} segments stitched ({} cut short by the restarts), {}",
            r.recording_segments,
            r.segments_cut_short,
            if missing == 0 {
                "nothing missing (each restarted recorder received what was published while it \
                 was down)"
                    .to_string()
            } else {
                format!("{missing} published messages missing (see channels)")
            }
        );
    }
}

/// Table 1 for this run: one row per controller segment.
fn render_segments(s: &mut String, r: &Report) {
    use std::fmt::Write;
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "{:<10} {:>4} {:>6} {:>7} {:>7} {:>12} {:>16} {:>14} {:>12}",
        "controller",
        "Ny",
        "lambda",
        "from_k",
        "to_k",
        "var(du)",
        "var(y(k+Ny)-yr)",
        "var(phi)",
        "out of band"
    );
    for g in &r.segments {
        let _ = writeln!(
            s,
            "{:<10} {:>4} {:>6} {:>7} {:>7} {:>12} {:>16} {:>14} {:>12}",
            g.controller,
            g.ny,
            g.lambda,
            g.from_k,
            g.to_k,
            sci(g.var_du),
            sci(g.var_e),
            sci(g.var_phi),
            g.out_of_band
        );
    }
}

/// What changed during the flight: external controllers, faults, commands to the drone, control events, plant changes.
fn render_changes(s: &mut String, r: &Report) {
    use std::fmt::Write;
    if !r.externals.is_empty() {
        let _ = writeln!(s, "\nexternal controllers:");
        for e in &r.externals {
            let hop = match (e.hop_p50_us, e.hop_p99_us, e.hop_max_us) {
                (Some(p50), Some(p99), Some(max)) => {
                    format!(
                        "; hop request -> proposal p50 {p50:.0} us, p99 {p99:.0} us, max {max:.0} us"
                    )
                }
                _ => String::new(),
            };
            let _ = writeln!(
                s,
                "  {:<12} {} proposals ({} not finite); active {} samples, {} answered by the fallback, {} clamped{hop}",
                e.controller,
                e.proposals,
                e.not_finite,
                e.active_samples,
                e.fallback_samples,
                e.clamped
            );
        }
    }
    if !r.faults.is_empty() {
        let _ = writeln!(s, "\nfaults:");
        for e in &r.faults {
            let _ = writeln!(
                s,
                "  {}{}",
                if e.k > 0 {
                    format!("k = {:>6}  ", e.k)
                } else {
                    String::new()
                },
                e.what
            );
        }
    }
    if !r.drone_commands.is_empty() {
        let _ = writeln!(s, "\ndrone commands:");
        for e in &r.drone_commands {
            let by = if e.by == "web" {
                " (from the web page)"
            } else {
                ""
            };
            let _ = writeln!(s, "  k = {:>6}  {}{by}", e.k, e.what);
        }
    }
    if !r.events.is_empty() {
        let _ = writeln!(s, "\nchanges:");
        for e in &r.events {
            let by = if e.by == "web" {
                " (from the web page)"
            } else {
                ""
            };
            let _ = writeln!(s, "  k = {:>6}  {}{by}", e.k, e.what);
        }
    }
    if !r.plant_changes.is_empty() {
        let _ = writeln!(
            s,
            "\nthe drone changed in flight (relative to the drone as configured):"
        );
        for e in &r.plant_changes {
            let by = match e.by.as_str() {
                "web" => " (from the web page)",
                "schedule" => " (scheduled)",
                _ => "",
            };
            let _ = writeln!(s, "  k = {:>6}  {}{by}", e.k, e.what);
        }
    }
    if r.segments.is_empty() {
        let _ = writeln!(
            s,
            "(no complete segment: the run is shorter than skip + Ny samples)"
        );
    }
}

/// The plant's samples, both link directions, the period's jitter and the start's transient.
fn render_link_and_timing(s: &mut String, r: &Report) {
    use std::fmt::Write;
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "plant samples: {} published, {} recorded{}, {} lost",
        r.plant_samples_published,
        r.plant_samples_recorded,
        if r.plant_samples_on_ground > 0 {
            format!(
                ", {} on the ground (commanded land to takeoff)",
                r.plant_samples_on_ground
            )
        } else {
            String::new()
        },
        r.plant_samples_lost
    );
    for (name, l) in [("downlink", &r.downlink), ("uplink", &r.uplink)] {
        let _ = writeln!(
            s,
            "{name:<8} \"{}\": {} sent, {} delivered, {} lost, {} in flight at the end, {} duplicated; delay mean {:.3} ms, p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
            l.spec,
            l.sent,
            l.delivered,
            l.lost,
            l.in_flight,
            l.duplicated,
            l.delay_mean_ms,
            l.delay_p50_ms,
            l.delay_p99_ms,
            l.delay_max_ms
        );
    }
    if let Some(j) = &r.jitter {
        let _ = writeln!(
            s,
            "plant period: mean {:.4} ms, |jitter| p50 {:.1} us, p99 {:.1} us, max {:.1} us, {} late periods",
            j.mean_period_ms, j.p50_abs_us, j.p99_abs_us, j.max_abs_us, j.missed
        );
    }
    if let Some(t) = &r.transient {
        let _ = writeln!(
            s,
            "first step {:.3} -> {:.3} m: peak {:.3} m at {:.2} s, overshoot {:.1} %, settling (±5 %) {} ({} altitude)",
            t.y0_m,
            t.reference_m,
            t.peak_m,
            t.peak_time_s,
            t.overshoot_pct,
            t.settling_time_s
                .map_or("not reached".to_string(), |v| format!("{v:.2} s")),
            if t.true_altitude { "true" } else { "measured" }
        );
    }
}

/// Per channel: published against recorded.
fn render_channels(s: &mut String, r: &Report) {
    use std::fmt::Write;
    let _ = writeln!(s, "channels (published by their publishers / recorded):");
    for (topic, c) in &r.channels {
        let lost = c.published.saturating_sub(c.recorded);
        let _ = writeln!(
            s,
            "  {topic:<24} {:>8} / {:>8}{}",
            c.published,
            c.recorded,
            if lost > 0 {
                format!("  ({lost} NOT RECORDED)")
            } else {
                String::new()
            }
        );
    }
}

/// Two (or more) reports as one table: a column per run and controller segment.
pub fn render_side_by_side(reports: &[&Report], names: &[String]) -> String {
    use std::fmt::Write;
    let mut cols: Vec<(String, &SegmentIndexes)> = Vec::new();
    for (i, r) in reports.iter().enumerate() {
        for g in &r.segments {
            cols.push((format!("{}:{}", (b'A' + i as u8) as char, g.controller), g));
        }
    }
    let mut s = String::new();
    for (i, n) in names.iter().enumerate() {
        let r = reports[i];
        let _ = writeln!(
            s,
            "{}: {n} ({} mode, seed {}, k >= {})",
            (b'A' + i as u8) as char,
            r.mode,
            r.seed,
            r.skip
        );
    }
    let _ = writeln!(s);
    let _ = write!(s, "{:<22}", "");
    for (name, _) in &cols {
        let _ = write!(s, " {name:>14}");
    }
    let _ = writeln!(s);
    type Cell = fn(&SegmentIndexes) -> String;
    let rows: [(&str, Cell); 7] = [
        ("segment k", |g| format!("{}-{}", g.from_k, g.to_k)),
        ("Ny / lambda", |g| format!("{}/{}", g.ny, g.lambda)),
        ("var(du)", |g| sci(g.var_du)),
        ("var(y(k+Ny)-y_r)", |g| sci(g.var_e)),
        ("var(phi)", |g| sci(g.var_phi)),
        ("out of band", |g| g.out_of_band.to_string()),
        ("samples", |g| g.samples.to_string()),
    ];
    for (label, f) in rows {
        let _ = write!(s, "{label:<22}");
        for (_, g) in &cols {
            let _ = write!(s, " {:>14}", f(g));
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s);
    for (i, r) in reports.iter().enumerate() {
        let c = (b'A' + i as u8) as char;
        if let Some(t) = &r.transient {
            let _ = writeln!(
                s,
                "{c}: overshoot {:.1} %, settling time {}, peak {:.3} m at {:.2} s",
                t.overshoot_pct,
                t.settling_time_s
                    .map_or("not settled".to_string(), |v| format!("{v:.2} s")),
                t.peak_m,
                t.peak_time_s
            );
        }
        let _ = writeln!(
            s,
            "{c}: downlink lost {}, uplink lost {}; plant samples {} published, {} recorded{}",
            r.downlink.lost,
            r.uplink.lost,
            r.plant_samples_published,
            r.plant_samples_recorded,
            if r.truncated {
                " (recording cut short)"
            } else {
                ""
            }
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(seq: u64, t: u64) -> Measurement {
        Measurement {
            seq,
            time_ns: t,
            ..Measurement::default()
        }
    }

    fn ev(kind: u32, t: u64) -> (u64, SupervisionEvent) {
        (
            t,
            SupervisionEvent {
                kind,
                time_ns: t,
                ..SupervisionEvent::default()
            },
        )
    }

    /// The gap between a commanded land and the next takeoff is on the ground, whether the land
    /// was asked before or after the flight's last measurement; the loss gap 51 -> 60 after the
    /// takeoff is not (47 = the samples 3..=49 only).
    #[test]
    fn time_on_the_ground_is_the_gap_after_a_commanded_land() {
        use supervision_kind::{COMMANDED_LAND, COMMANDED_TAKEOFF};
        let meas = [
            m(0, 0),
            m(1, 10),
            m(2, 20),
            m(50, 500),
            m(51, 510),
            m(60, 600),
        ];
        // Land asked while still flying (before seq 2), takeoff during the gap.
        let early = [ev(COMMANDED_LAND, 15), ev(COMMANDED_TAKEOFF, 450)];
        assert_eq!(samples_on_ground(&meas, &early), 47);
        // Land asked after the last flying measurement.
        let late = [ev(COMMANDED_LAND, 25), ev(COMMANDED_TAKEOFF, 450)];
        assert_eq!(samples_on_ground(&meas, &late), 47);
        // No land: every gap is loss.
        assert_eq!(samples_on_ground(&meas, &[]), 0);
    }
}
