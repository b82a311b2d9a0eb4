//! The impairment spec of one link direction, in Linux netem's own words:
//!
//! ```text
//! delay TIME [JITTER [CORR%]] [distribution uniform|normal|pareto|paretonormal]
//! loss random P% [CORR%]          (also: loss P%)
//! loss gemodel P% [R% [1-H% [1-K%]]]
//! duplicate P%
//! reorder P% [gap N]
//! rate N[pps]                     (packets per second)
//! limit N                         (queue bound; overflow is dropped and counted)
//! seed S
//! ```
//!
//! Times take a unit (`us`, `ms`, `s`); percentages may omit the `%`. An empty spec is a perfect link.
//! Errors name the token that is wrong.

use std::fmt;

/// Longest delay a spec may ask for.
pub const MAX_DELAY_NS: u64 = 60_000_000_000;
/// The fastest `rate` (one packet per ns): above it a rate limits nothing.
pub const MAX_RATE_PPS: f64 = 1e9;
/// Longest spec text, in bytes: what the control plane carries (`link set`), and so what a
/// config or `up --uplink` may give too.
pub const MAX_TEXT_LEN: usize = 240;

/// A long text shortened for an error message.
pub fn shorten(text: &str) -> String {
    const KEEP: usize = 60;
    if text.chars().count() <= KEEP {
        return text.to_string();
    }
    let head: String = text.chars().take(KEEP).collect();
    format!("{head}… ({} bytes)", text.len())
}

/// Queue bound when `limit` is not given (netem's default).
pub const DEFAULT_LIMIT: usize = 1000;

/// The distribution of jitter around the delay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Distribution {
    /// Uniform over ±jitter (netem's default).
    Uniform,
    /// Normal with σ = jitter.
    Normal,
    /// Pareto (α = 3) standardised to σ = jitter.
    Pareto,
    /// 25 % of the variance normal, 75 % Pareto.
    ParetoNormal,
}

impl Distribution {
    fn name(self) -> &'static str {
        match self {
            Distribution::Uniform => "uniform",
            Distribution::Normal => "normal",
            Distribution::Pareto => "pareto",
            Distribution::ParetoNormal => "paretonormal",
        }
    }
}

/// A loss model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    /// No loss.
    None,
    /// Bernoulli with probability `p`; `corr` is the lag-1 correlation of the loss indicator.
    Random {
        /// Loss probability.
        p: f64,
        /// Lag-1 correlation of the loss indicator.
        corr: f64,
    },
    /// Gilbert-Elliott: p = P(good → bad), r = P(bad → good), loss probability 1−h in bad, 1−k in good.
    /// Given as 1 (Bernoulli), 2 (simple Gilbert), 3 (Gilbert) or 4 parameters; `given` says how many.
    GilbertElliott {
        /// P(good → bad).
        p: f64,
        /// P(bad → good).
        r: f64,
        /// Loss probability in the bad state.
        one_minus_h: f64,
        /// Loss probability in the good state.
        one_minus_k: f64,
        /// Parameters given (1–4).
        given: u8,
    },
}

/// One direction's impairments.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    /// Base delay (ns).
    pub delay_ns: u64,
    /// Jitter around it (ns; see `distribution`).
    pub jitter_ns: u64,
    /// Correlation of successive jitter draws (0..1).
    pub delay_corr: f64,
    /// Distribution of the jitter.
    pub distribution: Distribution,
    /// The loss model.
    pub loss: Loss,
    /// Probability a sample is sent twice.
    pub duplicate: f64,
    /// Probability a sample skips the delay (sent at once: reordered).
    pub reorder: f64,
    /// Reorder only every gap-th sample (netem's `gap`).
    pub reorder_gap: u64,
    /// Packets per second; 0 = unlimited.
    pub rate_pps: f64,
    /// Most samples queued; more are dropped (0 = unlimited).
    pub limit: usize,
    /// Its own random stream's seed (else derived from `graph.seed`).
    pub seed: Option<u64>,
}

