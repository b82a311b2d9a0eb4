//! The paper's performance indexes (Table 1), computed from what the plant saw and applied:
//! σ²Δu, σ²[y(k+Ny) − y_r(k)] and σ²φ with φ(k+Ny) = y(k+Ny) − y_r(k) + λΔu(k).
//!
//! Index k is the controller's time: u(k) is the command computed from measurement y(k), carried
//! with `seq = k`. Δu(k) is taken from the thrust the plant *applied* for command k (the plant
//! echoes it in every measurement), so a command lost on the way counts as a held thrust.

use althold_wire::sample::{Command, ControlEvent, ControllerKind, Measurement, event_kind};
use serde::Serialize;
use std::collections::HashMap;

pub use althold_wire::sample::BAND_M;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentIndexes {
    /// Its name: `gmvss`, `p`, `ext:NAME` (named by the recording's config, see
    /// [`name_segments`]).
    pub controller: String,
    /// Its wire id (`Command::controller`).
    pub controller_id: u32,
    /// GMVSS tuning in force in the segment (also the Ny and λ of its indexes).
    pub ny: usize,
    pub lambda: f64,
    pub from_k: u64,
    pub to_k: u64,
    pub samples: u64,
    pub var_du: f64,
    pub var_e: f64,
    pub var_phi: f64,
    /// Samples k in the segment with |y(k) − y_r(k)| > 0.2 m (measured altitude).
    pub out_of_band: u64,
    /// Mean of y(k+Ny) − y_r(k): the steady-state error (P's, under a drone that is not its
    /// model; an integrating controller's is near 0).
    pub mean_e: f64,
    /// The same three as powers, E\[x²\] about zero rather than about the mean: what the paper
    /// calls "the power of the error" counts a steady-state offset, a variance does not.
    pub ms_du: f64,
    pub ms_e: f64,
    pub ms_phi: f64,
}

/// The population variance; NaN ("n/a") for fewer than two values, where a spread is not
/// a measurement.
fn variance(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return f64::NAN;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n
}

fn mean_square(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64
}

/// Reference changes in one direction at most this many samples apart are one ramp (a
/// profile's ramp changes the reference every sample; a burst of lost measurements delays
/// changes to the next sample that arrives). Two steps so close are read as a ramp too.
pub const RAMP_GAP_SAMPLES: u64 = 8;

/// `events` (sorted by k) with the reference changes that took effect at the same sample folded
/// into the last of them (two `ref` between two samples: the last one is flown), each with how
/// many it stands for.
pub fn fold_same_sample(events: &[ControlEvent]) -> Vec<(ControlEvent, usize)> {
    let mut out: Vec<(ControlEvent, usize)> = Vec::with_capacity(events.len());
    for e in events {
        match out.last_mut() {
            Some((last, n))
                if last.kind == event_kind::REFERENCE
                    && e.kind == event_kind::REFERENCE
                    && last.k == e.k =>
            {
                *last = *e;
                *n += 1;
            }
            _ => out.push((*e, 1)),
        }
    }
    out
}

/// `events` (sorted by k, [`fold_same_sample`]ed) in groups: a ramp's reference changes
/// together (one leg: the same direction throughout), every other event alone.
pub fn group_events(events: &[ControlEvent]) -> Vec<std::ops::Range<usize>> {
    let mut groups: Vec<std::ops::Range<usize>> = Vec::new();
    let direction = |i: usize| (events[i].y_r_m - events[i - 1].y_r_m).signum();
    for (i, e) in events.iter().enumerate() {
        let continues = i > 0
            && e.kind == event_kind::REFERENCE
            && events[i - 1].kind == event_kind::REFERENCE
            && e.k <= events[i - 1].k + RAMP_GAP_SAMPLES
            && events[i].y_r_m != events[i - 1].y_r_m
            && groups
                .last()
                .is_none_or(|g| g.len() < 2 || direction(g.start + 1) == direction(i));
        match groups.last_mut() {
            Some(g) if continues => g.end = i + 1,
            _ => groups.push(i..i + 1),
        }
    }
    groups
}

