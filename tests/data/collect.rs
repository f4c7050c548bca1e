//! `relce-gpu collect` on tiny budgets (InvertedPendulum, small networks): every dataset kind is
//! written in D4RL's schema with contiguous episodes and consistent MuJoCo states; medium-replay is a
//! prefix of the replay; a run resumed from a mid-training checkpoint writes the same datasets and logs;
//! a run stopped by SIGTERM between or during its datasets, or killed right after publishing one,
//! resumes to the files of an uninterrupted run; resuming a finished run changes nothing; an existing
//! file is never replaced unless asked.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use relce_gpu::data::{Dataset, meta};

use crate::runs::{assert_exit, assert_same_bytes, bin, scratch, stderr};

/// A tiny collection config in `dir`; the `[collect]` lines of `extra` replace those of their keys.
fn config(dir: &Path, extra: &str) -> PathBuf {
    let key = |line: &str| line.split('=').next().unwrap_or("").trim().to_string();
    let replaced: Vec<String> = extra.lines().map(key).collect();
    let collect: Vec<&str> = [
        "datasets = [\"random\", \"replay\", \"medium-replay\", \"medium\", \"expert\"]",
        "train_steps = 1500",
        "warmup_steps = 400",
        "transitions = 900",
        "eval_interval = 500",
        "eval_episodes = 2",
        "rollout_envs = 3",
    ]
    .into_iter()
    .filter(|line| !replaced.contains(&key(line)))
    .collect();
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\nseed = 3\ndevice = \"cpu\"\n\
         data_dir = \"{data}\"\nlog_interval = 250\ncheckpoint_interval = 500\nkeep_last = 10\n\n\
         [collect]\n{}\n{extra}\n\n[sac]\nhidden = [16, 16]\nbatch = 32\n",
        collect.join("\n"),
        data = dir.join("data").display()
    );
    let path = dir.join("collect.toml");
    std::fs::write(&path, text).expect("should write the config");
    path
}

