//! The local executor: a sweep stopped by SIGINT, or one whose running job was killed, continues with
//! the same command and ends with every file equal to an uninterrupted sweep's (the fixed clock makes
//! the logs comparable); a failed stage is reported, its dependents skipped, the rest run; a finished
//! sweep runs nothing again.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

use relce_gpu::experiment::{self, SweepPlan};

use super::write_tiny;
use crate::runs::{assert_exit, bin, scratch, stderr};

fn sweep(args: &[&str], file: &Path) -> Command {
    let mut cmd = bin();
    cmd.arg("sweep").arg(args[0]).arg(file).args(&args[1..]);
    cmd
}

fn run_to_end(file: &Path) -> Output {
    sweep(&["run", "--jobs", "1"], file).output().expect("should start relce-gpu")
}

fn plan_of(file: &Path) -> SweepPlan {
    experiment::plan(&experiment::read(file).expect("reads")).expect("plans")
}

/// The ReLCE stage's directory.
fn relce_dir(plan: &SweepPlan) -> PathBuf {
    plan.stages.iter().find(|s| s.algo == "relce").expect("a relce stage").dir.clone()
}

/// Waits until the ReLCE stage has written a checkpoint.
fn wait_for_checkpoint(dir: &Path, child: &mut Child) {
    let start = Instant::now();
    loop {
        let any = std::fs::read_dir(dir.join("ckpt")).map(|d| d.flatten().count() > 0).unwrap_or(false);
        if any {
            return;
        }
        if let Some(status) = child.try_wait().expect("try_wait") {
            panic!("the sweep ended ({status}) before the ReLCE stage checkpointed");
        }
        assert!(start.elapsed() < Duration::from_secs(120), "no checkpoint in {}", dir.display());
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn kill(signal: &str, pid: u32) {
    let status = Command::new("kill").args(["-s", signal, &pid.to_string()]).status().expect("kill");
    assert!(status.success());
}

/// Each stage's logs, in plan order (the two experiments' directories differ by their roots only).
fn results(plan: &SweepPlan) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for s in &plan.stages {
        for file in ["progress.csv", "eval.csv"] {
            let path = s.dir.join(file);
            if let Ok(bytes) = std::fs::read(&path) {
                out.push((format!("stage {} {} {file}", s.index, s.algo), bytes));
            }
        }
    }
    out
}

fn status_text(file: &Path) -> String {
    let out = sweep(&["status"], file).output().expect("should start relce-gpu");
    assert_exit(&out, 0);
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The state column of the status line of `method`.
fn state_of(status: &str, method: &str) -> String {
    let line = status.lines().find(|l| l.starts_with(method)).unwrap_or_else(|| panic!("no {method} in\n{status}"));
    line.split_whitespace().nth(3).expect("a state").to_string()
}

#[test]
fn a_stopped_or_killed_sweep_continues_to_the_same_results() {
    let dir = scratch("sweep-local");
    let reference = write_tiny(&dir, "reference", &[0], 1200);
    let out = run_to_end(&reference);
    assert_exit(&out, 0);
    let expected = results(&plan_of(&reference));
    assert_eq!(expected.len(), 2 * 4, "every stage logs progress.csv and eval.csv");
    // Again: nothing runs, nothing is rewritten.
    let before =
        std::fs::metadata(relce_dir(&plan_of(&reference)).join("eval.csv")).and_then(|m| m.modified()).expect("mtime");
    let again = run_to_end(&reference);
    assert_exit(&again, 0);
    assert!(stderr(&again).contains("0 stage(s) ran now, 4 had finished before"), "{}", stderr(&again));
    let after =
        std::fs::metadata(relce_dir(&plan_of(&reference)).join("eval.csv")).and_then(|m| m.modified()).expect("mtime");
    assert_eq!(before, after);

    // SIGINT to the executor: it stops its running job, which checkpoints; exit 3; resumable.
    let stopped = write_tiny(&dir, "stopped", &[0], 1200);
    let plan = plan_of(&stopped);
    let mut child =
        sweep(&["run", "--jobs", "1"], &stopped).stderr(std::process::Stdio::piped()).spawn().expect("spawn");
    wait_for_checkpoint(&relce_dir(&plan), &mut child);
    kill("INT", child.id());
    let out = child.wait_with_output().expect("wait");
    assert_exit(&out, 3);
    assert!(stderr(&out).contains("stopped by SIGINT"), "{}", stderr(&out));
    assert_eq!(state_of(&status_text(&stopped), "relce"), "interrupted");
    assert!(!relce_dir(&plan).join("stage.json").exists());
    let out = run_to_end(&stopped);
    assert_exit(&out, 0);
    assert_eq!(results(&plan), expected, "stopped and continued ≠ uninterrupted");
    assert_eq!(state_of(&status_text(&stopped), "relce"), "done");

    // SIGKILL to the running job: reported as failed, the other run goes on; the next run resumes it.
    let killed = write_tiny(&dir, "killed", &[0], 1200);
    let plan = plan_of(&killed);
    let mut child =
        sweep(&["run", "--jobs", "1"], &killed).stderr(std::process::Stdio::piped()).spawn().expect("spawn");
    let relce = relce_dir(&plan);
    wait_for_checkpoint(&relce, &mut child);
    let holder = std::fs::read_to_string(relce.join(relce_gpu::run::dir::LOCK_FILE)).expect("lock file");
    let pid: u32 = holder.split_whitespace().nth(1).and_then(|p| p.parse().ok()).expect("pid N on host H");
    kill("KILL", pid);
    let out = child.wait_with_output().expect("wait");
    assert_exit(&out, 1);
    assert!(stderr(&out).contains("killed by signal 9"), "{}", stderr(&out));
    let status = status_text(&killed);
    assert_eq!(state_of(&status, "relce"), "failed", "{status}");
    assert_eq!(state_of(&status, "rnn-sac"), "done", "{status}");
    let out = run_to_end(&killed);
    assert_exit(&out, 0);
    assert_eq!(results(&plan), expected, "killed and continued ≠ uninterrupted");
}

#[test]
fn a_failed_stage_skips_its_dependents_only() {
    let dir = scratch("sweep-failed");
    let file = write_tiny(&dir, "broken", &[0, 1], 300);
    // Seed 1's COMBO stage cannot start: its directory is a file.
    let plan = plan_of(&file);
    let combo =
        plan.stages.iter().find(|s| s.algo == "combo" && s.dir.to_string_lossy().contains("/s1/")).expect("combo s1");
    std::fs::create_dir_all(combo.dir.parent().expect("parent")).expect("parent");
    std::fs::write(&combo.dir, b"in the way").expect("a file in the way");
    let out = run_to_end(&file);
    assert_exit(&out, 1);
    let text = stderr(&out);
    assert!(text.contains("1 failed") && text.contains("1 skipped"), "{text}");
    let status = status_text(&file);
    let lines: Vec<&str> = status.lines().filter(|l| l.starts_with("relce") || l.starts_with("rnn-sac")).collect();
    let states: Vec<String> = lines.iter().map(|l| l.split_whitespace().nth(3).expect("state").to_string()).collect();
    // relce s0, rnn-sac s0, relce s1 (its COMBO failed), rnn-sac s1.
    assert_eq!(states, ["done", "done", "failed", "done"], "{status}");
    assert!(status.contains("log: "), "{status}");
}

#[test]
fn an_ood_stage_sweeps_each_finished_online_run_and_the_report_draws_it() {
    let dir = scratch("sweep-ood");
    let file = write_tiny(&dir, "ood", &[0], 300);
    let mut text = std::fs::read_to_string(&file).expect("written");
    text.push_str("\n[ood]\nfactors = [\"mass\"]\nepisodes = 1\n\n[ood.values]\nmass = [0.5, 2.0]\n");
    std::fs::write(&file, text).expect("should write");
    let out = run_to_end(&file);
    assert_exit(&out, 0);
    let plan = plan_of(&file);
    assert_eq!(plan.stages.iter().filter(|s| s.kind == "ood").count(), 2);
    for run in &plan.runs {
        let online = plan.online_dir(run);
        let csv = std::fs::read_to_string(online.join("ood_mass.csv")).expect("the sweep's csv");
        // Both values, for the method (and for ReLCE its offline policy), one episode each.
        let rows = csv.lines().skip(1).count();
        let policies = if run.method == "relce" { 2 } else { 1 };
        assert_eq!(rows, 2 * policies, "{}: {csv}", run.method);
        assert!(online.join("ood").join("stage.json").is_file());
    }
    let report = dir.join("report");
    let out = bin().arg("report").arg(&file).arg("--out").arg(&report).output().expect("should start relce-gpu");
    assert_exit(&out, 0);
    assert!(report.join("ood_invertedpendulum-replay_mass.png").is_file(), "{}", stderr(&out));
}

#[test]
fn a_task_out_of_range_or_before_its_dependencies_exits_2_and_writes_nothing() {
    let dir = scratch("sweep-task-bad");
    let file = write_tiny(&dir, "bad", &[0], 300);
    let plan = plan_of(&file);
    let out = sweep(&["task", "--index", "99"], &file).output().expect("should start relce-gpu");
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("--index 99: the experiment has stages 0..4"), "{}", stderr(&out));
    let relce = plan.stages.iter().find(|s| s.algo == "relce").expect("relce");
    let out = sweep(&["task", "--index", &relce.index.to_string()], &file).output().expect("should start relce-gpu");
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("finished first; it has not"), "{}", stderr(&out));
    assert!(!dir.join("bad-runs").exists(), "a refused task writes nothing");
}

