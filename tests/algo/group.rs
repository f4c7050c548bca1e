//! Seed groups (issue 27): each seed of a group writes what the same seed writes alone, bit for bit
//! (`eval.csv`, `progress.csv` with the fixed clock, every checkpoint's tensors, collect's dataset) for
//! SAC (`collect`), COMBO (`offline`) and ReLCE, on the cpu backend (groups of 3) and on the software
//! adapter (groups of 2, the adapter being slow); a
//! group stopped by SIGTERM and resumed equals the uninterrupted group; a seed that fails leaves the
//! others going, and the group's exit status and `group.json` say which.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::runs::{assert_exit, assert_same_bytes, bin, scratch, stderr};

/// A 600-step SAC collection (hidden [16, 16]) of the pendulum's replay dataset.
fn collect_config(dir: &Path) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\nseed = 0\ndevice = \"cpu\"\ndata_dir = \"{}\"\n\
         checkpoint_interval = 300\nlog_interval = 100\n\n\
         [collect]\ndatasets = [\"replay\"]\ntrain_steps = 600\nwarmup_steps = 300\neval_interval = 300\n\
         eval_episodes = 1\nrollout_envs = 2\n\n[sac]\nhidden = [16, 16]\nbatch = 32\n",
        dir.join("data").display()
    );
    let path = dir.join("collect.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn job(command: &str, config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg(command).arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

/// Every file under `dir` (relative paths, sorted).
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() { todo.push(p) } else { out.push(p.strip_prefix(dir).unwrap().to_path_buf()) }
        }
    }
    out.sort();
    out
}

/// The files of a run that must not depend on whether it ran alone or in a group: the logs with the
/// fixed clock and every checkpoint's tensors (`state.json` names the run directory).
fn compared(run: &Path) -> Vec<PathBuf> {
    let kept = |p: &PathBuf| {
        let name = p.file_name().unwrap().to_string_lossy();
        ["eval.csv", "progress.csv", "final_eval.csv", "dynamics.csv"].contains(&name.as_ref())
            || name.ends_with(".safetensors")
    };
    files(run).into_iter().filter(kept).collect()
}

/// The seed's run in `group` holds the same compared files as `alone`, byte for byte.
pub(super) fn assert_same_run(alone: &Path, member: &Path) {
    let (a, m) = (compared(alone), compared(member));
    assert!(a.iter().any(|p| p.ends_with("eval.csv")), "no eval.csv in {}", alone.display());
    assert!(a.iter().any(|p| p.to_string_lossy().contains("ckpt/")), "no checkpoint in {}", alone.display());
    assert_eq!(a, m, "{} and {} hold different files", alone.display(), member.display());
    for f in &a {
        assert_same_bytes(&alone.join(f), &member.join(f));
    }
}

/// The statuses of `group.json`'s members, in seed order.
fn statuses(group: &Path) -> Vec<(u64, String)> {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(group.join("group.json")).unwrap()).unwrap();
    v["members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| (m["seed"].as_u64().unwrap(), m["status"].as_str().unwrap().to_string()))
        .collect()
}

fn finished(seeds: &[u64]) -> Vec<(u64, String)> {
    seeds.iter().map(|&s| (s, "finished".to_string())).collect()
}

