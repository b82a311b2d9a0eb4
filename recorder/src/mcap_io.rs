//! The MCAP layout of an althold recording, and reading one back.
//!
//! One channel per service, topic = service name, JSON-encoded messages with a JSON Schema, so
//! Foxglove plots every field and the Python `mcap` reader decodes them. A message is the sample's
//! payload fields plus `sent_ns` and `publisher` from its per-hop stamp. log_time is the graph time
//! the copy was published (stamp), publish_time the sample's origin time.
//!
//! Metadata records: `althold` (mode, seed, versions, the effective config as TOML) at the start and
//! `recorder` (per-channel counts, and `run_end`: `finished` when the plant ran all its steps,
//! `stopped` when a signal ended the run first) at the end.

use althold_config::config::GraphConfig;
use althold_wire::graph;
use althold_wire::graph::Role;
use althold_wire::sample::{
    Command, ControlEvent, LinkEvent, Measurement, Reference, Stamp, Status, SupervisionEvent,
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
    Estimate,
    PlantEvent,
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
            Kind::Estimate => "althold.Estimate",
            Kind::PlantEvent => "althold.PlantEvent",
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
            Kind::StepDone => &althold_wire::sample::StepDone::LAYOUT,
            Kind::Status => &Status::LAYOUT,
            Kind::ProposalRequest => &althold_wire::sample::ProposalRequest::LAYOUT,
            Kind::Proposal => &althold_wire::sample::Proposal::LAYOUT,
            Kind::Estimate => &althold_wire::sample::Estimate::LAYOUT,
            Kind::PlantEvent => &althold_wire::sample::PlantEvent::LAYOUT,
        }
    }

    /// The kind whose CDR schema is named `name` ([`crate::cdr::schema_name`]).
    pub fn of_cdr_schema(name: &str) -> Option<Kind> {
        Self::ALL
            .into_iter()
            .find(|k| crate::cdr::schema_name(k.layout()) == name)
    }

    /// The schema of its channel in `encoding`: (name, schema encoding, schema text).
    pub fn schema(self, encoding: Encoding) -> (String, &'static str, String) {
        match encoding {
            Encoding::Json => (
                self.schema_name().to_string(),
                "jsonschema",
                self.json_schema(),
            ),
            Encoding::Cdr => (
                crate::cdr::schema_name(self.layout()),
                "ros2msg",
                crate::cdr::ros2msg_schema(self.layout()),
            ),
        }
    }

    /// The kind of a service of the graph table.
    pub fn of(spec: &graph::ServiceSpec) -> Option<Kind> {
        let name = spec.payload()?.type_name;
        Self::ALL.into_iter().find(|k| k.layout().type_name == name)
    }

    const ALL: [Kind; 12] = [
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
        Kind::Estimate,
        Kind::PlantEvent,
    ];

    /// (field, JSON type, description) of the payload, as the recorded JSON has them.
    pub fn fields(self) -> Vec<(&'static str, &'static str, &'static str)> {
        self.layout()
            .fields
            .iter()
            .map(|f| {
                let ty = match f.ty {
                    // LinkEvent's direction and cause are written by name.
                    _ if self == Kind::LinkEvent && matches!(f.name, "direction" | "cause") => {
                        "string"
                    }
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
            let ty = if matches!(*name, "y_true_m" | "y_m" | "vz_m_s" | "applied_u")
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
pub fn channels_of(first: u32, drones: u32, optional: graph::Optional) -> Vec<(String, Kind)> {
    graph::recorded_services(first, drones, optional)
        .into_iter()
        .filter_map(|(name, spec)| Some((name, Kind::of(spec)?)))
        .collect()
}

/// Every channel a single-drone recording of drone `id` may have (every optional one).
pub fn channels(id: u32) -> Vec<(String, Kind)> {
    channels_of(id, 1, graph::Optional::ALL)
}

/// How a recording's messages are encoded (`recorder.encoding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Encoding {
    /// JSON with a JSON Schema: Foxglove and a `json.loads` read it.
    #[default]
    Json,
    /// CDR with a `ros2msg` schema ([`crate::cdr`]): Foxglove, and Python's `mcap` with
    /// `mcap-ros2-support`, read it.
    Cdr,
}

impl From<althold_config::config::RecordEncoding> for Encoding {
    fn from(e: althold_config::config::RecordEncoding) -> Self {
        match e {
            althold_config::config::RecordEncoding::Json => Encoding::Json,
            althold_config::config::RecordEncoding::Cdr => Encoding::Cdr,
        }
    }
}

/// The chunk compression for a resolved `recorder.compression`
/// ([`althold_config::config::RecorderConfig::compression_for`]; `auto` is taken as none).
pub fn chunk_compression(
    c: althold_config::config::RecordCompression,
) -> Option<crate::mcap_write::Compression> {
    use crate::mcap_write::Compression;
    use althold_config::config::RecordCompression as C;
    match c {
        C::Auto | C::None => None,
        C::Zstd => Some(Compression::Zstd),
        C::Lz4 => Some(Compression::Lz4),
    }
}

impl Encoding {
    /// `recorder.encoding`'s value.
    pub fn parse(name: &str) -> Option<Encoding> {
        match name {
            "json" => Some(Encoding::Json),
            "cdr" => Some(Encoding::Cdr),
            _ => None,
        }
    }

    /// The MCAP message encoding.
    pub fn message_encoding(self) -> &'static str {
        match self {
            Encoding::Json => "json",
            Encoding::Cdr => "cdr",
        }
    }

    /// One recorded sample in this encoding, into `buf` (cleared first).
    pub fn encode_into<T: Serialize + graph::Wire>(
        self,
        buf: &mut Vec<u8>,
        stamp: &Stamp,
        sample: &T,
    ) {
        match self {
            Encoding::Json => crate::flat_json::encode_into(buf, stamp, sample),
            Encoding::Cdr => crate::cdr::encode_into(buf, stamp, sample),
        }
    }
}

/// The JSON message ([`crate::flat_json::encode_into`]) of CDR message `data` of `kind`, into
/// `out`: what every reader of a recording reads, whatever its encoding.
pub fn cdr_to_json(kind: Kind, data: &[u8], out: &mut Vec<u8>) -> Result<()> {
    use Kind as K;
    fn go<T: graph::Wire + Default + serde::Serialize>(
        data: &[u8],
        out: &mut Vec<u8>,
    ) -> Result<()> {
        let (value, env) = crate::cdr::decode::<T>(data)?;
        let stamp = Stamp {
            sent_ns: env.sent_ns,
            pub_seq: env.pub_seq,
            role: Role::parse(&env.publisher).map_or(u32::MAX, |r| r as u32),
            ..Default::default()
        };
        crate::flat_json::encode_into(out, &stamp, &value);
        Ok(())
    }
    use althold_wire::sample as s;
    match kind {
        K::Measurement => go::<s::Measurement>(data, out),
        K::Command => go::<s::Command>(data, out),
        K::Reference => go::<s::Reference>(data, out),
        K::Event => go::<s::ControlEvent>(data, out),
        K::LinkEvent => go::<s::LinkEvent>(data, out),
        K::Supervision => go::<s::SupervisionEvent>(data, out),
        K::StepDone => go::<s::StepDone>(data, out),
        K::Status => go::<s::Status>(data, out),
        K::ProposalRequest => go::<s::ProposalRequest>(data, out),
        K::Proposal => go::<s::Proposal>(data, out),
        K::Estimate => go::<s::Estimate>(data, out),
        K::PlantEvent => go::<s::PlantEvent>(data, out),
    }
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
    /// Heartbeats: the process that beats. Two processes of one role beat on `graph/status` at
    /// once in a split graph (each part's launcher and tunnel), so the role alone is not a
    /// publisher there.
    #[serde(default)]
    pid: Option<u64>,
}

/// Decodes a recorded message into its send time and payload.
pub fn decode<T: DeserializeOwned>(data: &[u8]) -> Result<(u64, T)> {
    let env: OwnedEnvelope<T> = serde_json::from_slice(data).context("bad recorded message")?;
    Ok((env.sent_ns, env.sample))
}

/// A recording read back into memory.
#[derive(Debug, Default, Clone)]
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
    /// The self-tuning GMVSS's estimates (none without `[controller.adaptive]`).
    pub estimates: Vec<(u64, althold_wire::sample::Estimate)>,
    /// The simulated drone's changes in flight (`plant set`, `--at K:plant=…`).
    pub plant_events: Vec<(u64, althold_wire::sample::PlantEvent)>,
    pub events: Vec<(u64, ControlEvent)>,
    pub link_events: Vec<(u64, LinkEvent)>,
    pub supervision: Vec<(u64, SupervisionEvent)>,
    pub statuses: Vec<(u64, Status)>,
    /// `gnc/<id>/ext/request` and `gnc/<id>/ext/proposal`: what the external controllers were
    /// asked and what they proposed.
    pub ext_requests: Vec<(u64, althold_wire::sample::ProposalRequest)>,
    pub proposals: Vec<(u64, althold_wire::sample::Proposal)>,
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

/// The segments before segment `path` ([`next_segment`]'s `<stem>.<n>.mcap`) that hold
/// something, in order: none for the first.
pub fn earlier_segments(path: &Path) -> Vec<std::path::PathBuf> {
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let Some((stem, n)) = name
        .strip_suffix(".mcap")
        .and_then(|s| s.rsplit_once('.'))
        .and_then(|(stem, n)| Some((stem.to_string(), n.parse::<u32>().ok()?)))
    else {
        return Vec::new();
    };
    std::iter::once(path.with_file_name(format!("{stem}.mcap")))
        .chain((1..n).map(|i| path.with_file_name(format!("{stem}.{i}.mcap"))))
        .filter(|p| std::fs::metadata(p).is_ok_and(|m| m.len() > 0))
        .collect()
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
    /// The message as JSON, whatever its recorded encoding (a CDR message is transcoded: every
    /// reader of a recording reads every encoding).
    pub data: &'a [u8],
    /// The message as recorded (the same bytes as `data` in a JSON recording).
    pub raw: &'a [u8],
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
pub fn scan(run: &Path, f: impl FnMut(&RawMessage) -> Result<()>) -> Result<Scan> {
    let path = recording_path(run)?;
    let buf = althold_config::files::read(&path, althold_config::files::RECORDING)?;
    scan_bytes(&path, &buf, f)
}

/// [`scan`] of a file's bytes `buf`; `path` names it in errors. Any bytes at all: a corrupt or
/// hostile file is an error or a file read up to its last good record, never a panic (the
/// `recorder/fuzz` target feeds it arbitrary input).
pub fn scan_bytes(
    path: &Path,
    buf: &[u8],
    mut f: impl FnMut(&RawMessage) -> Result<()>,
) -> Result<Scan> {
    if buf.is_empty() {
        bail!("{} is empty: not an MCAP file", path.display());
    }
    if !buf.starts_with(MCAP_MAGIC) {
        bail!(
            "{} is not an MCAP file (it does not start with MCAP's magic bytes)",
            path.display()
        );
    }
    let whole = check_records(buf)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{} is corrupt", path.display()))?;
    let cut_short = whole < buf.len() && !buf[whole..].starts_with(MCAP_MAGIC);
    let buf = &buf[..whole];
    let mut out = Scan::default();
    // Per channel: its topic, whether it is the first drone's, and the kind of a CDR channel.
    let mut topics: BTreeMap<u16, (String, bool, Option<Kind>)> = BTreeMap::new();
    let mut json = Vec::new();
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    // Channels are written before any message, the first drone's first.
    let mut first_drone: Option<u32> = None;
    let options = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let reader = mcap::read::ChunkFlattener::new_with_options(buf, options)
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
                let cdr = match c.message_encoding.as_str() {
                    "json" => None,
                    "cdr" => {
                        let schema = schemas.get(&c.schema_id).map_or("", String::as_str);
                        Some(Kind::of_cdr_schema(schema).ok_or_else(|| {
                            anyhow!(
                                "{}: channel {} has CDR schema {schema:?}, not one of althold's",
                                path.display(),
                                c.topic
                            )
                        })?)
                    }
                    other => bail!(
                        "{}: channel {} has message encoding {other:?} (althold writes json and cdr)",
                        path.display(),
                        c.topic
                    ),
                };
                topics.insert(c.id, (c.topic.clone(), primary, cdr));
            }
            Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            Record::Metadata(m) if m.name == "althold" => out.meta = m.metadata,
            Record::Metadata(m) if m.name == "recorder" => out.recorder_meta = m.metadata,
            Record::Footer(_) => saw_footer = true,
            Record::Message { header, data } => {
                let Some((topic, primary, cdr)) = topics.get(&header.channel_id) else {
                    continue;
                };
                let as_json: &[u8] = match cdr {
                    None => &data,
                    Some(kind) => {
                        cdr_to_json(*kind, &data, &mut json)
                            .with_context(|| format!("message {} on {topic}", out.messages + 1))?;
                        &json
                    }
                };
                out.messages += 1;
                if out.messages.is_multiple_of(50_000) {
                    progress.set_position(out.messages);
                }
                f(&RawMessage {
                    topic,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data: as_json,
                    raw: &data,
                    primary: *primary,
                })
                .with_context(|| format!("message {} on {topic}", out.messages))?;
            }
            _ => {}
        }
    }
    progress.finish_and_clear();
    out.truncated |= !saw_footer || cut_short;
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

/// Largest uncompressed chunk a reader accepts: the recorder closes a chunk at 1 MiB (one
/// message more may go over), so this is a corrupt or hostile file's claim, not a recording.
const MAX_CHUNK: u64 = 256 << 20;

/// The records of a compressed chunk, decompressed with at most `uncompressed` bytes (which
/// must not exceed [`MAX_CHUNK`]) and exactly that many.
fn decompress_chunk(
    compression: &[u8],
    data: &[u8],
    uncompressed: u64,
) -> std::result::Result<Vec<u8>, String> {
    if uncompressed > MAX_CHUNK {
        return Err(format!(
            "it claims {uncompressed} bytes uncompressed (at most {MAX_CHUNK})"
        ));
    }
    let out = match compression {
        b"zstd" => {
            zstd::bulk::decompress(data, uncompressed as usize).map_err(|e| format!("zstd: {e}"))?
        }
        b"lz4" => {
            use std::io::Read;
            let mut out = Vec::with_capacity(uncompressed as usize);
            lz4::Decoder::new(data)
                .and_then(|d| d.take(uncompressed + 1).read_to_end(&mut out))
                .map_err(|e| format!("lz4: {e}"))?;
            out
        }
        other => {
            return Err(format!(
                "compression {:?} (althold reads zstd and lz4)",
                String::from_utf8_lossy(other)
            ));
        }
    };
    if out.len() as u64 != uncompressed {
        return Err(format!(
            "{} bytes decompressed, the chunk claims {uncompressed}",
            out.len()
        ));
    }
    Ok(out)
}

/// The first bytes of every MCAP file.
const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Checks the records of an MCAP file before the mcap crate parses them: every record, and every
/// length-prefixed field inside the records althold reads, must fit in what contains it. The
/// crate reserves a string's or map's memory from its length prefix before it reads it, so a
/// hostile length (found by the `recorder/fuzz` target: a 1 GiB metadata string in a 100-byte
/// file) would allocate without bound. Returns the length of the prefix that holds whole records:
/// a record cut short at the end is a file cut short (a killed recorder), read up to there; a
/// record whose fields do not fit is an error naming its offset.
fn check_records(buf: &[u8]) -> std::result::Result<usize, String> {
    /// A cursor over one record's content.
    struct Fields<'a> {
        b: &'a [u8],
        at: usize,
    }
    impl Fields<'_> {
        fn take(&mut self, n: u64, what: &str) -> std::result::Result<usize, String> {
            let left = (self.b.len() - self.at) as u64;
            if n > left {
                return Err(format!(
                    "{what} of {n} bytes, only {left} left in the record"
                ));
            }
            let start = self.at;
            self.at += n as usize;
            Ok(start)
        }
        fn int(&mut self, n: usize) -> std::result::Result<u64, String> {
            let start = self.take(n as u64, "an integer")?;
            let mut v = [0u8; 8];
            v[..n].copy_from_slice(&self.b[start..start + n]);
            Ok(u64::from_le_bytes(v))
        }
        /// A u32-length string or byte array (or a u64-length one).
        fn bytes(&mut self, prefix: usize, what: &str) -> std::result::Result<usize, String> {
            let n = self.int(prefix)?;
            self.take(n, what)
        }
        /// A map: its u32 byte length, then entries of `entry`.
        fn map(
            &mut self,
            entry: impl Fn(&mut Fields) -> std::result::Result<(), String>,
        ) -> std::result::Result<(), String> {
            let start = self.bytes(4, "a map")?;
            let mut inner = Fields {
                b: &self.b[start..self.at],
                at: 0,
            };
            while inner.at < inner.b.len() {
                entry(&mut inner)?;
            }
            Ok(())
        }
    }
    fn strings(f: &mut Fields) -> std::result::Result<(), String> {
        f.bytes(4, "a string")?;
        f.bytes(4, "a string")?;
        Ok(())
    }
    // A file its recorder closed ends with the magic again: nothing in it is cut short.
    let closed = buf.len() >= 2 * MCAP_MAGIC.len() && buf.ends_with(MCAP_MAGIC);
    /// The records in `b` (a file after its magic, or a chunk's records), offsets from `base`.
    fn walk(b: &[u8], base: usize, top: bool, closed: bool) -> std::result::Result<usize, String> {
        let mut at = 0;
        while at < b.len() {
            if b.len() - at < 9 {
                return if top {
                    Ok(at)
                } else {
                    Err(format!("a cut record at offset {}", base + at))
                };
            }
            let opcode = b[at];
            if opcode == 0x00 {
                // Reserved in MCAP: zeroed or overwritten bytes, not a file cut short.
                return Err(format!(
                    "offset {}: opcode 0x00 is no MCAP record (zeroed or overwritten bytes)",
                    base + at
                ));
            }
            let len = u64::from_le_bytes(b[at + 1..at + 9].try_into().expect("8 bytes"));
            let left = (b.len() - at - 9) as u64;
            if len > left {
                // The end magic is not a record; a record longer than the rest is a cut file,
                // unless the file ends with the magic: it was closed, so a record that runs past
                // its end has a corrupt length.
                return if top && !closed {
                    Ok(at)
                } else if top {
                    Err(format!(
                        "the record 0x{opcode:02x} at offset {} claims {len} bytes, more than the \
                         {left} left, in a file that was closed (it ends with MCAP's magic): a \
                         corrupt length",
                        base + at
                    ))
                } else {
                    Err(format!(
                        "a record of {len} bytes at offset {} in a chunk with {left} left",
                        base + at
                    ))
                };
            }
            let content = &b[at + 9..at + 9 + len as usize];
            let mut f = Fields { b: content, at: 0 };
            let checked = match opcode {
                0x01 => strings(&mut f),
                0x03 => (|| {
                    f.int(2)?;
                    strings(&mut f)?;
                    f.bytes(4, "schema data")?;
                    Ok(())
                })(),
                0x04 => (|| {
                    f.int(2)?;
                    f.int(2)?;
                    strings(&mut f)?;
                    f.map(strings)
                })(),
                0x06 => (|| {
                    f.int(8)?;
                    f.int(8)?;
                    let uncompressed = f.int(8)?;
                    f.int(4)?;
                    let c = f.bytes(4, "a string")?;
                    let compression = &content[c..f.at];
                    let start = f.bytes(8, "chunk records")?;
                    let records = &content[start..f.at];
                    if compression.is_empty() {
                        return walk(records, base + at + 9 + start, false, closed).map(|_| ());
                    }
                    // The crate would allocate what the chunk claims and parse what it
                    // decompresses unchecked: decompress it here, bounded, and check that.
                    let inner = decompress_chunk(compression, records, uncompressed)
                        .map_err(|e| format!("the chunk at offset {}: {e}", base + at))?;
                    walk(&inner, 0, false, true).map(|_| ()).map_err(|e| {
                        format!("inside the compressed chunk at offset {}: {e}", base + at)
                    })
                })(),
                0x07 => (|| {
                    f.int(2)?;
                    f.bytes(4, "a message index")?;
                    Ok(())
                })(),
                0x08 => (|| {
                    for _ in 0..4 {
                        f.int(8)?;
                    }
                    f.map(|e| e.int(2).and(e.int(8)).map(|_| ()))?;
                    f.int(8)?;
                    f.bytes(4, "a string")?;
                    Ok(())
                })(),
                0x09 => (|| {
                    f.int(8)?;
                    f.int(8)?;
                    strings(&mut f)?;
                    f.bytes(8, "attachment data")?;
                    Ok(())
                })(),
                0x0A => (|| {
                    for _ in 0..5 {
                        f.int(8)?;
                    }
                    strings(&mut f)
                })(),
                0x0B => (|| {
                    f.int(8)?;
                    f.int(2)?;
                    for _ in 0..4 {
                        f.int(4)?;
                    }
                    f.int(8)?;
                    f.int(8)?;
                    f.map(|e| e.int(2).and(e.int(8)).map(|_| ()))
                })(),
                0x0C => (|| {
                    f.bytes(4, "a string")?;
                    f.map(strings)
                })(),
                0x0D => (|| {
                    f.int(8)?;
                    f.int(8)?;
                    f.bytes(4, "a string")?;
                    Ok(())
                })(),
                // Messages, footer, summary offsets, data end: fixed fields (the crate checks
                // them against the record); unknown records are skipped by their length.
                _ => Ok(()),
            };
            checked.map_err(|e| format!("record 0x{opcode:02x} at offset {}: {e}", base + at))?;
            at += 9 + len as usize;
        }
        Ok(at)
    }
    walk(&buf[MCAP_MAGIC.len()..], MCAP_MAGIC.len(), true, closed).map(|n| MCAP_MAGIC.len() + n)
}

