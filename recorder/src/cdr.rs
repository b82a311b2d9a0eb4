//! Recorded messages in CDR (OMG XCDR1, little endian: what ROS 2 and Foxglove call `cdr`) with
//! `ros2msg` schemas, both generated from the graph table's layouts: no schema file to drift.
//!
//! A message is the sample's fields in layout order, then the [`Stamp`]'s `sent_ns` and
//! `pub_seq` and the publisher's role name, as the JSON envelope has them. Every layout is
//! fixed-size, so the envelope sits at the same offset in every message of a type.

use althold_wire::graph::Role;
use althold_wire::graph::{FieldType, Layout, Prim, Wire};
use althold_wire::sample::Stamp;
use anyhow::{Result, bail};

/// The encapsulation header: CDR, little endian, no options.
const HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Zero bytes up to the next multiple of `n` from the start of the body (after the header).
fn pad(buf: &mut Vec<u8>, n: usize) {
    let at = buf.len() - HEADER.len();
    buf.resize(buf.len() + (at.next_multiple_of(n) - at), 0);
}

/// Appends primitive `p` read from `src`.
///
/// # Safety
/// `src` points to a readable, initialized value of `p`'s type.
unsafe fn put(buf: &mut Vec<u8>, p: Prim, src: *const u8) {
    pad(buf, p.size());
    // SAFETY: the caller's promise; unaligned reads need no alignment.
    unsafe {
        match p {
            Prim::U8 => buf.push(src.read()),
            Prim::U32 => buf.extend_from_slice(&src.cast::<u32>().read_unaligned().to_le_bytes()),
            Prim::I32 => buf.extend_from_slice(&src.cast::<i32>().read_unaligned().to_le_bytes()),
            Prim::U64 => buf.extend_from_slice(&src.cast::<u64>().read_unaligned().to_le_bytes()),
            Prim::F64 => buf.extend_from_slice(&src.cast::<f64>().read_unaligned().to_le_bytes()),
        }
    }
}

/// Appends every field of the struct at `src` with layout `l`.
///
/// # Safety
/// `src` points to a value whose `repr(C)` layout is `l` (only its fields are read, never its
/// padding).
unsafe fn put_struct(buf: &mut Vec<u8>, l: &Layout, src: *const u8) {
    for f in l.fields {
        // SAFETY: every field lies inside the value, at its offset (the layout's own test).
        unsafe {
            let at = src.add(f.offset);
            match f.ty {
                FieldType::Prim(p) => put(buf, p, at),
                FieldType::Array(p, n) => {
                    for i in 0..n {
                        put(buf, p, at.add(i * p.size()));
                    }
                }
                FieldType::Struct(inner) => put_struct(buf, inner, at),
            }
        }
    }
}

/// The CDR message of one recorded sample, into `buf` (cleared first; no allocation once it has
/// grown to a message's size).
pub fn encode_into<T: Wire>(buf: &mut Vec<u8>, stamp: &Stamp, sample: &T) {
    buf.clear();
    buf.extend_from_slice(&HEADER);
    // SAFETY: T's layout is T::LAYOUT (checked against the Rust type by the graph table's tests).
    unsafe { put_struct(buf, &T::LAYOUT, (sample as *const T).cast::<u8>()) };
    let publisher = Role::from_u32(stamp.role).map_or("unknown", Role::name);
    pad(buf, 8);
    buf.extend_from_slice(&stamp.sent_ns.to_le_bytes());
    buf.extend_from_slice(&stamp.pub_seq.to_le_bytes());
    // A CDR string: its length with the NUL, the bytes, the NUL.
    buf.extend_from_slice(&(publisher.len() as u32 + 1).to_le_bytes());
    buf.extend_from_slice(publisher.as_bytes());
    buf.push(0);
}

/// Reads CDR into a value: a cursor over a message's body.
struct Cursor<'a> {
    body: &'a [u8],
    at: usize,
}

