//! The local executor, `relce-gpu sweep run EXP --jobs N`: the stage graph on this machine, N stages
//! at once, each a child process `relce-gpu sweep task EXP --index I` (what a Slurm array task runs)
//! whose output is appended to the stage's `<dir>.log`, with `RAYON_NUM_THREADS` set so that N jobs
//! share the cores. A stage starts once the stages it needs have finished; a failed stage is reported
//! and only its dependents are skipped. Finished stages are never run again and an interrupted or
//! killed one resumes (its job runs with `--resume auto`), so the same command continues a sweep.
//!
//! The children run in their own process groups, so a Ctrl-C reaches this process only: it stops
//! launching, sends the signal once to every running child (each checkpoints and exits 3) and waits
//! for them.

use std::fs::OpenOptions;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::{Experiment, SweepPlan, SweepStage};
use crate::error::{Error, Result};
use crate::files::write_atomic;
use crate::run::signal::Signals;

/// What became of a sweep's stages.
#[derive(Debug, Default)]
pub struct Outcome {
    /// Stages that had finished before.
    pub finished_before: usize,
    /// Stages run to the end now.
    pub ran: Vec<usize>,
    /// Stages whose task failed, with how it ended.
    pub failed: Vec<(usize, String)>,
    /// Stages stopped by a signal (they resume on the next run).
    pub interrupted: Vec<usize>,
    /// Stages not started because a stage they need failed or was stopped.
    pub skipped: Vec<usize>,
    /// The stop signal this process received, if any.
    pub stopped_by: Option<&'static str>,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Slot {
    Waiting,
    Running,
    Done,
    /// Failed, stopped or skipped: its dependents cannot run.
    Blocked,
}

/// The threads each of `jobs` concurrent jobs gets: the cores shared out, at least one.
pub fn threads_per_job(jobs: usize) -> usize {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    (cores / jobs.max(1)).max(1)
}

/// Runs every unfinished stage of `plan` with at most `jobs` jobs at once (a job: one stage, or
/// `seeds_per_job` stages together).
pub fn run(exp: &Experiment, plan: &SweepPlan, jobs: usize) -> Result<Outcome> {
    if jobs == 0 {
        return Err(Error::Input("--jobs 0: expected at least one job".into()));
    }
    let signals = Signals::install()?;
    let exe =
        std::env::current_exe().map_err(|e| Error::Input(format!("cannot find the relce-gpu executable: {e}")))?;
    let file = std::path::absolute(&exp.file).map_err(|e| Error::io("resolving", &exp.file, e))?;
    let threads = threads_per_job(jobs);
    let mut slots: Vec<Slot> =
        plan.stages.iter().map(|s| if s.finished() { Slot::Done } else { Slot::Waiting }).collect();
    let mut outcome =
        Outcome { finished_before: slots.iter().filter(|s| **s == Slot::Done).count(), ..Outcome::default() };
    eprintln!(
        "sweep {}: {} stages, {} finished before; {jobs} at once, {threads} thread(s) each",
        exp.name,
        plan.stages.len(),
        outcome.finished_before
    );
    let mut running: Vec<(usize, Child, Instant)> = Vec::new();
    loop {
        let mut still = Vec::new();
        for (job, mut child, started) in running.drain(..) {
            match child.try_wait().map_err(|e| Error::Input(format!("waiting for stage {job}: {e}")))? {
                None => still.push((job, child, started)),
                Some(status) => {
                    let (stage, seconds) = (&plan.stages[job], started.elapsed().as_secs());
                    let members: Vec<usize> =
                        plan.members(job).into_iter().filter(|&m| slots[m] == Slot::Running).collect();
                    match status.code() {
                        Some(0) => {
                            for &m in &members {
                                slots[m] = Slot::Done;
                                outcome.ran.push(m);
                            }
                            eprintln!("{}  done    {} ({seconds} s)", clock(), describe(plan, stage));
                        }
                        Some(3) => {
                            for &m in &members {
                                slots[m] = Slot::Blocked;
                                outcome.interrupted.push(m);
                            }
                            eprintln!(
                                "{}  stopped {} (checkpointed; it resumes on the next run)",
                                clock(),
                                describe(plan, stage)
                            );
                        }
                        code => {
                            let how = match (code, status.signal()) {
                                (Some(c), _) => format!("exit code {c}"),
                                (None, Some(s)) => format!("killed by signal {s}"),
                                (None, None) => "ended".into(),
                            };
                            // In a job of several seeds, those that finished count as done.
                            for &m in &members {
                                let member = &plan.stages[m];
                                if member.finished() {
                                    slots[m] = Slot::Done;
                                    outcome.ran.push(m);
                                } else {
                                    slots[m] = Slot::Blocked;
                                    record_failure(member, &how)?;
                                    outcome.failed.push((m, how.clone()));
                                }
                            }
                            eprintln!(
                                "{}  FAILED  {} ({how}): see {}",
                                clock(),
                                describe(plan, stage),
                                stage.log_path().display()
                            );
                        }
                    }
                }
            }
        }
        running = still;
        if outcome.stopped_by.is_none()
            && let Some(signal) = signals.pending()
        {
            outcome.stopped_by = Some(signal);
            eprintln!("{}: stopping {} running job(s) (each writes a checkpoint)", signal, running.len());
            for (_, child, _) in &running {
                forward(signal, child.id());
            }
        }
        if outcome.stopped_by.is_none() {
            for job in plan.jobs() {
                if running.len() >= jobs {
                    break;
                }
                let waiting: Vec<usize> =
                    plan.members(job).into_iter().filter(|&m| slots[m] == Slot::Waiting).collect();
                if waiting.is_empty() {
                    continue;
                }
                let deps = plan.job_deps(job);
                if deps.iter().any(|&d| slots[d] == Slot::Blocked) {
                    for m in waiting {
                        slots[m] = Slot::Blocked;
                        outcome.skipped.push(m);
                    }
                    continue;
                }
                if deps.iter().all(|&d| slots[d] == Slot::Done) {
                    let stage = &plan.stages[job];
                    let child = spawn(&exe, &file, stage, threads)?;
                    eprintln!("{}  start   {} → {}", clock(), describe(plan, stage), stage.log_path().display());
                    for m in waiting {
                        slots[m] = Slot::Running;
                    }
                    running.push((job, child, Instant::now()));
                }
            }
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(outcome)
}

/// Starts stage `stage`'s task, its output appended to its log.
fn spawn(exe: &PathBuf, file: &PathBuf, stage: &SweepStage, threads: usize) -> Result<Child> {
    let log_path = stage.log_path();
    if let Some(parent) = log_path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| Error::io("creating directory", parent, e))?;
    }
    let log =
        OpenOptions::new().create(true).append(true).open(&log_path).map_err(|e| Error::io("opening", &log_path, e))?;
    let err = log.try_clone().map_err(|e| Error::io("opening", &log_path, e))?;
    Command::new(exe)
        .arg("sweep")
        .arg("task")
        .arg(file)
        .arg("--index")
        .arg(stage.index.to_string())
        .env("RAYON_NUM_THREADS", threads.to_string())
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .process_group(0)
        .spawn()
        .map_err(|e| Error::Input(format!("cannot start `{} sweep task`: {e}", exe.display())))
}

