//! Stop signals outside the stepped loops (issue 23, item 4): SIGTERM in each phase of the offline job
//! (dynamics training, a model rollout, an evaluation), of the ReLCE job (the step-0 evaluation, an
//! unfinished episode) and of `sac` stops the job within 5 s with exit 3, naming the phase and the
//! checkpoint a resume continues from (or that there is none), and `--resume auto` then finishes
//! with the same bytes as an uninterrupted run. A job whose MuJoCo model is broken fails with exit 2
//! before it trains anything (item 8).
//!
//! A signal is sent when the job prints the line that comes just before the phase, so that the
//! phase's first stop check is the first one after the signal.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::offline;
use crate::runs::{assert_exit, assert_same_bytes, bin, scratch, stderr};

/// Within this a stopped job must have exited.
const STOP_LIMIT: Duration = Duration::from_secs(5);

/// A job in a child process whose stdout and stderr are read line by line.
pub(super) struct Job {
    child: std::process::Child,
    lines: Receiver<String>,
    readers: [JoinHandle<()>; 2],
    seen: String,
}

/// How a signalled job ended.
pub(super) struct Stop {
    pub code: Option<i32>,
    /// From the signal to the exit.
    pub latency: Duration,
    /// Its stdout and stderr lines, interleaved as they came.
    pub stderr: String,
}

impl Job {
    pub(super) fn spawn(mut cmd: Command) -> Job {
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("should start relce-gpu");
        let (tx, lines) = channel();
        let read = |pipe: Box<dyn std::io::Read + Send>, tx: std::sync::mpsc::Sender<String>| {
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            })
        };
        let out = read(Box::new(child.stdout.take().expect("piped stdout")), tx.clone());
        let err = read(Box::new(child.stderr.take().expect("piped stderr")), tx);
        Job { child, lines, readers: [out, err], seen: String::new() }
    }

    /// Waits for an output line containing `needle`, then sends SIGTERM and waits for the exit.
    pub(super) fn term_on(mut self, needle: &str) -> Stop {
        loop {
            let line = self.lines.recv().unwrap_or_else(|_| {
                let _ = self.child.wait();
                panic!("the job ended without printing `{needle}`; stderr:\n{}", self.seen)
            });
            self.seen.push_str(&line);
            self.seen.push('\n');
            if line.contains(needle) {
                break;
            }
        }
        self.term()
    }

    /// Sends SIGTERM now and waits for the exit.
    pub(super) fn term(mut self) -> Stop {
        let sent = Instant::now();
        let kill = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap();
        assert!(kill.success(), "kill failed");
        let status = self.child.wait().unwrap();
        let latency = sent.elapsed();
        for reader in self.readers {
            reader.join().unwrap();
        }
        let mut stderr = self.seen;
        for line in self.lines.try_iter() {
            stderr.push_str(&line);
            stderr.push('\n');
        }
        Stop { code: status.code(), latency, stderr }
    }
}

impl Stop {
    /// Exit 3 within [`STOP_LIMIT`], the message of a stop during `phase` (its start) naming
    /// `checkpoint` (or that there is none). Prints the latency (the report asks for it).
    pub(super) fn assert_stopped(&self, phase: &str, checkpoint: Option<&Path>) {
        let err = &self.stderr;
        assert_eq!(self.code, Some(3), "exit status {:?} after SIGTERM during {phase}; stderr:\n{err}", self.code);
        assert!(self.latency < STOP_LIMIT, "stopped {:?} after SIGTERM during {phase}", self.latency);
        assert!(err.contains(&format!("interrupted by SIGTERM during {phase}")), "no stop during {phase}:\n{err}");
        match checkpoint {
            Some(c) => assert!(err.contains(&format!("last checkpoint, `{}`", c.display())), "{c:?}:\n{err}"),
            None => assert!(err.contains("no checkpoint was written yet"), "{err}"),
        }
        eprintln!("stop latency during {phase}: {:.0} ms", self.latency.as_secs_f64() * 1e3);
    }
}

fn ckpt(run: &Path, step: u64) -> PathBuf {
    run.join(format!("ckpt/step_{step:010}"))
}

