//! The MCAP layout of an althold recording, and reading one back.
//!
//! One channel per service, topic = service name, JSON-encoded messages with a JSON Schema, so
//! Foxglove plots every field and the Python `mcap` reader decodes them. A message is the sample's
//! payload fields plus `sent_ns` and `publisher` from its per-hop stamp. log_time is the graph time
//! the copy was published (stamp), publish_time the sample's origin time.
//!
//! Metadata records: `althold` (mode, seed, versions, the effective config as TOML) at the start and
//! `recorder` (per-channel counts) at the end.

use althold_contract::config::GraphConfig;
use althold_contract::graph;
use althold_contract::sample::{
    Command, ControlEvent, LinkEvent, Measurement, Reference, Role, Stamp, Status, SupervisionEvent,
};
use anyhow::{Context, Result, anyhow, bail};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// File name of the recording inside a run directory.
pub const RECORDING_FILE: &str = "recording.mcap";

/// What a channel carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Measurement,
    Command,
    Reference,
    Event,
    LinkEvent,
    Supervision,
    StepDone,
    Status,
    ProposalRequest,
    Proposal,
}

impl Kind {
    pub fn schema_name(self) -> &'static str {
        match self {
            Kind::Measurement => "althold.Measurement",
            Kind::Command => "althold.Command",
            Kind::Reference => "althold.Reference",
            Kind::Event => "althold.ControlEvent",
            Kind::LinkEvent => "althold.LinkEvent",
            Kind::Supervision => "althold.SupervisionEvent",
            Kind::StepDone => "althold.StepDone",
            Kind::Status => "althold.Status",
            Kind::ProposalRequest => "althold.ProposalRequest",
            Kind::Proposal => "althold.Proposal",
        }
    }

    /// The payload type it carries.
    pub fn layout(self) -> &'static graph::Layout {
        use graph::Wire;
        match self {
            Kind::Measurement => &Measurement::LAYOUT,
            Kind::Command => &Command::LAYOUT,
            Kind::Reference => &Reference::LAYOUT,
            Kind::Event => &ControlEvent::LAYOUT,
            Kind::LinkEvent => &LinkEvent::LAYOUT,
            Kind::Supervision => &SupervisionEvent::LAYOUT,
            Kind::StepDone => &althold_contract::sample::StepDone::LAYOUT,
            Kind::Status => &Status::LAYOUT,
            Kind::ProposalRequest => &althold_contract::sample::ProposalRequest::LAYOUT,
            Kind::Proposal => &althold_contract::sample::Proposal::LAYOUT,
        }
    }

    /// The kind of a service of the graph table.
    pub fn of(spec: &graph::ServiceSpec) -> Option<Kind> {
        let name = spec.payload()?.type_name;
        Self::ALL.into_iter().find(|k| k.layout().type_name == name)
    }

    const ALL: [Kind; 10] = [
        Kind::Measurement,
        Kind::Command,
        Kind::Reference,
        Kind::Event,
        Kind::LinkEvent,
        Kind::Supervision,
        Kind::StepDone,
        Kind::Status,
        Kind::ProposalRequest,
        Kind::Proposal,
    ];

    /// (field, JSON type, description) of the payload, as the recorded JSON has them.
    pub fn fields(self) -> Vec<(&'static str, &'static str, &'static str)> {
        self.layout()
            .fields
            .iter()
            .map(|f| {
                let ty = match f.ty {
                    // LinkEvent's direction is written by name.
                    _ if self == Kind::LinkEvent && f.name == "direction" => "string",
                    graph::FieldType::Prim(graph::Prim::F64) => "number",
                    graph::FieldType::Prim(_) => "integer",
                    graph::FieldType::Array(..) | graph::FieldType::Struct(_) => "string",
                };
                (f.name, ty, f.doc)
            })
            .collect()
    }

    /// The JSON Schema of a recorded message of this kind.
    pub fn json_schema(self) -> String {
        let mut props = serde_json::Map::new();
        for (name, ty, desc) in self.fields() {
            let (name, ty, desc) = (&name, &ty, &desc);
            let ty = if matches!(*name, "y_true_m" | "y_m" | "applied_u")
                || (self == Kind::Proposal && *name == "u")
            {
                serde_json::json!(["number", "null"])
            } else {
                serde_json::json!(ty)
            };
            props.insert(
                (*name).into(),
                serde_json::json!({"type": ty, "description": desc}),
            );
        }
        props.insert(
            "sent_ns".into(),
            serde_json::json!({"type": "integer", "description": "graph time this copy was published [ns]"}),
        );
        props.insert(
            "pub_seq".into(),
            serde_json::json!({"type": "integer", "description": "samples its publisher sent on this channel before it"}),
        );
        props.insert(
            "publisher".into(),
            serde_json::json!({"type": "string", "description": "role of the publisher"}),
        );
        let required: Vec<&str> = self.fields().iter().map(|f| f.0).collect();
        serde_json::json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": self.schema_name(),
            "type": "object",
            "properties": props,
            "required": required,
        })
        .to_string()
    }
}

