//! `althold secret FILE`: the user/password credential both parts of a split graph present and
//! accept (Zenoh's user/password authentication, `tunnel.secret_file`).

use crate::cli::SecretArgs;
use anyhow::{Context, Result, bail};
use std::io::{Read, Write};
use std::os::unix::fs::OpenOptionsExt;

pub fn run(a: SecretArgs) -> Result<i32> {
    if a.user.is_empty() || a.user.contains([':', '\n']) || a.user.contains(char::is_whitespace) {
        bail!("--user {:?}: a user name without ':' or spaces", a.user);
    }
    // 128 bits from the kernel's generator.
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .context("cannot read /dev/urandom")?;
    let password: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    let mut options = std::fs::OpenOptions::new();
    options.write(true).mode(0o600);
    if a.force {
        options.create(true).truncate(true);
    } else {
        options.create_new(true);
    }
    let mut file = options.open(&a.file).with_context(|| {
        if a.file.exists() {
            format!("{} exists (--force replaces it)", a.file.display())
        } else {
            format!("cannot create {}", a.file.display())
        }
    })?;
    writeln!(file, "{}:{password}", a.user)
        .with_context(|| format!("cannot write {}", a.file.display()))?;
    println!(
        "wrote {} (user {:?}): copy it to the other host, then start each part with --secret {}",
        a.file.display(),
        a.user,
        a.file.display()
    );
    Ok(0)
}