/// Reads a whole recording, every segment in order. A file cut short (no footer) is read up to its
/// last complete record.
pub fn read(run: &Path) -> Result<Recording> {
    let mut rec = Recording::default();
    // Per (topic, publisher): (samples counted for earlier instances, highest pub_seq + 1 of the
    // current one, the newest log time). A publisher numbers its samples 0, 1, 2, … in time, so
    // a number that does not go up on a newer sample is a restarted publisher.
    let mut last_seq: BTreeMap<(String, String), (u64, u64, u64)> = BTreeMap::new();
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
    for ((topic, _), (earlier, current, _)) in last_seq {
        *rec.published.entry(topic).or_default() += earlier + current;
    }
    Ok(rec)
}

/// Reads one recording file's bytes as [`read`] reads a segment: every message decoded. For the
/// fuzz target and tests; `path` names it in errors.
pub fn read_bytes(path: &Path, buf: &[u8]) -> Result<Recording> {
    let mut rec = Recording::default();
    let (mut first, mut last) = (u64::MAX, 0);
    let mut last_seq = BTreeMap::new();
    let scan = scan_one_bytes(path, buf, &mut rec, &mut last_seq, &mut first, &mut last)?;
    rec.meta = scan.meta;
    rec.truncated = scan.truncated;
    Ok(rec)
}