/// The tiny offline run of `offline::config`, in 2 epochs, with longer dynamics training (8-row
/// minibatches), a checkpoint just before each epoch's evaluation and 20-episode evaluations.
const OFFLINE_SETS: [&str; 5] =
    ["train.epochs=2", "dynamics.batch=8", "run.checkpoint_interval=99", "train.eval_episodes=20", "run.keep_last=10"];

fn offline_command(cfg: &Path, run: &Path, extra: &[&str]) -> Command {
    let mut cmd = bin();
    cmd.arg("offline").arg("--config").arg(cfg).arg("--run-dir").arg(run).args(extra);
    cmd.args(OFFLINE_SETS.iter().flat_map(|s| ["--set", *s]));
    cmd
}

const RELCE_SETS: [&str; 3] = ["online.total_steps=600", "online.eval_every=200", "run.checkpoint_interval=100"];

fn relce_command(cfg: &Path, run: &Path, extra: &[&str]) -> Command {
    let mut cmd = bin();
    cmd.arg("relce").arg("--config").arg(cfg).arg("--run-dir").arg(run).args(extra);
    cmd.args(RELCE_SETS.iter().flat_map(|s| ["--set", *s]));
    cmd
}

/// The log files and final checkpoint of `run` have the bytes of `reference`'s.
fn assert_same_run(reference: &Path, run: &Path, final_step: u64, logs: &[&str]) {
    for f in logs {
        assert_same_bytes(&reference.join(f), &run.join(f));
    }
    for f in ["model.safetensors", "state.json"] {
        assert_same_bytes(&ckpt(reference, final_step).join(f), &ckpt(run, final_step).join(f));
    }
}

#[test]
fn a_signal_in_every_phase_of_offline_and_relce_stops_within_5_s_with_exit_3_and_resumes_exactly() {
    let dir = scratch("stops");
    offline::dataset(&dir);
    let cfg = offline::config(&dir);
    let run = dir.join("combo");
    let output = |mut cmd: Command| cmd.output().unwrap();
    // The uninterrupted run, moved aside: the interrupted one is made in the same path.
    assert_exit(&output(offline_command(&cfg, &run, &[])), 0);
    let reference = dir.join("combo-reference");
    std::fs::rename(&run, &reference).unwrap();
    let logs = ["progress.csv", "eval.csv", "metrics.jsonl", "dynamics.csv"];

    let resume = ["--resume", "auto"];
    let stop = Job::spawn(offline_command(&cfg, &run, &[])).term_on("training the dynamics ensemble");
    stop.assert_stopped("dynamics training (epoch ", None);
    assert!(stop.stderr.contains("a resume trains the ensemble again from the start"), "{}", stop.stderr);
    // Trained dynamics are checkpointed at step 0 before the first rollout.
    Job::spawn(offline_command(&cfg, &run, &resume))
        .term_on("dynamics: ")
        .assert_stopped("a model rollout (", Some(&ckpt(&run, 0)));
    let out = output(offline_command(&cfg, &run, &resume));
    assert_exit(&out, 0);
    assert!(!stderr(&out).contains("training the dynamics"), "resumed from step 0, it trained again");
    assert_same_run(&reference, &run, 200, &logs);
    // Resumed from step 99, the job's first phase is step 100's evaluation.
    let step_99 = ckpt(&run, 99);
    Job::spawn(offline_command(&cfg, &run, &["--resume", step_99.to_str().unwrap()]))
        .term_on("dynamics from")
        .assert_stopped("an evaluation (20 episodes of invertedpendulum)", Some(&step_99));
    assert_exit(&output(offline_command(&cfg, &run, &resume)), 0);
    assert_same_run(&reference, &run, 200, &logs);

    relce_stops_and_resumes(&dir, &run);
    a_broken_model_fails_before_anything_is_trained(&dir, &cfg, &run);
}

