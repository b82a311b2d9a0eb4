//! The recorder's MCAP writer: records written directly, as the MCAP spec (version 0) lays them
//! out, instead of through the mcap crate's `Writer`.
//!
//! Why: of the crate's ~0.85 µs per 100-byte message, its CRCs (three hashers, each updated
//! field by field: seven small updates per message) cost ~0.3 µs and its per-chunk message
//! indexes ~0.2 µs (measured for issue 35). Here a message is appended to an in-memory chunk in
//! one pass, its index entry to a per-channel vector kept across chunks, and each CRC is taken
//! once over a contiguous buffer when the chunk closes. The file is what the crate writes, record
//! for record: header, schemas, channels and metadata up front, chunks each followed by their
//! message indexes, data end with the data section's CRC, then the summary (schemas, channels,
//! statistics, chunk indexes, metadata indexes), its summary offsets, the footer and its CRC.
//! The mcap crate still reads every recording (`mcap_io`), and `bench recorder` times this
//! writer against the crate's in the same run.
//!
//! Crash safety: a chunk reaches the file whole, when it closes (at `chunk_size`, on
//! [`McapWriter::flush`] and on [`McapWriter::finish`]), so a killed recorder's file holds every
//! chunk closed before the kill and no partial one.

use std::io::{self, Write};

/// The MCAP magic, at both ends of the file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

/// Chunk compression (the MCAP spec's names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    Zstd,
    Lz4,
}

/// A chunk's compressor (zstd's context is kept from chunk to chunk).
enum Encoder {
    Plain,
    Zstd(zstd::bulk::Compressor<'static>),
    Lz4,
}

impl Encoder {
    /// The chunk record's `compression` field.
    fn name(&self) -> &'static str {
        match self {
            Encoder::Plain => "",
            Encoder::Zstd(_) => "zstd",
            Encoder::Lz4 => "lz4",
        }
    }
}

/// Appends MCAP's primitive encodings (little-endian) to a buffer.
trait Put {
    fn u8(&mut self, v: u8);
    fn u16(&mut self, v: u16);
    fn u32(&mut self, v: u32);
    fn u64(&mut self, v: u64);
    /// A uint32 length, then the bytes.
    fn string(&mut self, s: &str);
    /// A `Map<string, string>`: its byte length (uint32), then the pairs in key order.
    fn map(&mut self, m: &std::collections::BTreeMap<String, String>);
    /// A record: opcode, then a placeholder length; returns where the length goes.
    fn open(&mut self, opcode: u8) -> usize;
    /// Fills the length of the record [`Put::open`] began at `at`.
    fn close(&mut self, at: usize);
}

impl Put for Vec<u8> {
    fn u8(&mut self, v: u8) {
        self.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.extend_from_slice(s.as_bytes());
    }
    fn map(&mut self, m: &std::collections::BTreeMap<String, String>) {
        let len: usize = m.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
        self.u32(len as u32);
        for (k, v) in m {
            self.string(k);
            self.string(v);
        }
    }
    fn open(&mut self, opcode: u8) -> usize {
        self.push(opcode);
        self.u64(0);
        self.len() - 8
    }
    fn close(&mut self, at: usize) {
        let len = (self.len() - at - 8) as u64;
        self[at..at + 8].copy_from_slice(&len.to_le_bytes());
    }
}

struct Schema {
    id: u16,
    name: String,
    encoding: String,
    data: Vec<u8>,
}

struct Channel {
    id: u16,
    schema_id: u16,
    topic: String,
    message_encoding: String,
}

struct ChunkIndex {
    start_time: u64,
    end_time: u64,
    offset: u64,
    length: u64,
    /// (channel id, file offset of its message index record).
    message_indexes: Vec<(u16, u64)>,
    message_index_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
}

struct MetadataIndex {
    offset: u64,
    length: u64,
    name: String,
}