#[test]
fn sac_combo_and_relce_groups_of_3_write_what_each_seed_writes_alone_on_cpu() {
    let dir = scratch("group-cpu");
    // SAC: collect's behaviour policy, its checkpoints and its dataset (in each seed's own directory).
    let cfg = collect_config(&dir);
    assert_exit(&job("collect", &cfg, &dir.join("collect-alone"), &["--seed", "1"]), 0);
    let out = job("collect", &cfg, &dir.join("collect-group"), &["--seeds", "0..3"]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("s2: "), "a group's lines name their seed:\n{}", stderr(&out));
    assert_eq!(statuses(&dir.join("collect-group")), finished(&[0, 1, 2]));
    let member = dir.join("collect-group/s1");
    assert!(member.join("data/invertedpendulum-replay.hdf5").is_file(), "each seed writes its own dataset");
    assert_same_bytes(
        &dir.join("data/invertedpendulum-replay.hdf5"),
        &member.join("data/invertedpendulum-replay.hdf5"),
    );
    assert_same_run(&dir.join("collect-alone"), &member);

    // COMBO on the dataset the seed alone wrote: dynamics ensemble, rollouts, updates, evaluations.
    super::offline::dataset(&dir);
    let offline = super::offline::config(&dir);
    let short = ["--set", "train.epochs=2", "--set", "dynamics.max_epochs=2"];
    assert_exit(&job("offline", &offline, &dir.join("combo-alone"), &[&short[..], &["--seed", "2"]].concat()), 0);
    assert_exit(&job("offline", &offline, &dir.join("combo-group"), &[&short[..], &["--seeds", "1..=3"]].concat()), 0);
    assert_eq!(statuses(&dir.join("combo-group")), finished(&[1, 2, 3]));
    assert_same_run(&dir.join("combo-alone"), &dir.join("combo-group/s2"));

    // ReLCE from that COMBO run.
    let relce = super::relce::relce_config(&dir, &dir.join("combo-alone"));
    let steps = ["--set", "online.total_steps=800", "--set", "online.eval_every=400"];
    assert_exit(&job("relce", &relce, &dir.join("relce-alone"), &[&steps[..], &["--seed", "0"]].concat()), 0);
    assert_exit(&job("relce", &relce, &dir.join("relce-group"), &[&steps[..], &["--seeds", "0,4,9"]].concat()), 0);
    assert_eq!(statuses(&dir.join("relce-group")), finished(&[0, 4, 9]));
    assert_same_run(&dir.join("relce-alone"), &dir.join("relce-group/s0"));
    // Different seeds do differ: the comparison can fail.
    let eval = |p: &str| std::fs::read(dir.join(p).join("eval.csv")).unwrap();
    assert_ne!(eval("relce-group/s0"), eval("relce-group/s4"));
}

#[test]
fn sac_combo_and_relce_groups_on_the_software_adapter_write_what_each_seed_writes_alone_there() {
    let dir = scratch("group-software");
    let software = ["--device", "software"];
    let cfg = collect_config(&dir);
    let short = [&software[..], &["--set", "collect.train_steps=350", "--set", "collect.warmup_steps=300"]].concat();
    assert_exit(&job("collect", &cfg, &dir.join("collect-alone"), &[&short[..], &["--seed", "1"]].concat()), 0);
    assert_exit(&job("collect", &cfg, &dir.join("collect-group"), &[&short[..], &["--seeds", "0..2"]].concat()), 0);
    assert_same_run(&dir.join("collect-alone"), &dir.join("collect-group/s1"));

    super::offline::dataset(&dir);
    let offline = super::offline::config(&dir);
    let one_epoch = [
        &software[..],
        &["--set", "train.epochs=1", "--set", "train.steps_per_epoch=30", "--set", "dynamics.max_epochs=1"],
    ]
    .concat();
    assert_exit(&job("offline", &offline, &dir.join("combo-alone"), &[&one_epoch[..], &["--seed", "5"]].concat()), 0);
    assert_exit(
        &job("offline", &offline, &dir.join("combo-group"), &[&one_epoch[..], &["--seeds", "4,5"]].concat()),
        0,
    );
    assert_same_run(&dir.join("combo-alone"), &dir.join("combo-group/s5"));

    let relce = super::relce::relce_config(&dir, &dir.join("combo-alone"));
    let set = ["--device", "software", "--set", "online.total_steps=300", "--set", "online.eval_every=150"];
    assert_exit(&job("relce", &relce, &dir.join("alone"), &[&set[..], &["--seed", "2"]].concat()), 0);
    assert_exit(&job("relce", &relce, &dir.join("group"), &[&set[..], &["--seeds", "2..4"]].concat()), 0);
    assert_eq!(statuses(&dir.join("group")), finished(&[2, 3]));
    assert_same_run(&dir.join("alone"), &dir.join("group/s2"));
}

