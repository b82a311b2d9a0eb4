//! A fixed-size latency histogram: recording a value never allocates, so it can sit on the sample
//! path of a process (the plant's loop-overhead figure, issue 7) and be summarised at exit.

use serde::{Deserialize, Serialize};

/// Resolution and range: 1 µs buckets up to [`Self::RANGE_US`], then [`Self::COARSE_US`]-µs
/// buckets up to [`Self::COARSE_RANGE_US`] (a loop through a delayed link: the default 325 ms);
/// longer values land in one overflow count (their maximum is still exact).
pub struct LatencyHistogram {
    buckets: Box<[u32]>,
    coarse: Box<[u32]>,
    /// Counts per [`Self::BLOCK`] buckets (fine, then coarse): a quantile walks these and one
    /// block, not 196 608 buckets (the plant computes its p50 and p99 at every heartbeat).
    blocks: Box<[u64]>,
    overflow: u64,
    count: u64,
    min_ns: u64,
    max_ns: u64,
    sum_ns: u128,
}

/// What a histogram says, in µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    /// Samples.
    pub count: u64,
    /// Smallest (µs).
    pub min_us: f64,
    /// Median (µs).
    pub p50_us: f64,
    /// 99th percentile (µs).
    pub p99_us: f64,
    /// 99.9th percentile (µs).
    pub p999_us: f64,
    /// Largest (µs).
    pub max_us: f64,
    /// Mean (µs).
    pub mean_us: f64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// Range of 1-µs bins; longer latencies count in the last one.
    pub const RANGE_US: usize = 1 << 17; // 131 ms: two sample periods
    /// Width of a bucket past [`Self::RANGE_US`].
    pub const COARSE_US: usize = 100;
    /// Buckets per entry of the block counts.
    const BLOCK: usize = 1024;
    /// Range of the coarse buckets.
    pub const COARSE_RANGE_US: usize = Self::RANGE_US + (1 << 16) * Self::COARSE_US; // 6.7 s

    /// An empty histogram.
    pub fn new() -> Self {
        Self {
            buckets: vec![0; Self::RANGE_US].into_boxed_slice(),
            coarse: vec![0; Self::COARSE_BUCKETS].into_boxed_slice(),
            blocks: vec![0; (Self::RANGE_US + Self::COARSE_BUCKETS) / Self::BLOCK]
                .into_boxed_slice(),
            overflow: 0,
            count: 0,
            min_ns: u64::MAX,
            max_ns: 0,
            sum_ns: 0,
        }
    }

    const COARSE_BUCKETS: usize = (Self::COARSE_RANGE_US - Self::RANGE_US) / Self::COARSE_US;

    /// Bucket `i` of the fine buckets followed by the coarse ones, and its upper edge (µs).
    fn bucket(&self, i: usize) -> (u32, usize) {
        match i.checked_sub(Self::RANGE_US) {
            None => (self.buckets[i], i + 1),
            Some(j) => (self.coarse[j], Self::RANGE_US + (j + 1) * Self::COARSE_US),
        }
    }

    /// Counts one latency of `ns`.
    pub fn record_ns(&mut self, ns: u64) {
        let us = (ns / 1000) as usize;
        let index = match us.checked_sub(Self::RANGE_US) {
            None => Some(us),
            Some(past) => Some(Self::RANGE_US + past / Self::COARSE_US)
                .filter(|&i| i < Self::RANGE_US + Self::COARSE_BUCKETS),
        };
        match index {
            Some(i) if i < Self::RANGE_US => {
                self.buckets[i] = self.buckets[i].saturating_add(1);
                self.blocks[i / Self::BLOCK] += 1;
            }
            Some(i) => {
                let b = &mut self.coarse[i - Self::RANGE_US];
                *b = b.saturating_add(1);
                self.blocks[i / Self::BLOCK] += 1;
            }
            None => self.overflow += 1,
        }
        self.count += 1;
        self.min_ns = self.min_ns.min(ns);
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += u128::from(ns);
    }

    /// Latencies counted.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The value (µs, the bucket's upper edge; exact min/max at the ends) at quantile `q`.
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0u64;
        for (b, &in_block) in self.blocks.iter().enumerate() {
            if seen + in_block < rank {
                seen += in_block;
                continue;
            }
            for i in b * Self::BLOCK..(b + 1) * Self::BLOCK {
                let (n, edge) = self.bucket(i);
                seen += u64::from(n);
                if seen >= rank {
                    return (edge as f64)
                        .min(self.max_ns as f64 / 1e3)
                        .max(self.min_ns as f64 / 1e3);
                }
            }
        }
        self.max_ns as f64 / 1e3
    }

    /// Count, min, p50, p99, p99.9, max and mean.
    pub fn summary(&self) -> LatencySummary {
        if self.count == 0 {
            return LatencySummary::default();
        }
        LatencySummary {
            count: self.count,
            min_us: self.min_ns as f64 / 1e3,
            p50_us: self.quantile_us(0.5),
            p99_us: self.quantile_us(0.99),
            p999_us: self.quantile_us(0.999),
            max_us: self.max_ns as f64 / 1e3,
            mean_us: self.sum_ns as f64 / self.count as f64 / 1e3,
        }
    }
}