/// The channels of a recording of drones `first .. first + drones`, in the order the recorder
/// writes them ([`graph::recorded_services`]).
pub fn channels_of(first: u32, drones: u32, external_controllers: bool) -> Vec<(String, Kind)> {
    graph::recorded_services(first, drones, external_controllers)
        .into_iter()
        .filter_map(|(name, spec)| Some((name, Kind::of(spec)?)))
        .collect()
}

/// Every channel a single-drone recording of drone `id` may have (with external controllers).
pub fn channels(id: u32) -> Vec<(String, Kind)> {
    channels_of(id, 1, true)
}

/// What [`encode_into`] writes, the serde way: the sample's fields, then the stamp's, in one
/// object. `#[serde(flatten)]` goes through serde's map serializer, field by field; the recorder
/// writes the same bytes more directly (it encodes every sample of a lockstep run: ~500 000 a
/// second).
#[cfg(test)]
#[derive(Serialize)]
struct Envelope<'a, T: Serialize> {
    #[serde(flatten)]
    sample: &'a T,
    sent_ns: u64,
    pub_seq: u64,
    publisher: &'static str,
}

/// The JSON message of one recorded sample.
pub fn encode<T: Serialize>(stamp: &Stamp, sample: &T) -> Vec<u8> {
    let mut buf = Vec::new();
    encode_into(&mut buf, stamp, sample);
    buf
}

/// [`encode`] into `buf` (cleared first): a reused buffer keeps the recorder's sample path free of
/// allocation once the buffers have grown to a message's size. The sample's JSON object, its
/// closing brace replaced by the stamp's fields.
pub fn encode_into<T: Serialize>(buf: &mut Vec<u8>, stamp: &Stamp, sample: &T) {
    use std::io::Write;
    buf.clear();
    let publisher = Role::from_u32(stamp.role).map_or("unknown", Role::name);
    // Serializing plain numeric structs to a Vec cannot fail; every sample is a JSON object.
    let _ = serde_json::to_writer(&mut *buf, sample);
    if buf.last() == Some(&b'}') {
        buf.pop();
        if buf.len() > 1 {
            buf.push(b',');
        }
    }
    // Role names are plain identifiers: no JSON escaping needed.
    let _ = write!(
        buf,
        "\"sent_ns\":{},\"pub_seq\":{},\"publisher\":\"{publisher}\"}}",
        stamp.sent_ns, stamp.pub_seq
    );
}

#[derive(Deserialize)]
struct OwnedEnvelope<T> {
    #[serde(flatten)]
    sample: T,
    sent_ns: u64,
}

#[derive(Deserialize)]
struct PublisherInfo {
    #[serde(default)]
    pub_seq: u64,
    #[serde(default)]
    publisher: String,
}

/// Decodes a recorded message into its send time and payload.
pub fn decode<T: DeserializeOwned>(data: &[u8]) -> Result<(u64, T)> {
    let env: OwnedEnvelope<T> = serde_json::from_slice(data).context("bad recorded message")?;
    Ok((env.sent_ns, env.sample))
}

