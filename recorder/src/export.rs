//! `althold export RUN --csv DIR`: one CSV per channel, a header row, SI units in the column names
//! (times in seconds as `*_s`; altitudes `*_m`; thrust is dimensionless).

use crate::mcap_io::{self, Kind, RawMessage};
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The columns of a channel: (JSON field, CSV column, scale applied to the value).
fn columns(kind: Kind) -> Vec<(String, String, Option<f64>)> {
    let mut cols = vec![(
        "@log_time".to_string(),
        "log_time_s".to_string(),
        Some(1e-9),
    )];
    for (field, _, _) in kind.fields_pub() {
        let (name, scale) = match field.strip_suffix("_ns") {
            Some(base) => (format!("{base}_s"), Some(1e-9)),
            None => (field.to_string(), None),
        };
        cols.push((field.to_string(), name, scale));
    }
    cols.push(("sent_ns".into(), "sent_s".into(), Some(1e-9)));
    cols.push(("pub_seq".into(), "pub_seq".into(), None));
    cols.push(("publisher".into(), "publisher".into(), None));
    cols
}

fn csv_field(v: &serde_json::Value, scale: Option<f64>) -> String {
    match v {
        serde_json::Value::Null => String::new(), // NaN / unknown
        // u64::MAX is the "none" sentinel (e.g. no command applied yet).
        serde_json::Value::Number(n) if n.as_u64() == Some(u64::MAX) => String::new(),
        serde_json::Value::Number(n) => match scale {
            Some(s) => format!("{}", n.as_f64().unwrap_or(f64::NAN) * s),
            None => n.to_string(),
        },
        serde_json::Value::String(s) if s.contains([',', '"', '\n']) => {
            format!("\"{}\"", s.replace('"', "\"\""))
        }
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Writes the CSVs; returns (file, rows) per channel that had messages.
pub fn csv(run: &Path, dir: &Path) -> Result<Vec<(PathBuf, u64)>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let rec_meta = mcap_io::scan(run, |_| Ok(()))?;
    let drone_id: u32 = rec_meta
        .meta
        .get("drone_id")
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let kinds: BTreeMap<String, Kind> = mcap_io::channels(drone_id).into_iter().collect();
    let mut files: BTreeMap<String, (std::io::BufWriter<std::fs::File>, PathBuf, u64, Kind)> =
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
            let header: Vec<String> = columns(kind).into_iter().map(|c| c.1).collect();
            writeln!(w, "{}", header.join(","))?;
            files.insert(m.topic.to_string(), (w, path, 0, kind));
        }
        let Some((w, _, rows, kind)) = files.get_mut(m.topic) else {
            return Ok(());
        };
        let v: serde_json::Value = serde_json::from_slice(m.data).context("bad message")?;
        let row: Vec<String> = columns(*kind)
            .iter()
            .map(|(field, _, scale)| {
                if field == "@log_time" {
                    format!("{}", m.log_time as f64 * 1e-9)
                } else {
                    csv_field(v.get(field).unwrap_or(&serde_json::Value::Null), *scale)
                }
            })
            .collect();
        writeln!(w, "{}", row.join(","))?;
        *rows += 1;
        Ok(())
    })?;
    let mut out = Vec::new();
    for (_, (mut w, path, rows, _)) in files {
        w.flush()?;
        out.push((path, rows));
    }
    Ok(out)
}
