//! Checkpoints: round trip, keep-last-N plus best, refusal of non-finite tensors, replacing a
//! checkpoint of the same step (and recovering when the writer died mid-replacement), and a child
//! process killed with SIGKILL at random moments while it writes checkpoints, which must leave the
//! previous checkpoint loadable and, resumed, end bit-identical to an uninterrupted run.

use std::path::Path;
use std::process::Stdio;

use relce_gpu::Error;
use relce_gpu::run::checkpoint::{self, Checkpoint, FORMAT_VERSION, Snapshot};
use relce_gpu::run::log::LogOffsets;
use relce_gpu::run::{Checkpointable, Run, RunRequest};

use super::{TestRng, assert_exit, assert_runs_identical, bin, run_toy, scratch, toy_command, toy_config};

fn offsets() -> LogOffsets {
    LogOffsets { progress: 10, metrics: 20, eval: 30, events: Some(40) }
}

fn snapshot(x: f32) -> Snapshot {
    let mut s = Snapshot::new(&serde_json::json!({ "counter": 3, "rng": { "key": [1, 2], "counter": 99 } })).unwrap();
    s.tensor("actor.l0.weight", &[2, 3], &[x, 1.0, 2.0, 3.0, 4.0, 5.0]);
    s.tensor("actor.l0.bias", &[2], &[-1.0, 1.5]);
    s.buffer("replay.obs", &[4], &[0.5; 4]);
    s
}

#[test]
fn checkpoint_round_trips_tensors_buffers_and_state() {
    let root = scratch("ckpt-roundtrip").join("ckpt");
    let dir = checkpoint::write(&root, 42, Some(7.5), &offsets(), &snapshot(0.25), true, None).unwrap();
    assert_eq!(dir.file_name().unwrap(), "step_0000000042");
    let c = Checkpoint::load(&dir).unwrap();
    assert_eq!((c.step, c.eval_score, &c.logs), (42, Some(7.5), &offsets()));
    assert_eq!(c.tensor("actor.l0.weight", &[2, 3]).unwrap(), [0.25, 1.0, 2.0, 3.0, 4.0, 5.0]);
    assert_eq!(c.buffer("replay.obs", &[4]).unwrap(), [0.5; 4]);
    assert_eq!(c.tensor_names().collect::<Vec<_>>(), ["actor.l0.bias", "actor.l0.weight"]);
    let state: serde_json::Value = c.state().unwrap();
    assert_eq!(state["rng"]["counter"], 99);
    assert!(matches!(c.tensor("actor.l0.weight", &[3, 2]), Err(Error::Checkpoint { .. })), "shape is checked");
    assert!(matches!(c.tensor("critic.l0.weight", &[1]), Err(Error::Checkpoint { .. })));

    // Without buffers, none are written, and asking for one says why.
    let dir = checkpoint::write(&root, 43, None, &offsets(), &snapshot(0.25), false, None).unwrap();
    let c = Checkpoint::load(&dir).unwrap();
    assert!(!dir.join("buffers.safetensors").exists());
    assert!(matches!(c.buffer("replay.obs", &[4]), Err(Error::Checkpoint { .. })));
}

#[test]
fn checkpoint_of_another_format_version_is_refused() {
    let root = scratch("ckpt-version").join("ckpt");
    let dir = checkpoint::write(&root, 1, None, &offsets(), &snapshot(0.0), true, None).unwrap();
    let state = dir.join("state.json");
    let original = std::fs::read_to_string(&state).unwrap();
    assert!(original.contains(&format!("\"format_version\": {FORMAT_VERSION}")), "{original}");
    let with_version = |v: u32| {
        original.replace(&format!("\"format_version\": {FORMAT_VERSION}"), &format!("\"format_version\": {v}"))
    };
    std::fs::write(&state, with_version(99)).unwrap();
    let err = Checkpoint::load(&dir).unwrap_err().to_string();
    assert!(err.contains("format version 99") && err.contains("reads 1 to 2"), "{err}");
    // Version 1 (frozen parameters still carried zero Adam moments) stays readable.
    std::fs::write(&state, with_version(1)).unwrap();
    assert!(Checkpoint::load(&dir).is_ok());
}

