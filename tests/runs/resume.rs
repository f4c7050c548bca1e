//! Resume: a run stopped by SIGTERM writes a checkpoint and exits 3, and resumed it ends with the
//! same bytes as an uninterrupted run (weights, state, every log file); NaN/inf stops with exit 4 and
//! keeps the last good checkpoint; a run directory is never silently reused or resumed with another
//! config.

use std::process::Stdio;

use relce_gpu::run::checkpoint::{self, Checkpoint};

use super::{assert_exit, assert_runs_identical, bin, run_toy, scratch, stderr, toy_command, toy_config, wait_for};

#[test]
fn sigterm_checkpoints_exits_3_and_resume_is_bit_identical() {
    let root = scratch("resume-sigterm");
    // 4 ms per step: the run lasts about half a second, long enough to be signalled mid-way.
    let cfg = toy_config(&root, "step_sleep_ms = 4\nbuffer_len = 1000");
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &[]), 0);
    let reference = root.join("reference");
    std::fs::rename(&dir, &reference).unwrap();

    let mut child = toy_command(&cfg, &dir, &[]).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    assert!(wait_for(&dir.join("ckpt/step_0000000020"), &mut child), "the run ended before its first checkpoint");
    let kill = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    assert_exit(&out, 3);
    let err = stderr(&out);
    let step: u64 = err
        .split("interrupted by SIGTERM at step ")
        .nth(1)
        .and_then(|rest| rest.split(';').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no interruption message in: {err}"));
    assert!((20..120).contains(&step), "stopped at step {step}");
    let stopped = Checkpoint::load(&dir.join(format!("ckpt/step_{step:010}"))).unwrap();
    assert_eq!(stopped.step, step);
    let rows = std::fs::read_to_string(dir.join("progress.csv")).unwrap().lines().count() as u64 - 1;
    assert_eq!(rows, step / 5, "the logs stop at the interrupted step");

    // Resume from the run directory alone (its config.toml), as a requeued Slurm job would.
    let out = bin().arg("toy").arg("--resume").arg(&dir).output().unwrap();
    assert_exit(&out, 0);
    assert_runs_identical(&reference, &dir, 120);
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["resumes"].as_array().unwrap().len(), 1);
    assert_eq!(meta["resumes"][0]["step"], step);
}

#[test]
fn resume_from_an_older_checkpoint_rewrites_the_same_future() {
    let root = scratch("resume-older");
    let cfg = toy_config(&root, "");
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &["--set", "run.keep_last=10"]), 0);
    let reference = root.join("reference");
    std::fs::rename(&dir, &reference).unwrap();
    assert_exit(&run_toy(&cfg, &dir, &["--set", "run.keep_last=10"]), 0);
    // Go back to step 40: later checkpoints are dropped, logs are cut back, and the rest is redone.
    let out = bin().arg("toy").arg("--resume").arg(dir.join("ckpt/step_0000000040")).output().unwrap();
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("newer than the one resumed from"), "{}", stderr(&out));
    assert_runs_identical(&reference, &dir, 120);
}

#[test]
fn nan_stops_with_exit_4_naming_metric_and_step_and_keeps_the_last_good_checkpoint() {
    let root = scratch("resume-nan");
    let cfg = toy_config(&root, "lr = 50.0");
    let dir = root.join("run");
    let out = run_toy(&cfg, &dir, &["--set", "run.checkpoint_interval=5"]);
    assert_exit(&out, 4);
    let err = stderr(&out);
    let step: u64 = err
        .split("`losses/toy` is ")
        .nth(1)
        .and_then(|rest| rest.split(" at step ").nth(1))
        .and_then(|rest| rest.split(';').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no divergence message naming losses/toy and a step in: {err}"));
    let ckpts = checkpoint::list(&dir.join("ckpt")).unwrap();
    let (last_step, last_dir) = ckpts.last().cloned().expect("a checkpoint before the divergence");
    assert!(last_step < step && step - last_step <= 5, "last checkpoint {last_step}, diverged at {step}");
    assert!(err.contains(&format!("Last good checkpoint: `{}`", last_dir.display())), "{err}");
    let c = Checkpoint::load(&last_dir).unwrap();
    assert!(c.tensor("toy.weight", &[16]).unwrap().iter().all(|v| v.is_finite()));
}

#[test]
fn an_existing_run_dir_needs_resume_and_the_same_config() {
    let root = scratch("resume-guard");
    let cfg = toy_config(&root, "");
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &[]), 0);
    let out = run_toy(&cfg, &dir, &[]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("--resume auto"), "{}", stderr(&out));
    let out = run_toy(&cfg, &dir, &["--resume", "auto", "--set", "toy.lr=0.3"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("`toy.lr` was 0.1, now 0.3"), "{}", stderr(&out));
    // A different device is allowed (bit-identity then holds only on the same backend).
    let out = run_toy(&cfg, &dir, &["--resume", "auto", "--device", "cpu"]);
    assert_exit(&out, 0);
    let out = bin().args(["toy", "--resume", "/nonexistent/dir"]).output().unwrap();
    assert_exit(&out, 2);
}

#[test]
fn a_hand_edited_config_toml_is_refused_against_the_checkpoints_config() {
    let root = scratch("resume-edited");
    let cfg = toy_config(&root, "");
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &[]), 0);
    let config = dir.join("config.toml");
    let original = std::fs::read_to_string(&config).unwrap();
    assert!(original.contains("seed = 7\n"), "{original}");
    let resume = || bin().arg("toy").arg("--resume").arg("auto").arg("--run-dir").arg(&dir).output().unwrap();

    std::fs::write(&config, original.replace("seed = 7\n", "seed = 8\n")).unwrap();
    let out = resume();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("config.toml differs from the one checkpoint step_0000000120 was written with"), "{err}");
    assert!(err.contains("`run.seed` was 7, now 8"), "{err}");

    std::fs::write(&config, &original).unwrap();
    assert_exit(&resume(), 0);

    // A checkpoint of an older relce-gpu records no config: it resumes without the check.
    let state = dir.join("ckpt/step_0000000120/state.json");
    let mut json: serde_json::Value = serde_json::from_slice(&std::fs::read(&state).unwrap()).unwrap();
    assert!(json.as_object_mut().unwrap().remove("config").is_some(), "state.json records the config");
    std::fs::write(&state, serde_json::to_string_pretty(&json).unwrap()).unwrap();
    std::fs::write(&config, original.replace("seed = 7\n", "seed = 8\n")).unwrap();
    assert_exit(&resume(), 0);
}
