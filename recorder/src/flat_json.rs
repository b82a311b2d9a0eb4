//! The recorder's JSON messages ([`encode_into`]: a sample's fields, then its stamp's) and the
//! writer under them for flat samples: the bytes `serde_json::to_writer` writes, for a struct of
//! numbers and booleans, written without serde_json's general machinery.
//!
//! Why: in a polling lockstep graph the recorder encodes every sample of the loop (five per tick)
//! on a machine whose cores the loop's pollers also need, so its CPU per message is the graph's
//! throughput. serde_json spends most of a message on its writer and key escaping; numbers are
//! written here by serde_json's own formatter (`CompactFormatter`: the same digits, so the same
//! bytes). Anything else (a string, a nested value, a map) is refused and the caller falls back to
//! serde_json; `encodes_what_serde_json_encodes` checks every recorded sample type against it.

use althold_wire::graph::Role;
use althold_wire::sample::Stamp;
use serde::Serialize;
use serde::ser::{self, Impossible};
use serde_json::ser::{CompactFormatter, Formatter};

/// The JSON message of one recorded sample (the tests' shorthand for [`encode_into`]).
#[cfg(test)]
pub fn encode<T: Serialize>(stamp: &Stamp, sample: &T) -> Vec<u8> {
    let mut buf = Vec::new();
    encode_into(&mut buf, stamp, sample);
    buf
}

/// The JSON message of one recorded sample, into `buf` (cleared first): a reused buffer keeps the recorder's sample path free of
/// allocation once the buffers have grown to a message's size. The sample's JSON object, its
/// closing brace replaced by the stamp's fields.
pub fn encode_into<T: Serialize>(buf: &mut Vec<u8>, stamp: &Stamp, sample: &T) {
    use serde_json::ser::{CompactFormatter, Formatter};
    buf.clear();
    let publisher = Role::from_u32(stamp.role).map_or("unknown", Role::name);
    if !write_flat_struct(buf, sample) {
        buf.clear();
        // Serializing plain numeric structs to a Vec cannot fail; every sample is a JSON object.
        let _ = serde_json::to_writer(&mut *buf, sample);
    }
    if buf.last() == Some(&b'}') {
        buf.pop();
        if buf.len() > 1 {
            buf.push(b',');
        }
    }
    // Role names are plain identifiers: no JSON escaping needed. The numbers by serde_json's
    // formatter, as in the sample.
    buf.extend_from_slice(b"\"sent_ns\":");
    let _ = CompactFormatter.write_u64(buf, stamp.sent_ns);
    buf.extend_from_slice(b",\"pub_seq\":");
    let _ = CompactFormatter.write_u64(buf, stamp.pub_seq);
    buf.extend_from_slice(b",\"publisher\":\"");
    buf.extend_from_slice(publisher.as_bytes());
    buf.extend_from_slice(b"\"}");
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

/// [`Envelope`]'s bytes: what [`encode`] must write (the tests' reference).
#[cfg(test)]
pub(crate) fn encode_the_serde_way<T: Serialize>(stamp: &Stamp, sample: &T) -> Vec<u8> {
    serde_json::to_vec(&Envelope {
        sample,
        sent_ns: stamp.sent_ns,
        pub_seq: stamp.pub_seq,
        publisher: Role::from_u32(stamp.role).map_or("unknown", Role::name),
    })
    .unwrap_or_default()
}

/// Writes `sample`, a struct of numbers and booleans, as serde_json would, appending to `out`.
/// Returns false (with `out` in an unspecified state past its old length) for any other shape.
pub fn write_flat_struct<T: Serialize + ?Sized>(out: &mut Vec<u8>, sample: &T) -> bool {
    sample.serialize(Flat { out }).is_ok()
}

/// Not a flat struct: the caller uses serde_json.
#[derive(Debug)]
pub struct NotFlat;

impl std::fmt::Display for NotFlat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("not a flat struct of numbers")
    }
}

impl std::error::Error for NotFlat {}

impl ser::Error for NotFlat {
    fn custom<M: std::fmt::Display>(_: M) -> Self {
        NotFlat
    }
}

type R = Result<(), NotFlat>;

/// The top level: only a struct.
struct Flat<'a> {
    out: &'a mut Vec<u8>,
}

/// A struct's fields.
struct Fields<'a> {
    out: &'a mut Vec<u8>,
    first: bool,
}

/// One field's value: only a number or a boolean.
struct Value<'a> {
    out: &'a mut Vec<u8>,
}

/// A key that serde_json writes as it is (no escaping): a field name without `"`, `\` or a
/// control character.
fn plain_key(key: &str) -> bool {
    key.bytes().all(|b| b >= 0x20 && b != b'"' && b != b'\\')
}