/// What a real-time plant measured of its loop, written to `loop-<id>.json` next to the recording.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LoopStats {
    /// The drone.
    pub drone_id: u32,
    /// Samples published.
    pub samples: u64,
    /// The first samples of the run, left out of the figures below (process start-up).
    pub warmup_samples: u64,
    /// Ticks taken more than half a period after their deadline.
    pub late_ticks: u64,
    /// Commands received that answer a measurement of this run.
    pub commands: u64,
    /// Of those, commands that arrived more than a period after their measurement: a missed period.
    pub late_commands: u64,
    /// From publishing y(k) to receiving the command u(k) computed from it, through link,
    /// controller and link again: with no impairment on the link, the graph's loop overhead; it
    /// includes whatever delay the link is set to.
    pub round_trip: LatencySummary,
}

impl LoopStats {
    /// Writes them to `path` (JSON) at the end of a flight. The flight is over and went well:
    /// statistics that do not fit (a full disk) are a warning, not a failed run.
    pub fn write_or_warn(&self, path: &std::path::Path) {
        let written = serde_json::to_string_pretty(self)
            .map_err(std::io::Error::other)
            .and_then(|text| std::fs::write(path, text + "\n"));
        if let Err(e) = written {
            let _ = std::fs::remove_file(path);
            tracing::warn!("cannot write the loop statistics {}: {e}", path.display());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_of_a_known_spread() {
        let mut h = LatencyHistogram::new();
        for us in 1..=1000u64 {
            h.record_ns(us * 1000 - 500);
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert!((s.p50_us - 500.0).abs() <= 1.0, "{s:?}");
        assert!((s.p99_us - 990.0).abs() <= 1.0, "{s:?}");
        assert!((s.min_us - 0.5).abs() < 1e-9 && (s.max_us - 999.5).abs() < 1e-9);
        assert!((s.mean_us - 500.0).abs() < 1e-6, "{s:?}");
    }

    #[test]
    fn overflow_keeps_the_maximum() {
        let mut h = LatencyHistogram::new();
        h.record_ns(10_000);
        h.record_ns(9_000_000_000);
        assert_eq!(h.quantile_us(1.0), 9e6);
        assert_eq!(h.summary().max_us, 9e6);
        assert_eq!(LatencyHistogram::new().summary().count, 0);
    }

    /// A loop through the default link (325 ms) has quantiles to 100 µs, not just its maximum.
    #[test]
    fn long_latencies_have_coarse_quantiles() {
        let mut h = LatencyHistogram::new();
        for i in 0..100u64 {
            h.record_ns(325_000_000 + i * 10_000); // 325.00 .. 325.99 ms
        }
        let s = h.summary();
        assert!((s.p50_us - 325_500.0).abs() <= 100.0, "{s:?}");
        assert!((s.p99_us - 325_990.0).abs() <= 100.0, "{s:?}");
        assert!(s.p50_us < s.p99_us, "{s:?}");
    }
}