/// A recording read back into memory.
#[derive(Debug, Default)]
pub struct Recording {
    /// The `althold` metadata record (mode, seed, config, …).
    pub meta: BTreeMap<String, String>,
    /// The `recorder` metadata record written when the file was closed; empty if it was cut short.
    pub recorder_meta: BTreeMap<String, String>,
    /// Messages recorded per topic.
    pub counts: BTreeMap<String, u64>,
    /// Messages published per topic, from the publishers' own numbering (the highest `pub_seq`
    /// seen + 1, per publisher). A publisher's samples after the last recorded one are not counted.
    pub published: BTreeMap<String, u64>,
    /// `drone/<id>/measurement`: (sent_ns, sample).
    pub drone_measurements: Vec<(u64, Measurement)>,
    pub gnc_measurements: Vec<(u64, Measurement)>,
    pub gnc_commands: Vec<(u64, Command)>,
    pub drone_commands: Vec<(u64, Command)>,
    pub references: Vec<(u64, Reference)>,
    pub events: Vec<(u64, ControlEvent)>,
    pub link_events: Vec<(u64, LinkEvent)>,
    pub supervision: Vec<(u64, SupervisionEvent)>,
    pub statuses: Vec<(u64, Status)>,
    /// `gnc/<id>/ext/request` and `gnc/<id>/ext/proposal`: what the external controllers were
    /// asked and what they proposed.
    pub ext_requests: Vec<(u64, althold_contract::sample::ProposalRequest)>,
    pub proposals: Vec<(u64, althold_contract::sample::Proposal)>,
    /// The file ended without its summary (recorder killed): data up to the last complete chunk.
    pub truncated: bool,
    /// Each segment: (file, first and last log time); more than one when the recorder restarted.
    pub segments: Vec<(String, u64, u64, bool)>,
}

impl Recording {
    pub fn config(&self) -> Result<GraphConfig> {
        let text = self
            .meta
            .get("config")
            .ok_or_else(|| anyhow!("the recording has no althold config metadata"))?;
        GraphConfig::from_toml(text).context("config stored in the recording")
    }
}

/// `path` if it does not exist yet, else the first free `<stem>.<n>.mcap` beside it.
pub fn next_segment(path: &Path) -> std::path::PathBuf {
    if !path.exists() {
        return path.to_path_buf();
    }
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    (1..)
        .map(|n| path.with_file_name(format!("{stem}.{n}.mcap")))
        .find(|p| !p.exists())
        .unwrap_or_else(|| path.to_path_buf())
}

/// The segments of a run, in order: recording.mcap, recording.1.mcap, recording.2.mcap, …
pub fn segments(run: &Path) -> Result<Vec<std::path::PathBuf>> {
    let first = recording_path(run)?;
    let mut out = vec![first.clone()];
    if run.is_dir() {
        let stem = first
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        for n in 1.. {
            let p = first.with_file_name(format!("{stem}.{n}.mcap"));
            if !p.exists() {
                break;
            }
            out.push(p);
        }
    }
    Ok(out)
}

/// Resolves a run directory (or a direct path to an .mcap file) to the recording file.
pub fn recording_path(run: &Path) -> Result<std::path::PathBuf> {
    if run.is_dir() {
        let p = run.join(RECORDING_FILE);
        if !p.exists() {
            bail!("{} has no {RECORDING_FILE}", run.display());
        }
        Ok(p)
    } else if run.exists() {
        Ok(run.to_path_buf())
    } else {
        bail!("no run at {}", run.display())
    }
}

/// One raw message of a recording.
pub struct RawMessage<'a> {
    pub topic: &'a str,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: &'a [u8],
    /// The topic is graph-wide or belongs to the file's first drone: the drone `report`, `plot` and
    /// `export` describe (a `--drones N` recording holds N drones' topics).
    pub primary: bool,
}

/// The drone id in a per-drone topic (`drone/3/measurement` → 3); None for graph-wide topics.
pub fn topic_drone(topic: &str) -> Option<u32> {
    let mut parts = topic.split('/');
    match parts.next() {
        Some("drone" | "gnc" | "link" | "sim") => parts.next()?.parse().ok(),
        _ => None,
    }
}

