//! `relce-gpu offline` (COMBO) end to end on tiny budgets: a small InvertedPendulum dataset from
//! `collect`, then the job writes its artifacts; a run resumed from a mid-run checkpoint, and a run
//! that reuses the first run's dynamics model (`--dynamics`), end with the same networks; a missing
//! dataset is a clear error.

use std::path::{Path, PathBuf};

use crate::runs::{assert_exit, bin, scratch, stderr};

/// Writes a 3000-transition uniform-random InvertedPendulum dataset into `dir/data`.
pub(super) fn dataset(dir: &Path) {
    let cfg = dir.join("collect.toml");
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\ndevice = \"cpu\"\ndata_dir = \"{}\"\n\n\
         [collect]\ndatasets = [\"random\"]\ntransitions = 3000\n",
        dir.join("data").display()
    );
    std::fs::write(&cfg, text).unwrap();
    let out = bin().arg("collect").arg("--config").arg(&cfg).arg("--run-dir").arg(dir.join("collect")).output();
    assert_exit(&out.unwrap(), 0);
}

/// A 3-epoch COMBO config on that dataset (hidden [16, 16], 100 steps an epoch).
pub(super) fn config(dir: &Path) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"combo\"\nseed = 4\ndevice = \"cpu\"\n\
         data_dir = \"{}\"\nlog_interval = 25\ncheckpoint_interval = 100\nkeep_last = 5\n\n\
         [dataset]\nenv = \"invertedpendulum\"\nfiles = [\"missing-v2.hdf5\", \"invertedpendulum-random.hdf5\"]\n\n\
         [dynamics]\nhidden = [16, 16]\nweight_decays = [2.5e-5, 5e-5, 1e-4]\nmax_epochs = 3\n\n\
         [combo]\nhidden = [16, 16]\nnum_repeat_actions = 3\n\n\
         [train]\nepochs = 3\nsteps_per_epoch = 100\neval_episodes = 2\nrollout_freq = 100\nrollout_batch = 300\n",
        dir.join("data").display()
    );
    let path = dir.join("offline.toml");
    std::fs::write(&path, text).unwrap();
    path
}

pub(super) fn offline(config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg("offline").arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

fn final_model(run_dir: &Path) -> Vec<u8> {
    std::fs::read(run_dir.join("ckpt/step_0000000300/model.safetensors")).unwrap()
}

#[test]
fn offline_writes_its_artifacts_resumes_exactly_and_reuses_a_model() {
    let dir = scratch("offline");
    dataset(&dir);
    let cfg = config(&dir);
    let first = dir.join("first");
    let out = offline(&cfg, &first, &[]);
    assert_exit(&out, 0);
    for file in ["dynamics.safetensors", "dynamics.csv", "eval.csv", "progress.csv", "config.toml", "meta.json"] {
        assert!(first.join(file).is_file(), "{file} missing");
    }
    let dynamics_csv = std::fs::read_to_string(first.join("dynamics.csv")).unwrap();
    assert_eq!(dynamics_csv.lines().count(), 1 + 3, "three dynamics epochs:\n{dynamics_csv}");
    let eval = std::fs::read_to_string(first.join("eval.csv")).unwrap();
    assert_eq!(eval.lines().count(), 1 + 3 * 2, "an evaluation of two episodes per epoch:\n{eval}");
    let seeds: Vec<&str> = eval.lines().skip(1).map(|l| l.rsplit(',').next().unwrap()).collect();
    assert!(seeds[0].parse::<u64>().is_ok() && seeds.iter().all(|&s| s == seeds[0]), "eval.csv seeds {seeds:?}");
    let progress = std::fs::read_to_string(first.join("progress.csv")).unwrap();
    let header = progress.lines().next().unwrap();
    assert!(header.contains("losses/cql") && header.contains("losses/dynamics_holdout"), "{header}");
    let model = final_model(&first);
    let metrics = std::fs::read_to_string(first.join("metrics.jsonl")).unwrap();

    // Resume the same run from step 100: the same networks, and the same log rows (fixed clock).
    let out = offline(&cfg, &first, &["--resume", first.join("ckpt/step_0000000100").to_str().unwrap()]);
    assert_exit(&out, 0);
    assert!(!stderr(&out).contains("training the dynamics"), "the saved model is reused on resume");
    assert!(final_model(&first) == model, "a resumed run ends with the same networks");
    assert_eq!(std::fs::read_to_string(first.join("metrics.jsonl")).unwrap(), metrics);

    // A new run on the first run's model trains no ensemble and ends where the first did.
    let second = dir.join("second");
    let out = offline(&cfg, &second, &["--dynamics", first.join("dynamics.safetensors").to_str().unwrap()]);
    assert_exit(&out, 0);
    let err = stderr(&out);
    assert!(err.contains("dynamics from") && !err.contains("training the dynamics"), "{err}");
    assert!(final_model(&second) == model, "the same model and seed give the same agent");
}

#[test]
fn policy_action_rollouts_run_to_the_end() {
    let dir = scratch("offline-policy-rollouts");
    dataset(&dir);
    let cfg = config(&dir);
    let run = dir.join("run");
    let sets = ["train.uniform_rollout=false", "train.epochs=2", "dynamics.max_epochs=1"];
    let extra: Vec<&str> = sets.iter().flat_map(|s| ["--set", *s]).collect();
    let out = offline(&cfg, &run, &extra);
    assert_exit(&out, 0);
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    assert_eq!(eval.lines().count(), 1 + 2 * 2, "two evaluations of two episodes:\n{eval}");
}

#[test]
fn a_missing_dataset_names_the_files_and_the_fix() {
    let dir = scratch("offline-missing");
    let out = offline(&config(&dir), &dir.join("run"), &[]);
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("missing-v2.hdf5") && err.contains("invertedpendulum-random.hdf5"), "{err}");
    assert!(err.contains("relce-gpu collect"), "{err}");
}