#[test]
fn prune_keeps_the_last_n_and_the_best() {
    let root = scratch("ckpt-prune").join("ckpt");
    for (step, score) in
        [(10, Some(1.0)), (20, Some(5.0)), (30, Some(2.0)), (40, Some(5.0)), (50, None), (60, Some(3.0))]
    {
        checkpoint::write(&root, step, score, &offsets(), &snapshot(0.0), false, None).unwrap();
    }
    let best = checkpoint::prune(&root, 2).unwrap();
    let left: Vec<u64> = checkpoint::list(&root).unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(left, [20, 50, 60], "last 2 plus the best (the earliest of tied scores)");
    assert_eq!(best.unwrap().file_name().unwrap(), "step_0000000020");
}

/// A checkpoint of a step that has one replaces it (collection checkpoints once per dataset at its
/// last step), hard-linking the files whose bytes did not change; a writer that died between moving
/// the old one aside and putting the new one in place leaves the old one, which the next open puts back.
#[test]
fn a_checkpoint_of_the_same_step_replaces_the_old_one() {
    use std::os::unix::fs::MetadataExt;
    let root = scratch("ckpt-replace").join("ckpt");
    let first = checkpoint::write(&root, 7, None, &offsets(), &snapshot(1.0), true, None).unwrap();
    let buffers_inode = std::fs::metadata(first.join("buffers.safetensors")).unwrap().ino();
    let mut changed = snapshot(2.0);
    changed.state = serde_json::json!({ "written": ["random", "replay"] });
    let second = checkpoint::write(&root, 7, Some(4.0), &offsets(), &changed, true, None).unwrap();
    assert_eq!(first, second);
    let c = Checkpoint::load(&second).unwrap();
    assert_eq!(c.tensor("actor.l0.weight", &[2, 3]).unwrap()[0], 2.0, "the new weights");
    assert_eq!(c.eval_score, Some(4.0));
    assert_eq!(c.state::<serde_json::Value>().unwrap()["written"][1], "replay", "the new state");
    let buffers = std::fs::metadata(second.join("buffers.safetensors")).unwrap();
    assert_eq!(
        (buffers.ino(), buffers.nlink()),
        (buffers_inode, 1),
        "the unchanged buffers were linked, not rewritten"
    );
    assert_eq!(entries(&root), ["step_0000000007"], "nothing left aside");

    // Died after moving the old one aside (`step_7` missing): the next open puts it back.
    let aside = root.join("step_0000000007");
    let replaced = root.join(".replaced-step_0000000007-4242");
    std::fs::rename(&aside, &replaced).unwrap();
    std::fs::create_dir(root.join(".tmp-step_0000000007-4242")).unwrap();
    checkpoint::remove_stale_temporaries(&root).unwrap();
    assert_eq!(entries(&root), ["step_0000000007"]);
    assert_eq!(Checkpoint::load(&aside).unwrap().eval_score, Some(4.0), "the old one, whole");

    // Died after the new one was in place: the one left aside is removed.
    checkpoint::write(&root, 8, None, &offsets(), &snapshot(3.0), true, None).unwrap();
    let stale = root.join(".replaced-step_0000000008-4242");
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join("state.json"), "{}").unwrap();
    checkpoint::remove_stale_temporaries(&root).unwrap();
    assert_eq!(entries(&root), ["step_0000000007", "step_0000000008"]);
    assert_eq!(
        Checkpoint::load(&root.join("step_0000000008")).unwrap().tensor("actor.l0.weight", &[2, 3]).unwrap()[0],
        3.0
    );
}

struct Bad;

impl Checkpointable for Bad {
    fn snapshot(&mut self, _: bool) -> relce_gpu::Result<Snapshot> {
        let mut s = Snapshot::new(&0u32)?;
        s.tensor("critic1.l2.bias", &[3], &[0.0, f32::NAN, 1.0]);
        Ok(s)
    }
}

