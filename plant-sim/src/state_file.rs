//! The simulated drone's [`Snapshot`] on disk, rewritten at every real-time tick, so that a
//! plant the supervisor restarts after a crash continues the flight (a real drone does not land
//! because its software restarted, and the simulated one should not jump back to y0).
//!
//! Why a file: it outlives the process (SIGKILL included) with no other process holding it, and
//! a write is one `pwrite` into the page cache (no fsync: it must survive the process, not the
//! machine). Two slots, written alternately, each with its generation, length and checksum: a
//! write cut by the kill leaves the other slot whole, and the reader takes the newest whole one.

use crate::Snapshot;
use anyhow::{Context, Result, bail};
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"ALTHST01";
/// Bytes per slot: header (magic, generation, length, checksum) and the JSON snapshot.
const SLOT: usize = 4096;
const HEADER: usize = 32;

/// The state file a plant writes.
pub struct StateFile {
    file: File,
    path: PathBuf,
    generation: u64,
    buf: Vec<u8>,
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

impl StateFile {
    /// Opens `path` for writing; `after` is the generation of the snapshot it continues (0 for a
    /// new flight: what the file held is overwritten).
    pub fn open(path: &Path, after: u64) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(after == 0)
            .open(path)
            .with_context(|| format!("cannot open the plant state file {}", path.display()))?;
        Ok(StateFile {
            file,
            path: path.to_path_buf(),
            generation: after,
            buf: Vec::with_capacity(SLOT),
        })
    }

    /// Writes `s` into the older slot. No allocation once the buffer has grown.
    pub fn write(&mut self, s: &Snapshot) -> Result<()> {
        self.generation += 1;
        self.buf.clear();
        self.buf.extend_from_slice(&[0; HEADER]);
        serde_json::to_writer(&mut self.buf, s)?;
        let len = self.buf.len() - HEADER;
        if self.buf.len() > SLOT {
            bail!("the plant state takes {len} bytes, more than a slot holds");
        }
        let sum = fnv1a(&self.buf[HEADER..]);
        self.buf[..8].copy_from_slice(MAGIC);
        self.buf[8..16].copy_from_slice(&self.generation.to_le_bytes());
        self.buf[16..24].copy_from_slice(&(len as u64).to_le_bytes());
        self.buf[24..32].copy_from_slice(&sum.to_le_bytes());
        let at = (self.generation % 2) * SLOT as u64;
        self.file
            .write_all_at(&self.buf, at)
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    /// The newest whole snapshot in `path` and its generation; None if the file does not exist
    /// or holds none (a plant killed before its first tick).
    pub fn read(path: &Path) -> Result<Option<(Snapshot, u64)>> {
        let Some(bytes) =
            althold_config::files::read_if_exists(path, althold_config::files::STATE)?
        else {
            return Ok(None);
        };
        let mut best: Option<(Snapshot, u64)> = None;
        for slot in bytes.chunks(SLOT) {
            if slot.len() < HEADER || &slot[..8] != MAGIC {
                continue;
            }
            let word = |i: usize| u64::from_le_bytes(slot[i..i + 8].try_into().unwrap_or([0; 8]));
            let (generation, len, sum) = (word(8), word(16) as usize, word(24));
            let Some(json) = slot.get(HEADER..HEADER.saturating_add(len)) else {
                continue;
            };
            if fnv1a(json) != sum || best.as_ref().is_some_and(|b| b.1 >= generation) {
                continue;
            }
            if let Ok(s) = serde_json::from_slice::<Snapshot>(json) {
                best = Some((s, generation));
            }
        }
        Ok(best)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snap(k: u64) -> Snapshot {
        Snapshot {
            x: vec![1.0 + k as f64 * 1e-3, -0.25, 1e-17],
            u_held: 0.123_456_789_012_345_67,
            next_k: k,
            noise_pos: [1, u64::MAX - k],
            deferred: Some((k, 0.5)),
            ..Snapshot::default()
        }
    }

    #[test]
    fn the_newest_whole_snapshot_is_read_back_exactly() {
        let dir = std::env::temp_dir().join(format!("althold-state-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("plant-0.state");
        assert!(StateFile::read(&path).unwrap().is_none());
        let mut f = StateFile::open(&path, 0).unwrap();
        for k in 1..=5 {
            f.write(&snap(k)).unwrap();
        }
        let (s, generation) = StateFile::read(&path).unwrap().unwrap();
        assert_eq!((s, generation), (snap(5), 5));
        // A write cut short (the process killed in it) leaves the other slot: generation 4.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[SLOT + HEADER + 3] ^= 0xff; // generation 5 is in slot 1
        std::fs::write(&path, &bytes).unwrap();
        let (s, generation) = StateFile::read(&path).unwrap().unwrap();
        assert_eq!((s, generation), (snap(4), 4));
        // Continuing after generation 4 overwrites the damaged slot first.
        let mut f = StateFile::open(&path, 4).unwrap();
        f.write(&snap(6)).unwrap();
        assert_eq!(StateFile::read(&path).unwrap().unwrap(), (snap(6), 5));
        std::fs::write(&path, b"garbage").unwrap();
        assert!(StateFile::read(&path).unwrap().is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
