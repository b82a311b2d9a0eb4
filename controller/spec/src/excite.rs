//! Excitation for identification (`up --excite`): a known signal added to the active
//! controller's thrust, inside the saturation, so that a closed-loop flight carries enough
//! information about the thrust → altitude dynamics (a P loop alone excites only with its noise).
//!
//! - `prbs:AMP[:p=P]`: ±AMP, changing sign with probability P per sample (default 0.05: on
//!   average every 20 samples, 1.3 s at the paper's Ts — slow enough to move the altitude).
//! - `steps:AMP@PERIOD`: +AMP, then −AMP, changing every PERIOD (samples, or a time: `2s`,
//!   `650ms`).
//!
//! The value at sample k is a function of (spec, seed, the k it started at, k) alone: a
//! restarted controller that knows those continues the same signal, and a run's seed fixes it.

/// The largest amplitude accepted: half the thrust range, so that the controller always keeps
/// authority to hold the drone.
pub const MAX_AMPLITUDE: f64 = 0.5;

/// Default probability per sample of a PRBS sign change.
pub const DEFAULT_P: f64 = 0.05;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Excitation {
    Prbs { amplitude: f64, p: f64 },
    Steps { amplitude: f64, period: u64 },
}

/// Why an excitation spec is refused, in the words `up --excite` answers with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecError(String);

impl std::fmt::Display for SpecError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SpecError {}

impl Excitation {
    /// Parses `prbs:AMP[:p=P]` or `steps:AMP@PERIOD`; `ts_s` turns a time period into samples.
    pub fn parse(spec: &str, ts_s: f64) -> Result<Excitation, SpecError> {
        Self::parse_text(spec, ts_s).map_err(SpecError)
    }

    fn parse_text(spec: &str, ts_s: f64) -> Result<Excitation, String> {
        let spec = spec.trim();
        let amp = |s: &str| -> Result<f64, String> {
            let a: f64 = s
                .parse()
                .map_err(|_| format!("excitation amplitude {s:?}: not a number"))?;
            if !(a > 0.0 && a <= MAX_AMPLITUDE) {
                return Err(format!(
                    "excitation amplitude {a}: must be in (0, {MAX_AMPLITUDE}] (gaz units; the \
                     controller keeps the rest of the thrust range to hold the drone)"
                ));
            }
            Ok(a)
        };
        if let Some(rest) = spec.strip_prefix("prbs:") {
            let mut parts = rest.split(':');
            let amplitude = amp(parts.next().unwrap_or(""))?;
            let mut p = DEFAULT_P;
            for opt in parts {
                let Some(v) = opt.strip_prefix("p=") else {
                    return Err(format!(
                        "excitation option {opt:?}: prbs takes p=P (the probability per sample of a sign change)"
                    ));
                };
                p = v
                    .parse()
                    .map_err(|_| format!("excitation p={v:?}: not a number"))?;
                if !(p > 0.0 && p <= 1.0) {
                    return Err(format!("excitation p = {p}: must be in (0, 1]"));
                }
            }
            return Ok(Excitation::Prbs { amplitude, p });
        }
        if let Some(rest) = spec.strip_prefix("steps:") {
            let (a, period) = rest.split_once('@').ok_or_else(|| {
                format!("excitation {spec:?}: steps needs AMP@PERIOD (e.g. steps:0.1@2s)")
            })?;
            let amplitude = amp(a)?;
            let period = parse_period(period, ts_s)?;
            return Ok(Excitation::Steps { amplitude, period });
        }
        Err(format!(
            "excitation {spec:?}: expected prbs:AMP[:p=P] or steps:AMP@PERIOD (or off)"
        ))
    }

    pub fn amplitude(&self) -> f64 {
        match *self {
            Excitation::Prbs { amplitude, .. } | Excitation::Steps { amplitude, .. } => amplitude,
        }
    }
}

/// The spec it parses from (a period in samples).
impl std::fmt::Display for Excitation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Excitation::Prbs { amplitude, p } => write!(f, "prbs:{amplitude}:p={p}"),
            Excitation::Steps { amplitude, period } => write!(f, "steps:{amplitude}@{period}"),
        }
    }
}

/// A period in samples (`40`) or as a time (`2s`, `650ms`), at least one sample.
fn parse_period(s: &str, ts_s: f64) -> Result<u64, String> {
    let s = s.trim();
    let bad = || format!("excitation period {s:?}: expected samples (40) or a time (2s, 650ms)");
    let samples = if let Some(ms) = s.strip_suffix("ms") {
        let t: f64 = ms.parse().map_err(|_| bad())?;
        (t / 1000.0 / ts_s).round()
    } else if let Some(sec) = s.strip_suffix('s') {
        let t: f64 = sec.parse().map_err(|_| bad())?;
        (t / ts_s).round()
    } else {
        s.parse::<u64>().map_err(|_| bad())? as f64
    };
    if !(1.0..=1e9).contains(&samples) {
        return Err(format!(
            "excitation period {s:?}: must be at least one sample and finite"
        ));
    }
    Ok(samples as u64)
}

