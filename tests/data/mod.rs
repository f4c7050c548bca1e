//! Offline datasets (issue 5): HDF5 round trip of every key, files written by h5py with D4RL's
//! conventions, our files read back by h5py, errors on corrupt/truncated/wrong files, episode
//! statistics, `data inspect`, and (`safety.rs`) what must never pass silently. h5py comes from the repository's `.venv` (README install command);
//! the tests that need it fail, not skip, without it.

use std::path::{Path, PathBuf};
use std::process::Command;

use relce_gpu::Error;
use relce_gpu::data::{Dataset, EpisodeStats, MetaValue, Transition, meta, task_from_name};
use relce_gpu::env::Task;

use crate::runs::{assert_exit, bin, python_with, scratch, stderr};

mod collect;
mod minari;
mod safety;

/// Runs a Python script with h5py, `args` as `sys.argv[1:]`; returns its stdout, panicking with its stderr.
fn h5py(script: &str, args: &[&Path]) -> String {
    let out = Command::new(python_with("h5py")).arg("-c").arg(script).args(args).output().expect("should run python");
    assert!(out.status.success(), "python failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A hopper dataset of `n` transitions with every optional key; episodes of 4 rows: a terminal one,
/// then a timed-out one, alternating, and an unfinished tail when `n % 4 != 0`.
fn hopper_dataset(n: usize) -> Dataset {
    let task = Task::Hopper;
    let mut ds = Dataset::new(task);
    for i in 0..n {
        let ends = i % 4 == 3;
        let obs_of = |i: usize| (0..task.obs_dim()).map(|j| i as f32 + j as f32 / 100.0).collect::<Vec<f32>>();
        let obs = obs_of(i);
        // Within an episode the next observation is the next row's; at an episode's end it is not.
        let next: Vec<f32> = obs_of(i + 1).iter().map(|v| if ends { v + 0.5 } else { *v }).collect();
        let act: Vec<f32> = (0..task.act_dim()).map(|j| (i * 3 + j) as f32 / n as f32 - 0.5).collect();
        let qpos: Vec<f32> = (0..6).map(|j| -(i as f32) - j as f32).collect();
        let qvel: Vec<f32> = (0..6).map(|j| (i * j) as f32 * 0.25).collect();
        ds.push(&Transition {
            observation: &obs,
            action: &act,
            reward: i as f32 * 0.5 - 1.0,
            next_observation: &next,
            terminal: ends && (i / 4) % 2 == 0,
            timeout: ends && (i / 4) % 2 == 1,
            qpos: Some(&qpos),
            qvel: Some(&qvel),
            action_log_prob: Some(-(i as f32) / 7.0),
        })
        .expect("should push a well-sized transition");
    }
    ds.metadata.insert(meta::ALGORITHM, "sac").insert(meta::SEED, 42i64).insert(meta::BEHAVIOUR_SCORE, 33.25);
    ds.metadata.insert("eval/return_mean", 1234.5);
    ds
}

fn expect_dataset_err(result: relce_gpu::Result<Dataset>) -> (PathBuf, String, String) {
    match result {
        Err(Error::Dataset { path, key, detail }) => (path, key, detail),
        other => panic!("expected Error::Dataset, got {other:?}"),
    }
}

#[test]
fn hdf5_round_trip_keeps_every_key() {
    let dir = scratch("data-roundtrip");
    let path = dir.join("hopper-test.hdf5");
    let ds = hopper_dataset(37);
    ds.write(&path).unwrap();
    let back = Dataset::load(&path, Some(Task::Hopper)).unwrap();

    assert_eq!(back.task, Some(Task::Hopper));
    assert_eq!(back.observations, ds.observations);
    assert_eq!(back.actions, ds.actions);
    assert_eq!(back.rewards, ds.rewards);
    assert_eq!(back.next_observations, ds.next_observations);
    assert_eq!(back.terminals, ds.terminals);
    assert_eq!(back.timeouts, ds.timeouts);
    assert!(back.terminals.iter().any(|t| *t) && back.timeouts.iter().any(|t| *t), "both flags exercised");
    assert_eq!(back.qpos, ds.qpos);
    assert_eq!(back.qvel, ds.qvel);
    assert_eq!(back.action_log_probs, ds.action_log_probs);
    assert!(!back.notes.built_next_observations);
    assert_eq!(back.notes.dropped_rows, 0);
    assert_eq!(back.notes.unflagged_breaks, 0, "every episode end is flagged");
    // Our metadata, plus what the writer adds.
    for (k, v) in ds.metadata.iter() {
        assert_eq!(back.metadata.get(k), Some(v), "metadata/{k}");
    }
    assert_eq!(back.metadata.get_str(meta::VERSION), Some(env!("CARGO_PKG_VERSION")));
    assert_eq!(back.metadata.get_str(meta::TASK), Some("hopper"));
    assert_eq!(back.metadata.get(meta::TRANSITIONS), Some(&MetaValue::Int(37)));
    assert_eq!(back.metadata.get(meta::FORMAT_VERSION), Some(&MetaValue::Int(relce_gpu::data::FORMAT_VERSION)));
    // Task found from metadata/task without --task.
    assert_eq!(Dataset::load(&path, None).unwrap().notes.task_source, Some("metadata"));
}

#[test]
fn write_is_atomic_and_replaces() {
    let dir = scratch("data-atomic");
    let path = dir.join("hopper-a.hdf5");
    hopper_dataset(8).write(&path).unwrap();
    hopper_dataset(12).write(&path).unwrap();
    assert_eq!(Dataset::load(&path, None).unwrap().len(), 12, "the second write replaced the first");
    let names: Vec<String> =
        std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into()).collect();
    assert_eq!(names, vec!["hopper-a.hdf5".to_string()], "no temporary file left behind");
    // A write that cannot finish leaves nothing at the destination.
    let missing = dir.join("no-such-dir").join("x.hdf5");
    assert!(hopper_dataset(4).write(&missing).is_err());
    assert!(!missing.exists());
    // An empty dataset is refused rather than written as a file no reader accepts.
    assert!(Dataset::new(Task::Hopper).write(&dir.join("empty.hdf5")).is_err());
}

/// h5py with D4RL's conventions: bool terminals/timeouts, (N, 1) rewards, f64 actions and qpos, gzip,
/// a fixed-length byte-string algorithm, no next_observations. Rows: episode 0 = rows 0..=3 (terminal
/// at 3), episode 1 = rows 4..=6 (timeout at 6), episode 2 = rows 7..=9 (unfinished).
const D4RL_STYLE: &str = r#"
import sys, h5py, numpy as np
n = 10
obs = np.array([[i + j / 100 for j in range(11)] for i in range(n)], dtype=np.float32)
term = np.zeros(n, dtype=bool); term[3] = True
tout = np.zeros(n, dtype=bool); tout[6] = True
with h5py.File(sys.argv[1], 'w') as f:
    f.create_dataset('observations', data=obs, compression='gzip')
    f.create_dataset('actions', data=np.arange(n * 3, dtype=np.float64).reshape(n, 3) / 100, compression='gzip')
    f.create_dataset('rewards', data=np.arange(n, dtype=np.float32).reshape(n, 1))
    f.create_dataset('terminals', data=term)
    f.create_dataset('timeouts', data=tout)
    f.create_dataset('infos/qpos', data=np.arange(n * 6, dtype=np.float64).reshape(n, 6))
    f.create_dataset('infos/action_log_probs', data=-np.arange(n, dtype=np.float32))
    f['metadata/algorithm'] = np.bytes_('SAC')
    f['metadata/iteration'] = np.int64(7)
    f['metadata/policy/fc0/weight'] = np.zeros((4, 11), dtype=np.float32)
"#;

#[test]
fn h5py_d4rl_conventions_load() {
    let dir = scratch("data-h5py");
    let path = dir.join("hopper-medium-v2.hdf5");
    h5py(D4RL_STYLE, &[&path]);
    let ds = Dataset::load(&path, None).unwrap();

    assert_eq!(ds.task, Some(Task::Hopper));
    assert_eq!(ds.notes.task_source, Some("file name"));
    assert!(ds.notes.built_next_observations);
    assert_eq!(ds.notes.file_rows, 10);
    // D4RL's `qlearning_dataset`: the time-out (row 6) and the file's last row (9) are dropped; the
    // terminal row 3 stays a done transition whose next observation is row 4, the next episode's first.
    assert_eq!((ds.notes.dropped_rows, ds.notes.dropped_terminals), (2, 0));
    let kept = [0usize, 1, 2, 3, 4, 5, 7, 8];
    assert_eq!(ds.len(), kept.len());
    for (t, &i) in kept.iter().enumerate() {
        assert_eq!(ds.observations.row(t)[0], i as f32, "observation of transition {t}");
        assert_eq!(ds.next_observations.row(t)[0], (i + 1) as f32, "next observation of transition {t}");
        assert_eq!(ds.next_observations.row(t)[5], (i + 1) as f32 + 0.05);
        assert_eq!(ds.rewards[t], i as f32, "(N, 1) rewards squeezed");
        assert!((ds.actions.row(t)[2] - (i * 3 + 2) as f32 / 100.0).abs() < 1e-7, "f64 actions read as f32");
        assert_eq!(ds.qpos.as_ref().unwrap().row(t)[1], (i * 6 + 1) as f32);
        assert_eq!(ds.action_log_probs.as_ref().unwrap()[t], -(i as f32));
    }
    // The fall stays a termination; episode ends stay where they were: the row before the dropped
    // time-out is cut as a time-out (its next observation is real: it bootstraps).
    assert_eq!(ds.terminals, vec![false, false, false, true, false, false, false, false]);
    assert_eq!(ds.timeouts, vec![false, false, false, false, false, true, false, false]);
    let stats = ds.episode_stats();
    assert_eq!((stats.episodes, stats.terminated, stats.timed_out, stats.unfinished_last), (3, 1, 1, true));
    assert_eq!(ds.metadata.get_str("algorithm"), Some("SAC"));
    assert_eq!(ds.metadata.get("iteration"), Some(&MetaValue::Int(7)));
    assert_eq!(ds.metadata.get("policy/fc0/weight"), None, "arrays are not metadata values");

    // `data inspect` gives the statistics of the file's rows as stored, and says how they load.
    let out = bin().args(["data", "inspect", "--json"]).arg(&path).output().unwrap();
    assert_exit(&out, 0);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((j["transitions"].as_u64(), j["episodes"].as_u64()), (Some(10), Some(3)));
    assert_eq!(j["return"]["max"], 7.0 + 8.0 + 9.0, "the unfinished episode keeps its last reward (row 9)");
    assert_eq!(j["loaded"]["transitions"], 8);
    assert_eq!((j["loaded"]["dropped_rows"].as_u64(), j["loaded"]["dropped_terminals"].as_u64()), (Some(2), Some(0)));
    assert_eq!(j["keys"][3]["key"], "terminals");
    assert_eq!(j["keys"][3]["dtype"], "bool");
}

/// No next_observations, with D4RL's edge cases: row 4 is both terminal and a time-out, row 5 a one-row
/// terminated episode, and the file ends on a terminal row (7).
const D4RL_EDGES: &str = r#"
import sys, h5py, numpy as np
n = 8
obs = np.array([[i + j / 100 for j in range(11)] for i in range(n)], dtype=np.float32)
term = np.zeros(n, dtype=bool); term[[2, 4, 5, 7]] = True
tout = np.zeros(n, dtype=bool); tout[4] = True
with h5py.File(sys.argv[1], 'w') as f:
    f.create_dataset('observations', data=obs)
    f.create_dataset('actions', data=np.zeros((n, 3), dtype=np.float32))
    f.create_dataset('rewards', data=np.arange(n, dtype=np.float32))
    f.create_dataset('terminals', data=term)
    f.create_dataset('timeouts', data=tout)
"#;

#[test]
fn built_next_observations_keep_terminations_and_drop_only_time_outs_and_the_last_row() {
    let dir = scratch("data-h5py-edges");
    let path = dir.join("hopper-edges.hdf5");
    h5py(D4RL_EDGES, &[&path]);
    let ds = Dataset::load(&path, None).unwrap();
    // As D4RL's `qlearning_dataset`: a time-out is dropped even when it is terminal too (row 4), and the
    // file's last row has no next observation (7); both were terminal.
    let kept = [0usize, 1, 2, 3, 5, 6];
    let rows: Vec<f32> = (0..ds.len()).map(|t| ds.observations.row(t)[0]).collect();
    assert_eq!(rows, kept.map(|i| i as f32), "kept rows");
    assert_eq!((ds.notes.dropped_rows, ds.notes.dropped_terminals), (2, 2));
    let next: Vec<f32> = (0..ds.len()).map(|t| ds.next_observations.row(t)[0]).collect();
    assert_eq!(next, kept.map(|i| (i + 1) as f32), "every next observation is the next row's");
    assert_eq!(ds.terminals, vec![false, false, true, false, true, false], "rows 2 and 5 stay terminal");
    // Row 3 ends its episode once row 4 is dropped, row 6 once the last row is: both are cut short.
    assert_eq!(ds.timeouts, vec![false, false, false, true, false, true]);
    let stats = ds.episode_stats();
    assert_eq!((stats.episodes, stats.terminated, stats.timed_out, stats.unfinished_last), (4, 2, 2, false));

    let out = bin().args(["data", "inspect"]).arg(&path).output().unwrap();
    assert_exit(&out, 0);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("loads as      6 transitions") && text.contains("2 rows dropped, 2 of them terminal"),
        "{text}"
    );
}

