//! Fixed-size UTF-8 texts inside samples and requests: a node's name, an impairment spec.

use iceoryx2::prelude::*;

/// Declares a fixed-size UTF-8 text type for samples: its length and zero-padded bytes, `cut`
/// (at a character boundary) and `as_str`.
macro_rules! fixed_text {
    ($(#[$m:meta])* $t:ident, $type_name:literal, $len:expr) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
        #[type_name($type_name)]
        pub struct $t {
            /// Bytes of text.
            pub len: u32,
            /// UTF-8 text, zero-padded.
            pub bytes: [u8; $len],
        }

        impl Default for $t {
            fn default() -> Self {
                Self {
                    len: 0,
                    bytes: [0; $len],
                }
            }
        }

        impl $t {
            /// `text`, cut at a character boundary if it does not fit.
            pub fn cut(text: &str) -> Self {
                let mut t = Self::default();
                t.len = write_cut(&mut t.bytes, text);
                t
            }

            /// The text.
            pub fn as_str(&self) -> &str {
                read_text(&self.bytes, self.len)
            }
        }
    };
}

pub(crate) use fixed_text;

/// Largest spec text a link request or response carries.
pub const SPEC_LEN: usize = crate::spec::MAX_TEXT_LEN;

fixed_text!(
    /// Fixed-size UTF-8 text inside a sample (an impairment spec).
    SpecText,
    "althold::SpecText",
    SPEC_LEN
);

impl SpecText {
    /// None if `text` does not fit.
    pub fn new(text: &str) -> Option<Self> {
        (text.len() <= SPEC_LEN).then(|| Self::cut(text))
    }
}

/// Longest external node name.
pub const NODE_NAME_LEN: usize = 28;

fixed_text!(
    /// An external node's name inside a sample.
    NodeName,
    "althold::NodeName",
    NODE_NAME_LEN
);

impl serde::Serialize for NodeName {
    fn serialize<S: serde::Serializer>(&self, s: S) -> core::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> serde::Deserialize<'de> for NodeName {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> core::result::Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        if text.len() > NODE_NAME_LEN {
            return Err(serde::de::Error::custom("node name too long"));
        }
        Ok(Self::cut(&text))
    }
}

/// Copies as much of `text` as fits into `buf` (cut at a character boundary, the rest zeroed);
/// returns the length written.
pub(crate) fn write_cut(buf: &mut [u8], text: &str) -> u32 {
    let mut end = text.len().min(buf.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    buf.fill(0);
    buf[..end].copy_from_slice(&text.as_bytes()[..end]);
    end as u32
}

/// The text of `len` bytes at the start of `buf`.
pub(crate) fn read_text(buf: &[u8], len: u32) -> &str {
    let len = (len as usize).min(buf.len());
    core::str::from_utf8(&buf[..len]).unwrap_or("<invalid text>")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_text_round_trips_and_refuses_what_does_not_fit() {
        assert_eq!(
            SpecText::new("delay 325ms").unwrap().as_str(),
            "delay 325ms"
        );
        assert!(SpecText::new(&"x".repeat(SPEC_LEN + 1)).is_none());
    }
}