/// What a raw pass over a recording found besides the messages.
#[derive(Debug, Default)]
pub struct Scan {
    pub meta: BTreeMap<String, String>,
    pub recorder_meta: BTreeMap<String, String>,
    /// Every channel of the file (also those without a message).
    pub topics: Vec<String>,
    pub messages: u64,
    pub truncated: bool,
}

/// Hands every message of the recording at `run` to `f`, in file order. A file cut short (no
/// footer: the recorder was killed) is read up to its last complete record.
pub fn scan(run: &Path, mut f: impl FnMut(&RawMessage) -> Result<()>) -> Result<Scan> {
    let path = recording_path(run)?;
    let buf = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
    if buf.is_empty() {
        bail!("{} is empty: not an MCAP file", path.display());
    }
    if !buf.starts_with(MCAP_MAGIC) {
        bail!(
            "{} is not an MCAP file (it does not start with MCAP's magic bytes)",
            path.display()
        );
    }
    let mut out = Scan::default();
    let mut topics: BTreeMap<u16, (String, bool)> = BTreeMap::new();
    // Channels are written before any message, the first drone's first.
    let mut first_drone: Option<u32> = None;
    let options = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let reader = mcap::read::ChunkFlattener::new_with_options(&buf, options)
        .with_context(|| format!("{} is not an MCAP file", path.display()))?;
    let mut saw_footer = false;
    let progress = crate::progress::counter("reading", buf.len() > 64 << 20);
    for record in reader {
        let Ok(record) = record else {
            out.truncated = true;
            break;
        };
        use mcap::records::Record;
        match record {
            Record::Channel(c) => {
                if !out.topics.contains(&c.topic) {
                    out.topics.push(c.topic.clone());
                }
                let drone = topic_drone(&c.topic);
                if first_drone.is_none() {
                    first_drone = drone;
                }
                let primary = drone.is_none() || drone == first_drone;
                topics.insert(c.id, (c.topic.clone(), primary));
            }
            Record::Metadata(m) if m.name == "althold" => out.meta = m.metadata,
            Record::Metadata(m) if m.name == "recorder" => out.recorder_meta = m.metadata,
            Record::Footer(_) => saw_footer = true,
            Record::Message { header, data } => {
                let Some((topic, primary)) = topics.get(&header.channel_id) else {
                    continue;
                };
                out.messages += 1;
                if out.messages.is_multiple_of(50_000) {
                    progress.set_position(out.messages);
                }
                f(&RawMessage {
                    topic,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data: &data,
                    primary: *primary,
                })
                .with_context(|| format!("message {} on {topic}", out.messages))?;
            }
            _ => {}
        }
    }
    progress.finish_and_clear();
    out.truncated |= !saw_footer;
    if out.meta.is_empty() {
        bail!(
            "no althold recording in {}: the MCAP file has no althold metadata{}",
            path.display(),
            if out.truncated {
                format!(" (it is cut short after {} bytes)", buf.len())
            } else {
                String::new()
            }
        );
    }
    Ok(out)
}

/// The first bytes of every MCAP file.
const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Reads a whole recording, every segment in order. A file cut short (no footer) is read up to its
/// last complete record.
pub fn read(run: &Path) -> Result<Recording> {
    let mut rec = Recording::default();
    // Per (topic, publisher): (samples counted for earlier instances, highest pub_seq + 1 of the
    // current one). A publisher numbers its samples 0, 1, 2, … and they arrive in order, so a
    // number that does not go up is a restarted publisher.
    let mut last_seq: BTreeMap<(String, String), (u64, u64)> = BTreeMap::new();
    for (n, file) in segments(run)?.into_iter().enumerate() {
        let (mut first, mut last) = (u64::MAX, 0);
        // A restarted recorder that could not write anything (a full disk) leaves an empty
        // segment: nothing to read in it, and no reason to refuse the segments around it.
        if n > 0 && std::fs::metadata(&file).is_ok_and(|m| m.len() == 0) {
            rec.truncated = true;
            rec.segments
                .push((file.display().to_string(), first, last, true));
            continue;
        }
        let scan = scan_one(&file, &mut rec, &mut last_seq, &mut first, &mut last)?;
        if rec.meta.is_empty() {
            rec.meta = scan.meta.clone();
        }
        if !scan.recorder_meta.is_empty() {
            rec.recorder_meta = scan.recorder_meta.clone();
        }
        rec.truncated |= scan.truncated;
        for topic in &scan.topics {
            rec.counts.entry(topic.clone()).or_default();
            rec.published.entry(topic.clone()).or_default();
        }
        rec.segments
            .push((file.display().to_string(), first, last, scan.truncated));
    }
    for ((topic, _), (earlier, current)) in last_seq {
        *rec.published.entry(topic).or_default() += earlier + current;
    }
    Ok(rec)
}