/// uint8 terminals, float32 timeouts, (N,) rewards and next_observations present: used as they are.
/// Row 3 has no flag, but its next observation is not row 4's (an unflagged episode end).
const NUMERIC_FLAGS: &str = r#"
import sys, h5py, numpy as np
n = 6
with h5py.File(sys.argv[1], 'w') as f:
    f['observations'] = np.arange(n * 17, dtype=np.float32).reshape(n, 17)
    nxt = np.arange(n * 17, dtype=np.float32).reshape(n, 17) + 17
    nxt[3] += 1000
    f['next_observations'] = nxt
    f['actions'] = np.zeros((n, 6), dtype=np.float32)
    f['rewards'] = np.ones(n, dtype=np.float32)
    f['terminals'] = np.array([0, 0, 1, 0, 0, 0], dtype=np.uint8)
    f['timeouts'] = np.array([0, 0, 0, 0, 0, 1], dtype=np.float32)
"#;

#[test]
fn h5py_numeric_flags_and_next_observations_load() {
    let dir = scratch("data-h5py-num");
    let path = dir.join("walker2d_medium-replay-v2.hdf5");
    h5py(NUMERIC_FLAGS, &[&path]);
    let ds = Dataset::load(&path, None).unwrap();
    assert_eq!(ds.task, Some(Task::Walker2d));
    assert!(!ds.notes.built_next_observations);
    assert_eq!(ds.len(), 6, "every row kept when next_observations exist");
    assert_eq!(ds.terminals, vec![false, false, true, false, false, false]);
    assert_eq!(ds.timeouts, vec![false, false, false, false, false, true]);
    assert_eq!(ds.next_observations.row(4)[0], 5.0 * 17.0);
    assert_eq!(ds.next_observations.row(3)[0], 1000.0 + 4.0 * 17.0);
    assert_eq!(ds.notes.unflagged_breaks, 1, "row 3 ends an episode without a flag");
    // The same file as halfcheetah (also 17/6) is accepted; as hopper it is not.
    assert!(Dataset::load(&path, Some(Task::HalfCheetah)).is_ok());
    match Dataset::load(&path, Some(Task::Hopper)) {
        Err(Error::DatasetShape { key, got, expected, .. }) => {
            assert_eq!((key.as_str(), got), ("observations", vec![6, 17]));
            assert!(expected.contains("(6, 11)"), "{expected}");
        }
        other => panic!("expected a shape error, got {other:?}"),
    }
}

