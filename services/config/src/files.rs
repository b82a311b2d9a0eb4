//! The files althold reads and the small ones it rewrites: every read has a bound suited to
//! what the file is, and refuses what is not a regular file, so `--config /dev/zero` is an error
//! naming the file and the bound instead of a read until the machine runs out of memory.
//!
//! **Never**: `std::fs::read*` on a path a user or another process names, outside this module.

use anyhow::{Context, Result, bail};
use std::io::Read;
use std::path::Path;

/// What a file is and how large it may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bound {
    /// The file's kind in words, for errors ("config file").
    pub what: &'static str,
    /// Bytes at most.
    pub max: u64,
}

/// A graph config: the default one with every comment is 12 KiB.
pub const CONFIG: Bound = Bound {
    what: "config file",
    max: 1 << 20,
};
/// A reference profile (`file:PATH`): a line per point; a ramp one per sample, so hours of it.
pub const PROFILE: Bound = Bound {
    what: "reference profile",
    max: 16 << 20,
};
/// A tunnel secret: `user:password` lines.
pub const SECRET: Bound = Bound {
    what: "secret file",
    max: 64 << 10,
};
/// A process's state file (the plant's snapshot slots, the operator's settings).
pub const STATE: Bound = Bound {
    what: "state file",
    max: 64 << 10,
};
/// An MCAP recording, read whole into memory by `report`, `plot`, `export` and `replay` (a
/// 100-drone hour in JSON is about 5 GB).
pub const RECORDING: Bound = Bound {
    what: "recording",
    max: 16 << 30,
};
/// A small JSON or CSV output of althold's own that it reads back (loop statistics, a sweep's
/// rows).
pub const OUTPUT: Bound = Bound {
    what: "output file",
    max: 256 << 20,
};

fn kind_of(t: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_dir() {
        "a directory"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Checks that `path` is a regular file of at most `bound.max` bytes; its length.
pub fn check(path: &Path, bound: Bound) -> Result<u64> {
    let meta = std::fs::metadata(path)
        .with_context(|| format!("cannot read {} {}", bound.what, path.display()))?;
    if !meta.is_file() {
        bail!(
            "{} {} is {}: althold reads a {} from a regular file",
            bound.what,
            path.display(),
            kind_of(meta.file_type()),
            bound.what
        );
    }
    if meta.len() > bound.max {
        bail!(
            "{} {} has {} bytes, more than the {} a {} may have",
            bound.what,
            path.display(),
            meta.len(),
            human(bound.max),
            bound.what
        );
    }
    Ok(meta.len())
}

/// The bytes of `path`, a regular file of at most `bound.max` bytes (checked before and while
/// reading: a file that grows meanwhile is cut off at the bound and refused).
pub fn read(path: &Path, bound: Bound) -> Result<Vec<u8>> {
    let len = check(path, bound)?;
    let file = std::fs::File::open(path)
        .with_context(|| format!("cannot open {} {}", bound.what, path.display()))?;
    let mut buf = Vec::with_capacity(len as usize);
    file.take(bound.max + 1)
        .read_to_end(&mut buf)
        .with_context(|| format!("cannot read {} {}", bound.what, path.display()))?;
    if buf.len() as u64 > bound.max {
        bail!(
            "{} {} grew past the {} a {} may have while it was read",
            bound.what,
            path.display(),
            human(bound.max),
            bound.what
        );
    }
    Ok(buf)
}

/// [`read`] as UTF-8 text.
pub fn read_to_string(path: &Path, bound: Bound) -> Result<String> {
    let bytes = read(path, bound)?;
    String::from_utf8(bytes)
        .with_context(|| format!("{} {} is not UTF-8 text", bound.what, path.display()))
}

/// [`read`], or None if `path` does not exist.
pub fn read_if_exists(path: &Path, bound: Bound) -> Result<Option<Vec<u8>>> {
    match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        _ => read(path, bound).map(Some),
    }
}

/// A process's JSON state file (`what`: whose, for the error), read within [`STATE`]: None if
/// there is none.
pub fn read_state<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<Option<T>> {
    let Some(bytes) = read_if_exists(path, STATE)? else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .with_context(|| format!("bad {what} state in {}", path.display()))
}

/// Replaces the JSON state file at `path` with `value` ([`write_atomic`]).
pub fn write_state<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    write_atomic(path, &serde_json::to_vec(value)?)
}

/// Replaces `path` with `bytes` at once: written beside it, then renamed over it, so a reader
/// (or a successor after a SIGKILL in the middle) sees the old file or the new one, never a
/// part. No fsync: it must outlive the process, not the machine.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".new");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))
}

/// `n` bytes in words (KiB/MiB).
fn human(n: u64) -> String {
    if n >= 1 << 20 && n.is_multiple_of(1 << 20) {
        format!("{} MiB", n >> 20)
    } else if n >= 1 << 10 && n.is_multiple_of(1 << 10) {
        format!("{} KiB", n >> 10)
    } else {
        format!("{n} bytes")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_regular_and_oversized_files_are_refused_with_the_bound() {
        let e = read(Path::new("/dev/zero"), CONFIG)
            .unwrap_err()
            .to_string();
        assert!(e.contains("/dev/zero is a character device"), "{e}");
        let e = read(Path::new("/"), PROFILE).unwrap_err().to_string();
        assert!(e.contains("is a directory"), "{e}");
        let dir = std::env::temp_dir().join(format!("althold-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let big = dir.join("big.toml");
        std::fs::write(&big, vec![b'#'; (CONFIG.max + 1) as usize]).unwrap();
        let e = read(&big, CONFIG).unwrap_err().to_string();
        assert!(
            e.contains("more than the 1 MiB a config file may have"),
            "{e}"
        );
        let ok = dir.join("ok.toml");
        write_atomic(&ok, b"[graph]\n").unwrap();
        assert_eq!(read_to_string(&ok, CONFIG).unwrap(), "[graph]\n");
        assert!(read_if_exists(&dir.join("none"), STATE).unwrap().is_none());
        std::fs::write(&ok, [0xff, 0xfe]).unwrap();
        assert!(
            read_to_string(&ok, CONFIG)
                .unwrap_err()
                .to_string()
                .contains("UTF-8")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
