//! Tests of the run machinery (issue 4). Most drive the real binary's hidden `toy` job in a child
//! process, so signals, SIGKILL and exit codes are the ones users see.

mod chaos;
mod checkpoint;
mod config;
mod failed_resume;
mod failed_start;
mod fuzz;
mod lock;
mod logs;
mod resume;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The relce-gpu binary under test.
pub fn bin() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_relce-gpu"));
    cmd.env(relce_gpu::run::FIXED_CLOCK_ENV, "1");
    cmd
}

/// A fresh, empty directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("runs-tests").join(format!(
        "{name}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("should create a scratch directory");
    dir
}

/// Writes a toy config into `dir` and returns its path.
pub fn toy_config(dir: &Path, extra_toy: &str) -> PathBuf {
    let path = dir.join("toy.toml");
    let text = format!(
        "[run]\ntask = \"toy\"\nalgo = \"toy\"\nseed = 7\nlog_interval = 5\ncheckpoint_interval = 20\nkeep_last = 2\n\n[toy]\nsteps = 120\ndim = 16\neval_interval = 30\n{extra_toy}\n"
    );
    std::fs::write(&path, text).expect("should write the config");
    path
}

/// The command of the toy job with `config` in `run_dir`, then `extra` flags.
pub fn toy_command(config: &Path, run_dir: &Path, extra: &[&str]) -> Command {
    let mut cmd = bin();
    cmd.arg("toy").arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra);
    cmd
}

/// Runs the toy job to the end and returns its output.
pub fn run_toy(config: &Path, run_dir: &Path, extra: &[&str]) -> Output {
    toy_command(config, run_dir, extra).output().expect("should start relce-gpu")
}

/// The output's stderr as text.
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Asserts the process exited with `code`, printing its stderr otherwise.
pub fn assert_exit(out: &Output, code: i32) {
    assert_eq!(out.status.code(), Some(code), "exit status {:?}, stderr:\n{}", out.status, stderr(out));
}

/// The one TensorBoard event file of a run directory.
pub fn event_file(dir: &Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .expect("should list the run dir")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("events.out.tfevents.")))
        .collect();
    assert_eq!(files.len(), 1, "expected one event file in {}, found {files:?}", dir.display());
    files[0].clone()
}

/// Asserts two files have the same bytes.
pub fn assert_same_bytes(a: &Path, b: &Path) {
    let (x, y) = (std::fs::read(a).expect("should read"), std::fs::read(b).expect("should read"));
    assert!(
        x == y,
        "{} ({} bytes) and {} ({} bytes) differ{}",
        a.display(),
        x.len(),
        b.display(),
        y.len(),
        x.iter().zip(&y).position(|(p, q)| p != q).map(|i| format!(" first at byte {i}")).unwrap_or_default()
    );
}