#[test]
fn our_file_reads_back_in_h5py() {
    let dir = scratch("data-ours-h5py");
    let path = dir.join("hopper-medium.hdf5");
    hopper_dataset(20).write(&path).unwrap();
    let script = r#"
import sys, json, h5py
out = {}
with h5py.File(sys.argv[1], 'r') as f:
    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            v = obj[()] if obj.shape == () else None
            if isinstance(v, bytes): v = v.decode()
            elif v is not None: v = v.item()
            out[name] = [list(obj.shape), str(obj.dtype), v]
    f.visititems(visit)
    out['_sums'] = [float(f['rewards'][:].sum()), int(f['terminals'][:].sum()), int(f['timeouts'][:].sum()),
                    float(f['observations'][5, 3]), float(f['infos/qvel'][7, 2])]
print(json.dumps(out))
"#;
    let out: serde_json::Value = serde_json::from_str(&h5py(script, &[&path])).unwrap();
    let expect = [
        ("observations", vec![20, 11], "float32"),
        ("next_observations", vec![20, 11], "float32"),
        ("actions", vec![20, 3], "float32"),
        ("rewards", vec![20], "float32"),
        ("terminals", vec![20], "bool"),
        ("timeouts", vec![20], "bool"),
        ("infos/qpos", vec![20, 6], "float32"),
        ("infos/qvel", vec![20, 6], "float32"),
        ("infos/action_log_probs", vec![20], "float32"),
    ];
    for (key, shape, dtype) in expect {
        let got = &out[key];
        assert_eq!(got[0], serde_json::json!(shape), "{key} shape");
        assert_eq!(got[1], dtype, "{key} dtype");
    }
    assert_eq!(out["metadata/algorithm"][2], "sac");
    assert_eq!(out["metadata/seed"][1], "int64");
    assert_eq!(out["metadata/seed"][2], 42);
    assert_eq!(out["metadata/behaviour_score"][2], 33.25);
    assert_eq!(out["metadata/eval/return_mean"][2], 1234.5);
    assert_eq!(out["metadata/task"][2], "hopper");
    assert_eq!(out["metadata/relce_gpu_version"][2], env!("CARGO_PKG_VERSION"));
    let ds = hopper_dataset(20);
    let sums = &out["_sums"];
    assert_eq!(sums[0], ds.rewards.iter().map(|&r| f64::from(r)).sum::<f64>());
    assert_eq!(sums[1], ds.terminals.iter().filter(|t| **t).count());
    assert_eq!(sums[2], ds.timeouts.iter().filter(|t| **t).count());
    assert_eq!(sums[3], f64::from(ds.observations.row(5)[3]));
    assert_eq!(sums[4], f64::from(ds.qvel.as_ref().unwrap().row(7)[2]));
}

