//! `relce-gpu collect` on tiny budgets (InvertedPendulum, small networks): every dataset kind is
//! written in D4RL's schema with contiguous episodes and consistent MuJoCo states; medium-replay is a
//! prefix of the replay; a run resumed from a mid-training checkpoint writes the same datasets; an
//! existing file is never replaced unless asked.

use std::path::{Path, PathBuf};

use relce_gpu::data::{Dataset, meta};

use crate::runs::{assert_exit, bin, scratch, stderr};

/// A tiny collection config in `dir`; `extra` goes at the end of `[collect]`.
fn config(dir: &Path, extra: &str) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\nseed = 3\ndevice = \"cpu\"\n\
         data_dir = \"{data}\"\nlog_interval = 250\ncheckpoint_interval = 500\nkeep_last = 10\n\n\
         [collect]\ndatasets = [\"random\", \"replay\", \"medium-replay\", \"medium\", \"expert\"]\n\
         train_steps = 1500\nwarmup_steps = 400\ntransitions = 900\neval_interval = 500\neval_episodes = 2\n\
         rollout_envs = 3\n{extra}\n\n[sac]\nhidden = [16, 16]\nbatch = 32\n",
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
    Dataset::load(&dir.join(format!("data/invertedpendulum-{kind}.hdf5")), None).unwrap()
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
fn a_resumed_collection_writes_the_same_datasets() {
    let dir = scratch("collect-resume");
    let cfg = config(&dir, "overwrite = true");
    let run_dir = dir.join("run");
    assert_exit(&collect(&cfg, &run_dir, &[]), 0);
    let first: Vec<Dataset> = ["replay", "medium", "expert"].iter().map(|k| load(&dir, k)).collect();
    // Checkpoints fall on the first episode end after each multiple of 500 steps.
    let mid = std::fs::read_dir(run_dir.join("ckpt"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("step_000000050"))
        .min()
        .expect("a checkpoint shortly after step 500");
    let out = collect(&cfg, &run_dir, &["--resume", mid.to_str().unwrap()]);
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