#[test]
fn a_group_stopped_by_sigterm_and_resumed_equals_the_uninterrupted_group() {
    let dir = scratch("group-resume");
    super::offline::dataset(&dir);
    let offline = super::offline::config(&dir);
    assert_exit(&job("offline", &offline, &dir.join("combo"), &["--set", "train.epochs=1"]), 0);
    let relce = super::relce::relce_config(&dir, &dir.join("combo"));
    let set = ["--seeds", "0..2", "--set", "online.total_steps=1500"];
    assert_exit(&job("relce", &relce, &dir.join("whole"), &set), 0);

    let group = dir.join("stopped");
    let mut child = bin()
        .arg("relce")
        .arg("--config")
        .arg(&relce)
        .arg("--run-dir")
        .arg(&group)
        .args(set)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Once both seeds have a checkpoint, and before either finished.
    let has_checkpoint = |s: &str| std::fs::read_dir(group.join(s).join("ckpt")).is_ok_and(|mut d| d.next().is_some());
    let start = Instant::now();
    while !(has_checkpoint("s0") && has_checkpoint("s1")) {
        assert!(start.elapsed() < Duration::from_secs(120), "no checkpoints in {}", group.display());
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(3), "a stopped group exits 3");
    let stopped = statuses(&group);
    assert!(stopped.iter().all(|(_, s)| s == "interrupted"), "{stopped:?}");

    let out = bin().arg("relce").arg("--resume").arg(&group).output().unwrap();
    assert_exit(&out, 0);
    assert_eq!(statuses(&group), finished(&[0, 1]));
    for seed in ["s0", "s1"] {
        // The stop may have written a checkpoint of its own (at an episode end past the signal),
        // which the uninterrupted run does not have; everything else is the same, byte for byte.
        let stopped = group.join(seed);
        let (whole, resumed) = (compared(&dir.join("whole").join(seed)), compared(&stopped));
        let extra: Vec<&PathBuf> = resumed.iter().filter(|p| !whole.contains(p)).collect();
        let steps: std::collections::BTreeSet<_> = extra.iter().map(|p| p.parent().unwrap()).collect();
        assert!(
            steps.len() <= 1 && steps.iter().all(|s| s.starts_with("ckpt")),
            "{seed}: beyond the stop's checkpoint the resumed run has {extra:?}"
        );
        assert!(whole.iter().all(|p| resumed.contains(p)), "{seed}: the resumed run lacks files of the whole one");
        for f in &whole {
            assert_same_bytes(&dir.join("whole").join(seed).join(f), &stopped.join(f));
        }
    }
}

#[test]
fn a_seed_that_fails_leaves_the_others_going_and_the_group_names_it() {
    let dir = scratch("group-failure");
    let cfg = crate::runs::toy_config(&dir, "");
    let group = dir.join("group");
    // Seed 1's directory holds a file of no run: that seed is refused, the others run.
    std::fs::create_dir_all(group.join("s1")).unwrap();
    std::fs::write(group.join("s1/notes.txt"), "mine").unwrap();
    let out = crate::runs::run_toy(&cfg, &group, &["--seeds", "0..3"]);
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("1 of the group") && err.contains("seed 1:") && err.contains("no config.toml"), "{err}");
    assert_eq!(statuses(&group), vec![(0, "finished".into()), (1, "failed".into()), (2, "finished".into())]);
    assert_eq!(std::fs::read_to_string(group.join("s1/notes.txt")).unwrap(), "mine");

    // A config error is said once, exits 2 and leaves no group directory.
    let bad = dir.join("bad");
    let out = crate::runs::run_toy(&cfg, &bad, &["--seeds", "0..3", "--set", "toy.stepz=3"]);
    assert_exit(&out, 2);
    assert_eq!(stderr(&out).matches("unknown field `stepz`").count(), 1, "{}", stderr(&out));
    assert!(!bad.exists(), "a group that never started leaves nothing");
    // Seeds must be distinct; a second fresh start of a group is refused, naming --resume.
    assert_exit(&crate::runs::run_toy(&cfg, &dir.join("x"), &["--seeds", "1,1"]), 2);
    let again = crate::runs::run_toy(&cfg, &group, &["--seeds", "0..3"]);
    assert_exit(&again, 2);
    assert!(stderr(&again).contains("--resume auto"), "{}", stderr(&again));
    // Other seeds in a group's directory are refused, naming both groups, and change nothing.
    let before = std::fs::read_to_string(group.join("group.json")).unwrap();
    let other = crate::runs::run_toy(&cfg, &group, &["--seeds", "0..4", "--resume", "auto"]);
    assert_exit(&other, 2);
    assert!(stderr(&other).contains("seeds [0, 1, 2], not of toy toy seeds [0, 1, 2, 3]"), "{}", stderr(&other));
    assert_eq!(std::fs::read_to_string(group.join("group.json")).unwrap(), before);
}

