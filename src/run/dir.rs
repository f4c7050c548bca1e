//! The run directory: its name (`<task>__<algo>__s<seed>__<YYYYmmdd-HHMMSS>`, UTC), finding the
//! newest one of a task/algo/seed for `--resume auto`, and `meta.json` (relce-gpu version and git
//! commit, backend/adapter/driver and MuJoCo version as the caller reports them, seeds, host, Slurm
//! variables, and one entry per resume). Writes `config.toml` and `meta.json` atomically. [`lock`]
//! takes the directory's `.lock` (an exclusive `flock`, released by the kernel when the process
//! ends, however it ends), so that two processes never write one run.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The resolved config, as the run used it.
pub const CONFIG_FILE: &str = "config.toml";
/// Versions, machine, seeds.
pub const META_FILE: &str = "meta.json";
/// Checkpoints.
pub const CKPT_DIR: &str = "ckpt";
/// The state at the best evaluation, for a job that evaluates between its checkpoints (ReLCE).
pub const BEST_DIR: &str = "best";

/// Locked by the process that uses the directory; holds its pid and host.
pub const LOCK_FILE: &str = ".lock";

/// The git commit relce-gpu was built from (`unknown` outside a git checkout).
pub const GIT_COMMIT: &str = env!("RELCE_GPU_GIT_COMMIT");

/// The Slurm variables recorded in `meta.json` when set.
pub const SLURM_VARS: [&str; 6] = [
    "SLURM_JOB_ID",
    "SLURM_ARRAY_JOB_ID",
    "SLURM_ARRAY_TASK_ID",
    "SLURM_RESTART_COUNT",
    "SLURM_JOB_NAME",
    "SLURM_NODELIST",
];

/// What the caller knows about the machine and the job, for `meta.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct SystemInfo {
    /// Compute backend, e.g. `wgpu/vulkan` or `cpu`.
    pub backend: String,
    /// Adapter name, e.g. `llvmpipe (LLVM 15.0.6, 256 bits)`.
    pub adapter: String,
    /// Driver name and version.
    pub driver: String,
    /// MuJoCo version, when the job uses MuJoCo.
    pub mujoco_version: Option<String>,
    /// Named seeds derived from the master seed (stream name → seed), if the job has any.
    pub seeds: BTreeMap<String, u64>,
}

/// The contents of `meta.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Meta {
    /// relce-gpu's version.
    pub relce_gpu_version: String,
    /// The git commit it was built from.
    pub git_commit: String,
    /// `run.task`.
    pub task: String,
    /// `run.algo`.
    pub algo: String,
    /// `run.seed`, the master seed.
    pub seed: u64,
    /// Caller-reported backend, adapter, MuJoCo version and derived seeds.
    pub system: SystemInfo,
    /// This session's start and machine.
    pub started: Session,
    /// One entry per resume, oldest first.
    #[serde(default)]
    pub resumes: Vec<Session>,
}

/// One process's start: when, where, from which step.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Session {
    /// UTC time, `YYYY-mm-ddTHH:MM:SSZ`.
    pub time: String,
    /// Host name.
    pub host: String,
    /// Process id.
    pub pid: u32,
    /// The step it started from (0 for a fresh run).
    pub step: u64,
    /// The command line.
    pub argv: Vec<String>,
    /// Slurm variables that were set.
    pub slurm: BTreeMap<String, String>,
}

impl Session {
    /// This process, starting at `step`.
    pub fn now(step: u64) -> Self {
        let slurm = SLURM_VARS.iter().filter_map(|k| std::env::var(k).ok().map(|v| (k.to_string(), v))).collect();
        Self {
            time: utc_iso(unix_now()),
            host: host_name(),
            pid: std::process::id(),
            step,
            argv: std::env::args().collect(),
            slurm,
        }
    }
}

/// Seconds since the Unix epoch.
pub fn unix_now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

/// The machine's host name (`unknown` if it cannot be read).
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".to_string())
}