#[test]
fn corrupt_and_truncated_files_name_the_problem() {
    let dir = scratch("data-corrupt");
    let corrupt = dir.join("hopper-corrupt.hdf5");
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let bytes: Vec<u8> = (0..4096)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        })
        .collect();
    std::fs::write(&corrupt, bytes).unwrap();
    let (path, key, detail) = expect_dataset_err(Dataset::load(&corrupt, None));
    assert_eq!((path, key.as_str()), (corrupt.clone(), ""));
    assert!(detail.contains("not an HDF5 file"), "{detail}");

    let good = dir.join("hopper-good.hdf5");
    hopper_dataset(3000).write(&good).unwrap();
    let all = std::fs::read(&good).unwrap();
    let truncated = dir.join("hopper-truncated.hdf5");
    std::fs::write(&truncated, &all[..all.len() / 2]).unwrap();
    let err = Dataset::load(&truncated, None).expect_err("a file cut in half must not load");
    let text = err.to_string();
    assert!(matches!(err, Error::Dataset { ref path, .. } if *path == truncated), "{err:?}");
    assert!(text.contains("truncated"), "{text}");

    let missing = dir.join("nothing-here.hdf5");
    assert!(matches!(Dataset::load(&missing, None), Err(Error::Io { .. })));
}

#[test]
fn missing_keys_wrong_shapes_and_dtypes_are_named() {
    let dir = scratch("data-bad-keys");
    let base = r#"
import sys, h5py, numpy as np
n = 5
case = sys.argv[2]
with h5py.File(sys.argv[1], 'w') as f:
    f['observations'] = np.zeros((n, 11), dtype=np.int32 if case == 'int_obs' else np.float32)
    f['actions'] = np.zeros((n, 4 if case == 'wide_actions' else 3), dtype=np.float32)
    f['rewards'] = np.zeros((n, 2) if case == 'rewards_2d' else (n,), dtype=np.float32)
    f['terminals'] = np.array([0, 2, 0, 0, 0], dtype=np.uint8) if case == 'flag_2' else np.zeros(n, dtype=bool)
    if case != 'no_timeouts':
        f['timeouts'] = np.zeros(n - 1 if case == 'short_timeouts' else n, dtype=bool)
"#;
    let run = |case: &str| {
        let path = dir.join(format!("hopper-{case}.hdf5"));
        let out = Command::new(python_with("h5py")).arg("-c").arg(base).arg(&path).arg(case).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        (Dataset::load(&path, None), path)
    };

    let (res, path) = run("no_timeouts");
    let (p, key, detail) = expect_dataset_err(res);
    assert_eq!((p, key.as_str()), (path, "timeouts"));
    assert!(detail.contains("missing"), "{detail}");

    let (res, _) = run("int_obs");
    let (_, key, detail) = expect_dataset_err(res);
    assert_eq!(key, "observations");
    assert!(detail.contains("int32") && detail.contains("float32"), "{detail}");

    let (res, _) = run("flag_2");
    let (_, key, detail) = expect_dataset_err(res);
    assert_eq!(key, "terminals");
    assert!(detail.contains("row 1 holds 2"), "{detail}");

    for (case, key, got, expected) in [
        ("wide_actions", "actions", vec![5, 4], "(5, 3)"),
        ("rewards_2d", "rewards", vec![5, 2], "(5,) or (5, 1)"),
        ("short_timeouts", "timeouts", vec![4], "(5,) or (5, 1)"),
    ] {
        match run(case).0 {
            Err(e @ Error::DatasetShape { .. }) => {
                let Error::DatasetShape { key: k, got: g, expected: x, .. } = &e else { unreachable!() };
                assert_eq!((k.as_str(), g), (key, &got), "{case}");
                assert!(x.contains(expected), "{case}: {x}");
                assert!(
                    e.to_string().contains(&format!("hopper-{case}.hdf5")),
                    "{case}: the message names the file: {e}"
                );
            }
            other => panic!("{case}: expected a shape error, got {other:?}"),
        }
    }
}

