//! One direction's impairment engine (pure, seeded, in graph time): loss, duplication, limit,
//! reordering, delay with jitter, and rate, applied to each sample as it enters the link.
//!
//! Order per sample, as in netem: loss model → duplication → queue limit → reorder decision →
//! delay + jitter → rate. Delivered samples are the sent ones, bit for bit (the engine moves `T`).
//!
//! Jitter does not reorder: a delayed sample leaves no earlier than the delayed sample before it
//! (netem reorders on jitter, which surprises users controlling a plant); only `reorder` sends a
//! sample ahead of the queue. Correlated jitter uses a Gaussian AR(1) process mapped through each
//! distribution's quantile function, so the marginal distribution is exactly the one asked for.

use althold_wire::spec::{Distribution, Loss, Spec};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::{Rng, SeedableRng};
use rand_distr::{Distribution as _, StandardNormal};
use std::collections::VecDeque;

/// Live counters of one direction.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Counters {
    /// Samples that entered the link.
    pub sent: u64,
    pub delivered: u64,
    pub dropped_model: u64,
    pub dropped_limit: u64,
    pub duplicated: u64,
    /// Samples the reorder model sent ahead, undelayed (netem's `reorder P%`). One that finds the
    /// queue empty overtakes nothing, so out-of-order deliveries can be fewer.
    pub reordered: u64,
    /// Samples in flight that a change of spec released earlier than they were due (see
    /// [`Impairment::set_spec`]).
    pub released_early: u64,
    pub delay_sum_ns: f64,
}

/// Delay statistics over the last delivered samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DelayStats {
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub samples: u64,
}

const DELAY_WINDOW: usize = 4096;

struct Slot<T> {
    release_ns: u64,
    entered_ns: u64,
    item: T,
}

pub struct Impairment<T> {
    spec: Spec,
    rng: ChaCha8Rng,
    loss_prev: bool,
    ge_bad: bool,
    z_prev: f64,
    since_reorder: u64,
    queue: VecDeque<Slot<T>>,
    last_delayed_release: u64,
    last_rate_release: Option<u64>,
    pub counters: Counters,
    delays: Vec<u64>,
    delay_head: usize,
}

/// SplitMix64: derives independent seeds for the two directions from the graph seed.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed.wrapping_add(stream.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Standard normal CDF Φ(z), via erfc (Numerical Recipes' Chebyshev fit, |error| < 1.2e-7).
pub fn normal_cdf(z: f64) -> f64 {
    let x = -z / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * x.abs());
    let y = t
        * (-x * x - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    let erfc = if x >= 0.0 { y } else { 2.0 - y };
    0.5 * erfc
}

/// Pareto(α = 3, x_m = 1) at quantile u, standardized to mean 0, standard deviation 1.
fn std_pareto(u: f64) -> f64 {
    const MEAN: f64 = 1.5;
    const SD: f64 = 0.866_025_403_784_438_6; // sqrt(3/4)
    let x = (1.0 - u.clamp(0.0, 1.0 - 1e-12)).powf(-1.0 / 3.0);
    (x - MEAN) / SD
}