/// Writes one MCAP file to `W`, records as the spec lays them out (see the module's doc).
pub struct McapWriter<W: Write> {
    sink: Sink<W>,
    encoder: Encoder,
    chunk_size: usize,
    /// The open chunk's records, uncompressed.
    chunk: Vec<u8>,
    /// The open chunk's messages' time bounds.
    chunk_bounds: Option<(u64, u64)>,
    /// The compressed chunk, and a buffer for records written outside chunks (reused).
    compressed: Vec<u8>,
    scratch: Vec<u8>,
    /// Per channel id: the open chunk's (log time, offset in the chunk) entries.
    indexes: Vec<Vec<(u64, u64)>>,
    schemas: Vec<Schema>,
    channels: Vec<Channel>,
    /// Per channel id: messages written.
    counts: Vec<u64>,
    bounds: Option<(u64, u64)>,
    chunk_indexes: Vec<ChunkIndex>,
    metadata_indexes: Vec<MetadataIndex>,
}

/// The file as written so far: its bytes go through here, counted and CRC'd (a field of its
/// own, so a buffer of the writer can be written while borrowed).
struct Sink<W: Write> {
    out: W,
    /// Bytes written to `out`: every offset in the file is this at some point.
    position: u64,
    /// The data section's CRC, over every byte before the data end record.
    data_crc: crc32fast::Hasher,
}

impl<W: Write> Sink<W> {
    /// Writes `bytes` to the data section.
    fn data(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.data_crc.update(bytes);
        self.out.write_all(bytes)?;
        self.position += bytes.len() as u64;
        Ok(())
    }
}

impl<W: Write> McapWriter<W> {
    /// Starts the file: magic and header. `chunk_size`: a chunk closes once its records pass
    /// this many bytes.
    pub fn new(
        out: W,
        profile: &str,
        compression: Option<Compression>,
        chunk_size: usize,
    ) -> io::Result<Self> {
        let encoder = match compression {
            None => Encoder::Plain,
            // Level 0: zstd's default (3), as the mcap crate uses.
            Some(Compression::Zstd) => Encoder::Zstd(zstd::bulk::Compressor::new(0)?),
            Some(Compression::Lz4) => Encoder::Lz4,
        };
        let mut w = McapWriter {
            sink: Sink {
                out,
                position: 0,
                data_crc: crc32fast::Hasher::new(),
            },
            encoder,
            chunk_size,
            chunk: Vec::with_capacity(chunk_size + 4096),
            chunk_bounds: None,
            compressed: Vec::new(),
            scratch: Vec::new(),
            indexes: Vec::new(),
            schemas: Vec::new(),
            channels: Vec::new(),
            counts: Vec::new(),
            bounds: None,
            chunk_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
        };
        let mut b = Vec::with_capacity(64);
        b.extend_from_slice(MAGIC);
        let at = b.open(op::HEADER);
        b.string(profile);
        b.string(concat!("althold-", env!("CARGO_PKG_VERSION")));
        b.close(at);
        w.sink.data(&b)?;
        Ok(w)
    }

    /// Writes the scratch buffer's records to the data section, outside any chunk.
    fn emit_scratch(&mut self) -> io::Result<()> {
        let r = self.sink.data(&self.scratch);
        self.scratch.clear();
        r
    }

    /// Adds a schema (ids from 1); written at once, and again in the summary.
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> io::Result<u16> {
        let schema = Schema {
            id: self.schemas.len() as u16 + 1,
            name: name.into(),
            encoding: encoding.into(),
            data: data.to_vec(),
        };
        self.close_chunk()?;
        put_schema(&mut self.scratch, &schema);
        self.emit_scratch()?;
        let id = schema.id;
        self.schemas.push(schema);
        Ok(id)
    }