/// (year, month, day, hour, minute, second) in UTC of a Unix time.
fn civil(unix: u64) -> (i64, u32, u32, u32, u32, u32) {
    let days = (unix / 86_400) as i64;
    let secs = unix % 86_400;
    // Howard Hinnant's days-to-civil algorithm.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d, (secs / 3600) as u32, (secs / 60 % 60) as u32, (secs % 60) as u32)
}

/// `YYYYmmdd-HHMMSS` (UTC), as in run directory names.
pub fn utc_stamp(unix: u64) -> String {
    let (y, mo, d, h, mi, s) = civil(unix);
    format!("{y:04}{mo:02}{d:02}-{h:02}{mi:02}{s:02}")
}

/// `YYYY-mm-ddTHH:MM:SSZ`.
pub fn utc_iso(unix: u64) -> String {
    let (y, mo, d, h, mi, s) = civil(unix);
    format!("{y:04}-{mo:02}-{d:02}T{h:02}:{mi:02}:{s:02}Z")
}

/// The prefix shared by every run directory of one task, algorithm and seed (`seeds`: `s<seed>`), or
/// of one group of seeds (`g<seeds>`, see `run::group`).
pub fn name_prefix(task: &str, algo: &str, seeds: &str) -> String {
    format!("{task}__{algo}__{seeds}__")
}

/// A new, not yet existing directory under `root` whose name starts with `prefix` ([`name_prefix`]).
pub fn new_auto_dir(root: &Path, prefix: &str) -> PathBuf {
    let base = format!("{prefix}{}", utc_stamp(unix_now()));
    let mut dir = root.join(&base);
    let mut n = 2;
    while dir.exists() {
        dir = root.join(format!("{base}-{n}"));
        n += 1;
    }
    dir
}

/// The newest existing directory under `root` whose name starts with `prefix` (by name, i.e. start time).
pub fn newest_auto_dir(root: &Path, prefix: &str) -> Result<Option<PathBuf>> {
    if !root.exists() {
        return Ok(None);
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| Error::io("listing", root, e))?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix) && e.path().is_dir())
        .map(|e| e.path())
        .collect();
    found.sort();
    Ok(found.pop())
}

use crate::files::write_atomic;

/// Takes the exclusive lock of `dir` (created, with its `.lock`, if missing) and writes this
/// process's pid and host into the lock file; the lock lasts as long as the returned file is open.
/// Refuses, naming the holder, a directory another process holds. Take it before anything else in
/// the directory is read or written.
pub fn lock(dir: &Path) -> Result<File> {
    use std::io::Write;
    std::fs::create_dir_all(dir).map_err(|e| Error::io("creating directory", dir, e))?;
    let path = dir.join(LOCK_FILE);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| Error::io("opening", &path, e))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).unwrap_or_default().trim().to_string();
            let holder = if holder.is_empty() { "a process that has not yet written its pid".into() } else { holder };
            return Err(Error::RunDir {
                path: dir.to_path_buf(),
                detail: format!(
                    "is in use by {holder} (another relce-gpu process); wait for it to finish or pick another --run-dir"
                ),
            });
        }
        Err(TryLockError::Error(e)) => return Err(Error::io("locking", &path, e)),
    }
    let holder = format!("pid {} on host {}\n", std::process::id(), host_name());
    file.set_len(0).and_then(|()| file.write_all(holder.as_bytes())).map_err(|e| Error::io("writing", &path, e))?;
    Ok(file)
}

/// Reads `meta.json` of a run directory.
pub fn read_meta(dir: &Path) -> Result<Meta> {
    let path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io("reading", &path, e))?;
    serde_json::from_str(&text)
        .map_err(|e| Error::RunDir { path: dir.to_path_buf(), detail: format!("meta.json is not readable: {e}") })
}

/// Writes `meta.json` of a run directory.
pub fn write_meta(dir: &Path, meta: &Meta) -> Result<()> {
    let text = serde_json::to_string_pretty(meta).map_err(|e| Error::Input(format!("meta.json: {e}")))? + "\n";
    write_atomic(&dir.join(META_FILE), &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamp_matches_known_dates() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        // 2024-02-29T12:34:56Z, a leap day.
        assert_eq!(utc_iso(1_709_210_096), "2024-02-29T12:34:56Z");
    }
}
