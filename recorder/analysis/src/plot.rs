//! `althold plot`: the paper's figure layout (Figs. 3–6) from a recording: altitude against the
//! reference with the ±0.2 m band, the applied thrust u, and Δu; one colour per controller
//! segment, every switch, retune and reference change marked. PNG or SVG, by the file's extension.

use crate::indexes::BAND_M;
use althold_recorder::mcap_io::Recording;
use althold_wire::sample::{ControllerKind, event_kind};
use anyhow::{Context, Result, bail};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// The time window to draw, in seconds from the first sample.
#[derive(Debug, Clone, Copy)]
pub struct Window {
    pub from_s: f64,
    pub to_s: Option<f64>,
}

fn colour(controller: u32) -> RGBColor {
    match controller {
        g if g == ControllerKind::Gmvss as u32 => RGBColor(31, 119, 180),
        p if p == ControllerKind::P as u32 => RGBColor(214, 39, 40),
        _ => RGBColor(44, 160, 44),
    }
}

/// (t, y, y_r, u, du, controller) of one plant sample.
type Row = (f64, f64, f64, f64, f64, u32);

struct Series {
    /// The recording's config: it names the controllers (`ext:NAME`).
    cfg: althold_config::config::GraphConfig,
    rows: Vec<Row>,
    /// (t, label) of each change.
    marks: Vec<(f64, String)>,
}

fn series(rec: &Recording, window: Window) -> Result<Series> {
    let cfg = rec.config()?;
    let ts = cfg.model.ts_s;
    let mut meas: Vec<_> = rec.drone_measurements.iter().map(|(_, m)| *m).collect();
    meas.sort_by_key(|m| m.seq);
    if meas.is_empty() {
        bail!("the recording has no plant sample to plot");
    }
    let mut cmd_of = std::collections::HashMap::new();
    for (_, c) in &rec.gnc_commands {
        cmd_of.insert(c.seq, *c);
    }
    let first_seq = meas[0].seq;
    let t_of = |seq: u64| (seq - first_seq) as f64 * ts;
    let mut rows = Vec::with_capacity(meas.len());
    let mut y_r = cfg.controller.reference_m;
    let mut ctl = ControllerKind::Gmvss as u32;
    if let Some(c) = rec.gnc_commands.first() {
        ctl = c.1.controller;
    }
    let mut prev_u = None;
    for m in &meas {
        if let Some(c) = cmd_of.get(&m.seq) {
            y_r = c.y_r_m;
            ctl = c.controller;
        }
        let du = prev_u.map_or(0.0, |p| m.applied_u - p);
        prev_u = Some(m.applied_u);
        let t = t_of(m.seq);
        if t + 1e-9 < window.from_s || window.to_s.is_some_and(|to| t > to + 1e-9) {
            continue;
        }
        rows.push((t, m.y_m, y_r, m.applied_u, du, ctl));
    }
    if rows.is_empty() {
        bail!(
            "no sample in the window {:.1} s .. {}",
            window.from_s,
            window
                .to_s
                .map_or_else(|| "the end".to_string(), |t| format!("{t:.1} s"))
        );
    }
    let mut events: Vec<_> = rec
        .events
        .iter()
        .map(|(_, e)| *e)
        .filter(|e| e.k >= first_seq)
        .collect();
    events.sort_by_key(|e| e.k);
    // References that took effect at one sample are one change (the last).
    let events: Vec<_> = crate::indexes::fold_same_sample(&events)
        .into_iter()
        .map(|f| f.0)
        .collect();
    // A ramp changes the reference every sample: one mark at its start, not one per change.
    let marks = crate::indexes::group_events(&events)
        .into_iter()
        .map(|g| {
            let (e, last) = (&events[g.start], &events[g.end - 1]);
            let label = match e.kind {
                event_kind::SWITCH | event_kind::FALLBACK => {
                    format!("-> {}", cfg.controller_name(e.controller))
                }
                event_kind::RETUNE => {
                    format!("Ny={} l={}", e.ny, althold_wire::number(e.lambda))
                }
                event_kind::RESTORED | event_kind::RESTARTED => "restart".to_string(),
                event_kind::ADAPTED => "adapted".to_string(),
                event_kind::ADAPT_ON => "adapt on".to_string(),
                event_kind::ADAPT_OFF => "adapt off".to_string(),
                event_kind::ADAPT_REFUSED => "refused".to_string(),
                _ if g.len() > 1 => format!("ramp to {:.2} m", last.y_r_m),
                _ => format!("ref {} m", e.y_r_m),
            };
            (t_of(e.k), label)
        })
        .collect();
    Ok(Series { cfg, rows, marks })
}