impl Default for Spec {
    fn default() -> Self {
        Spec {
            delay_ns: 0,
            jitter_ns: 0,
            delay_corr: 0.0,
            distribution: Distribution::Uniform,
            loss: Loss::None,
            duplicate: 0.0,
            reorder: 0.0,
            reorder_gap: 1,
            rate_pps: 0.0,
            limit: DEFAULT_LIMIT,
            seed: None,
        }
    }
}

/// A spec that could not be parsed; the message names the bad token.
#[derive(Debug, Clone, PartialEq)]
pub struct SpecError(pub String);

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SpecError {}

fn err<T>(msg: String) -> Result<T, SpecError> {
    Err(SpecError(msg))
}

fn parse_time(tok: &str) -> Result<u64, SpecError> {
    let (num, scale) = if let Some(v) = tok.strip_suffix("us") {
        (v, 1e3)
    } else if let Some(v) = tok.strip_suffix("usec") {
        (v, 1e3)
    } else if let Some(v) = tok.strip_suffix("ms") {
        (v, 1e6)
    } else if let Some(v) = tok.strip_suffix("msec") {
        (v, 1e6)
    } else if let Some(v) = tok.strip_suffix("sec") {
        (v, 1e9)
    } else if let Some(v) = tok.strip_suffix('s') {
        (v, 1e9)
    } else {
        return err(format!(
            "{tok:?}: a time needs a unit (us, ms or s), e.g. 325ms"
        ));
    };
    let v: f64 = num
        .parse()
        .map_err(|_| SpecError(format!("{tok:?} is not a time (e.g. 325ms)")))?;
    if !v.is_finite() {
        return err(format!("{tok:?} is not a finite time (e.g. 325ms)"));
    }
    if v < 0.0 {
        return err(format!("{tok:?}: a time must not be negative"));
    }
    let ns = v * scale;
    if ns > MAX_DELAY_NS as f64 {
        return err(format!("{tok:?}: longer than the 60 s a link may delay"));
    }
    Ok(ns.round() as u64)
}

fn looks_like_time(tok: &str) -> bool {
    tok.chars()
        .next()
        .is_some_and(|c| c.is_ascii_digit() || c == '.' || c == '-')
        && tok.chars().last().is_some_and(|c| c == 's' || c == 'c')
}

fn parse_percent(tok: &str) -> Result<f64, SpecError> {
    let num = tok.strip_suffix('%').unwrap_or(tok);
    let v: f64 = num
        .parse()
        .map_err(|_| SpecError(format!("{tok:?} is not a percentage (e.g. 30%)")))?;
    if !v.is_finite() || !(0.0..=100.0).contains(&v) {
        return err(format!("{tok:?}: a percentage must be between 0% and 100%"));
    }
    Ok(v / 100.0)
}

fn looks_like_number(tok: &str) -> bool {
    tok.chars()
        .next()
        .is_some_and(|c| c.is_ascii_digit() || c == '.' || c == '-')
}