#[test]
fn episode_stats_of_a_hand_made_dataset() {
    // Episodes: [1, 2, 3] terminal (6), [10, 10] timeout (20), [-4] terminal (-4), [0.5, 0.5] unfinished (1).
    let rewards = [1.0, 2.0, 3.0, 10.0, 10.0, -4.0, 0.5, 0.5];
    let terminals = [false, false, true, false, false, true, false, false];
    let timeouts = [false, false, false, false, true, false, false, false];
    let s = EpisodeStats::compute(&rewards, &terminals, &timeouts);
    assert_eq!((s.transitions, s.episodes, s.terminated, s.timed_out, s.unfinished_last), (8, 4, 2, 1, true));
    assert_eq!(s.returns, vec![6.0, 20.0, -4.0, 1.0]);
    assert_eq!(s.lengths, vec![3, 2, 1, 2]);
    let r = s.r#return.unwrap();
    assert_eq!((r.mean, r.min, r.max), (5.75, -4.0, 20.0));
    // Population std of [6, 20, -4, 1]: sqrt(((0.25)² + 14.25² + 9.75² + 4.75²) / 4).
    let std = ((0.25f64.powi(2) + 14.25f64.powi(2) + 9.75f64.powi(2) + 4.75f64.powi(2)) / 4.0).sqrt();
    assert!((r.std - std).abs() < 1e-12, "{} vs {std}", r.std);
    let norm = s.normalized(Task::Hopper).unwrap();
    let (lo, hi) = Task::Hopper.score_reference();
    assert!((norm.mean - 100.0 * (5.75 - lo) / (hi - lo)).abs() < 1e-9);
    assert!((norm.max - Task::Hopper.normalized_score(20.0)).abs() < 1e-12);
    assert!((norm.std - 100.0 * std / (hi - lo)).abs() < 1e-9);
    // A flag on the last row leaves no unfinished episode; no rows, no episodes.
    let s = EpisodeStats::compute(&[1.0, 1.0], &[false, false], &[false, true]);
    assert_eq!((s.episodes, s.unfinished_last), (1, false));
    let s = EpisodeStats::compute(&[], &[], &[]);
    assert_eq!((s.episodes, s.r#return), (0, None));
}

#[test]
fn task_from_dataset_names() {
    assert_eq!(task_from_name("hopper-medium-v2"), Some(Task::Hopper));
    assert_eq!(task_from_name("/x/y/halfcheetah_expert-v2.hdf5"), Some(Task::HalfCheetah));
    assert_eq!(task_from_name("walker2d-medium-replay-v2.hdf5"), Some(Task::Walker2d));
    assert_eq!(task_from_name("invertedpendulum-replay"), Some(Task::InvertedPendulum));
    assert_eq!(task_from_name("inverted_pendulum-replay.hdf5"), Some(Task::InvertedPendulum));
    assert_eq!(task_from_name("antmaze-umaze-v2"), None);
}

#[test]
fn push_rejects_wrong_sizes() {
    let mut ds = Dataset::new(Task::InvertedPendulum);
    let t = Transition {
        observation: &[0.0; 4],
        action: &[0.0; 1],
        reward: 1.0,
        next_observation: &[0.0; 4],
        terminal: false,
        timeout: false,
        qpos: None,
        qvel: None,
        action_log_prob: None,
    };
    ds.push(&t).unwrap();
    let err = ds.push(&Transition { action: &[0.0; 2], ..t }).unwrap_err().to_string();
    assert!(err.contains("`action` has 2 values, expected 1"), "{err}");
    let err = ds.push(&Transition { qpos: Some(&[0.0; 2]), ..t }).unwrap_err().to_string();
    assert!(err.contains("qpos"), "{err}");
    assert_eq!(ds.len(), 1, "a rejected transition adds nothing");
}

#[test]
fn inspect_prints_keys_stats_and_score() {
    let dir = scratch("data-inspect");
    let path = dir.join("hopper-medium.hdf5");
    let ds = hopper_dataset(22);
    ds.write(&path).unwrap();

    // A bare name is looked up in --data-dir.
    let out = bin().args(["data", "inspect", "hopper-medium", "--json", "--data-dir"]).arg(&dir).output().unwrap();
    assert_exit(&out, 0);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let stats = ds.episode_stats();
    assert_eq!(j["transitions"], 22);
    assert_eq!(j["episodes"], 6, "5 complete + 1 unfinished");
    assert_eq!(j["terminated"], 3);
    assert_eq!(j["timed_out"], 2);
    assert_eq!(j["task"], "hopper");
    assert_eq!(j["return"]["mean"], stats.r#return.unwrap().mean);
    let score = stats.normalized(Task::Hopper).unwrap().mean;
    assert!((j["normalized"]["mean"].as_f64().unwrap() - score).abs() < 1e-9);
    assert_eq!(j["metadata"]["algorithm"], "sac");
    assert_eq!(j["loaded"]["transitions"], 22);
    let keys: Vec<&str> = j["keys"].as_array().unwrap().iter().map(|k| k["key"].as_str().unwrap()).collect();
    for key in ["observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "infos/qpos"] {
        assert!(keys.contains(&key), "{key} in {keys:?}");
    }

    let out = bin().args(["data", "inspect"]).arg(&path).output().unwrap();
    assert_exit(&out, 0);
    let text = String::from_utf8_lossy(&out.stdout);
    for want in
        ["observations", "(22, 11)", "float32", "terminals", "bool", "episodes      6", "normalized", "algorithm"]
    {
        assert!(text.contains(want), "`{want}` missing from:\n{text}");
    }
    assert!(!text.contains("warning"), "no unflagged episode ends in our file:\n{text}");

    // A wrong task exits 2 with the key and shapes named.
    let out = bin().args(["data", "inspect", "--task", "walker2d"]).arg(&path).output().unwrap();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("observations") && err.contains("(22, 11)") && err.contains("(22, 17)"), "{err}");
}

#[test]
fn a_file_another_process_holds_open_for_writing_still_reads() {
    // HDF5's exclusive lock, held by h5py in append mode (as by a child that inherited a writer's
    // descriptor), must not stop our reader: our files are renamed into place whole.
    use std::io::{BufRead, BufReader, Write};
    let dir = scratch("data-held");
    let path = dir.join("hopper-medium.hdf5");
    hopper_dataset(8).write(&path).unwrap();
    let script = "import h5py, sys; f = h5py.File(sys.argv[1], 'a'); print('held', flush=True); sys.stdin.read()";
    let mut holder = Command::new(python_with("h5py"))
        .args(["-c", script])
        .arg(&path)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("should run python");
    let mut line = String::new();
    BufReader::new(holder.stdout.take().unwrap()).read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "held");
    let out = bin().args(["data", "inspect"]).arg(&path).output().unwrap();
    holder.stdin.take().unwrap().write_all(b"").unwrap();
    assert!(holder.wait().unwrap().success());
    assert_exit(&out, 0);
    assert!(String::from_utf8_lossy(&out.stdout).contains("transitions"), "{}", stderr(&out));
}