fn scan_one(
    file: &Path,
    rec: &mut Recording,
    last_seq: &mut BTreeMap<(String, String), (u64, u64)>,
    first: &mut u64,
    last: &mut u64,
) -> Result<Scan> {
    scan(file, |m| {
        *first = (*first).min(m.log_time);
        *last = (*last).max(m.log_time);
        *rec.counts.entry(m.topic.to_string()).or_default() += 1;
        let info: PublisherInfo = serde_json::from_slice(m.data).context("bad recorded message")?;
        let key = (m.topic.to_string(), info.publisher);
        let (earlier, current) = last_seq.entry(key).or_default();
        if info.pub_seq < *current {
            *earlier += *current;
            *current = 0;
        }
        *current = (*current).max(info.pub_seq + 1);
        if !m.primary {
            return Ok(());
        }
        let data = m.data;
        match (
            m.topic.split('/').next(),
            m.topic.rsplit('/').next().unwrap_or(""),
        ) {
            (Some("drone"), "measurement") => rec.drone_measurements.push(decode(data)?),
            (Some("gnc"), "measurement") => rec.gnc_measurements.push(decode(data)?),
            (Some("gnc"), "command") => rec.gnc_commands.push(decode(data)?),
            (Some("drone"), "command") => rec.drone_commands.push(decode(data)?),
            (Some("gnc"), "reference") => rec.references.push(decode(data)?),
            (Some("gnc"), "event") => rec.events.push(decode(data)?),
            (Some("link"), "event") => rec.link_events.push(decode(data)?),
            (Some("graph"), "supervision") => rec.supervision.push(decode(data)?),
            (Some("graph"), "status") => rec.statuses.push(decode(data)?),
            (Some("gnc"), "request") => rec.ext_requests.push(decode(data)?),
            (Some("gnc"), "proposal") => rec.proposals.push(decode(data)?),
            _ => {}
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use althold_contract::sample::*;

    /// The recorder's direct encoding writes the bytes serde's flattened envelope writes, for
    /// every recorded payload type (recordings stay byte for byte what they were).
    #[test]
    fn direct_encoding_equals_the_flattened_envelope() {
        fn check<T: Serialize>(sample: &T) {
            for (role, sent_ns, pub_seq) in [
                (1u32, 0u64, 0u64),
                (3, 195_000_000, 7),
                (99, u64::MAX, u64::MAX),
            ] {
                let stamp = Stamp {
                    sent_ns,
                    pub_seq,
                    role,
                    _reserved: 0,
                };
                let envelope = serde_json::to_vec(&Envelope {
                    sample,
                    sent_ns,
                    pub_seq,
                    publisher: Role::from_u32(role).map_or("unknown", Role::name),
                })
                .unwrap();
                assert_eq!(
                    String::from_utf8(encode(&stamp, sample)).unwrap(),
                    String::from_utf8(envelope).unwrap()
                );
            }
        }
        check(&Measurement {
            seq: 12,
            time_ns: 1_234_567,
            y_m: -0.123_456_789_012_345_6,
            y_true_m: f64::NAN,
            ..Default::default()
        });
        check(&Command {
            seq: 3,
            u: 1e-300,
            ..Default::default()
        });
        check(&Reference::default());
        check(&ControlEvent::default());
        check(&SupervisionEvent::default());
        check(&LinkEvent::default());
        check(&StepDone {
            tick: 5,
            time_ns: 9,
        });
        check(&Status::default());
        check(&ProposalRequest::default());
        check(&Proposal::default());
    }
}