/// Asserts two runs of the toy job, made in the same directory path one after the other (the first
/// moved to `reference` afterwards), produced the same bytes: every log file, `config.toml`, the
/// TensorBoard events, the final evaluation of an online job (`final_eval.csv`, where the reference
/// has one), and the final and best checkpoints (weights, buffers, state.json). Only `meta.json`
/// (times, pids, resumes) and the event file's name (start time, pid) may differ.
pub fn assert_runs_identical(reference: &Path, run: &Path, final_step: u64) {
    for f in ["progress.csv", "metrics.jsonl", "eval.csv", "config.toml"] {
        assert_same_bytes(&reference.join(f), &run.join(f));
    }
    let final_eval = relce_gpu::run::log::FINAL_EVAL_CSV;
    if reference.join(final_eval).exists() {
        assert_same_bytes(&reference.join(final_eval), &run.join(final_eval));
    } else {
        assert!(!run.join(final_eval).exists(), "{final_eval} only in {}", run.display());
    }
    assert_same_bytes(&event_file(reference), &event_file(run));
    let best =
        |dir: &Path| relce_gpu::run::checkpoint::prune(&dir.join("ckpt"), usize::MAX).expect("should list checkpoints");
    let (best_ref, best_run) = (best(reference), best(run));
    assert_eq!(
        best_ref.as_ref().and_then(|p| p.file_name().map(|n| n.to_owned())),
        best_run.as_ref().and_then(|p| p.file_name().map(|n| n.to_owned())),
        "best checkpoints differ"
    );
    let mut dirs = vec![format!("ckpt/step_{final_step:010}")];
    if let Some(b) = best_ref {
        dirs.push(format!("ckpt/{}", b.file_name().unwrap().to_string_lossy()));
    }
    for ck in dirs {
        let names = |d: &Path| {
            let mut v: Vec<String> = std::fs::read_dir(d)
                .unwrap_or_else(|e| panic!("{}: {e}", d.display()))
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        let files = names(&reference.join(&ck));
        assert_eq!(files, names(&run.join(&ck)), "{ck} holds different files");
        assert!(files.contains(&"model.safetensors".to_string()) && files.contains(&"state.json".to_string()));
        for f in files {
            assert_same_bytes(&reference.join(&ck).join(&f), &run.join(&ck).join(&f));
        }
    }
}

/// Every file and directory under `dir` (paths relative to it) with its bytes (`None` for a directory),
/// except the lock file, whose text names the last process that took it.
pub fn dir_contents(dir: &Path) -> std::collections::BTreeMap<PathBuf, Option<Vec<u8>>> {
    let mut out = std::collections::BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())).flatten() {
            let path = entry.path();
            let rel = path.strip_prefix(dir).unwrap().to_path_buf();
            if path.is_dir() {
                out.insert(rel, None);
                todo.push(path);
            } else if rel != Path::new(".lock") {
                out.insert(rel, Some(std::fs::read(&path).unwrap()));
            }
        }
    }
    out
}

/// Asserts `dir` holds exactly `before` (see [`dir_contents`]), naming the first paths that differ.
#[track_caller]
pub fn assert_unchanged(dir: &Path, before: &std::collections::BTreeMap<PathBuf, Option<Vec<u8>>>, what: &str) {
    let after = dir_contents(dir);
    let changed: std::collections::BTreeSet<String> = before
        .keys()
        .chain(after.keys())
        .filter(|k| before.get(*k) != after.get(*k))
        .map(|k| k.display().to_string())
        .collect();
    assert!(changed.is_empty(), "{what}: the run directory changed: {changed:?}");
}

/// Waits until `path` exists or the child exits; returns whether it exists.
pub fn wait_for(path: &Path, child: &mut std::process::Child) -> bool {
    loop {
        if path.exists() {
            return true;
        }
        if child.try_wait().expect("should poll the child").is_some() {
            return path.exists();
        }
        std::thread::sleep(std::time::Duration::from_micros(200));
    }
}

/// A small deterministic generator for test randomness (xorshift64*).
pub struct TestRng(pub u64);

impl TestRng {
    /// Uniform in `0..n`.
    pub fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) % n
    }
}

/// The Python interpreter with the `tensorboard` package (see [`python_with`]).
#[track_caller]
pub fn python_with_tensorboard() -> String {
    python_with("tensorboard")
}

/// The Python interpreter that can import `module` (`tensorboard`, `h5py`, …): `$RELCE_TEST_PYTHON`, else
/// the repository's `.venv` (which the README's install command creates), else `python3`. Fails the
/// test (it does not skip) when the module is missing.
#[track_caller]
pub fn python_with(module: &str) -> String {
    let venv = concat!(env!("CARGO_MANIFEST_DIR"), "/.venv/bin/python");
    let fallback = if std::path::Path::new(venv).exists() { venv } else { "python3" };
    let python = std::env::var("RELCE_TEST_PYTHON").unwrap_or_else(|_| fallback.to_string());
    let ok = Command::new(&python)
        .args(["-c", &format!("import {module}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "the Python `{module}` package is needed by this test (an independent reader/writer of our files): run \
         `python3 -m venv .venv && .venv/bin/pip install tensorboard h5py` in the repository (or set \
         RELCE_TEST_PYTHON); `{python}` lacks it"
    );
    python
}