fn collect(config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg("collect").arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

fn load(dir: &Path, kind: &str) -> Dataset {
    Dataset::load(&dataset(dir, kind), None).unwrap()
}

fn dataset(dir: &Path, kind: &str) -> PathBuf {
    dir.join(format!("data/invertedpendulum-{kind}.hdf5"))
}

const KINDS: [&str; 5] = ["random", "replay", "medium-replay", "medium", "expert"];
/// Every log row carries the newest training episode's return, so a resume that lost it shows.
const LOG_EVERY_STEP: [&str; 2] = ["--set", "run.log_interval=1"];

/// A collection of all five kinds with rollouts long enough (about 0.3 s each) for a signal sent
/// after the replay is written to land before the run ends.
const SEVERAL: &str = "transitions = 6000";
/// Only the policy rollouts, each long enough (about 0.5 s) for a signal to land inside it.
const ROLLOUTS: &str = "datasets = [\"medium\", \"expert\"]\ntransitions = 10000";

/// The uninterrupted collection of `extra` (run with [`LOG_EVERY_STEP`]) that tests compare with,
/// made once per test binary; returns the directory holding its `run/` and `data/`.
fn reference(cell: &'static OnceLock<PathBuf>, extra: &str) -> &'static Path {
    cell.get_or_init(|| {
        let dir = scratch("collect-reference");
        assert_exit(&collect(&config(&dir, extra), &dir.join("run"), &LOG_EVERY_STEP), 0);
        dir
    })
}

/// The logs and datasets of `kinds` are byte for byte those of `reference`, and so are the final
/// checkpoint's weights and buffers (its state.json names the run's own directories).
fn assert_same_files(reference: &Path, dir: &Path, kinds: &[&str]) {
    for kind in kinds {
        assert_same_bytes(&dataset(reference, kind), &dataset(dir, kind));
    }
    for f in ["progress.csv", "metrics.jsonl", "eval.csv", "ckpt/step_0000001500/model.safetensors"] {
        assert_same_bytes(&reference.join("run").join(f), &dir.join("run").join(f));
    }
    assert_same_bytes(
        &reference.join("run/ckpt/step_0000001500/buffers.safetensors"),
        &dir.join("run/ckpt/step_0000001500/buffers.safetensors"),
    );
}

/// Runs the collection until a line of its console contains `marker`, then sends it SIGTERM; returns
/// its exit status, its console and the time from the signal to its exit.
fn stop_at(config: &Path, run_dir: &Path, marker: &str) -> (ExitStatus, String, Duration) {
    let mut child = bin()
        .arg("collect")
        .arg("--config")
        .arg(config)
        .arg("--run-dir")
        .arg(run_dir)
        .args(LOG_EVERY_STEP)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (mut console, mut sent) = (String::new(), None);
    for line in BufReader::new(child.stderr.take().unwrap()).lines() {
        let line = line.unwrap();
        if sent.is_none() && line.contains(marker) {
            let kill = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
            assert!(kill.success());
            sent = Some(Instant::now());
        }
        console.push_str(&line);
        console.push('\n');
    }
    let status = child.wait().unwrap();
    let sent = sent.unwrap_or_else(|| panic!("`{marker}` never printed:\n{console}"));
    (status, console, sent.elapsed())
}

/// The job's state in the run's newest checkpoint.
fn newest_state(run_dir: &Path) -> serde_json::Value {
    let newest = relce_gpu::run::checkpoint::latest(&run_dir.join("ckpt")).unwrap().expect("a checkpoint");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(newest.join("state.json")).unwrap()).unwrap();
    file["state"].clone()
}

/// Every file under `dirs` but `meta.json` (which records each resume) and the lock, with its bytes.
fn files(dirs: &[PathBuf]) -> Vec<(PathBuf, Vec<u8>)> {
    fn walk(dir: &Path, out: &mut Vec<(PathBuf, Vec<u8>)>) {
        for entry in std::fs::read_dir(dir).unwrap().flatten() {
            let path = entry.path();
            if path.is_dir() {
                walk(&path, out);
            } else if entry.file_name() != "meta.json" && entry.file_name() != ".lock" {
                out.push((path.clone(), std::fs::read(&path).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    for d in dirs {
        walk(d, &mut out);
    }
    out.sort();
    out
}

#[test]
fn every_kind_is_written_with_contiguous_episodes_and_states() {
    let dir = scratch("collect-kinds");
    let out = collect(&config(&dir, ""), &dir.join("run"), &[]);
    assert_exit(&out, 0);
    let kinds = ["random", "replay", "medium-replay", "medium", "expert"];
    for kind in kinds {
        let ds = load(&dir, kind);
        let expected = match kind {
            "replay" => 1500,
            "medium-replay" => ds.len(),
            _ => 900,
        };
        assert_eq!(ds.len(), expected, "{kind}");
        assert_eq!(ds.metadata.get_str(meta::KIND), Some(kind));
        assert!(ds.metadata.get_f64(meta::BEHAVIOUR_SCORE).is_some(), "{kind}: behaviour score recorded");
        let (qpos, qvel) = (ds.qpos.as_ref().unwrap(), ds.qvel.as_ref().unwrap());
        for i in 0..ds.len() {
            // InvertedPendulum observes [qpos, qvel] exactly: the recorded state is the observed one.
            let obs = ds.observations.row(i);
            assert_eq!(&obs[..2], qpos.row(i), "{kind} row {i}: qpos");
            assert_eq!(&obs[2..], qvel.row(i), "{kind} row {i}: qvel");
            assert!(ds.actions.row(i).iter().all(|a| a.abs() <= 1.0), "{kind} row {i}: action in [-1, 1]");
            // Within an episode, a row's next observation is the next row's observation.
            if i + 1 < ds.len() && !ds.terminals[i] && !ds.timeouts[i] {
                assert_eq!(ds.next_observations.row(i), ds.observations.row(i + 1), "{kind} row {i}: contiguous");
            }
        }
        // InvertedPendulum ends by falling, before its time limit in these short runs.
        assert!(ds.terminals.iter().filter(|&&t| t).count() > 1, "{kind}: episodes terminate");
    }
    let (replay, medium_replay) = (load(&dir, "replay"), load(&dir, "medium-replay"));
    let n = medium_replay.len();
    assert!(n > 0 && n <= replay.len() && n % 500 == 0, "medium-replay ends at an evaluation step, got {n}");
    assert_eq!(medium_replay.observations.data, replay.observations.data[..n * 4]);
    assert_eq!(medium_replay.metadata.get_f64(meta::POLICY_STEPS), Some(n as f64));
    assert_eq!(load(&dir, "expert").metadata.get_f64(meta::POLICY_STEPS), Some(1500.0));
    assert_eq!(load(&dir, "random").metadata.get_str(meta::ALGORITHM), Some("uniform-random"));
    let eval = std::fs::read_to_string(dir.join("run/eval.csv")).unwrap();
    assert_eq!(eval.lines().count(), 1 + 3 * 2, "three evaluations of two episodes:\n{eval}");
}

#[test]
fn a_resumed_collection_writes_the_same_datasets_and_logs() {
    let dir = scratch("collect-resume");
    let cfg = config(&dir, "overwrite = true");
    let run_dir = dir.join("run");
    assert_exit(&collect(&cfg, &run_dir, &LOG_EVERY_STEP), 0);
    let first: Vec<Dataset> = ["replay", "medium", "expert"].iter().map(|k| load(&dir, k)).collect();
    let logs = ["progress.csv", "metrics.jsonl", "eval.csv"];
    let reference = dir.join("reference");
    std::fs::create_dir(&reference).unwrap();
    for f in logs {
        std::fs::copy(run_dir.join(f), reference.join(f)).unwrap();
    }
    // Checkpoints fall on the first episode end after each multiple of 500 steps.
    let mid = std::fs::read_dir(run_dir.join("ckpt"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("step_000000050"))
        .min()
        .expect("a checkpoint shortly after step 500");
    let out = collect(&cfg, &run_dir, &[&["--resume", mid.to_str().unwrap()][..], &LOG_EVERY_STEP].concat());
    assert_exit(&out, 0);
    let err = stderr(&out);
    assert!(!err.contains("uniform random actions"), "the random dataset was written before the checkpoint:\n{err}");
    let meta = std::fs::read_to_string(run_dir.join("meta.json")).unwrap();
    assert!(meta.contains("\"resumes\"") && meta.matches("argv").count() == 2, "one resume recorded:\n{meta}");
    for (kind, before) in ["replay", "medium", "expert"].iter().zip(first) {
        let after = load(&dir, kind);
        assert_eq!(after.observations, before.observations, "{kind}: observations");
        assert_eq!(after.actions, before.actions, "{kind}: actions");
        assert_eq!(after.rewards, before.rewards, "{kind}: rewards");
        assert_eq!(after.terminals, before.terminals, "{kind}: terminals");
    }
    // The rows after the resumed step still carry the last training episode's return and length.
    for f in logs {
        assert_same_bytes(&reference.join(f), &run_dir.join(f));
    }
}

#[test]
fn a_collection_stopped_after_its_second_dataset_resumes_to_the_same_files() {
    static REFERENCE: OnceLock<PathBuf> = OnceLock::new();
    let reference = reference(&REFERENCE, SEVERAL);
    let dir = scratch("collect-stop-between");
    let cfg = config(&dir, SEVERAL);
    let run_dir = dir.join("run");
    let (status, console, _) = stop_at(&cfg, &run_dir, "invertedpendulum-replay.hdf5");
    assert_eq!(status.code(), Some(3), "{console}");
    assert!(console.contains("interrupted by SIGTERM during") && console.contains("step_0000001500"), "{console}");
    let written: Vec<String> = serde_json::from_value(newest_state(&run_dir)["written"].clone()).unwrap();
    assert_eq!(written[..2], ["random", "replay"], "both written datasets are in the newest checkpoint");

    let out = collect(&cfg, &run_dir, &["--resume", "auto", LOG_EVERY_STEP[0], LOG_EVERY_STEP[1]]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    assert!(
        !err.contains("uniform random actions") && !err.contains("invertedpendulum-replay.hdf5"),
        "nothing is redone:\n{err}"
    );
    assert_same_files(reference, &dir, &KINDS);
}

#[test]
fn resuming_a_finished_collection_does_nothing() {
    let dir = scratch("collect-finished");
    let cfg = config(&dir, "");
    let run_dir = dir.join("run");
    assert_exit(&collect(&cfg, &run_dir, &[]), 0);
    let before = files(&[run_dir.clone(), dir.join("data")]);
    let out = collect(&cfg, &run_dir, &["--resume", "auto"]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("nothing to do"), "{}", stderr(&out));
    let after = files(&[run_dir.clone(), dir.join("data")]);
    assert_eq!(before.iter().map(|f| &f.0).collect::<Vec<_>>(), after.iter().map(|f| &f.0).collect::<Vec<_>>());
    for ((path, a), (_, b)) in before.iter().zip(&after) {
        assert!(a == b, "{} changed", path.display());
    }
}

/// SIGTERM during the medium policy's rollouts stops the run at once (they cannot checkpoint), naming
/// the checkpoint that records `medium` as pending. Then the process is made to look killed right
/// after publishing the medium file, before its checkpoint (the reference's file put in place): the
/// resume makes it again rather than refusing it, but still refuses a file this run did not write.
#[test]
fn a_stop_during_the_rollouts_and_a_kill_after_a_publish_resume_to_the_same_files() {
    static REFERENCE: OnceLock<PathBuf> = OnceLock::new();
    let reference = reference(&REFERENCE, ROLLOUTS);
    let dir = scratch("collect-stop-rollouts");
    let cfg = config(&dir, ROLLOUTS);
    let run_dir = dir.join("run");
    let (status, console, took) = stop_at(&cfg, &run_dir, "transitions of the medium policy");
    assert_eq!(status.code(), Some(3), "{console}");
    assert!(took < Duration::from_secs(5), "stopped {took:?} after the signal");
    assert!(console.contains("interrupted by SIGTERM during the medium rollouts"), "{console}");
    assert!(console.contains("continues from the last checkpoint") && console.contains("step_0000001500"), "{console}");
    assert_eq!(newest_state(&run_dir)["pending"], "medium");
    assert!(!dataset(&dir, "medium").exists());

    std::fs::create_dir_all(dir.join("data")).unwrap();
    std::fs::copy(dataset(reference, "medium"), dataset(&dir, "medium")).unwrap();
    std::fs::copy(dataset(reference, "expert"), dataset(&dir, "expert")).unwrap();
    let resume = ["--resume", "auto", LOG_EVERY_STEP[0], LOG_EVERY_STEP[1]];
    let out = collect(&cfg, &run_dir, &resume);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("invertedpendulum-expert.hdf5` exists"), "{}", stderr(&out));
    std::fs::remove_file(dataset(&dir, "expert")).unwrap();
    let out = collect(&cfg, &run_dir, &resume);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("making it again"), "{}", stderr(&out));
    assert_same_files(reference, &dir, &["medium", "expert"]);
}

#[test]
fn an_existing_dataset_is_not_replaced() {
    let dir = scratch("collect-exists");
    std::fs::create_dir_all(dir.join("data")).unwrap();
    let existing = dir.join("data/invertedpendulum-medium.hdf5");
    std::fs::write(&existing, b"keep me").unwrap();
    let out = collect(&config(&dir, ""), &dir.join("run"), &[]);
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("invertedpendulum-medium.hdf5") && err.contains("collect.overwrite"), "{err}");
    assert_eq!(std::fs::read(&existing).unwrap(), b"keep me");
    assert!(!dir.join("data/invertedpendulum-random.hdf5").exists(), "nothing is collected before the check");
}

/// What a writer killed mid-write leaves (`.NAME.tmp-PID`, see `relce_gpu::files`) is removed by the
/// next process: in the run directory under its lock, and the temporary of a dataset before it is
/// written. A temporary `config.toml` alone must not make the directory look like files of no run.
#[test]
fn temporaries_left_by_a_killed_writer_are_removed_and_do_not_block_the_run() {
    let dir = scratch("collect-temporaries");
    let cfg = config(&dir, "datasets = [\"random\"]");
    let (run, data) = (dir.join("run"), dir.join("data"));
    std::fs::create_dir_all(&run).unwrap();
    std::fs::create_dir_all(&data).unwrap();
    let left = [
        run.join(".config.toml.tmp-4000001"),
        run.join(".meta.json.tmp-4000001"),
        data.join(".invertedpendulum-random.hdf5.tmp-4000002"),
    ];
    for file in &left {
        std::fs::write(file, b"half a file").unwrap();
    }
    // Another dataset's temporary in the shared data directory is not this run's to remove.
    let other = data.join(".hopper-random.hdf5.tmp-4000003");
    std::fs::write(&other, b"another writer").unwrap();
    let out = collect(&cfg, &run, &[]);
    assert_exit(&out, 0);
    for file in &left {
        assert!(!file.exists(), "`{}` was left", file.display());
    }
    assert!(other.exists(), "another dataset's temporary was removed");
    assert!(data.join("invertedpendulum-random.hdf5").is_file());
}