/// The excitation signal of one run from sample `start_k` on.
#[derive(Debug, Clone)]
pub struct Exciter {
    spec: Excitation,
    seed: u64,
    start_k: u64,
    /// The PRBS sign at `at_k` (+1 or −1).
    sign: f64,
    at_k: u64,
}

impl Exciter {
    pub fn new(spec: Excitation, seed: u64, start_k: u64) -> Exciter {
        Exciter {
            spec,
            seed,
            start_k,
            sign: 1.0,
            at_k: start_k,
        }
    }

    pub fn spec(&self) -> Excitation {
        self.spec
    }

    pub fn start_k(&self) -> u64 {
        self.start_k
    }

    /// e(k): 0 before the start; samples may be skipped (lost measurements), never revisited
    /// except by starting over (which a k before the last one does: the same value again).
    pub fn value(&mut self, k: u64) -> f64 {
        if k < self.start_k {
            return 0.0;
        }
        match self.spec {
            Excitation::Steps { amplitude, period } => {
                if ((k - self.start_k) / period).is_multiple_of(2) {
                    amplitude
                } else {
                    -amplitude
                }
            }
            Excitation::Prbs { amplitude, p } => {
                if k < self.at_k {
                    self.sign = 1.0;
                    self.at_k = self.start_k;
                }
                while self.at_k < k {
                    self.at_k += 1;
                    if uniform(self.seed, self.at_k) < p {
                        self.sign = -self.sign;
                    }
                }
                amplitude * self.sign
            }
        }
    }
}

/// A uniform number in [0, 1) from (seed, k): SplitMix64 of both, so the signal needs no
/// generator state to be continued.
fn uniform(seed: u64, k: u64) -> f64 {
    let mut z = seed
        ^ 0x6578_6369_7465_u64.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ k.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_bad_ones_are_refused_with_why() {
        assert_eq!(
            Excitation::parse("prbs:0.1", 0.065),
            Ok(Excitation::Prbs {
                amplitude: 0.1,
                p: DEFAULT_P
            })
        );
        assert_eq!(
            Excitation::parse("prbs:0.2:p=0.1", 0.065),
            Ok(Excitation::Prbs {
                amplitude: 0.2,
                p: 0.1
            })
        );
        assert_eq!(
            Excitation::parse("steps:0.1@2s", 0.065),
            Ok(Excitation::Steps {
                amplitude: 0.1,
                period: 31
            })
        );
        for spec in ["prbs:0.2:p=0.1", "steps:0.1@31"] {
            let x = Excitation::parse(spec, 0.065).unwrap();
            assert_eq!(x.to_string(), spec);
            assert_eq!(Excitation::parse(&x.to_string(), 0.065), Ok(x));
        }
        assert_eq!(
            Excitation::parse("steps:0.1@650ms", 0.065),
            Ok(Excitation::Steps {
                amplitude: 0.1,
                period: 10
            })
        );
        for (bad, why) in [
            ("prbs:0.9", "(0, 0.5]"),
            ("prbs:x", "not a number"),
            ("prbs:0.1:q=2", "p=P"),
            ("prbs:0.1:p=0", "(0, 1]"),
            ("steps:0.1", "AMP@PERIOD"),
            ("steps:0.1@0", "at least one sample"),
            ("sine:0.1", "expected prbs"),
        ] {
            let e = Excitation::parse(bad, 0.065).unwrap_err().to_string();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn prbs_is_seeded_switches_at_its_rate_and_continues_after_a_restart() {
        let spec = Excitation::parse("prbs:0.1:p=0.1", 0.065).unwrap();
        let mut a = Exciter::new(spec, 7, 100);
        let xs: Vec<f64> = (0..20_100).map(|k| a.value(k)).collect();
        assert!(xs[..100].iter().all(|&x| x == 0.0));
        assert!(xs[100..].iter().all(|&x| x.abs() == 0.1));
        let flips = xs[100..].windows(2).filter(|w| w[0] != w[1]).count();
        assert!((1700..2300).contains(&flips), "{flips} flips in 20000");
        // A new exciter (a restarted controller) that knows the seed and the start agrees.
        let mut b = Exciter::new(spec, 7, 100);
        assert_eq!(b.value(15_000), xs[15_000]);
        // Skipped samples change nothing; another seed is another signal.
        assert_eq!(b.value(15_007), xs[15_007]);
        let mut c = Exciter::new(spec, 8, 100);
        let ys: Vec<f64> = (0..20_100).map(|k| c.value(k)).collect();
        assert_ne!(xs, ys);
        // The mean is near zero: it does not push the drone away on average.
        let mean = xs[100..].iter().sum::<f64>() / 20_000.0;
        assert!(mean.abs() < 0.02, "mean {mean}");
    }

    #[test]
    fn steps_alternate_every_period() {
        let mut s = Exciter::new(
            Excitation::Steps {
                amplitude: 0.2,
                period: 3,
            },
            0,
            10,
        );
        let xs: Vec<f64> = (8..20).map(|k| s.value(k)).collect();
        assert_eq!(
            xs,
            [
                0.0, 0.0, 0.2, 0.2, 0.2, -0.2, -0.2, -0.2, 0.2, 0.2, 0.2, -0.2
            ]
        );
    }
}