impl Spec {
    /// Parses netem words; see the module doc.
    ///
    /// ```
    /// use althold_wire::spec::{Loss, Spec};
    /// let s = Spec::parse("delay 195ms 20ms loss random 30%").unwrap();
    /// assert_eq!((s.delay_ns, s.jitter_ns), (195_000_000, 20_000_000));
    /// assert!(matches!(s.loss, Loss::Random { p, .. } if (p - 0.3).abs() < 1e-12));
    /// assert!(Spec::parse("delay fast").is_err());
    /// ```
    pub fn parse(text: &str) -> Result<Spec, SpecError> {
        if text.len() > MAX_TEXT_LEN {
            return err(format!(
                "the spec is {} bytes, longer than the {MAX_TEXT_LEN} a link spec may have",
                text.len()
            ));
        }
        let toks: Vec<&str> = text.split_whitespace().collect();
        let mut s = Spec::default();
        let mut i = 0;
        let next_is_number = |i: usize| toks.get(i).is_some_and(|t| looks_like_number(t));
        let mut seen: Vec<&str> = Vec::new();
        while i < toks.len() {
            let word = toks[i];
            i += 1;
            // netem refuses a repeated option rather than taking the last one; so does althold.
            if seen.contains(&word) {
                return err(format!("{word:?} is given twice"));
            }
            seen.push(word);
            match word {
                "delay" => {
                    let Some(t) = toks.get(i) else {
                        return err("\"delay\" needs a time, e.g. delay 325ms".into());
                    };
                    s.delay_ns = parse_time(t)?;
                    i += 1;
                    if toks.get(i).is_some_and(|t| looks_like_time(t)) {
                        s.jitter_ns = parse_time(toks[i])?;
                        i += 1;
                        if next_is_number(i) {
                            s.delay_corr = parse_percent(toks[i])?;
                            i += 1;
                        }
                    }
                }
                "distribution" => {
                    let Some(t) = toks.get(i) else {
                        return err(
                            "\"distribution\" needs uniform, normal, pareto or paretonormal".into(),
                        );
                    };
                    s.distribution = match *t {
                        "uniform" => Distribution::Uniform,
                        "normal" => Distribution::Normal,
                        "pareto" => Distribution::Pareto,
                        "paretonormal" => Distribution::ParetoNormal,
                        other => {
                            return err(format!(
                                "{other:?}: unknown distribution (uniform, normal, pareto, paretonormal)"
                            ));
                        }
                    };
                    i += 1;
                }
                "loss" => {
                    let model = toks.get(i).copied();
                    match model {
                        Some("random") | Some("gemodel") => i += 1,
                        Some(t) if looks_like_number(t) => {}
                        Some(t) => {
                            return err(format!("{t:?}: unknown loss model (random, gemodel)"));
                        }
                        None => {
                            return err(
                                "\"loss\" needs a model or a percentage, e.g. loss random 30%"
                                    .into(),
                            );
                        }
                    }
                    if !next_is_number(i) {
                        return err(format!(
                            "\"loss {}\" needs a percentage",
                            model.unwrap_or("")
                        ));
                    }
                    let mut params = Vec::new();
                    let max = if model == Some("gemodel") { 4 } else { 2 };
                    while params.len() < max && next_is_number(i) {
                        params.push(parse_percent(toks[i])?);
                        i += 1;
                    }
                    s.loss = if model == Some("gemodel") {
                        let p = params[0];
                        let given = params.len() as u8;
                        // netem: r defaults to 1 − p (memoryless: Bernoulli), 1−h to 100 %, 1−k to 0 %.
                        let r = params.get(1).copied().unwrap_or(1.0 - p);
                        let one_minus_h = params.get(2).copied().unwrap_or(1.0);
                        let one_minus_k = params.get(3).copied().unwrap_or(0.0);
                        if p + r == 0.0 {
                            return err("loss gemodel: p and r cannot both be 0%".into());
                        }
                        Loss::GilbertElliott {
                            p,
                            r,
                            one_minus_h,
                            one_minus_k,
                            given,
                        }
                    } else {
                        Loss::Random {
                            p: params[0],
                            corr: params.get(1).copied().unwrap_or(0.0),
                        }
                    };
                }
                "duplicate" => {
                    let Some(t) = toks.get(i) else {
                        return err("\"duplicate\" needs a percentage".into());
                    };
                    s.duplicate = parse_percent(t)?;
                    i += 1;
                }
                "reorder" => {
                    let Some(t) = toks.get(i) else {
                        return err("\"reorder\" needs a percentage".into());
                    };
                    s.reorder = parse_percent(t)?;
                    i += 1;
                    if toks.get(i) == Some(&"gap") {
                        let Some(g) = toks.get(i + 1) else {
                            return err("\"gap\" needs a number of packets".into());
                        };
                        s.reorder_gap =
                            g.parse::<u64>().ok().filter(|g| *g >= 1).ok_or_else(|| {
                                SpecError(format!("gap {g:?}: must be a whole number >= 1"))
                            })?;
                        i += 2;
                    }
                }
                "rate" => {
                    let Some(t) = toks.get(i) else {
                        return err("\"rate\" needs packets per second, e.g. rate 100pps".into());
                    };
                    let num = t.strip_suffix("pps").unwrap_or(t);
                    let v: f64 = num.parse().map_err(|_| {
                        SpecError(format!(
                            "rate {t:?}: expected packets per second, e.g. 100pps"
                        ))
                    })?;
                    if !v.is_finite() || v <= 0.0 {
                        return err(format!("rate {t:?}: must be > 0 packets per second"));
                    }
                    if v > MAX_RATE_PPS {
                        return err(format!(
                            "rate {t:?}: faster than {MAX_RATE_PPS:e} packets per second (one per ns) means no rate"
                        ));
                    }
                    s.rate_pps = v;
                    i += 1;
                }
                "limit" => {
                    let Some(t) = toks.get(i) else {
                        return err("\"limit\" needs a number of packets".into());
                    };
                    s.limit = t.parse::<usize>().ok().filter(|l| *l >= 1).ok_or_else(|| {
                        SpecError(format!("limit {t:?}: must be a whole number >= 1"))
                    })?;
                    i += 1;
                }
                "seed" => {
                    let Some(t) = toks.get(i) else {
                        return err("\"seed\" needs a number".into());
                    };
                    s.seed =
                        Some(t.parse::<u64>().map_err(|_| {
                            SpecError(format!("seed {t:?}: must be a whole number"))
                        })?);
                    i += 1;
                }
                other => {
                    return err(format!(
                        "{other:?}: unknown word (delay, distribution, loss, duplicate, reorder, rate, limit, seed)"
                    ));
                }
            }
        }
        if s.delay_ns + s.jitter_ns > MAX_DELAY_NS {
            return err(format!(
                "delay {} with jitter {}: {:.3} s together, more than the 60 s a link may delay",
                fmt_time(s.delay_ns),
                fmt_time(s.jitter_ns),
                (s.delay_ns + s.jitter_ns) as f64 / 1e9
            ));
        }
        Ok(s)
    }