/// Table 1 per segment over k ≥ `skip`. A segment is a run of consecutive samples with the same
/// controller and no change between them: every switch, retune and reference step (`events`)
/// starts a new one; a ramp is one segment, from its first change to its last. `ny`/`lambda` are the tuning at the start; a retune event brings its own.
/// `measurements` are the drone-side samples, `commands` the ground-side ones (any order).
pub fn segments(
    measurements: &[Measurement],
    commands: &[Command],
    events: &[ControlEvent],
    ny: usize,
    lambda: f64,
    skip: u64,
) -> Vec<SegmentIndexes> {
    let Some(max_seq) = measurements.iter().map(|m| m.seq).max() else {
        return Vec::new();
    };
    let len = max_seq as usize + 1;
    let Series { y, cmd, u_app } = Series::of(measurements, commands, len);

    let (events, mut splits) = law_changes(events);
    let mut next_split = 0;
    let mut next_event = 0;
    let (ny_start, lambda_start) = (ny, lambda);
    let (mut ny, mut lambda) = (ny, lambda);
    let mut out: Vec<SegmentIndexes> = Vec::new();
    let mut current: Option<Segment> = None;
    let mut last_cmd: Option<&Command> = None;
    for k in 1..len {
        // Every change that took effect by k closes the running segment.
        let mut changed = false;
        while next_event < events.len() && events[next_event].k <= k as u64 {
            ny = events[next_event].ny as usize;
            lambda = events[next_event].lambda;
            next_event += 1;
        }
        while next_split < splits.len() && splits[next_split] <= k as u64 {
            next_split += 1;
            changed = true;
        }
        if changed {
            out.extend(current.take().map(Segment::finish));
        }
        // A sample whose measurement was lost on the way has no command: it still flew, under the
        // controller and reference of the last command (and Δu = 0: the plant held its thrust).
        if cmd[k].is_some() {
            last_cmd = cmd[k];
        }
        if (k as u64) < skip || k + ny >= len {
            continue;
        }
        let (Some(c), yk, yk_ny) = (last_cmd, y[k], y[k + ny]) else {
            continue;
        };
        if !(yk.is_finite() && yk_ny.is_finite()) {
            continue;
        }
        if current
            .as_ref()
            .is_some_and(|cur| cur.controller != c.controller)
        {
            out.extend(current.take().map(Segment::finish));
        }
        let cur = current.get_or_insert_with(|| Segment::new(c.controller, k as u64, ny, lambda));
        let du = u_app[k] - u_app[k - 1];
        let e = yk_ny - c.y_r_m;
        cur.du.push(du);
        cur.e.push(e);
        cur.phi.push(e + lambda * du);
        if (yk - c.y_r_m).abs() > BAND_M {
            cur.out_of_band += 1;
        }
        cur.to_k = k as u64;
    }
    out.extend(current.map(Segment::finish));
    // A change whose segment has no sample to index (a horizon Ny longer than what was flown
    // after it, or a change in the last samples) is still a segment: listed, with n/a indexes.
    splits.dedup();
    let start = (ny_start, lambda_start);
    let unindexed = unindexed_segments(&out, &splits, commands, &events, start, skip, len);
    out.extend(unindexed);
    out.sort_by_key(|s| s.from_k);
    out
}

/// What the plant saw and applied, by k: y(k), command k as sent, and the thrust u_app(k) the
/// plant applied for it.
struct Series<'a> {
    y: Vec<f64>,
    cmd: Vec<Option<&'a Command>>,
    u_app: Vec<f64>,
}

impl<'a> Series<'a> {
    fn of(measurements: &[Measurement], commands: &'a [Command], len: usize) -> Self {
        let mut y = vec![f64::NAN; len];
        let mut applied: HashMap<u64, f64> = HashMap::new();
        for m in measurements {
            y[m.seq as usize] = m.y_m;
            if m.applied_cmd_seq != althold_wire::sample::NO_COMMAND {
                applied.insert(m.applied_cmd_seq, m.applied_u);
            }
        }
        let mut cmd: Vec<Option<&Command>> = vec![None; len];
        for c in commands {
            if (c.seq as usize) < len {
                cmd[c.seq as usize] = Some(c);
            }
        }
        // u_app(k): thrust the plant applied for command k; a command never applied holds the last one.
        let mut u_app = vec![0.0; len];
        let mut last = 0.0;
        for (k, u) in u_app.iter_mut().enumerate() {
            if let Some(v) = applied.get(&(k as u64)) {
                last = *v;
            }
            *u = last;
        }
        Series { y, cmd, u_app }
    }
}

/// The events that change the law, sorted and folded ([`fold_same_sample`]), and the samples
/// where segments split: each group's first, and after a ramp's last.
fn law_changes(events: &[ControlEvent]) -> (Vec<ControlEvent>, Vec<u64>) {
    let mut events: Vec<ControlEvent> = events
        .iter()
        .filter(|e| event_kind::changes_the_law(e.kind))
        .copied()
        .collect();
    events.sort_by_key(|e| e.k);
    let events: Vec<ControlEvent> = fold_same_sample(&events).into_iter().map(|e| e.0).collect();
    let mut splits: Vec<u64> = Vec::new();
    for g in group_events(&events) {
        splits.push(events[g.start].k);
        if g.len() > 1 {
            splits.push(events[g.end - 1].k + 1);
        }
    }
    splits.sort_unstable();
    (events, splits)
}