    /// Adds a channel (ids from 0); written at once, and again in the summary.
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
    ) -> io::Result<u16> {
        let channel = Channel {
            id: self.channels.len() as u16,
            schema_id,
            topic: topic.into(),
            message_encoding: message_encoding.into(),
        };
        self.close_chunk()?;
        put_channel(&mut self.scratch, &channel);
        self.emit_scratch()?;
        let id = channel.id;
        self.channels.push(channel);
        self.indexes.push(Vec::new());
        self.counts.push(0);
        Ok(id)
    }

    /// Writes a metadata record (after closing the open chunk), indexed in the summary.
    pub fn write_metadata(
        &mut self,
        name: &str,
        metadata: &std::collections::BTreeMap<String, String>,
    ) -> io::Result<()> {
        self.close_chunk()?;
        let at = self.scratch.open(op::METADATA);
        self.scratch.string(name);
        self.scratch.map(metadata);
        self.scratch.close(at);
        let (offset, length) = (self.sink.position, self.scratch.len() as u64);
        self.emit_scratch()?;
        self.metadata_indexes.push(MetadataIndex {
            offset,
            length,
            name: name.into(),
        });
        Ok(())
    }

    /// Appends a message to the open chunk; the chunk closes first if it is full.
    pub fn write(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> io::Result<()> {
        let ch = channel_id as usize;
        if ch >= self.channels.len() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("MCAP channel {channel_id} was never added"),
            ));
        }
        if self.chunk.len() >= self.chunk_size {
            self.close_chunk()?;
        }
        self.indexes[ch].push((log_time, self.chunk.len() as u64));
        let c = &mut self.chunk;
        c.push(op::MESSAGE);
        c.u64(2 + 4 + 8 + 8 + data.len() as u64);
        c.u16(channel_id);
        c.u32(sequence);
        c.u64(log_time);
        c.u64(publish_time);
        c.extend_from_slice(data);
        self.counts[ch] += 1;
        self.chunk_bounds = Some(widen(self.chunk_bounds, log_time));
        self.bounds = Some(widen(self.bounds, log_time));
        Ok(())
    }

    /// Closes the open chunk (if it holds anything) and hands what was written to `W`.
    pub fn flush(&mut self) -> io::Result<()> {
        self.close_chunk()?;
        self.sink.out.flush()
    }

    /// Writes the open chunk, then its message indexes.
    fn close_chunk(&mut self) -> io::Result<()> {
        let Some((start_time, end_time)) = self.chunk_bounds.take() else {
            return Ok(());
        };
        let uncompressed_size = self.chunk.len() as u64;
        let uncompressed_crc = crc32fast::hash(&self.chunk);
        let records = match &mut self.encoder {
            Encoder::Plain => None,
            Encoder::Zstd(z) => {
                self.compressed.clear();
                self.compressed
                    .reserve(zstd::zstd_safe::compress_bound(self.chunk.len()));
                z.compress_to_buffer(&self.chunk, &mut self.compressed)?;
                Some(())
            }
            Encoder::Lz4 => {
                let mut out = std::mem::take(&mut self.compressed);
                out.clear();
                // As the mcap crate: no block checksum (the chunk's CRC covers it).
                let mut enc = lz4::EncoderBuilder::new()
                    .block_checksum(lz4::liblz4::BlockChecksum::NoBlockChecksum)
                    .build(out)?;
                enc.write_all(&self.chunk)?;
                let (out, done) = enc.finish();
                self.compressed = out;
                done?;
                Some(())
            }
        };
        let compression = self.encoder.name();
        let offset = self.sink.position;
        let body = match records {
            None => &self.chunk,
            Some(()) => &self.compressed,
        };
        let records_len = body.len() as u64;
        let head = &mut self.scratch;
        head.clear();
        head.push(op::CHUNK);
        head.u64(8 + 8 + 8 + 4 + 4 + compression.len() as u64 + 8 + records_len);
        head.u64(start_time);
        head.u64(end_time);
        head.u64(uncompressed_size);
        head.u32(uncompressed_crc);
        head.string(compression);
        head.u64(records_len);
        self.sink.data(head)?;
        self.sink.data(body)?;
        let length = self.sink.position - offset;
        self.chunk.clear();

        // The message indexes, one record per channel with messages in the chunk.
        let index_start = self.sink.position;
        let mut message_indexes = Vec::new();
        self.scratch.clear();
        for (ch, entries) in self.indexes.iter_mut().enumerate() {
            if entries.is_empty() {
                continue;
            }
            message_indexes.push((ch as u16, index_start + self.scratch.len() as u64));
            let at = self.scratch.open(op::MESSAGE_INDEX);
            self.scratch.u16(ch as u16);
            self.scratch.u32((entries.len() * 16) as u32);
            for &(t, o) in entries.iter() {
                self.scratch.u64(t);
                self.scratch.u64(o);
            }
            self.scratch.close(at);
            entries.clear();
        }
        let message_index_length = self.scratch.len() as u64;
        self.emit_scratch()?;
        self.chunk_indexes.push(ChunkIndex {
            start_time,
            end_time,
            offset,
            length,
            message_indexes,
            message_index_length,
            compressed_size: records_len,
            uncompressed_size,
        });
        Ok(())
    }

    /// Closes the last chunk, writes the data end, the summary and the footer, and flushes.
    /// Nothing may be written after it.
    pub fn finish(&mut self) -> io::Result<()> {
        self.close_chunk()?;
        let mut b = Vec::new();
        let at = b.open(op::DATA_END);
        b.u32(self.sink.data_crc.clone().finalize());
        b.close(at);
        self.sink.out.write_all(&b)?;
        self.sink.position += b.len() as u64;

        let summary_start = self.sink.position;
        let mut s = Vec::new();
        let mut groups = Vec::new();
        let mut group = |s: &mut Vec<u8>, opcode: u8, start: usize| {
            if s.len() > start {
                groups.push((opcode, start, s.len() - start));
            }
        };
        let start = s.len();
        for schema in &self.schemas {
            put_schema(&mut s, schema);
        }
        group(&mut s, op::SCHEMA, start);
        let start = s.len();
        for channel in &self.channels {
            put_channel(&mut s, channel);
        }
        group(&mut s, op::CHANNEL, start);
        let start = s.len();
        let at = s.open(op::STATISTICS);
        s.u64(self.counts.iter().sum());
        s.u16(self.schemas.len() as u16);
        s.u32(self.channels.len() as u32);
        s.u32(0); // attachments
        s.u32(self.metadata_indexes.len() as u32);
        s.u32(self.chunk_indexes.len() as u32);
        let (first, last) = self.bounds.unwrap_or((0, 0));
        s.u64(first);
        s.u64(last);
        let counted: Vec<(u16, u64)> = (self.counts.iter().enumerate())
            .filter(|(_, n)| **n > 0)
            .map(|(ch, n)| (ch as u16, *n))
            .collect();
        s.u32((counted.len() * 10) as u32);
        for (ch, n) in counted {
            s.u16(ch);
            s.u64(n);
        }
        s.close(at);
        group(&mut s, op::STATISTICS, start);
        let start = s.len();
        for c in &self.chunk_indexes {
            let at = s.open(op::CHUNK_INDEX);
            s.u64(c.start_time);
            s.u64(c.end_time);
            s.u64(c.offset);
            s.u64(c.length);
            s.u32((c.message_indexes.len() * 10) as u32);
            for &(ch, o) in &c.message_indexes {
                s.u16(ch);
                s.u64(o);
            }
            s.u64(c.message_index_length);
            s.string(self.encoder.name());
            s.u64(c.compressed_size);
            s.u64(c.uncompressed_size);
            s.close(at);
        }
        group(&mut s, op::CHUNK_INDEX, start);
        let start = s.len();
        for m in &self.metadata_indexes {
            let at = s.open(op::METADATA_INDEX);
            s.u64(m.offset);
            s.u64(m.length);
            s.string(&m.name);
            s.close(at);
        }
        group(&mut s, op::METADATA_INDEX, start);
        let summary_offset_start = summary_start + s.len() as u64;
        for (opcode, start, length) in groups {
            let at = s.open(op::SUMMARY_OFFSET);
            s.u8(opcode);
            s.u64(summary_start + start as u64);
            s.u64(length as u64);
            s.close(at);
        }
        // The footer; its CRC covers the summary and the footer up to the CRC itself.
        s.push(op::FOOTER);
        s.u64(8 + 8 + 4);
        s.u64(summary_start);
        s.u64(summary_offset_start);
        let crc = crc32fast::hash(&s);
        s.u32(crc);
        s.extend_from_slice(MAGIC);
        self.sink.out.write_all(&s)?;
        self.sink.out.flush()
    }

    /// Gives up the file as it is: what was written stays, the open chunk is dropped, nothing
    /// more is written (after a write error, a summary written past a gap would corrupt it).
    pub fn into_inner(self) -> W {
        self.sink.out
    }
}