impl Cursor<'_> {
    fn take(&mut self, n: usize, align: usize) -> Result<&[u8]> {
        let start = self.at.next_multiple_of(align);
        let end = start + n;
        if end > self.body.len() {
            bail!(
                "CDR message cut short: {} bytes, a field needs {end}",
                self.body.len() + HEADER.len()
            );
        }
        self.at = end;
        Ok(&self.body[start..end])
    }

    /// Reads primitive `p` into `dst`.
    ///
    /// # Safety
    /// `dst` points to writable memory for a value of `p`'s type.
    unsafe fn get(&mut self, p: Prim, dst: *mut u8) -> Result<()> {
        let b = self.take(p.size(), p.size())?;
        // SAFETY: the caller's promise; `b` has exactly the size of `p`.
        unsafe { core::ptr::copy_nonoverlapping(b.as_ptr(), dst, b.len()) };
        Ok(())
    }

    /// # Safety
    /// `dst` points to a value whose `repr(C)` layout is `l`.
    unsafe fn get_struct(&mut self, l: &Layout, dst: *mut u8) -> Result<()> {
        for f in l.fields {
            // SAFETY: every field lies inside the value, at its offset; every field type is
            // plain data for which any bytes are a valid value.
            unsafe {
                let at = dst.add(f.offset);
                match f.ty {
                    FieldType::Prim(p) => self.get(p, at)?,
                    FieldType::Array(p, n) => {
                        for i in 0..n {
                            self.get(p, at.add(i * p.size()))?;
                        }
                    }
                    FieldType::Struct(inner) => self.get_struct(inner, at)?,
                }
            }
        }
        Ok(())
    }

    fn u64(&mut self) -> Result<u64> {
        let b = self.take(8, 8)?;
        Ok(u64::from_le_bytes(b.try_into().expect("8 bytes")))
    }
}

/// What the envelope of a CDR message says besides the sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Envelope {
    /// The stamp's graph time.
    pub sent_ns: u64,
    /// The publisher's count of samples before this one.
    pub pub_seq: u64,
    /// The publisher's role name.
    pub publisher: String,
}

/// Decodes a CDR message of type T (a little-endian body; the only one the recorder writes).
pub fn decode<T: Wire + Default>(data: &[u8]) -> Result<(T, Envelope)> {
    let Some(body) = data.strip_prefix(&HEADER[..]) else {
        bail!("not a little-endian CDR message (its header is not 00 01 00 00)");
    };
    let mut c = Cursor { body, at: 0 };
    let mut value = T::default();
    // SAFETY: T's layout is T::LAYOUT and every field is plain data (integers, floats, bytes).
    unsafe { c.get_struct(&T::LAYOUT, (&mut value as *mut T).cast::<u8>())? };
    let sent_ns = c.u64()?;
    let pub_seq = c.u64()?;
    let len = u32::from_le_bytes(c.take(4, 4)?.try_into().expect("4 bytes")) as usize;
    let text = c.take(len, 1)?;
    let publisher = String::from_utf8_lossy(text.strip_suffix(&[0]).unwrap_or(text)).into_owned();
    Ok((
        value,
        Envelope {
            sent_ns,
            pub_seq,
            publisher,
        },
    ))
}

/// The ros2msg name of a layout: `althold::Measurement` → `althold/msg/Measurement`.
pub fn schema_name(l: &Layout) -> String {
    format!("althold/msg/{}", short_name(l))
}

fn short_name(l: &Layout) -> &str {
    l.type_name.rsplit("::").next().unwrap_or(l.type_name)
}

fn prim_name(p: Prim) -> &'static str {
    match p {
        Prim::U8 => "uint8",
        Prim::U32 => "uint32",
        Prim::I32 => "int32",
        Prim::U64 => "uint64",
        Prim::F64 => "float64",
    }
}

/// The `ros2msg` schema of a recorded message of layout `l` (the sample's fields, then the
/// envelope's), with the definitions of the structs it nests.
pub fn ros2msg_schema(l: &Layout) -> String {
    let mut text = String::new();
    let mut nested: Vec<&Layout> = Vec::new();
    fields(&mut text, l, &mut nested);
    text.push_str("uint64 sent_ns\nuint64 pub_seq\nstring publisher\n");
    let mut i = 0;
    while i < nested.len() {
        let n = nested[i];
        text.push_str(
            "================================================================================\n",
        );
        text.push_str(&format!("MSG: althold/{}\n", short_name(n)));
        fields(&mut text, n, &mut nested);
        i += 1;
    }
    text
}