/// The segments that start at a split in `splits` and hold no indexed sample of `indexed`.
fn unindexed_segments(
    indexed: &[SegmentIndexes],
    splits: &[u64],
    commands: &[Command],
    events: &[ControlEvent],
    start: (usize, f64),
    skip: u64,
    len: usize,
) -> Vec<SegmentIndexes> {
    let mut found = Vec::new();
    for (i, &from) in splits.iter().enumerate() {
        let to = splits.get(i + 1).map_or(len as u64, |&n| n);
        if from < skip.max(1)
            || from >= len as u64
            || indexed.iter().any(|s| (from..to).contains(&s.from_k))
        {
            continue;
        }
        let Some(c) = commands
            .iter()
            .filter(|c| c.seq >= from && c.seq < to)
            .min_by_key(|c| c.seq)
            .or_else(|| {
                commands
                    .iter()
                    .filter(|c| c.seq < from)
                    .max_by_key(|c| c.seq)
            })
        else {
            continue;
        };
        let (ny, lambda) = events
            .iter()
            .rev()
            .find(|e| e.k <= from)
            .map_or(start, |e| (e.ny as usize, e.lambda));
        found.push(Segment::new(c.controller, from, ny, lambda).finish());
    }
    found
}

/// Samples of one controller segment, collected before the variances are taken.
struct Segment {
    controller: u32,
    ny: usize,
    lambda: f64,
    from_k: u64,
    to_k: u64,
    du: Vec<f64>,
    e: Vec<f64>,
    phi: Vec<f64>,
    out_of_band: u64,
}

impl Segment {
    fn new(controller: u32, from_k: u64, ny: usize, lambda: f64) -> Self {
        Segment {
            controller,
            ny,
            lambda,
            from_k,
            to_k: from_k,
            du: Vec::new(),
            e: Vec::new(),
            phi: Vec::new(),
            out_of_band: 0,
        }
    }

    fn finish(self) -> SegmentIndexes {
        SegmentIndexes {
            controller: ControllerKind::name_of(self.controller).to_string(),
            controller_id: self.controller,
            ny: self.ny,
            lambda: self.lambda,
            from_k: self.from_k,
            to_k: self.to_k,
            samples: self.du.len() as u64,
            var_du: variance(&self.du),
            var_e: variance(&self.e),
            var_phi: variance(&self.phi),
            out_of_band: self.out_of_band,
            ms_du: mean_square(&self.du),
            ms_e: mean_square(&self.e),
            ms_phi: mean_square(&self.phi),
            mean_e: if self.e.is_empty() {
                f64::NAN
            } else {
                self.e.iter().sum::<f64>() / self.e.len() as f64
            },
        }
    }
}