/// Overwrites every tensor value of a checkpoint's `model.safetensors` with NaN (the header stays).
fn poison(checkpoint: &Path) {
    let path = checkpoint.join("model.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    for value in bytes[8 + header..].chunks_exact_mut(4) {
        value.copy_from_slice(&f32::NAN.to_le_bytes());
    }
    std::fs::write(&path, bytes).unwrap();
}

#[test]
fn a_seed_that_diverges_stops_with_its_message_while_the_others_finish() {
    let dir = scratch("group-nan");
    let cfg = crate::runs::toy_config(&dir, "step_sleep_ms = 5");
    let group = dir.join("group");
    let mut child = crate::runs::toy_command(&cfg, &group, &["--seeds", "0..3"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let newest = |s: &str| {
        let mut steps: Vec<PathBuf> = std::fs::read_dir(group.join(s).join("ckpt"))
            .map(|d| d.flatten().map(|e| e.path()).filter(|p| p.join("state.json").is_file()).collect())
            .unwrap_or_default();
        steps.sort();
        steps.pop()
    };
    let start = Instant::now();
    while ["s0", "s1", "s2"].iter().any(|s| newest(s).is_none()) {
        assert!(start.elapsed() < Duration::from_secs(60), "no checkpoints in {}", group.display());
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    assert_eq!(child.wait().unwrap().code(), Some(3));
    // Seed 1 goes on from parameters that are NaN: it diverges at its first log row.
    poison(&newest("s1").unwrap());
    // As for a run alone, `--resume auto --run-dir DIR` needs no config: the group's file names it.
    let out = bin().arg("toy").arg("--run-dir").arg(&group).args(["--resume", "auto"]).output().unwrap();
    assert_exit(&out, 4);
    let err = stderr(&out);
    assert!(err.contains("1 of the group") && err.contains("seed 1: `losses/toy` is NaN"), "{err}");
    assert_eq!(statuses(&group), vec![(0, "finished".into()), (1, "diverged".into()), (2, "finished".into())]);
    assert!(group.join("s0/ckpt/step_0000000120").is_dir() && group.join("s2/ckpt/step_0000000120").is_dir());
    // Another job's command refuses the group, naming the right one.
    let other = bin().arg("relce").arg("--resume").arg(&group).output().unwrap();
    assert_exit(&other, 2);
    assert!(stderr(&other).contains("relce-gpu toy --resume"), "{}", stderr(&other));
}

#[test]
fn bench_with_seeds_measures_each_group_size_over_one_window_and_refuses_what_it_cannot() {
    let bench = |extra: &[&str]| {
        bin()
            .args(["bench", "sac-update", "--device", "cpu", "--batch", "32", "--hidden", "16,16", "--seconds", "0.2"])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = bench(&["--seeds", "1,3", "--json"]);
    assert_exit(&out, 0);
    let records: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(records.iter().map(|r| r["seeds"].as_u64().unwrap()).collect::<Vec<_>>(), [1, 3]);
    for r in &records {
        let (total, per_seed, seeds) = (
            r["steps_per_s"].as_f64().unwrap(),
            r["per_seed_steps_per_s"].as_f64().unwrap(),
            r["seeds"].as_f64().unwrap(),
        );
        assert!(r["steps"].as_u64().unwrap() > 0 && r["seconds"].as_f64().unwrap() >= 0.2, "{r}");
        assert!((total - per_seed * seeds).abs() < 1e-6 * total, "{r}");
    }
    assert!(records[0]["vs_one_seed"].is_null() && records[1]["vs_one_seed"].as_f64().is_some_and(|x| x > 0.0));
    let text = bench(&["--seeds", "2"]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("sac-update E = 2: "), "{}", stderr(&text));
    for bad in [&["--seeds", "0"][..], &["--seeds", "1", "--profile"]] {
        assert_exit(&bench(bad), 2);
    }
}