    /// A spec with just a fixed delay.
    pub fn delay(delay_ns: u64) -> Spec {
        Spec {
            delay_ns,
            ..Spec::default()
        }
    }

    /// No delay, no jitter, no loss, nothing else: a perfect link.
    pub fn is_clean(&self) -> bool {
        *self
            == Spec {
                seed: self.seed,
                ..Spec::default()
            }
    }
}

fn fmt_time(ns: u64) -> String {
    if ns.is_multiple_of(1_000_000) {
        format!("{}ms", ns / 1_000_000)
    } else {
        format!("{}us", ns as f64 / 1e3)
    }
}

fn pct(v: f64) -> String {
    format!("{}%", (v * 100.0 * 1e6).round() / 1e6)
}

impl fmt::Display for Spec {
    /// The canonical netem words of the spec (parses back to the same spec).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts: Vec<String> = Vec::new();
        if self.delay_ns > 0 || self.jitter_ns > 0 {
            let mut d = format!("delay {}", fmt_time(self.delay_ns));
            if self.jitter_ns > 0 {
                d += &format!(" {}", fmt_time(self.jitter_ns));
                if self.delay_corr > 0.0 {
                    d += &format!(" {}", pct(self.delay_corr));
                }
                if self.distribution != Distribution::Uniform {
                    d += &format!(" distribution {}", self.distribution.name());
                }
            }
            parts.push(d);
        }
        match self.loss {
            Loss::None => {}
            Loss::Random { p, corr } => {
                let mut l = format!("loss random {}", pct(p));
                if corr > 0.0 {
                    l += &format!(" {}", pct(corr));
                }
                parts.push(l);
            }
            Loss::GilbertElliott {
                p,
                r,
                one_minus_h,
                one_minus_k,
                given,
            } => {
                let all = [p, r, one_minus_h, one_minus_k];
                let words: Vec<String> = all[..given as usize].iter().map(|v| pct(*v)).collect();
                parts.push(format!("loss gemodel {}", words.join(" ")));
            }
        }
        if self.duplicate > 0.0 {
            parts.push(format!("duplicate {}", pct(self.duplicate)));
        }
        if self.reorder > 0.0 {
            let mut r = format!("reorder {}", pct(self.reorder));
            if self.reorder_gap > 1 {
                r += &format!(" gap {}", self.reorder_gap);
            }
            parts.push(r);
        }
        if self.rate_pps > 0.0 {
            parts.push(format!("rate {}pps", self.rate_pps));
        }
        if self.limit != DEFAULT_LIMIT {
            parts.push(format!("limit {}", self.limit));
        }
        if let Some(seed) = self.seed {
            parts.push(format!("seed {seed}"));
        }
        f.write_str(&parts.join(" "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_netem_words() {
        let s = Spec::parse("delay 325ms").unwrap();
        assert_eq!(s.delay_ns, 325_000_000);
        let s = Spec::parse("delay 100ms 10ms 25% distribution normal loss random 30% 5% duplicate 1% reorder 25% gap 5 rate 50pps limit 20 seed 9").unwrap();
        assert_eq!(
            (s.delay_ns, s.jitter_ns, s.delay_corr),
            (100_000_000, 10_000_000, 0.25)
        );
        assert_eq!(s.distribution, Distribution::Normal);
        assert_eq!(s.loss, Loss::Random { p: 0.3, corr: 0.05 });
        assert_eq!((s.duplicate, s.reorder, s.reorder_gap), (0.01, 0.25, 5));
        assert_eq!((s.rate_pps, s.limit, s.seed), (50.0, 20, Some(9)));
        assert_eq!(
            Spec::parse("loss 2%").unwrap().loss,
            Loss::Random { p: 0.02, corr: 0.0 }
        );
        assert_eq!(Spec::parse("").unwrap(), Spec::default());
        assert!(Spec::parse("").unwrap().is_clean());
    }

    #[test]
    fn gemodel_forms_follow_netem_defaults() {
        let ge = |t| Spec::parse(t).unwrap().loss;
        assert!(matches!(ge("loss gemodel 10%"),
            Loss::GilbertElliott { p, r, one_minus_h, one_minus_k, given: 1 }
            if p == 0.1 && (r - 0.9).abs() < 1e-12 && one_minus_h == 1.0 && one_minus_k == 0.0));
        assert!(matches!(ge("loss gemodel 1% 30%"),
            Loss::GilbertElliott { r, one_minus_h, given: 2, .. } if r == 0.3 && one_minus_h == 1.0));
        assert!(matches!(ge("loss gemodel 1% 30% 80% 0.1%"),
            Loss::GilbertElliott { one_minus_h, one_minus_k, given: 4, .. }
            if one_minus_h == 0.8 && (one_minus_k - 0.001).abs() < 1e-12));
    }

    #[test]
    fn errors_name_the_bad_token() {
        for (text, token) in [
            ("delay -5ms", "-5ms"),
            ("delay 61s", "61s"),
            ("delay 325", "325"),
            ("loss random 130%", "130%"),
            ("loss random x", "random"),
            ("loss burst 3%", "burst"),
            ("delay 10ms jitter", "jitter"),
            ("dleay 10ms", "dleay"),
            ("distribution weibull", "weibull"),
            ("reorder 10% gap 0", "0"),
            ("rate 0", "0"),
            ("limit many", "many"),
            ("duplicate 101", "101"),
            ("delay 60s 60s", "60000ms"),
            ("delay 30s 30001ms", "30001ms"),
            ("rate 1e308pps", "1e308pps"),
        ] {
            let e = Spec::parse(text).unwrap_err();
            assert!(e.0.contains(token), "{text}: {e}");
        }
    }

    #[test]
    fn display_round_trips() {
        for text in [
            "delay 325ms",
            "delay 100ms 10ms 25% distribution pareto",
            "loss random 30% 5%",
            "loss gemodel 1% 30% 80% 0.1%",
            "loss gemodel 5%",
            "delay 20ms duplicate 1% reorder 25% gap 5 rate 50pps limit 20 seed 3",
            "",
        ] {
            let s = Spec::parse(text).unwrap();
            assert_eq!(Spec::parse(&s.to_string()).unwrap(), s, "{text} -> {s}");
        }
    }
}