fn scan_one(
    file: &Path,
    rec: &mut Recording,
    last_seq: &mut BTreeMap<(String, String), (u64, u64, u64)>,
    first: &mut u64,
    last: &mut u64,
) -> Result<Scan> {
    let path = recording_path(file)?;
    let buf = althold_config::files::read(&path, althold_config::files::RECORDING)?;
    scan_one_bytes(&path, &buf, rec, last_seq, first, last)
}

fn scan_one_bytes(
    file: &Path,
    buf: &[u8],
    rec: &mut Recording,
    last_seq: &mut BTreeMap<(String, String), (u64, u64, u64)>,
    first: &mut u64,
    last: &mut u64,
) -> Result<Scan> {
    scan_bytes(file, buf, |m| {
        *first = (*first).min(m.log_time);
        *last = (*last).max(m.log_time);
        *rec.counts.entry(m.topic.to_string()).or_default() += 1;
        let info: PublisherInfo = serde_json::from_slice(m.data).context("bad recorded message")?;
        let publisher = match info.pid {
            Some(pid) if m.topic == althold_wire::graph::STATUS.spec().template => {
                format!("{}/{pid}", info.publisher)
            }
            _ => info.publisher,
        };
        let key = (m.topic.to_string(), publisher);
        let (earlier, current, newest) = last_seq.entry(key).or_default();
        // A number that does not go up, on a sample newer than any before, is a restarted
        // publisher; on an older one, a sample that came late (through a restarted tunnel).
        if info.pub_seq < *current && m.log_time > *newest {
            *earlier += *current;
            *current = 0;
        }
        *current = (*current).max(info.pub_seq.saturating_add(1));
        *newest = (*newest).max(m.log_time);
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
            (Some("gnc"), "estimate") => rec.estimates.push(decode(data)?),
            (Some("drone"), "event") => rec.plant_events.push(decode(data)?),
            _ => {}
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use althold_wire::sample::*;

    /// A recording made before measurements carried the velocity and commands the excitation
    /// still reads: the velocity is NaN (unknown), the excitation 0 (there was none).
    #[test]
    fn messages_recorded_before_the_velocity_and_excitation_fields_still_read() {
        let m = br#"{"sent_ns":5,"pub_seq":0,"seq":3,"time_ns":195000000,"y_m":0.5,"y_true_m":null,"applied_u":0.1,"applied_cmd_seq":2,"drone_id":0,"flags":0}"#;
        let (t, m): (u64, Measurement) = decode(m).unwrap();
        assert_eq!((t, m.seq, m.y_m), (5, 3, 0.5));
        assert!(m.vz_m_s.is_nan() && m.y_true_m.is_nan());
        let c = br#"{"sent_ns":5,"pub_seq":0,"seq":3,"meas_time_ns":0,"u":0.2,"du":0.0,"y_r_m":1.0,"controller":2,"drone_id":0,"flags":0,"_reserved":0}"#;
        let (_, c): (u64, Command) = decode(c).unwrap();
        assert_eq!((c.u, c.excitation), (0.2, 0.0));
    }

    /// The recorder's direct encoding writes the bytes serde's flattened envelope writes, for
    /// every recorded payload type (recordings stay byte for byte what they were).
    #[test]
    fn direct_encoding_equals_the_flattened_envelope() {
        use crate::flat_json::{encode, encode_the_serde_way};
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
                let envelope = encode_the_serde_way(&stamp, sample);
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
            commands: 4,
        });
        check(&Status::default());
        check(&ProposalRequest::default());
        check(&Proposal::default());
    }

    /// A record of `opcode` with `content`, as MCAP frames it.
    fn record(opcode: u8, content: &[u8]) -> Vec<u8> {
        let mut r = vec![opcode];
        r.extend_from_slice(&(content.len() as u64).to_le_bytes());
        r.extend_from_slice(content);
        r
    }

    fn string(s: &str) -> Vec<u8> {
        let mut b = (s.len() as u32).to_le_bytes().to_vec();
        b.extend_from_slice(s.as_bytes());
        b
    }

    /// Fuzz finding 1 (mcap_reader, oom-199d04e2…): a metadata record whose string claims 1 GiB
    /// made the mcap crate reserve 1 GiB. Now an error naming the file and the record's offset.
    #[test]
    fn a_hostile_length_is_an_error_with_its_offset_not_an_allocation() {
        let mut file = MCAP_MAGIC.to_vec();
        file.extend(record(0x01, &[string("althold"), string("x")].concat()));
        let at = file.len();
        let mut meta = 0x4000_0000u32.to_le_bytes().to_vec(); // name: "1 GiB"
        meta.extend_from_slice(b"althold");
        file.extend(record(0x0C, &meta));
        file.extend_from_slice(MCAP_MAGIC);
        let e = read_bytes(Path::new("hostile.mcap"), &file).unwrap_err();
        let text = format!("{e:#}");
        assert!(text.contains("hostile.mcap is corrupt"), "{text}");
        assert!(text.contains(&format!("offset {at}")), "{text}");
    }

    /// A file cut inside its last record (a killed recorder) is read up to there, as before.
    #[test]
    fn a_file_cut_short_is_read_up_to_its_last_whole_record() {
        let mut file = MCAP_MAGIC.to_vec();
        file.extend(record(0x01, &[string("althold"), string("x")].concat()));
        let mut meta = string("althold");
        let mut map = Vec::new();
        map.extend(string("seed"));
        map.extend(string("1"));
        meta.extend_from_slice(&(map.len() as u32).to_le_bytes());
        meta.extend(map);
        file.extend(record(0x0C, &meta));
        let whole = read_bytes(Path::new("cut.mcap"), &file).unwrap();
        assert_eq!(whole.meta.get("seed").map(String::as_str), Some("1"));
        file.extend(&record(0x05, &[0u8; 40])[..20]);
        let cut = read_bytes(Path::new("cut.mcap"), &file).unwrap();
        assert!(cut.truncated);
        assert_eq!(cut.meta.get("seed").map(String::as_str), Some("1"));
    }

    /// Issue 29: a record length that runs past the end of a file that was closed, and zeroed
    /// bytes where records should be, are corrupt files, not files cut short.
    #[test]
    fn corrupt_lengths_and_zeroed_records_are_corrupt_not_cut_short() {
        let mut file = MCAP_MAGIC.to_vec();
        file.extend(record(0x01, &[string("althold"), string("x")].concat()));
        let at = file.len();
        let mut bad = record(0x0C, &string("althold"));
        bad[1..9].copy_from_slice(&(1u64 << 40).to_le_bytes());
        file.extend(bad);
        file.extend_from_slice(MCAP_MAGIC);
        let e = format!(
            "{:#}",
            read_bytes(Path::new("len.mcap"), &file).unwrap_err()
        );
        assert!(
            e.contains("len.mcap is corrupt") && e.contains(&format!("offset {at}")),
            "{e}"
        );
        assert!(e.contains("corrupt length"), "{e}");
        let mut zeroed = MCAP_MAGIC.to_vec();
        zeroed.extend(record(0x01, &[string("althold"), string("x")].concat()));
        zeroed.extend(vec![0u8; 4096]);
        let e = format!(
            "{:#}",
            read_bytes(Path::new("zero.mcap"), &zeroed).unwrap_err()
        );
        assert!(
            e.contains("zero.mcap is corrupt") && e.contains("opcode 0x00"),
            "{e}"
        );
    }
}