/// Panel `i` of the flight's figure (0: altitude with the reference and its band, 1: thrust,
/// 2: Δu), over `y` and the flight's time span `t`.
fn draw_panel<DB: DrawingBackend>(
    panel: &DrawingArea<DB, Shift>,
    i: usize,
    ylabel: &str,
    (y0, y1): (f64, f64),
    s: &Series,
    (t0, t1): (f64, f64),
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err =
        |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::Error::new(e).context("drawing failed");
    let mut chart = ChartBuilder::on(panel)
        .margin(8)
        .x_label_area_size(38)
        .y_label_area_size(64)
        .build_cartesian_2d(t0..t1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("time [s]")
        .y_desc(ylabel)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 15))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;
    if i == 0 {
        // The ±0.2 m band around the reference (sec. 4.1), then the reference itself.
        let mut band: Vec<(f64, f64)> = s.rows.iter().map(|r| (r.0, r.2 + BAND_M)).collect();
        band.extend(s.rows.iter().rev().map(|r| (r.0, r.2 - BAND_M)));
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                RGBColor(200, 200, 200).mix(0.45).filled(),
            )))
            .map_err(err)?
            .label("±0.2 m band")
            .legend(|(x, y)| {
                Rectangle::new(
                    [(x, y - 5), (x + 18, y + 5)],
                    RGBColor(200, 200, 200).filled(),
                )
            });
        chart
            .draw_series(LineSeries::new(
                s.rows.iter().map(|r| (r.0, r.2)),
                BLACK.stroke_width(1),
            ))
            .map_err(err)?
            .label("reference y_r")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK));
    }
    // One line per controller segment, one legend entry per controller.
    let mut labelled = Vec::new();
    let mut start = 0;
    while start < s.rows.len() {
        let ctl = s.rows[start].5;
        let mut end = start;
        while end + 1 < s.rows.len() && s.rows[end + 1].5 == ctl {
            end += 1;
        }
        let pts: Vec<(f64, f64)> = s.rows[start..=end.min(s.rows.len() - 1)]
            .iter()
            .chain(s.rows.get(end + 1))
            .map(|r| (r.0, [r.1, r.3, r.4][i]))
            .collect();
        let c = colour(ctl);
        let drawn = chart
            .draw_series(LineSeries::new(pts, c.stroke_width(1)))
            .map_err(err)?;
        if !labelled.contains(&ctl) {
            labelled.push(ctl);
            let name = match i {
                0 => format!("altitude y, {}", s.cfg.controller_name(ctl)),
                1 => format!("u, {}", s.cfg.controller_name(ctl)),
                _ => format!("du, {}", s.cfg.controller_name(ctl)),
            };
            drawn.label(name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
            });
        }
        start = end + 1;
    }
    // Changes: a vertical line each, labelled on the top panel.
    for (t, label) in &s.marks {
        if *t < t0 || *t > t1 {
            continue;
        }
        chart
            .draw_series(LineSeries::new(
                vec![(*t, y0), (*t, y1)],
                RGBColor(90, 90, 90).stroke_width(1),
            ))
            .map_err(err)?;
        if i == 0 {
            chart
                .draw_series(std::iter::once(Text::new(
                    label.clone(),
                    (*t, y1 - 0.04 * (y1 - y0)),
                    ("sans-serif", 13).into_font().color(&RGBColor(60, 60, 60)),
                )))
                .map_err(err)?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(150, 150, 150))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err)?;
    Ok(())
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, s: &Series, title: &str) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err =
        |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::Error::new(e).context("drawing failed");
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    let panels = root.split_evenly((3, 1));
    let t0 = s.rows[0].0;
    let t1 = s.rows[s.rows.len() - 1].0.max(t0 + 1e-3);
    let range = |f: &dyn Fn(&Row) -> [f64; 2], pad: f64| {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for r in &s.rows {
            for v in f(r) {
                if v.is_finite() {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
        }
        if !(lo.is_finite() && hi.is_finite()) {
            return (-1.0, 1.0);
        }
        let span = (hi - lo).max(1e-3);
        (lo - pad * span, hi + pad * span)
    };
    let panels_spec: [(&str, (f64, f64)); 3] = [
        ("altitude [m]", range(&|r| [r.1, r.2 + BAND_M], 0.05)),
        ("thrust u", range(&|r| [r.3, r.3], 0.1)),
        ("du", range(&|r| [r.4, r.4], 0.1)),
    ];
    for (i, (panel, (ylabel, (y0, y1)))) in panels.iter().zip(panels_spec).enumerate() {
        // The altitude's panel shows the band below the reference too.
        let y0 = if i == 0 {
            y0.min(
                s.rows
                    .iter()
                    .map(|r| r.2 - BAND_M)
                    .fold(f64::INFINITY, f64::min),
            )
        } else {
            y0
        };
        draw_panel(panel, i, ylabel, (y0, y1), s, (t0, t1))?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Smallest and largest plot side in pixels: a 8000 x 8000 PNG is 192 MB of pixels already.
pub const MIN_SIDE: u32 = 200;
pub const MAX_SIDE: u32 = 8000;

/// Draws the recording to `out` (.png or .svg), `width`×`height` pixels.
pub fn plot(
    rec: &Recording,
    out: &Path,
    window: Window,
    title: &str,
    size: (u32, u32),
) -> Result<()> {
    let (w, h) = size;
    if !(MIN_SIDE..=MAX_SIDE).contains(&w) || !(MIN_SIDE..=MAX_SIDE).contains(&h) {
        bail!("the plot must be {MIN_SIDE} to {MAX_SIDE} pixels wide and high, not {w}x{h}");
    }
    if !(window.from_s.is_finite() && window.from_s >= 0.0)
        || window
            .to_s
            .is_some_and(|t| !t.is_finite() || t <= window.from_s)
    {
        bail!("the window must have 0 <= --from < --to");
    }
    // Say which folder is missing, not the image library's error chain.
    let folder = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if !folder.is_dir() {
        bail!(
            "cannot write {}: the folder {} does not exist",
            out.display(),
            folder.display()
        );
    }
    register_font();
    let s = series(rec, window)?;
    match out.extension().and_then(|e| e.to_str()) {
        Some("png") => draw(BitMapBackend::new(out, size).into_drawing_area(), &s, title),
        Some("svg") => draw(SVGBackend::new(out, size).into_drawing_area(), &s, title),
        _ => bail!("{}: the output must end in .png or .svg", out.display()),
    }
}

/// One line of an [`xy_chart`]: its name and points, drawn as a line with markers, or as
/// markers only.
pub struct XySeries {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub line: bool,
}

/// A scatter/line chart of `series` (PNG), for `althold sweep`: the σ²Δu–σ²e trade-off and
/// out-of-band against loss. `log_y`: a logarithmic y axis (the trade-off spans decades).
pub fn xy_chart(
    out: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[XySeries],
    log_y: bool,
) -> Result<()> {
    register_font();
    let all: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite() && (!log_y || *y > 0.0))
        .collect();
    if all.is_empty() {
        bail!("nothing to draw in {}", out.display());
    }
    let span = |v: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
        if hi > lo {
            (lo, hi)
        } else {
            (lo - 0.5 * lo.abs().max(1e-9), hi + 0.5 * hi.abs().max(1e-9))
        }
    };
    let (x0, x1) = span(&mut all.iter().map(|p| p.0));
    let (y0, y1) = span(&mut all.iter().map(|p| p.1));
    let pad = (x1 - x0) * 0.05;
    let root = BitMapBackend::new(out, (1000, 700)).into_drawing_area();
    root.fill(&WHITE).context("drawing failed")?;
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
        RGBColor(23, 190, 207),
    ];
    let mut builder = ChartBuilder::on(&root);
    let chart = builder
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(80);
    macro_rules! draw_into {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(y_label)
                .label_style(("sans-serif", 14))
                .draw()
                .context("drawing failed")?;
            for (i, s) in series.iter().enumerate() {
                let c = palette[i % palette.len()];
                let pts: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .copied()
                    .filter(|(x, y)| x.is_finite() && y.is_finite() && (!log_y || *y > 0.0))
                    .collect();
                if s.line {
                    chart
                        .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
                        .context("drawing failed")?
                        .label(s.name.clone())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
                    chart
                        .draw_series(pts.iter().map(|p| Circle::new(*p, 4, c.filled())))
                        .context("drawing failed")?;
                } else {
                    chart
                        .draw_series(pts.iter().map(|p| Cross::new(*p, 8, c.stroke_width(3))))
                        .context("drawing failed")?
                        .label(s.name.clone())
                        .legend(move |(x, y)| Cross::new((x + 10, y), 6, c.stroke_width(2)));
                }
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .context("drawing failed")?;
        }};
    }
    if log_y {
        draw_into!(
            chart
                .build_cartesian_2d((x0 - pad)..(x1 + pad), (y0 * 0.7..y1 * 1.4).log_scale())
                .context("drawing failed")?
        );
    } else {
        let ypad = (y1 - y0) * 0.08;
        draw_into!(
            chart
                .build_cartesian_2d((x0 - pad)..(x1 + pad), (y0 - ypad)..(y1 + ypad))
                .context("drawing failed")?
        );
    }
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}