impl<T> Impairment<T> {
    /// `seed` is used unless the spec has its own.
    pub fn new(spec: Spec, seed: u64) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(spec.seed.unwrap_or(seed));
        Impairment {
            spec,
            rng,
            loss_prev: false,
            ge_bad: false,
            z_prev: 0.0,
            since_reorder: 0,
            queue: VecDeque::with_capacity(1024),
            last_delayed_release: 0,
            last_rate_release: None,
            counters: Counters::default(),
            delays: Vec::with_capacity(DELAY_WINDOW),
            delay_head: 0,
        }
    }

    pub fn spec(&self) -> &Spec {
        &self.spec
    }

    /// Changes the impairment at graph time `now_ns` for samples entering from then on. What
    /// is in flight keeps its schedule, but leaves no later than the new spec would have let it
    /// (entered + delay + jitter, or now if that has passed): without that, new samples would
    /// queue behind old ones the new spec does not hold (jitter does not reorder), and
    /// `link set --clear` after a 20 s delay, or `--reset` after a slow `rate`, would deliver
    /// nothing for as long. Nothing is dropped: the samples released early leave in their
    /// order (counted, `released_early`); returns how many. A spec with its own seed restarts
    /// the random stream from it.
    pub fn set_spec(&mut self, spec: Spec, now_ns: u64) -> u64 {
        if let Some(seed) = spec.seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let hold = spec.delay_ns.saturating_add(spec.jitter_ns);
        let mut early = 0;
        for slot in &mut self.queue {
            let latest = slot.entered_ns.saturating_add(hold).max(now_ns);
            if slot.release_ns > latest {
                slot.release_ns = latest;
                early += 1;
            }
        }
        if early > 0 {
            // Stable: samples due at the same time keep their order.
            self.queue
                .make_contiguous()
                .sort_by_key(|slot| slot.release_ns);
            let last = self.queue.back().map_or(0, |slot| slot.release_ns);
            self.last_delayed_release = self.last_delayed_release.min(last);
            self.last_rate_release = self.last_rate_release.map(|r| r.min(last.max(now_ns)));
        }
        if spec.rate_pps == 0.0 {
            self.last_rate_release = None;
        }
        self.counters.released_early += early;
        self.spec = spec;
        self.since_reorder = 0;
        early
    }

    /// Samples in flight longer than the spec in force delays one (delay + jitter): held by an
    /// earlier spec or queued behind a rate.
    pub fn overdue(&self, now_ns: u64) -> usize {
        let hold = self.spec.delay_ns.saturating_add(self.spec.jitter_ns);
        self.queue
            .iter()
            .filter(|s| now_ns.saturating_sub(s.entered_ns) > hold)
            .count()
    }

    fn uniform(&mut self) -> f64 {
        // 53 random bits → [0, 1)
        (self.rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn gauss(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    fn lost(&mut self) -> bool {
        match self.spec.loss {
            Loss::None => false,
            Loss::Random { p, corr } => {
                // Two-state chain with stationary loss rate p and lag-1 correlation corr.
                let q = if self.loss_prev {
                    p + corr * (1.0 - p)
                } else {
                    p * (1.0 - corr)
                };
                let lost = self.uniform() < q;
                self.loss_prev = lost;
                lost
            }
            Loss::GilbertElliott {
                p,
                r,
                one_minus_h,
                one_minus_k,
                ..
            } => {
                let switch = self.uniform();
                self.ge_bad = if self.ge_bad { switch >= r } else { switch < p };
                let loss = if self.ge_bad {
                    one_minus_h
                } else {
                    one_minus_k
                };
                self.uniform() < loss
            }
        }
    }

    /// The jitter of the next delayed sample (ns, may be negative).
    fn jitter(&mut self) -> f64 {
        let j = self.spec.jitter_ns as f64;
        if j == 0.0 {
            return 0.0;
        }
        let rho = self.spec.delay_corr;
        let z = rho * self.z_prev + (1.0 - rho * rho).sqrt() * self.gauss();
        self.z_prev = z;
        let x = match self.spec.distribution {
            // netem's default: uniform over ±jitter.
            Distribution::Uniform => 2.0 * normal_cdf(z) - 1.0,
            Distribution::Normal => z,
            Distribution::Pareto => std_pareto(normal_cdf(z)),
            // A normal part with 25 % of the variance plus a Pareto part with 75 %.
            Distribution::ParetoNormal => {
                0.5 * self.gauss() + 0.75f64.sqrt() * std_pareto(normal_cdf(z))
            }
        };
        j * x
    }

    fn schedule(&mut self, entered_ns: u64, item: T) {
        if self.queue.len() >= self.spec.limit {
            self.counters.dropped_limit += 1;
            return;
        }
        let immediate = self.spec.reorder > 0.0
            && self.since_reorder + 1 >= self.spec.reorder_gap
            && self.uniform() < self.spec.reorder;
        let mut release = if immediate {
            self.since_reorder = 0;
            self.counters.reordered += 1;
            entered_ns
        } else {
            if self.spec.reorder > 0.0 {
                self.since_reorder += 1;
            }
            // A heavy-tailed jitter draw never holds a sample past the 60 s a link may delay.
            let d = (self.spec.delay_ns as f64 + self.jitter())
                .clamp(0.0, althold_wire::spec::MAX_DELAY_NS as f64)
                .round() as u64;
            // No reordering from jitter: leave after the previous delayed sample.
            let r = (entered_ns + d).max(self.last_delayed_release);
            self.last_delayed_release = r;
            r
        };
        if self.spec.rate_pps > 0.0 {
            let interval = (1e9 / self.spec.rate_pps).round() as u64;
            if let Some(last) = self.last_rate_release {
                release = release.max(last + interval);
            }
            self.last_rate_release = Some(release);
        }
        let pos = self.queue.partition_point(|s| s.release_ns <= release);
        self.queue.insert(
            pos,
            Slot {
                release_ns: release,
                entered_ns,
                item,
            },
        );
    }

    /// Takes a sample that entered the link at graph time `entered_ns`.
    pub fn push(&mut self, entered_ns: u64, item: T)
    where
        T: Copy,
    {
        self.counters.sent += 1;
        if self.lost() {
            self.counters.dropped_model += 1;
            return;
        }
        let duplicate = self.spec.duplicate > 0.0 && self.uniform() < self.spec.duplicate;
        self.schedule(entered_ns, item);
        if duplicate {
            self.counters.duplicated += 1;
            self.schedule(entered_ns, item);
        }
    }

    /// The next sample due at or before `now_ns`, with the time it entered the link.
    pub fn pop_due(&mut self, now_ns: u64) -> Option<(u64, T)> {
        if self.queue.front()?.release_ns > now_ns {
            return None;
        }
        let slot = self.queue.pop_front()?;
        let delay = now_ns - slot.entered_ns;
        self.counters.delivered += 1;
        self.counters.delay_sum_ns += delay as f64;
        if self.delays.len() < DELAY_WINDOW {
            self.delays.push(delay);
        } else {
            self.delays[self.delay_head] = delay;
            self.delay_head = (self.delay_head + 1) % DELAY_WINDOW;
        }
        Some((slot.entered_ns, slot.item))
    }

    pub fn next_due(&self) -> Option<u64> {
        self.queue.front().map(|s| s.release_ns)
    }

    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    /// Mean over all delivered samples; percentiles over the last 4096.
    pub fn delay_stats(&self) -> DelayStats {
        let mut d = self.delays.clone();
        d.sort_unstable();
        let pick = |q: f64| {
            if d.is_empty() {
                0.0
            } else {
                d[((d.len() - 1) as f64 * q).round() as usize] as f64 / 1e6
            }
        };
        DelayStats {
            mean_ms: if self.counters.delivered > 0 {
                self.counters.delay_sum_ns / self.counters.delivered as f64 / 1e6
            } else {
                0.0
            },
            p50_ms: pick(0.5),
            p99_ms: pick(0.99),
            samples: self.counters.delivered,
        }
    }
}

#[cfg(test)]
mod tests {
    //! Statistical tests over ≥ 100 000 samples in simulated time (one sample every 65 ms).

    use super::*;

    const TS: u64 = 65_000_000;
    const N: u64 = 200_000;

    fn run(spec: &str, n: u64) -> (Impairment<u64>, Vec<(u64, u64, u64)>) {
        let mut imp = Impairment::new(Spec::parse(spec).unwrap(), 42);
        let mut out = Vec::new(); // (seq, entered, delivered at)
        for k in 0..n {
            let t = k * TS;
            imp.push(t, k);
            while let Some((entered, seq)) = imp.pop_due(t) {
                out.push((seq, entered, t));
            }
        }
        (imp, out)
    }

    /// Loss indicator of every sent sample.
    fn loss_pattern(spec: &str, n: u64) -> Vec<bool> {
        let mut imp: Impairment<u64> = Impairment::new(Spec::parse(spec).unwrap(), 7);
        (0..n)
            .map(|k| {
                let before = imp.counters.dropped_model;
                imp.push(k, k);
                while imp.pop_due(u64::MAX).is_some() {}
                imp.counters.dropped_model > before
            })
            .collect()
    }

    /// Mean and 3 σ of a statistic over 200 batches (batch means: valid for correlated series).
    fn batch_mean(values: &[f64]) -> (f64, f64) {
        let b = 200;
        let size = values.len() / b;
        let means: Vec<f64> = (0..b)
            .map(|i| values[i * size..(i + 1) * size].iter().sum::<f64>() / size as f64)
            .collect();
        let m = means.iter().sum::<f64>() / b as f64;
        let var = means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (b - 1) as f64;
        (m, 3.0 * (var / b as f64).sqrt())
    }

    fn runs_of_losses(pattern: &[bool]) -> (f64, u64) {
        let mut runs = 0;
        let mut lost = 0;
        for (i, l) in pattern.iter().enumerate() {
            if *l {
                lost += 1;
                if i == 0 || !pattern[i - 1] {
                    runs += 1;
                }
            }
        }
        (lost as f64 / runs as f64, runs)
    }

    #[test]
    fn bernoulli_loss_rate_within_3_sigma() {
        for p in [0.01, 0.3] {
            let pat = loss_pattern(&format!("loss random {}%", p * 100.0), N);
            let rate = pat.iter().filter(|l| **l).count() as f64 / N as f64;
            let sigma = (p * (1.0 - p) / N as f64).sqrt();
            assert!((rate - p).abs() < 3.0 * sigma, "p = {p}: {rate}");
        }
    }

    #[test]
    fn correlated_loss_keeps_its_rate_and_correlation() {
        let pat = loss_pattern("loss random 20% 50%", N);
        let x: Vec<f64> = pat.iter().map(|l| f64::from(u8::from(*l))).collect();
        let (rate, three_sigma) = batch_mean(&x);
        assert!((rate - 0.2).abs() < three_sigma, "{rate} ± {three_sigma}");
        let both = pat.windows(2).filter(|w| w[0] && w[1]).count() as f64 / (N - 1) as f64;
        let corr = (both - rate * rate) / (rate * (1.0 - rate));
        assert!((corr - 0.5).abs() < 0.02, "lag-1 correlation {corr}");
    }

    /// Closed-form loss rate and mean loss-burst length of a Gilbert-Elliott chain.
    fn ge_closed_form(p: f64, r: f64, lb: f64, lg: f64) -> (f64, f64) {
        let pb = p / (p + r);
        let pg = 1.0 - pb;
        let rate = pg * lg + pb * lb;
        // P(L(t−1) = 0, L(t) = 1) with the transition taken before the loss draw.
        let t = [[1.0 - p, p], [r, 1.0 - r]]; // from [good, bad] to [good, bad]
        let pi = [pg, pb];
        let l = [lg, lb];
        let mut start = 0.0;
        for a in 0..2 {
            for b in 0..2 {
                start += pi[a] * (1.0 - l[a]) * t[a][b] * l[b];
            }
        }
        (rate, rate / start)
    }

    #[test]
    fn gilbert_elliott_rate_and_burst_length_within_3_sigma() {
        for (spec, p, r, lb, lg) in [
            ("loss gemodel 1% 30%", 0.01, 0.3, 1.0, 0.0),
            ("loss gemodel 2% 20% 80%", 0.02, 0.2, 0.8, 0.0),
            ("loss gemodel 2% 25% 70% 1%", 0.02, 0.25, 0.7, 0.01),
        ] {
            let pat = loss_pattern(spec, 400_000);
            let (rate_cf, burst_cf) = ge_closed_form(p, r, lb, lg);
            let x: Vec<f64> = pat.iter().map(|l| f64::from(u8::from(*l))).collect();
            let (rate, rate_3s) = batch_mean(&x);
            assert!(
                (rate - rate_cf).abs() < rate_3s,
                "{spec}: rate {rate} vs {rate_cf} ± {rate_3s}"
            );
            // Burst lengths: batch the series of run lengths.
            let mut bursts = Vec::new();
            let mut cur = 0.0;
            for l in &pat {
                if *l {
                    cur += 1.0;
                } else if cur > 0.0 {
                    bursts.push(cur);
                    cur = 0.0;
                }
            }
            let (burst, burst_3s) = batch_mean(&bursts);
            assert!(
                (burst - burst_cf).abs() < burst_3s,
                "{spec}: burst {burst} vs {burst_cf} ± {burst_3s}"
            );
            let (whole, _) = runs_of_losses(&pat);
            assert!((whole - burst).abs() / burst < 0.05);
        }
    }

    /// The delays the engine schedules (entered → release, not the 65 ms tick they are read at),
    /// with samples 10 s apart so that no jitter draw is clamped by the no-reorder rule.
    fn delays(spec: &str) -> Vec<f64> {
        let mut imp: Impairment<u64> = Impairment::new(Spec::parse(spec).unwrap(), 42);
        (0..N)
            .map(|k| {
                imp.push(k * 10_000_000_000, k);
                let due = imp.next_due().unwrap();
                let (entered, _) = imp.pop_due(due).unwrap();
                (due - entered) as f64 / 1e6
            })
            .collect()
    }

    fn mean_sd(v: &[f64]) -> (f64, f64) {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        (
            m,
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
        )
    }

    #[test]
    fn jitter_distributions_have_the_asked_mean_and_sd_within_2_percent() {
        for (spec, sd_expected) in [
            ("delay 100ms 10ms", 10.0 / 3f64.sqrt()),
            ("delay 100ms 10ms distribution normal", 10.0),
            ("delay 100ms 10ms 50% distribution normal", 10.0),
            ("delay 100ms 10ms 30%", 10.0 / 3f64.sqrt()),
        ] {
            let (m, sd) = mean_sd(&delays(spec));
            assert!((m - 100.0).abs() / 100.0 < 0.02, "{spec}: mean {m}");
            assert!(
                (sd - sd_expected).abs() / sd_expected < 0.02,
                "{spec}: sd {sd} vs {sd_expected}"
            );
        }
        let v = delays("delay 100ms 10ms distribution uniform");
        assert!(
            v.iter().all(|d| (90.0..=110.0).contains(d)),
            "uniform stays within ±jitter"
        );
        // Pareto (α = 3): its sample sd converges too slowly to test; its quantiles are closed-form.
        // Standardized: x(u) = ((1 − u)^(−1/3) − 1.5) / sqrt(3/4).
        let mut v = delays("delay 200ms 10ms distribution pareto");
        v.sort_by(f64::total_cmp);
        let q = |u: f64| v[((v.len() - 1) as f64 * u) as usize];
        let x = |u: f64| 200.0 + 10.0 * (((1.0f64 - u).powf(-1.0 / 3.0)) - 1.5) / 0.75f64.sqrt();
        for u in [0.1, 0.5, 0.9, 0.99] {
            assert!(
                (q(u) - x(u)).abs() / x(u) < 0.005,
                "pareto q({u}) = {} vs {}",
                q(u),
                x(u)
            );
        }
        // Pareto-normal: mean as asked, skewed right.
        let mut v = delays("delay 200ms 10ms distribution paretonormal");
        let (m, _) = mean_sd(&v);
        assert!((m - 200.0).abs() < 1.0, "paretonormal mean {m}");
        v.sort_by(f64::total_cmp);
        let q = |u: f64| v[((v.len() - 1) as f64 * u) as usize];
        assert!(
            q(0.99) - q(0.5) > 1.5 * (q(0.5) - q(0.01)),
            "a heavy right tail"
        );
    }

    #[test]
    fn jitter_does_not_reorder_but_reorder_does() {
        let (imp, out) = run("delay 100ms 60ms distribution normal", 50_000);
        assert!(
            out.windows(2).all(|w| w[0].0 < w[1].0),
            "jitter alone keeps the order"
        );
        assert_eq!(imp.counters.reordered, 0);
        let (imp, out) = run("delay 200ms reorder 25%", N);
        let rate = imp.counters.reordered as f64 / N as f64;
        let sigma = (0.25 * 0.75 / N as f64).sqrt();
        assert!((rate - 0.25).abs() < 3.0 * sigma, "reorder rate {rate}");
        let out_of_order = out.windows(2).filter(|w| w[0].0 > w[1].0).count() as f64 / N as f64;
        assert!(out_of_order > 0.2 && out_of_order <= rate, "{out_of_order}");
        let (imp, _) = run("delay 200ms reorder 50% gap 4", N);
        // Every 4th delayed sample may go ahead, with probability 50 %: 1 in (3 + 1/0.5) = 1 in 5.
        let rate = imp.counters.reordered as f64 / N as f64;
        assert!((rate - 0.2).abs() < 0.005, "gap rate {rate}");
    }

    #[test]
    fn duplicates_within_3_sigma_and_bit_identical() {
        let (imp, out) = run("duplicate 5%", N);
        let rate = imp.counters.duplicated as f64 / N as f64;
        let sigma = (0.05 * 0.95 / N as f64).sqrt();
        assert!((rate - 0.05).abs() < 3.0 * sigma, "{rate}");
        assert_eq!(out.len() as u64, N + imp.counters.duplicated);
        // Every delivered sample is one that was sent, unchanged; duplicates are adjacent copies.
        assert!(out.iter().all(|(seq, entered, _)| *entered == seq * TS));
    }

    #[test]
    fn rate_and_limit_bound_the_queue_and_count_drops() {
        // 15.4 samples/s into a 5 pps link: the queue fills to the limit and the rest is dropped.
        let (imp, out) = run("rate 5pps limit 10", 10_000);
        let c = imp.counters;
        assert!(c.dropped_limit > 0);
        assert_eq!(c.sent, c.delivered + c.dropped_limit + imp.queued() as u64);
        let spacing: Vec<u64> = out.windows(2).map(|w| w[1].2 - w[0].2).collect();
        assert!(
            spacing.iter().all(|s| *s >= 195_000_000),
            "at most one per 200 ms (on 65 ms ticks)"
        );
    }

    #[test]
    fn a_change_releases_what_the_new_spec_would_not_hold_and_counts_it() {
        // 20 s of delay, then a clean link 2 s later: the 31 samples in flight would hold every
        // new one behind them (jitter does not reorder) for 18 s; they leave at once, in order.
        let mut imp = Impairment::new(Spec::parse("delay 20s").unwrap(), 1);
        for k in 0..31u64 {
            imp.push(k * TS, k);
        }
        let now = 31 * TS;
        assert_eq!(imp.set_spec(Spec::default(), now), 31);
        assert_eq!(imp.counters.released_early, 31);
        imp.push(now, 99);
        let out: Vec<u64> = std::iter::from_fn(|| imp.pop_due(now).map(|(_, v)| v)).collect();
        assert_eq!(out, (0..31).chain([99]).collect::<Vec<_>>());
        // A shorter delay: each leaves no later than it would have under it.
        let mut imp = Impairment::new(Spec::parse("delay 195ms").unwrap(), 1);
        imp.push(0, 1);
        imp.push(TS, 2);
        assert_eq!(imp.set_spec(Spec::parse("delay 100ms").unwrap(), TS + 1), 2);
        assert_eq!(imp.pop_due(100_000_000), Some((0, 1)));
        assert_eq!(imp.pop_due(TS + 100_000_000), Some((TS, 2)));
        // A longer delay keeps what is in flight on its schedule.
        let mut imp = Impairment::new(Spec::parse("delay 130ms").unwrap(), 1);
        imp.push(0, 1);
        assert_eq!(imp.set_spec(Spec::parse("delay 500ms").unwrap(), TS), 0);
        assert_eq!(imp.pop_due(130_000_000 - 1), None);
        assert_eq!(imp.pop_due(130_000_000), Some((0, 1)));
        // A rate queue that would take months: emptied by going back to the start's spec.
        let mut imp = Impairment::new(Spec::parse("rate 0.0000001pps").unwrap(), 1);
        for k in 0..157u64 {
            imp.push(k * TS, k);
        }
        let now = 157 * TS;
        assert!(imp.overdue(now) >= 150, "{}", imp.overdue(now));
        assert_eq!(imp.set_spec(Spec::parse("delay 195ms").unwrap(), now), 156);
        let out: Vec<u64> = std::iter::from_fn(|| imp.pop_due(now).map(|(_, v)| v)).collect();
        assert_eq!(
            out,
            (0..155).collect::<Vec<_>>(),
            "those in flight over 195 ms at once"
        );
        let out: Vec<u64> =
            std::iter::from_fn(|| imp.pop_due(now + 195_000_000).map(|(_, v)| v)).collect();
        assert_eq!(out, [155, 156], "the others 195 ms after they entered");
        assert_eq!(imp.queued(), 0);
    }

    #[test]
    fn same_seed_same_pattern() {
        let a = loss_pattern("loss random 30% delay 10ms 5ms", 10_000);
        let b = loss_pattern("loss random 30% delay 10ms 5ms", 10_000);
        let c = loss_pattern("loss random 30% delay 10ms 5ms seed 5", 10_000);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn normal_cdf_is_accurate() {
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-7);
        assert!((normal_cdf(1.96) - 0.975_002_1).abs() < 1e-6);
        assert!((normal_cdf(-3.0) - 0.001_349_898).abs() < 1e-6);
    }
}
