//! A start that fails before its first step leaves nothing behind (issue 23, 7): a plain retry
//! reuses the run directory, and `--resume auto` with the fixed config starts the run. The failure
//! here comes after the run is opened: `collect` refuses to replace an existing dataset.

use std::path::{Path, PathBuf};

use super::{assert_exit, bin, scratch, stderr};

/// A collection of 60 random transitions into `root/data`, whose dataset file is already there.
fn config_with_existing_dataset(root: &Path) -> PathBuf {
    let data = root.join("data");
    std::fs::create_dir_all(&data).unwrap();
    std::fs::write(data.join("invertedpendulum-random.hdf5"), "an earlier dataset").unwrap();
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\nseed = 3\ndevice = \"cpu\"\ndata_dir = \"{}\"\n\
         runs_root = \"{}\"\n\n[collect]\ndatasets = [\"random\"]\ntransitions = 60\nrollout_envs = 2\n",
        data.display(),
        root.join("runs").display()
    );
    let path = root.join("collect.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn collect(config: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg("collect").arg("--config").arg(config).args(extra).output().unwrap()
}

#[track_caller]
fn assert_refused_dataset(out: &std::process::Output) {
    assert_exit(out, 2);
    assert!(stderr(out).contains("invertedpendulum-random.hdf5` exists"), "{}", stderr(out));
}

#[test]
fn after_a_failed_start_a_plain_retry_reuses_the_run_dir() {
    let root = scratch("failed-start-retry");
    let cfg = config_with_existing_dataset(&root);
    let run = root.join("run");
    let run_dir = ["--run-dir", run.to_str().unwrap()];
    assert_refused_dataset(&collect(&cfg, &run_dir));
    std::fs::remove_file(root.join("data/invertedpendulum-random.hdf5")).unwrap();
    assert_exit(&collect(&cfg, &run_dir), 0);
    assert!(run.join("ckpt").is_dir() && run.join("progress.csv").is_file());
}

#[test]
fn after_a_failed_start_resume_auto_with_the_fixed_config_starts_the_run() {
    let root = scratch("failed-start-resume");
    let cfg = config_with_existing_dataset(&root);
    let run = root.join("run");
    assert_refused_dataset(&collect(&cfg, &["--run-dir", run.to_str().unwrap()]));
    let out =
        collect(&cfg, &["--run-dir", run.to_str().unwrap(), "--resume", "auto", "--set", "collect.overwrite=true"]);
    assert_exit(&out, 0);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("overwrite = true"), "{config}");
}

#[test]
fn a_failed_start_in_an_automatic_run_dir_leaves_nothing_behind() {
    let root = scratch("failed-start-auto");
    let cfg = config_with_existing_dataset(&root);
    assert_refused_dataset(&collect(&cfg, &[]));
    let runs: Vec<_> =
        std::fs::read_dir(root.join("runs")).map(|d| d.flatten().map(|e| e.path()).collect()).unwrap_or_default();
    assert!(runs.is_empty(), "left behind: {runs:?}");
    assert_exit(&collect(&cfg, &["--set", "collect.overwrite=true"]), 0);
    assert_eq!(std::fs::read_dir(root.join("runs")).unwrap().count(), 1);
}
