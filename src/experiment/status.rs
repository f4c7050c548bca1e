//! `relce-gpu sweep status`: the state of every run of a sweep, read from its run directories only
//! (the same for the local and the Slurm executor): a stage is finished (`stage.json`), running (its
//! directory's lock is held, seen in `/proc/locks` without taking it), failed (`<dir>.failed`, written
//! by its task), interrupted (started, stopped before it finished) or not started. A stage whose lock
//! names another host (a Slurm node) counts as running there while its log grew in the last
//! [`REMOTE_FRESH_S`] seconds: `/proc/locks` shows this host's locks only. A run is in the
//! state of its first unfinished stage; its step is that stage's last logged step and its score the
//! online stage's latest (or final) evaluation.

use std::path::Path;

use super::{SweepPlan, SweepRun, SweepStage};
use crate::pipeline::STAGE_MARKER;
use crate::run::dir::CONFIG_FILE;

/// The state of a stage, or of a run (its first unfinished stage's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    Done,
    Running,
    Interrupted,
    Failed,
    /// Not started; its dependencies may not have finished.
    Pending,
}

impl State {
    pub fn name(self) -> &'static str {
        match self {
            State::Done => "done",
            State::Running => "running",
            State::Interrupted => "interrupted",
            State::Failed => "failed",
            State::Pending => "pending",
        }
    }
}

/// The state of stage `stage` now.
pub fn stage_state(stage: &SweepStage) -> State {
    if stage.dir.join(STAGE_MARKER).is_file() {
        State::Done
    } else if is_locked(&stage.dir) || runs_elsewhere(stage) {
        State::Running
    } else if stage.failure_path().is_file() {
        State::Failed
    } else if stage.dir.join(CONFIG_FILE).is_file() || stage.log_path().is_file() {
        State::Interrupted
    } else {
        State::Pending
    }
}

/// One run's state.
#[derive(Debug, Clone, PartialEq)]
pub struct RunStatus {
    pub state: State,
    /// The stage the state is of (the online stage once the run is done): its kind and index.
    pub stage: (&'static str, usize),
    /// That stage's last logged step.
    pub step: Option<u64>,
    /// The online stage's final evaluation's mean score when it has one, else its latest evaluation's.
    pub score: Option<f64>,
}

/// The state of every run of `plan`, in the plan's order.
pub fn status(plan: &SweepPlan) -> Vec<RunStatus> {
    plan.runs.iter().map(|run| run_status(plan, run)).collect()
}

fn run_status(plan: &SweepPlan, run: &SweepRun) -> RunStatus {
    let unfinished = run.stages.iter().map(|&i| (i, stage_state(&plan.stages[i]))).find(|(_, s)| *s != State::Done);
    let (index, state) = unfinished.unwrap_or((*run.stages.last().expect("a run has stages"), State::Done));
    let stage = &plan.stages[index];
    let online = plan.online_dir(run);
    RunStatus { state, stage: (stage.kind, index), step: last_step(&stage.dir), score: latest_score(online) }
}

/// The step of the last row of `progress.csv` in `dir`.
fn last_step(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join(crate::run::log::PROGRESS_CSV)).ok()?;
    text.lines().rev().find(|l| !l.trim().is_empty())?.split(',').next()?.parse().ok()
}

/// The mean score of the final evaluation of the online run at `dir`, else of its latest one.
fn latest_score(dir: &Path) -> Option<f64> {
    let final_eval = dir.join(crate::run::log::FINAL_EVAL_CSV);
    let rows = crate::run::log::read_eval_csv(&final_eval).ok().filter(|r| !r.is_empty());
    match rows {
        Some(rows) => Some(rows.iter().map(|(_, e)| crate::report::score(e)).sum::<f64>() / rows.len() as f64),
        None => crate::report::evaluations(dir).ok()?.last().map(|s| s.mean),
    }
}

/// How recent (seconds) the log of a stage locked on another host must be for it to count as running.
pub const REMOTE_FRESH_S: u64 = 600;

/// Whether the stage's lock file names another host and its log was written in the last
/// [`REMOTE_FRESH_S`] seconds.
fn runs_elsewhere(stage: &SweepStage) -> bool {
    let Ok(holder) = std::fs::read_to_string(stage.dir.join(crate::run::dir::LOCK_FILE)) else {
        return false;
    };
    // `pid N on host H`, as `run::dir::lock` writes it.
    let host = holder.split_whitespace().nth(4).unwrap_or_default();
    let fresh = std::fs::metadata(stage.log_path())
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_some_and(|age| age.as_secs() < REMOTE_FRESH_S);
    !host.is_empty() && host != crate::run::dir::host_name() && fresh
}

/// Whether some process holds the lock of the run directory `dir` (`run::dir::lock`): looked up in
/// `/proc/locks` by the lock file's device and inode, so that looking never takes the lock from a
/// process starting at that moment.
fn is_locked(dir: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    let Ok(meta) = std::fs::metadata(dir.join(crate::run::dir::LOCK_FILE)) else {
        return false;
    };
    let Ok(locks) = std::fs::read_to_string("/proc/locks") else {
        return false;
    };
    let (major, minor) = (libc_major(meta.dev()), libc_minor(meta.dev()));
    let wanted = format!("{major:02x}:{minor:02x}:{}", meta.ino());
    locks.lines().any(|line| {
        let fields: Vec<&str> = line.split_whitespace().collect();
        // `1: FLOCK  ADVISORY  WRITE 1234 08:01:567890 0 EOF`; a blocked waiter's line has `->`.
        fields.get(1) == Some(&"FLOCK") && fields.iter().any(|f| f.eq_ignore_ascii_case(&wanted))
    })
}

/// The major number of a device id (glibc's `gnu_dev_major`).
fn libc_major(dev: u64) -> u64 {
    ((dev >> 32) & 0xffff_f000) | ((dev >> 8) & 0x0000_0fff)
}

/// The minor number of a device id (glibc's `gnu_dev_minor`).
fn libc_minor(dev: u64) -> u64 {
    ((dev >> 12) & 0xffff_ff00) | (dev & 0x0000_00ff)
}