#[test]
fn a_non_finite_parameter_is_never_checkpointed() {
    let root = scratch("ckpt-nan");
    let cfg = toy_config(&root, "");
    let run_dir = root.join("run");
    let args = RunRequest {
        config: Some(cfg),
        overrides: vec![relce_gpu::run::Override::string(
            "run.run_dir",
            &run_dir.to_string_lossy(),
            "--run-dir".into(),
        )],
        run_dir: Some(run_dir),
        ..RunRequest::default()
    };
    let (mut run, ckpt) = Run::<relce_gpu::toy::ToyConfig>::open(&args, Default::default(), &[]).unwrap();
    assert!(ckpt.is_none());
    match run.checkpoint(5, &mut Bad) {
        Err(Error::Diverged { metric, step, value, last_good }) => {
            assert_eq!((metric.as_str(), step, last_good), ("critic1.l2.bias", 5, None));
            assert!(value.is_nan());
        }
        other => panic!("expected Diverged, got {other:?}"),
    }
    assert!(checkpoint::list(&root.join("run/ckpt")).unwrap().is_empty());
}

/// Kills the toy job with SIGKILL at random moments while a checkpoint is being written, several
/// times over one run; after each kill the newest complete checkpoint must load, and the run resumed
/// after the last kill must end with the same bytes as one that was never killed.
#[test]
fn sigkill_during_checkpoint_writes_leaves_the_previous_checkpoint_loadable() {
    let root = scratch("ckpt-sigkill");
    // 2 Mi f32 of buffer (8 MiB) per checkpoint, every 10 steps: most of the run is checkpoint writing.
    let cfg = toy_config(&root, "buffer_len = 2097152");
    let set = ["--set", "run.checkpoint_interval=10", "--set", "toy.steps=100"];
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &set), 0);
    let reference = root.join("reference");
    std::fs::rename(&dir, &reference).unwrap();

    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64 | 1;
    eprintln!("sigkill test: random seed {seed}");
    let mut rng = TestRng(seed);
    let (mut kills, mut mid_write) = (0, 0);
    for round in 0..6 {
        let mut child = toy_command(&cfg, &dir, &set)
            .args(["--resume", "auto"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // Wait until this process has started checkpointing (any new entry under ckpt/), then let a
        // random 0–80 ms pass (about one checkpoint's writing time here): most of that time goes to writing the 8 MiB checkpoints.
        let before = entries(&dir.join("ckpt"));
        let started = loop {
            if child.try_wait().unwrap().is_some() {
                break false;
            }
            if entries(&dir.join("ckpt")) != before {
                break true;
            }
            std::thread::sleep(std::time::Duration::from_micros(100));
        };
        if !started {
            eprintln!("round {round}: the run finished before a kill");
            break;
        }
        std::thread::sleep(std::time::Duration::from_micros(rng.below(80_000)));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        kills += 1;
        if temporaries(&dir.join("ckpt"), ".tmp-") > 0 {
            mid_write += 1;
        }
        // The previous checkpoint (if any was complete) loads, with every tensor of the job.
        if let Some(latest) = checkpoint::latest(&dir.join("ckpt")).unwrap() {
            let c = Checkpoint::load(&latest)
                .unwrap_or_else(|e| panic!("round {round}: newest checkpoint does not load: {e}"));
            assert_eq!(c.tensor("toy.weight", &[16]).unwrap().len(), 16);
            assert_eq!(c.buffer("toy.buffer", &[2_097_152]).unwrap().len(), 2_097_152);
            for (step, d) in checkpoint::list(&dir.join("ckpt")).unwrap() {
                Checkpoint::load(&d).unwrap_or_else(|e| panic!("round {round}: checkpoint {step} does not load: {e}"));
            }
        }
    }
    eprintln!("sigkill test: {kills} kills, {mid_write} left a half-written checkpoint behind");
    assert!(kills >= 1, "no kill landed while a checkpoint was written");

    // Resume to the end: the result is the uninterrupted run's, byte for byte.
    let out = bin()
        .arg("toy")
        .arg("--config")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&dir)
        .args(set)
        .args(["--resume", "auto"])
        .output()
        .unwrap();
    assert_exit(&out, 0);
    assert_eq!(temporaries(&dir.join("ckpt"), ".tmp-"), 0, "stale temporaries are removed");
    assert_runs_identical(&reference, &dir, 100);
}

fn entries(ckpt: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(ckpt)
        .map(|it| it.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

fn temporaries(ckpt: &Path, prefix: &str) -> usize {
    std::fs::read_dir(ckpt)
        .map(|it| it.flatten().filter(|e| e.file_name().to_string_lossy().starts_with(prefix)).count())
        .unwrap_or(0)
}