#[test]
fn seeds_per_job_runs_the_seeds_stages_of_a_kind_together_with_the_results_of_jobs_alone() {
    let dir = scratch("sweep-grouped");
    let reference = write_tiny(&dir, "alone", &[0, 1], 300);
    assert_exit(&run_to_end(&reference), 0);
    let grouped = write_tiny(&dir, "grouped", &[0, 1], 300);
    let text = std::fs::read_to_string(&grouped)
        .expect("written")
        .replace("[experiment]\n", "[experiment]\nseeds_per_job = 2\n");
    std::fs::write(&grouped, text).expect("should write");
    let plan = plan_of(&grouped);
    // One dataset; COMBO, ReLCE and RNN SAC each one job of both seeds.
    assert_eq!(plan.stages.len(), 7);
    let jobs: Vec<Vec<usize>> = plan.jobs().into_iter().map(|j| plan.members(j)).collect();
    assert_eq!(jobs.iter().map(Vec::len).collect::<Vec<_>>(), [1, 2, 2, 2], "{jobs:?}");
    let member = jobs[1][1];
    let out = sweep(&["task", "--index", &member.to_string()], &grouped).output().expect("should start relce-gpu");
    assert_exit(&out, 2);
    assert!(stderr(&out).contains(&format!("--index {}", jobs[1][0])), "{}", stderr(&out));
    let shown = sweep(&["plan"], &grouped).output().expect("should start relce-gpu");
    assert!(
        String::from_utf8_lossy(&shown.stdout).contains("7 stages in 4 jobs"),
        "{}",
        String::from_utf8_lossy(&shown.stdout)
    );

    let out = run_to_end(&grouped);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("7 stage(s) ran now"), "{}", stderr(&out));
    // A job's stages write one log, its first stage's.
    assert!(plan.stages[jobs[1][0]].log_path().is_file() && !sibling_log(&plan.stages[member].dir).is_file());
    assert_eq!(results(&plan), results(&plan_of(&reference)), "stages run together ≠ stages run alone");
}

/// `<dir>.log` beside a stage's directory.
fn sibling_log(dir: &Path) -> PathBuf {
    dir.with_file_name(format!("{}.log", dir.file_name().expect("a name").to_string_lossy()))
}