fn relce_stops_and_resumes(dir: &Path, offline_run: &Path) {
    let cfg = super::relce::relce_config(dir, offline_run);
    let run = dir.join("relce");
    assert_exit(&relce_command(&cfg, &run, &[]).output().unwrap(), 0);
    let reference = dir.join("relce-reference");
    std::fs::rename(&run, &reference).unwrap();
    assert_one_row_per_step(&reference.join("progress.csv"));

    let resume = ["--resume", "auto"];
    // The job opens everything after the device line; its first phase is the step-0 evaluation.
    Job::spawn(relce_command(&cfg, &run, &[]))
        .term_on("device: ")
        .assert_stopped("an evaluation (2 episodes of invertedpendulum)", None);
    // Stopped anywhere after its first checkpoint: mid-episode (no checkpoint) or at an episode end
    // (a checkpoint), exit 3 either way.
    let mut job = Job::spawn(relce_command(&cfg, &run, &resume));
    let written = |d: std::fs::ReadDir| d.flatten().any(|e| e.file_name().to_string_lossy().starts_with("step_"));
    while !std::fs::read_dir(run.join("ckpt")).is_ok_and(written) {
        assert!(job.child.try_wait().unwrap().is_none(), "the job ended before its first checkpoint");
        std::thread::sleep(Duration::from_millis(1));
    }
    let stop = job.term();
    assert_eq!(stop.code, Some(3), "{}", stop.stderr);
    eprintln!("stop latency while training (ReLCE): {:.0} ms", stop.latency.as_secs_f64() * 1e3);
    // Resumed at an episode end, the job's first phase is the next episode.
    let newest = relce_gpu::run::checkpoint::latest(&run.join("ckpt")).unwrap().expect("a checkpoint");
    job = Job::spawn(relce_command(&cfg, &run, &resume));
    job.term_on("device: ").assert_stopped("training episode ", Some(&newest));
    assert_exit(&relce_command(&cfg, &run, &resume).output().unwrap(), 0);
    assert_same_run(&reference, &run, 600, &["progress.csv", "eval.csv", "metrics.jsonl"]);
}

/// README: progress.csv has one row per log step (losses, evaluation and episode values merged).
fn assert_one_row_per_step(progress: &Path) {
    let text = std::fs::read_to_string(progress).unwrap();
    let steps: Vec<&str> = text.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    let mut unique = steps.clone();
    unique.dedup();
    assert_eq!(steps.len(), unique.len(), "progress.csv has several rows for one step:\n{text}");
}

/// With a models directory whose pendulum does not compile, `offline` and `relce` exit 2 naming the
/// file before any dynamics training or step.
fn a_broken_model_fails_before_anything_is_trained(dir: &Path, cfg: &Path, offline_run: &Path) {
    let models = dir.join("broken-models");
    std::fs::create_dir_all(&models).unwrap();
    std::fs::write(models.join("inverted_pendulum.xml"), "<mujoco><worldbody><geom type=").unwrap();
    let run = dir.join("combo-broken");
    let started = Instant::now();
    let out = offline_command(cfg, &run, &[]).env(relce_gpu::env::MODELS_DIR_VAR, &models).output().unwrap();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("inverted_pendulum.xml") && !err.contains("training the dynamics"), "{err}");
    assert!(!run.join("dynamics.csv").exists(), "dynamics were trained");
    eprintln!("offline with a broken model failed after {:.0} ms", started.elapsed().as_secs_f64() * 1e3);

    let cfg = super::relce::relce_config(dir, offline_run);
    let run = dir.join("relce-broken");
    let out = relce_command(&cfg, &run, &[]).env(relce_gpu::env::MODELS_DIR_VAR, &models).output().unwrap();
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("inverted_pendulum.xml"), "{}", stderr(&out));
    // A start that fails before its first step leaves nothing behind (and so evaluated nothing).
    assert!(!run.join("eval.csv").exists(), "relce evaluated");
}

#[test]
fn sac_stops_within_5_s_with_exit_3() {
    let mut cmd = bin();
    cmd.args(["sac", "--task", "invertedpendulum", "--steps", "1000000", "--device", "cpu"]);
    cmd.args(["--warmup", "100", "--eval-every", "200"]);
    // After its first evaluation's line (stdout), the job is training.
    Job::spawn(cmd).term_on("step      200").assert_stopped("online SAC training (step ", None);
}