fn fields<'a>(text: &mut String, l: &'a Layout, nested: &mut Vec<&'a Layout>) {
    for f in l.fields {
        let ty = match f.ty {
            FieldType::Prim(p) => prim_name(p).to_string(),
            FieldType::Array(p, n) => format!("{}[{n}]", prim_name(p)),
            FieldType::Struct(inner) => {
                if !nested.iter().any(|x| x.type_name == inner.type_name) {
                    nested.push(inner);
                }
                format!("althold/{}", short_name(inner))
            }
        };
        // ros2msg field names may not start with '_' (reserved fields do).
        let name = f.name.trim_start_matches('_');
        text.push_str(&format!("{ty} {name}\n"));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use althold_wire::graph::Role;
    use althold_wire::sample::*;

    fn stamp(role: Role) -> Stamp {
        Stamp {
            sent_ns: 123_456_789,
            pub_seq: 42,
            role: role as u32,
            ..Default::default()
        }
    }

    fn round_trip<T: Wire + Default + PartialEq + core::fmt::Debug>(sample: T) -> usize {
        let mut buf = Vec::new();
        encode_into(&mut buf, &stamp(Role::Controller), &sample);
        let (back, env) = decode::<T>(&buf).unwrap();
        assert_eq!(back, sample, "{}", T::LAYOUT.type_name);
        assert_eq!(env.sent_ns, 123_456_789);
        assert_eq!(env.pub_seq, 42);
        assert_eq!(env.publisher, "controller");
        // Cut anywhere, it is an error, never a panic.
        for n in 0..buf.len() - 1 {
            assert!(decode::<T>(&buf[..n]).is_err(), "{n}");
        }
        buf.len()
    }

    #[test]
    fn every_recorded_type_round_trips_bit_for_bit() {
        let m = Measurement {
            seq: 7,
            time_ns: 455_000_000,
            y_m: 1.0123,
            y_true_m: f64::NAN,
            vz_m_s: -0.25,
            applied_u: 0.125,
            applied_cmd_seq: 6,
            drone_id: 3,
            ..Default::default()
        };
        let mut buf = Vec::new();
        encode_into(&mut buf, &stamp(Role::Plant), &m);
        let (back, _) = decode::<Measurement>(&buf).unwrap();
        // NaN compares unequal: compare the bits.
        assert_eq!(back.y_true_m.to_bits(), m.y_true_m.to_bits());
        assert_eq!(back.y_m, m.y_m);
        assert_eq!(back.drone_id, 3);
        round_trip(Command {
            seq: 9,
            u: -0.5,
            ..Default::default()
        });
        round_trip(Reference::default());
        round_trip(ControlEvent {
            k: 100,
            kind: 9,
            ..Default::default()
        });
        round_trip(LinkEvent::default());
        round_trip(SupervisionEvent::default());
        round_trip(Status {
            pid: 4242,
            state: 2,
            ..Default::default()
        });
        round_trip(ProposalRequest::default());
        let n = round_trip(Proposal {
            seq: 1,
            u: 0.25,
            node: althold_wire::text::NodeName::cut("pd"),
            ..Default::default()
        });
        assert!(n > 40, "{n}");
        round_trip(Estimate::default());
        round_trip(PlantEvent::default());
        round_trip(StepDone::default());
    }

    #[test]
    fn a_measurement_is_smaller_than_its_json() {
        let m = Measurement {
            seq: 12345,
            time_ns: 802_425_000_000,
            y_m: 1.0123456789,
            y_true_m: 1.01,
            vz_m_s: -0.25,
            applied_u: 0.125,
            applied_cmd_seq: 12344,
            ..Default::default()
        };
        let st = stamp(Role::Plant);
        let mut cdr = Vec::new();
        encode_into(&mut cdr, &st, &m);
        let json = crate::flat_json::encode(&st, &m);
        assert!(cdr.len() < json.len(), "{} vs {}", cdr.len(), json.len());
    }

    #[test]
    fn schemas_name_every_field_and_nested_struct() {
        let s = ros2msg_schema(&Proposal::LAYOUT);
        assert!(s.starts_with("uint64 seq\nfloat64 u\n"), "{s}");
        assert!(s.contains("althold/NodeName node\n"), "{s}");
        assert!(s.contains("MSG: althold/NodeName\n"), "{s}");
        assert!(s.contains("string publisher\n"), "{s}");
        assert_eq!(schema_name(&Measurement::LAYOUT), "althold/msg/Measurement");
        for l in [&Measurement::LAYOUT, &Status::LAYOUT, &ControlEvent::LAYOUT] {
            let s = ros2msg_schema(l);
            assert!(!s.contains(" _"), "{s}");
        }
    }
}