impl ser::SerializeStruct for Fields<'_> {
    type Ok = ();
    type Error = NotFlat;

    fn serialize_field<V: Serialize + ?Sized>(&mut self, key: &'static str, value: &V) -> R {
        if !plain_key(key) {
            return Err(NotFlat);
        }
        if !self.first {
            self.out.push(b',');
        }
        self.first = false;
        self.out.push(b'"');
        self.out.extend_from_slice(key.as_bytes());
        self.out.extend_from_slice(b"\":");
        value.serialize(Value { out: self.out })
    }

    fn end(self) -> R {
        self.out.push(b'}');
        Ok(())
    }
}

// Writing to a Vec cannot fail.
fn number(out: &mut Vec<u8>, write: impl FnOnce(&mut Vec<u8>) -> std::io::Result<()>) -> R {
    write(out).map_err(|_| NotFlat)
}

macro_rules! refuse {
    ($($name:ident($($t:ty),*)),* $(,)?) => {
        $(fn $name(self, $(_: $t),*) -> R { Err(NotFlat) })*
    };
}

macro_rules! refuse_compound {
    () => {
        type SerializeSeq = Impossible<(), NotFlat>;
        type SerializeTuple = Impossible<(), NotFlat>;
        type SerializeTupleStruct = Impossible<(), NotFlat>;
        type SerializeTupleVariant = Impossible<(), NotFlat>;
        type SerializeMap = Impossible<(), NotFlat>;
        type SerializeStructVariant = Impossible<(), NotFlat>;

        fn serialize_some<V: Serialize + ?Sized>(self, _: &V) -> R {
            Err(NotFlat)
        }
        fn serialize_newtype_struct<V: Serialize + ?Sized>(self, _: &'static str, _: &V) -> R {
            Err(NotFlat)
        }
        fn serialize_newtype_variant<V: Serialize + ?Sized>(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: &V,
        ) -> R {
            Err(NotFlat)
        }
        fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, NotFlat> {
            Err(NotFlat)
        }
        fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, NotFlat> {
            Err(NotFlat)
        }
        fn serialize_tuple_struct(
            self,
            _: &'static str,
            _: usize,
        ) -> Result<Self::SerializeTupleStruct, NotFlat> {
            Err(NotFlat)
        }
        fn serialize_tuple_variant(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: usize,
        ) -> Result<Self::SerializeTupleVariant, NotFlat> {
            Err(NotFlat)
        }
        fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, NotFlat> {
            Err(NotFlat)
        }
        fn serialize_struct_variant(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: usize,
        ) -> Result<Self::SerializeStructVariant, NotFlat> {
            Err(NotFlat)
        }
        refuse!(
            serialize_char(char),
            serialize_str(&str),
            serialize_bytes(&[u8]),
            serialize_none(),
            serialize_unit(),
            serialize_unit_struct(&'static str),
            serialize_unit_variant(&'static str, u32, &'static str),
        );
    };
}

impl<'a> ser::Serializer for Flat<'a> {
    type Ok = ();
    type Error = NotFlat;
    type SerializeStruct = Fields<'a>;
    refuse_compound!();
    refuse!(
        serialize_bool(bool),
        serialize_i8(i8),
        serialize_i16(i16),
        serialize_i32(i32),
        serialize_i64(i64),
        serialize_u8(u8),
        serialize_u16(u16),
        serialize_u32(u32),
        serialize_u64(u64),
        serialize_f32(f32),
        serialize_f64(f64),
    );

    fn serialize_struct(self, _: &'static str, len: usize) -> Result<Fields<'a>, NotFlat> {
        self.out.push(b'{');
        // serde_json writes `{}` at once for a struct of no fields, and nothing at its end.
        if len == 0 {
            return Err(NotFlat);
        }
        Ok(Fields {
            out: self.out,
            first: true,
        })
    }
}

impl ser::Serializer for Value<'_> {
    type Ok = ();
    type Error = NotFlat;
    type SerializeStruct = Impossible<(), NotFlat>;
    refuse_compound!();

    fn serialize_struct(self, _: &'static str, _: usize) -> Result<Self::SerializeStruct, NotFlat> {
        Err(NotFlat)
    }
    fn serialize_bool(self, v: bool) -> R {
        number(self.out, |o| CompactFormatter.write_bool(o, v))
    }
    fn serialize_i8(self, v: i8) -> R {
        number(self.out, |o| CompactFormatter.write_i8(o, v))
    }
    fn serialize_i16(self, v: i16) -> R {
        number(self.out, |o| CompactFormatter.write_i16(o, v))
    }
    fn serialize_i32(self, v: i32) -> R {
        number(self.out, |o| CompactFormatter.write_i32(o, v))
    }
    fn serialize_i64(self, v: i64) -> R {
        number(self.out, |o| CompactFormatter.write_i64(o, v))
    }
    fn serialize_u8(self, v: u8) -> R {
        number(self.out, |o| CompactFormatter.write_u8(o, v))
    }
    fn serialize_u16(self, v: u16) -> R {
        number(self.out, |o| CompactFormatter.write_u16(o, v))
    }
    fn serialize_u32(self, v: u32) -> R {
        number(self.out, |o| CompactFormatter.write_u32(o, v))
    }
    fn serialize_u64(self, v: u64) -> R {
        number(self.out, |o| CompactFormatter.write_u64(o, v))
    }
    // serde_json writes a NaN or an infinity as `null`.
    fn serialize_f32(self, v: f32) -> R {
        if v.is_finite() {
            number(self.out, |o| CompactFormatter.write_f32(o, v))
        } else {
            number(self.out, |o| CompactFormatter.write_null(o))
        }
    }
    fn serialize_f64(self, v: f64) -> R {
        if v.is_finite() {
            number(self.out, |o| CompactFormatter.write_f64(o, v))
        } else {
            number(self.out, |o| CompactFormatter.write_null(o))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use althold_wire::graph::Role;
    use althold_wire::sample::{
        Command, ControlEvent, LinkEvent, Measurement, Proposal, ProposalRequest, Reference, Stamp,
        Status, StepDone, SupervisionEvent,
    };

    /// A sample of plain numbers with every field random: NaN, infinities, subnormals and the
    /// extremes of the integers come up among random bit patterns, and are added by hand.
    fn random<T: Copy + Default>(rng: &mut u64, edge: Option<u64>) -> T {
        let mut sample = T::default();
        let words = std::mem::size_of::<T>() / 8;
        let mut bits = Vec::with_capacity(words);
        for _ in 0..words {
            *rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            bits.push(edge.unwrap_or(*rng ^ (*rng >> 29)));
        }
        assert_eq!(std::mem::size_of::<T>() % 8, 0);
        // SAFETY: only called for `#[repr(C)]` samples made of u64, i32, u32 and f64 fields, of
        // which every bit pattern is a value, and whose size is a multiple of 8 (checked above).
        unsafe {
            std::ptr::copy_nonoverlapping(
                bits.as_ptr().cast::<u8>(),
                (&raw mut sample).cast::<u8>(),
                words * 8,
            )
        };
        sample
    }

    fn check<T: Copy + Default + Serialize>(flat: bool) {
        let name = std::any::type_name::<T>();
        let mut rng = 0x5eed_u64;
        let edges = [
            0,
            u64::MAX,
            f64::NAN.to_bits(),
            f64::INFINITY.to_bits(),
            1,
            1 << 63,
        ];
        let mut buf = Vec::new();
        for i in 0..3000 {
            let edge = edges.get(i).copied();
            let sample: T = random(&mut rng, edge);
            let mut out = Vec::new();
            assert_eq!(write_flat_struct(&mut out, &sample), flat, "{name}: flat?");
            if flat {
                let expected = serde_json::to_vec(&sample).unwrap();
                assert_eq!(
                    String::from_utf8_lossy(&out),
                    String::from_utf8_lossy(&expected),
                    "{name}"
                );
            }
            let stamp = Stamp {
                sent_ns: random(&mut rng, edge),
                pub_seq: rng >> (i % 64),
                role: (i % 12) as u32,
                _reserved: 0,
            };
            encode_into(&mut buf, &stamp, &sample);
            assert_eq!(
                String::from_utf8_lossy(&buf),
                String::from_utf8_lossy(&encode_the_serde_way(&stamp, &sample)),
                "{name}"
            );
        }
    }

    /// Every recorded sample type: the loop's (which must take the fast path) and the rare ones,
    /// flat or not (a name or a spec string goes through serde_json).
    #[test]
    fn encodes_what_serde_json_encodes() {
        check::<Measurement>(true);
        check::<Command>(true);
        check::<StepDone>(true);
        check::<Reference>(true);
        check::<ControlEvent>(true);
        check::<SupervisionEvent>(true);
        check::<Status>(true);
        check::<ProposalRequest>(true);
    }

    #[test]
    fn a_sample_with_text_falls_back_to_serde_json() {
        let stamp = Stamp {
            sent_ns: 65_000_000,
            pub_seq: 7,
            role: Role::Link as u32,
            _reserved: 0,
        };
        for (flat, expected) in [
            (
                write_flat_struct(&mut Vec::new(), &LinkEvent::default()),
                encode_the_serde_way(&stamp, &LinkEvent::default()),
            ),
            (
                write_flat_struct(&mut Vec::new(), &Proposal::default()),
                encode_the_serde_way(&stamp, &Proposal::default()),
            ),
        ] {
            assert!(!flat);
            assert!(expected.starts_with(b"{"));
        }
        let mut buf = Vec::new();
        encode_into(&mut buf, &stamp, &LinkEvent::default());
        assert_eq!(buf, encode_the_serde_way(&stamp, &LinkEvent::default()));
        encode_into(&mut buf, &stamp, &Proposal::default());
        assert_eq!(buf, encode_the_serde_way(&stamp, &Proposal::default()));
        // Not a struct at all.
        assert!(!write_flat_struct(&mut Vec::new(), &3u64));
        assert!(!write_flat_struct(&mut Vec::new(), &"text"));
    }
}
