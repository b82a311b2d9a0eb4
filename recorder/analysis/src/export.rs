//! `althold export RUN --csv DIR`: one CSV per channel, a header row, SI units in the column names
//! (times in seconds as `*_s`; altitudes `*_m`; thrust is dimensionless).

use althold_recorder::mcap_io::{self, Kind, RawMessage};
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// How a column's JSON value becomes a CSV cell.
#[derive(Debug, Clone, Copy)]
enum Cell {
    Plain,
    /// A time in ns written in seconds.
    Seconds,
    /// A controller id written as its name (p, gmvss, openloop).
    Controller,
    /// An event or supervision kind, or a process role, written as its name.
    Named(fn(u32) -> &'static str),
}

fn role_name(v: u32) -> &'static str {
    althold_wire::graph::Role::from_u32(v).map_or("unknown", |r| r.name())
}

/// The columns of a channel: (JSON field, CSV column, how the value is written). The first two
/// are the log time: seconds since the run's first message, and the graph clock in ns.
fn columns(kind: Kind) -> Vec<(String, String, Cell)> {
    use althold_wire::sample::{event_kind, origin, supervision_kind};
    let mut cols = vec![
        (
            "@log_time_s".to_string(),
            "log_time_s".to_string(),
            Cell::Plain,
        ),
        (
            "@log_time_ns".to_string(),
            "log_time_ns".to_string(),
            Cell::Plain,
        ),
    ];
    for (field, _, _) in kind.fields() {
        let field = &field;
        // Padding carries nothing.
        if field.starts_with('_') {
            continue;
        }
        let (name, cell) = match (*field, kind) {
            ("controller" | "previous" | "active", _) => (field.to_string(), Cell::Controller),
            ("kind", Kind::Event) => (field.to_string(), Cell::Named(event_kind::name)),
            ("kind", Kind::Supervision) => (field.to_string(), Cell::Named(supervision_kind::name)),
            ("origin", Kind::Event) => (field.to_string(), Cell::Named(origin::name)),
            ("role", Kind::Supervision | Kind::Status) => {
                (field.to_string(), Cell::Named(role_name))
            }
            _ => match field.strip_suffix("_ns") {
                Some(base) => (format!("{base}_s"), Cell::Seconds),
                None => (field.to_string(), Cell::Plain),
            },
        };
        cols.push((field.to_string(), name, cell));
    }
    cols.push(("sent_ns".into(), "sent_s".into(), Cell::Seconds));
    cols.push(("pub_seq".into(), "pub_seq".into(), Cell::Plain));
    cols.push(("publisher".into(), "publisher".into(), Cell::Plain));
    cols
}

/// One CSV cell; controller ids are named as the recording's config names them (`ext:NAME`).
fn csv_field(
    v: &serde_json::Value,
    cell: Cell,
    cfg: &althold_config::config::GraphConfig,
) -> String {
    match v {
        serde_json::Value::Null => String::new(), // NaN / unknown
        // u64::MAX is the "none" sentinel (e.g. no command applied yet).
        serde_json::Value::Number(n) if n.as_u64() == Some(u64::MAX) => String::new(),
        serde_json::Value::Number(n) => match (cell, n.as_u64()) {
            (Cell::Seconds, _) => format!("{}", n.as_f64().unwrap_or(f64::NAN) * 1e-9),
            (Cell::Controller, Some(id)) => cfg.controller_name(id as u32),
            (Cell::Named(name), Some(id)) => name(id as u32).to_string(),
            _ => n.to_string(),
        },
        serde_json::Value::String(s) if s.contains([',', '"', '\n']) => {
            format!("\"{}\"", s.replace('"', "\"\""))
        }
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Writes the CSVs; returns (file, rows) per channel that had messages. Refuses a folder that
/// already holds CSV files unless `force` (they would be overwritten).
pub fn csv(run: &Path, dir: &Path, force: bool) -> Result<Vec<(PathBuf, u64)>> {
    // Read the recording first: a file that is not one fails before anything is created.
    let mut t0 = u64::MAX;
    let rec_meta = mcap_io::scan(run, |m| {
        t0 = t0.min(m.log_time);
        Ok(())
    })?;
    if rec_meta.messages == 0 {
        bail!("no message to export in {}", run.display());
    }
    if !force && let Ok(entries) = std::fs::read_dir(dir) {
        let existing: Vec<String> = entries
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".csv"))
            .collect();
        if !existing.is_empty() {
            bail!(
                "{} already holds {} CSV file(s) (e.g. {}); choose another folder or pass --force to overwrite",
                dir.display(),
                existing.len(),
                existing[0]
            );
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let drone_id: u32 = rec_meta
        .meta
        .get("drone_id")
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let kinds: BTreeMap<String, Kind> = mcap_io::channels(drone_id).into_iter().collect();
    // The recording's own config names its external controllers; an unreadable one leaves
    // them `unknown` (the built-in names need no config).
    let cfg = rec_meta
        .meta
        .get("config")
        .and_then(|t| althold_config::config::GraphConfig::from_toml(t).ok())
        .unwrap_or_default();
    type Columns = Vec<(String, String, Cell)>;
    let mut files: BTreeMap<String, (std::io::BufWriter<std::fs::File>, PathBuf, u64, Columns)> =
        BTreeMap::new();
    mcap_io::scan(run, |m: &RawMessage| {
        let Some(kind) = kinds.get(m.topic).copied() else {
            return Ok(());
        };
        if !files.contains_key(m.topic) {
            let path = dir.join(format!("{}.csv", m.topic.replace('/', "_")));
            let mut w = std::io::BufWriter::new(
                std::fs::File::create(&path)
                    .with_context(|| format!("cannot create {}", path.display()))?,
            );
            let cols = columns(kind);
            let header: Vec<&str> = cols.iter().map(|c| c.1.as_str()).collect();
            writeln!(w, "{}", header.join(","))
                .with_context(|| format!("cannot write {}", path.display()))?;
            files.insert(m.topic.to_string(), (w, path, 0, cols));
        }
        let Some((w, path, rows, cols)) = files.get_mut(m.topic) else {
            return Ok(());
        };
        let v: serde_json::Value = serde_json::from_slice(m.data).context("bad message")?;
        let row: Vec<String> = cols
            .iter()
            .map(|(field, _, cell)| match field.as_str() {
                "@log_time_s" => format!("{}", m.log_time.saturating_sub(t0) as f64 * 1e-9),
                "@log_time_ns" => m.log_time.to_string(),
                _ => csv_field(
                    v.get(field).unwrap_or(&serde_json::Value::Null),
                    *cell,
                    &cfg,
                ),
            })
            .collect();
        writeln!(w, "{}", row.join(","))
            .with_context(|| format!("cannot write {}", path.display()))?;
        *rows += 1;
        Ok(())
    })?;
    let mut out = Vec::new();
    for (_, (mut w, path, rows, _)) in files {
        w.flush()
            .with_context(|| format!("cannot write {}", path.display()))?;
        out.push((path, rows));
    }
    Ok(out)
}