fn widen(bounds: Option<(u64, u64)>, t: u64) -> (u64, u64) {
    match bounds {
        None => (t, t),
        Some((a, b)) => (a.min(t), b.max(t)),
    }
}

fn put_schema(b: &mut Vec<u8>, s: &Schema) {
    let at = b.open(op::SCHEMA);
    b.u16(s.id);
    b.string(&s.name);
    b.string(&s.encoding);
    b.u32(s.data.len() as u32);
    b.extend_from_slice(&s.data);
    b.close(at);
}

fn put_channel(b: &mut Vec<u8>, c: &Channel) {
    let at = b.open(op::CHANNEL);
    b.u16(c.id);
    b.u16(c.schema_id);
    b.string(&c.topic);
    b.string(&c.message_encoding);
    b.u32(0); // no channel metadata
    b.close(at);
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// A file of three channels, two chunks and metadata, in every compression.
    fn sample_file(compression: Option<Compression>) -> Vec<u8> {
        let mut w = McapWriter::new(Vec::new(), "althold", compression, 300).unwrap();
        let mut meta = BTreeMap::new();
        meta.insert("mode".to_string(), "lockstep".to_string());
        w.write_metadata("althold", &meta).unwrap();
        let s = w
            .add_schema("althold/msg/A", "ros2msg", b"float64 x")
            .unwrap();
        let chans: Vec<u16> = ["a", "b", "c"]
            .iter()
            .map(|t| w.add_channel(s, t, "cdr").unwrap())
            .collect();
        for k in 0..40u64 {
            for (i, &ch) in chans.iter().enumerate() {
                if i == 2 && k % 2 == 1 {
                    continue;
                }
                let data = format!("{k}:{i}").into_bytes();
                w.write(ch, k as u32, k * 10 + i as u64, k, &data).unwrap();
            }
            if k == 20 {
                w.flush().unwrap();
            }
        }
        w.write_metadata("recorder", &BTreeMap::new()).unwrap();
        w.finish().unwrap();
        w.into_inner()
    }

    /// The mcap crate reads back every message, in order, with its summary and indexes: what
    /// any reader that seeks (Foxglove, Python's `mcap`) uses.
    #[test]
    fn the_mcap_crate_reads_what_it_wrote_indexed_and_linear() {
        for compression in [None, Some(Compression::Zstd), Some(Compression::Lz4)] {
            let file = sample_file(compression);
            let linear: Vec<_> = mcap::MessageStream::new(&file)
                .unwrap()
                .map(|m| m.unwrap())
                .map(|m| (m.channel.topic.clone(), m.log_time, m.data.to_vec()))
                .collect();
            assert_eq!(linear.len(), 40 + 40 + 20, "{compression:?}");
            assert_eq!(linear[0], ("a".into(), 0, b"0:0".to_vec()));
            assert_eq!(linear.last().unwrap().2, b"39:1".to_vec());

            let summary = mcap::Summary::read(&file).unwrap().expect("a summary");
            let stats = summary.stats.as_ref().unwrap();
            assert_eq!(stats.message_count, 100);
            assert_eq!(stats.channel_count, 3);
            assert_eq!(stats.metadata_count, 2);
            assert_eq!(stats.channel_message_counts[&2], 20);
            assert!(summary.chunk_indexes.len() >= 3, "{compression:?}");
            assert_eq!(summary.metadata_indexes.len(), 2);
            let mut indexed = 0;
            for chunk in &summary.chunk_indexes {
                let indexes = summary.read_message_indexes(&file, chunk).unwrap();
                for (channel, entries) in indexes {
                    for e in entries {
                        let m = summary.seek_message(&file, chunk, &e).unwrap();
                        assert_eq!(m.channel.id, channel.id);
                        assert_eq!(m.log_time, e.log_time);
                        indexed += 1;
                    }
                }
            }
            assert_eq!(indexed, 100, "{compression:?}");
            let meta = summary.metadata_indexes[0].clone();
            let m = mcap::read::metadata(&file, &meta).unwrap();
            assert_eq!(m.metadata["mode"], "lockstep");
        }
    }

    /// The CRCs check out: a reader that verifies them (the mcap crate with
    /// `ValidateChunkCrcs`) finds a flipped byte in a chunk.
    #[test]
    fn the_crcs_are_right_and_catch_a_flipped_byte() {
        let file = sample_file(None);
        let validate = enumset::EnumSet::only(mcap::read::Options::ValidateChunkCrcs);
        let all = mcap::MessageStream::new_with_options(&file, validate)
            .unwrap()
            .collect::<Result<Vec<_>, _>>();
        assert_eq!(all.map(|m| m.len()).ok(), Some(100));
        // The data section's CRC (the data end record sits just before the summary) and the
        // summary's (from the summary's start to the footer's CRC field).
        let footer = &file[file.len() - 8 - 20..file.len() - 8];
        let summary_start = u64::from_le_bytes(footer[0..8].try_into().unwrap()) as usize;
        let data_end = &file[summary_start - 13..summary_start];
        assert_eq!(data_end[0], op::DATA_END);
        assert_eq!(
            u32::from_le_bytes(data_end[9..13].try_into().unwrap()),
            crc32fast::hash(&file[..summary_start - 13])
        );
        assert_eq!(
            u32::from_le_bytes(footer[16..20].try_into().unwrap()),
            crc32fast::hash(&file[summary_start..file.len() - 8 - 4])
        );
        let mut bad = file.clone();
        let at = bad.windows(4).position(|w| w == b"12:1").unwrap();
        bad[at] = b'X';
        let read = mcap::MessageStream::new_with_options(&bad, validate)
            .unwrap()
            .collect::<Result<Vec<_>, _>>();
        assert!(read.is_err(), "a flipped byte went unnoticed");
    }

    /// A file cut after a flushed chunk (a killed recorder) still yields that chunk's messages.
    #[test]
    fn a_file_cut_after_a_flush_keeps_the_flushed_chunks() {
        let mut w = McapWriter::new(Vec::new(), "althold", None, 1 << 20).unwrap();
        let s = w.add_schema("s", "ros2msg", b"").unwrap();
        let ch = w.add_channel(s, "a", "cdr").unwrap();
        for k in 0..10 {
            w.write(ch, k, k as u64, k as u64, b"x").unwrap();
        }
        w.flush().unwrap();
        w.write(ch, 10, 10, 10, b"y").unwrap();
        let cut = w.into_inner();
        let options = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
        let n = mcap::MessageStream::new_with_options(&cut, options)
            .unwrap()
            .filter_map(|m| m.ok())
            .count();
        assert_eq!(n, 10);
    }

    #[test]
    fn a_message_on_an_unknown_channel_is_an_error() {
        let mut w = McapWriter::new(Vec::new(), "althold", None, 1024).unwrap();
        let e = w.write(3, 0, 0, 0, b"x").unwrap_err();
        assert!(e.to_string().contains("never added"), "{e}");
    }
}
