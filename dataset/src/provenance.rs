//! Where and how a run was made, kept in every run's JSON (`train.json`,
//! `pretrain.json`, the `summary.json` of `aap bc` and `aap
//! pretrain-encoder`, an evaluation's `provenance.json`): the source
//! revision, host, GPU adapter, device, thread counts and the exact
//! command line, so a number in a table can be traced to what made it.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Threads {
    /// Cores the OS offers this process.
    pub cores: usize,
    /// Workers of the rayon pool (physics, frame decoding).
    pub rayon: usize,
    /// The environment's settings, as given (candle's CPU matmul pool
    /// follows `CANDLE_NUM_THREADS`).
    pub candle_num_threads: Option<String>,
    pub rayon_num_threads: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// `git rev-parse HEAD` in the working directory, if it is a checkout.
    pub git_revision: Option<String>,
    /// The commit the running binary was built from (`set_build_revision`;
    /// the `aap` binary sets it at start). It differs from `git_revision`
    /// when a binary built earlier runs beside a newer checkout. A binary
    /// built from uncommitted changes names the commit they were made on.
    #[serde(default)]
    pub build_revision: Option<String>,
    pub host: Option<String>,
    /// The process's arguments, the program first.
    pub command: Vec<String>,
    /// The renderer's GPU adapter (None: the run rendered nothing).
    pub adapter: Option<String>,
    /// Where the tensors ran.
    pub device: String,
    pub threads: Threads,
}

impl Provenance {
    /// This process, now; `adapter` as the caller's renderer reports it.
    pub fn here(adapter: Option<String>) -> Provenance {
        Provenance {
            git_revision: git_revision(),
            build_revision: BUILD_REVISION.get().cloned(),
            host: host(),
            command: std::env::args().collect(),
            adapter,
            device: "cpu".into(),
            threads: Threads {
                cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
                rayon: rayon::current_num_threads(),
                candle_num_threads: std::env::var("CANDLE_NUM_THREADS").ok(),
                rayon_num_threads: std::env::var("RAYON_NUM_THREADS").ok(),
            },
        }
    }

    /// Like `here`, naming the adapter a renderer opened now would use.
    pub fn with_gpu() -> Provenance {
        let adapter = render::gpu::Gpu::new().ok().map(|g| g.describe());
        Provenance::here(adapter)
    }
}

static BUILD_REVISION: std::sync::OnceLock<String> = std::sync::OnceLock::new();

/// Names the commit this process's binary was built from, for every
/// `Provenance::here` after it (the first call wins; an empty one, from a
/// build outside a checkout, is ignored).
pub fn set_build_revision(revision: &str) {
    if !revision.is_empty() {
        let _ = BUILD_REVISION.set(revision.to_string());
    }
}

/// The source revision, when run from a git checkout.
pub fn git_revision() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn host() -> Option<String> {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .or_else(|| std::env::var("COMPUTERNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_this_process() {
        let p = Provenance::here(Some("test adapter".into()));
        assert!(!p.command.is_empty());
        assert!(p.threads.cores >= 1 && p.threads.rayon >= 1);
        assert_eq!(p.adapter.as_deref(), Some("test adapter"));
        assert_eq!(p.device, "cpu");
        // A checkout's revision is a full hash.
        if let Some(r) = &p.git_revision {
            assert_eq!(r.len(), 40, "{r}");
        }
    }
}
