//! Records the git commit the binary was built from, for the recordings' metadata.
//!
//! Only read-only git commands (`rev-parse`): `git status` refreshes and rewrites `.git/index`,
//! which made cargo rebuild the recorder and everything above it on every second build. The
//! script reruns only when HEAD moves (a checkout or a commit), so no "-dirty" mark is kept: it
//! would go stale between commits.
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    Command::new("git")
        .args(args)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
}

fn main() {
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=ALTHOLD_GIT_COMMIT={commit}");
    // HEAD itself (a checkout), the branch it points to (a commit), and packed refs.
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        let dir = std::path::PathBuf::from(dir);
        let mut watch = vec![dir.join("HEAD"), dir.join("packed-refs")];
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watch.push(dir.join(branch));
        }
        // A path that does not exist would make cargo rerun the script on every build.
        for p in watch.iter().filter(|p| p.exists()) {
            println!("cargo:rerun-if-changed={}", p.display());
        }
    } else {
        println!("cargo:rerun-if-changed=build.rs");
    }
}