/// Sends `signal` (`SIGINT`, …) to the process `pid` (with `kill`, so that this crate needs no
/// `unsafe`); a child that already ended is no error.
fn forward(signal: &str, pid: u32) {
    let name = signal.trim_start_matches("SIG");
    let _ = Command::new("kill").arg("-s").arg(name).arg(pid.to_string()).stderr(Stdio::null()).status();
}

/// Writes `<dir>.failed` for a task that ended without writing it (killed, or a crash).
fn record_failure(stage: &SweepStage, how: &str) -> Result<()> {
    let path = stage.failure_path();
    if path.is_file() {
        return Ok(());
    }
    let record = serde_json::json!({
        "stage": stage.index,
        "error": format!("the task ended with {how}; its output is in {}", stage.log_path().display()),
        "time": crate::run::dir::utc_iso(crate::run::dir::unix_now()),
    });
    write_atomic(&path, serde_json::to_string_pretty(&record).expect("json"))
}

/// `stage 3 (offline combo, s1/combo-…)`, and the job's other stages (`+ stages 4, 5`).
pub fn describe(plan: &SweepPlan, stage: &SweepStage) -> String {
    let tail: Vec<String> = stage.dir.iter().rev().take(3).map(|p| p.to_string_lossy().into_owned()).collect();
    let tail: Vec<&str> = tail.iter().rev().map(String::as_str).collect();
    let others: Vec<String> =
        plan.members(stage.job).into_iter().filter(|&m| m != stage.index).map(|m| m.to_string()).collect();
    let with = if others.is_empty() { String::new() } else { format!(" + stages {}", others.join(", ")) };
    format!("stage {} ({} {}, {}){with}", stage.index, stage.kind, stage.algo, tail.join("/"))
}

/// The time of day, UTC, for the executor's lines.
fn clock() -> String {
    let iso = crate::run::dir::utc_iso(crate::run::dir::unix_now());
    iso.get(11..19).unwrap_or(&iso).to_string()
}
