//! Records the commit the `aap` binary is built from (`AAP_BUILD_REVISION`,
//! empty outside a git checkout), so every run's provenance names the code
//! that made it even when the binary runs beside a newer checkout.

use std::path::Path;
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    // Rerun when HEAD moves (HEAD itself, the branch it names, packed
    // refs), not on every source change; only existing files are named,
    // since a missing one would rerun this script on every build.
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        let mut watch = vec![format!("{dir}/HEAD"), format!("{dir}/packed-refs")];
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watch.push(format!("{dir}/{branch}"));
        }
        for w in watch.iter().filter(|w| Path::new(w).exists()) {
            println!("cargo:rerun-if-changed={w}");
        }
    } else {
        println!("cargo:rerun-if-changed=build.rs");
    }
    let rev = git(&["rev-parse", "HEAD"]).unwrap_or_default();
    println!("cargo:rustc-env=AAP_BUILD_REVISION={rev}");
}