/// Names each segment's controller as the recording's config does (external controllers are
/// `ext:NAME` only there).
pub fn name_segments(segments: &mut [SegmentIndexes], cfg: &althold_config::config::GraphConfig) {
    for s in segments {
        s.controller = cfg.controller_name(s.controller_id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variance_is_population_variance() {
        assert_eq!(variance(&[1.0, 3.0]), 1.0);
        assert!(variance(&[]).is_nan());
    }

    #[test]
    fn segments_split_at_controller_changes_and_use_applied_thrust() {
        let n = 40u64;
        let meas: Vec<Measurement> = (0..n)
            .map(|k| Measurement {
                seq: k,
                y_m: if k == 12 { 1.5 } else { 1.0 },
                // The plant applied command k−1 at sample k, with thrust 0.1·(k−1) except command 5
                // which was lost (never echoed).
                applied_u: 0.1 * (k as f64 - 1.0),
                applied_cmd_seq: if k == 0 || k == 6 { u64::MAX } else { k - 1 },
                ..Default::default()
            })
            .collect();
        let cmds: Vec<Command> = (0..n)
            .map(|k| Command {
                seq: k,
                y_r_m: 1.0,
                controller: if k < 20 {
                    ControllerKind::Gmvss as u32
                } else {
                    ControllerKind::P as u32
                },
                ..Default::default()
            })
            .collect();
        let s = segments(&meas, &cmds, &[], 5, 2.0, 2);
        assert_eq!(s.len(), 2);
        assert_eq!(
            (s[0].controller.as_str(), s[0].from_k, s[0].to_k),
            ("gmvss", 2, 19)
        );
        assert_eq!(
            (s[1].controller.as_str(), s[1].from_k, s[1].to_k),
            ("p", 20, 34)
        );
        assert_eq!(s[0].out_of_band, 1, "y(12) = 1.5 is outside ±0.2 m");
        // Δu is 0.1 everywhere except around the lost command 5: u_app(5) holds 0.4, so Δu(5) = 0
        // and Δu(6) = 0.2; the variance is not zero.
        assert!(s[0].var_du > 0.0);
        assert!(s[1].var_du < 1e-20, "constant increments in the P segment");
    }

    /// A step starts a segment; a ramp (a change every sample, or every second one where a
    /// measurement was lost) is one segment from its first change to its last; and the mean
    /// squares count the offset the variances leave out.
    #[test]
    fn a_ramp_is_one_segment_and_powers_count_the_offset() {
        let n = 400u64;
        let meas: Vec<Measurement> = (0..n)
            .map(|k| Measurement {
                seq: k,
                y_m: 1.1,
                applied_u: 0.0,
                applied_cmd_seq: k.saturating_sub(1),
                ..Default::default()
            })
            .collect();
        let cmds: Vec<Command> = (0..n)
            .map(|k| Command {
                seq: k,
                y_r_m: 1.0,
                ..Default::default()
            })
            .collect();
        let reference = |k: u64, y_r_m: f64| ControlEvent {
            k,
            kind: event_kind::REFERENCE,
            ny: 5,
            lambda: 2.0,
            y_r_m,
            ..Default::default()
        };
        let mut events = vec![reference(100, 1.2)];
        // Up from 1.2 to 1.7 (k 230's measurement lost: its change comes with k 231's), then
        // down again: two legs.
        let up = (200..=250).filter(|k| *k != 230);
        events.extend(up.map(|k| reference(k, 1.2 + 0.01 * (k - 200) as f64)));
        events.extend((251..=260).map(|k| reference(k, 1.7 - 0.01 * (k - 250) as f64)));
        events.push(ControlEvent {
            kind: event_kind::SWITCH,
            ..reference(300, 1.6)
        });
        let s = segments(&meas, &cmds, &events, 5, 2.0, 1);
        let spans: Vec<(u64, u64)> = s.iter().map(|s| (s.from_k, s.to_k)).collect();
        assert_eq!(
            spans,
            [
                (1, 99),
                (100, 199),
                (200, 250),
                (251, 260),
                (261, 299),
                (300, 394)
            ]
        );
        assert_eq!(group_events(&events).len(), 4);
        // e = 0.1 throughout: no variance, a power of 0.01.
        assert!(s[0].var_e < 1e-20);
        assert!((s[0].ms_e - 0.01).abs() < 1e-12, "{}", s[0].ms_e);
    }

    /// Issue 29, defect 11: a change whose horizon reaches past the flight still has its
    /// segment (n/a indexes), a one-sample segment has n/a variances, and two references that
    /// took effect at the same sample are one change (the last), not a ramp.
    #[test]
    fn short_and_unreachable_segments_are_listed_and_same_sample_changes_fold() {
        let n = 214u64;
        let meas: Vec<Measurement> = (0..n)
            .map(|k| Measurement {
                seq: k,
                y_m: 1.0 + 0.001 * (k % 7) as f64,
                applied_cmd_seq: k.saturating_sub(1),
                applied_u: 0.01 * (k % 5) as f64,
                ..Default::default()
            })
            .collect();
        let cmds: Vec<Command> = (0..n)
            .map(|k| Command {
                seq: k,
                y_r_m: 1.0,
                controller: if k == 150 {
                    ControllerKind::P as u32
                } else {
                    ControllerKind::Gmvss as u32
                },
                ..Default::default()
            })
            .collect();
        let ev = |k: u64, kind: u32, ny: u64, y_r_m: f64| ControlEvent {
            k,
            kind,
            ny,
            lambda: 5.0,
            y_r_m,
            ..Default::default()
        };
        let events = [
            ev(100, event_kind::REFERENCE, 25, 3.0),
            ev(100, event_kind::REFERENCE, 25, 0.0),
            ev(150, event_kind::SWITCH, 25, 0.0),
            ev(151, event_kind::SWITCH, 25, 0.0),
            ev(184, event_kind::RETUNE, 1000, 0.0),
        ];
        assert_eq!(fold_same_sample(&events).len(), 4);
        assert_eq!(fold_same_sample(&events)[0].1, 2);
        assert_eq!(
            group_events(
                &fold_same_sample(&events)
                    .iter()
                    .map(|e| e.0)
                    .collect::<Vec<_>>()
            )
            .len(),
            4
        );
        let s = segments(&meas, &cmds, &events, 25, 5.0, 1);
        let spans: Vec<(u64, u64, usize)> = s.iter().map(|s| (s.from_k, s.to_k, s.ny)).collect();
        assert_eq!(
            spans,
            [
                (1, 99, 25),
                (100, 149, 25),
                (150, 150, 25),
                (151, 183, 25),
                (184, 184, 1000)
            ],
            "{s:#?}"
        );
        assert_eq!(s[2].samples, 1);
        assert!(
            s[2].var_du.is_nan() && s[2].var_e.is_nan(),
            "one sample: n/a"
        );
        assert_eq!(s[4].samples, 0);
        assert!(
            s[4].var_phi.is_nan(),
            "Ny = 1000 reaches past the flight: n/a"
        );
    }
}
