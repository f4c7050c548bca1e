//! Minari datasets (issue 28): files written by h5py in Minari's layout load with the right counts,
//! flags and dtypes, malformed ones are refused naming the episode group and key; what relce-gpu
//! writes is read back by the real `minari` package (`.venv`); D4RL → Minari → D4RL keeps every
//! array; `collect` writes Minari datasets too; an offline stage trains from a Minari dataset exactly
//! as from the same data in D4RL's schema.

use std::path::Path;
use std::process::Command;

use relce_gpu::data::minari::{self, GymEnv};
use relce_gpu::data::{Dataset, RawDataset, Transition, meta};
use relce_gpu::env::Task;

use super::hopper_dataset;
use crate::runs::{assert_exit, assert_same_bytes, bin, python_with, scratch, stderr};

/// h5py, in Minari 0.5.4's layout: InvertedPendulum of `sys.argv[1]` (e.g. `InvertedPendulum-v5`),
/// float64 observations, float32 actions in [-3, 3]; episode 0: 4 steps, terminated; episode 1: 3
/// steps, truncated; episode 2: 2 steps, neither (cut). Then pairs of arguments: a dataset's directory
/// and what to spoil in it (`ok`: nothing).
const MINARI_STYLE: &str = r#"
import sys, os, json, h5py, numpy as np
env_id = sys.argv[1]
for root, case in zip(sys.argv[2::2], sys.argv[3::2]):
  data = os.path.join(root, 'data'); os.makedirs(data)
  lengths = [4, 3, 2]
  low, high = (-1.0, 1.0) if case == 'action_range' else (-3.0, 3.0)
  meta = {
      'dataset_id': 'test/pendulum/mixed-v0', 'total_episodes': len(lengths), 'total_steps': sum(lengths),
      'data_format': 'hdf5', 'minari_version': '0.5.4', 'algorithm_name': 'hand-made',
      'observation_space': json.dumps({'type': 'Box', 'dtype': 'float64', 'shape': [4],
                                       'low': [-np.inf] * 4, 'high': [np.inf] * 4}),
      'action_space': json.dumps({'type': 'Box', 'dtype': 'float32', 'shape': [1], 'low': [low], 'high': [high]}),
      'env_spec': json.dumps({'id': 'Ant-v4' if case == 'unknown_env' else env_id,
                              'entry_point': 'gymnasium.envs.mujoco.inverted_pendulum_' + env_id[-2:] + ':InvertedPendulumEnv',
                              'reward_threshold': 950.0, 'nondeterministic': False, 'max_episode_steps': 1000,
                              'order_enforce': True, 'disable_env_checker': False, 'kwargs': {},
                              'additional_wrappers': [], 'vector_entry_point': None}),
  }
  if case == 'no_env_spec':
      del meta['env_spec']
  json.dump(meta, open(os.path.join(data, 'metadata.json'), 'w'))
  with h5py.File(os.path.join(data, 'main_data.hdf5'), 'w') as f:
      for e, T in enumerate(lengths):
          g = f.create_group(f'episode_{e}')
          g.attrs['id'] = e; g.attrs['total_steps'] = T
          rows = T if (case == 'short_obs' and e == 1) else T + 1
          cols = 5 if (case == 'wide_obs' and e == 2) else 4
          obs = np.array([[e * 100 + t + j / 3 for j in range(cols)] for t in range(rows)], dtype=np.float64)
          g['observations'] = obs
          g['actions'] = np.array([[(t - 1.5) * 1.1] for t in range(T)], dtype=np.float32)
          g['rewards'] = np.arange(T, dtype=np.float64) + e
          term = np.zeros(T, dtype=bool); trunc = np.zeros(T, dtype=bool)
          if e == 0: term[-1] = True
          if e == 1: trunc[-1] = True
          g['terminations'] = term
          if not (case == 'no_truncations' and e == 1):
              g['truncations'] = trunc
          g.create_group('infos')
"#;

/// Writes [`MINARI_STYLE`] datasets of `env_id`: each of `cases` is a directory and what to spoil.
fn minari_style(env_id: &str, cases: &[(&Path, &str)]) {
    let mut cmd = Command::new(python_with("h5py"));
    cmd.arg("-c").arg(MINARI_STYLE).arg(env_id);
    for (dir, case) in cases {
        cmd.arg(dir).arg(case);
    }
    let out = cmd.output();
    let out = out.expect("should run python");
    assert!(out.status.success(), "python failed:\n{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn h5py_minari_datasets_load_with_counts_flags_and_dtypes() {
    let root = scratch("minari-h5py");
    let dir = root.join("test/pendulum/mixed-v0");
    minari_style("InvertedPendulum-v5", &[(&dir, "ok")]);
    let ds = Dataset::load(&dir, None).unwrap();
    assert_eq!(ds.task, Some(Task::InvertedPendulum));
    assert_eq!(ds.notes.task_source, Some("env_spec"));
    assert_eq!(ds.len(), 9, "4 + 3 + 2 steps: T transitions from T + 1 observations per episode");
    let mut terminals = vec![false; 9];
    terminals[3] = true;
    let mut timeouts = vec![false; 9];
    timeouts[6] = true;
    assert_eq!(ds.terminals, terminals, "terminations stay terminations");
    assert_eq!(ds.timeouts, timeouts, "truncations stay time-outs");
    assert_eq!(ds.notes.unflagged_breaks, 0, "the cut episode is the last");
    // Transitions pair consecutive observations of one episode (float64 on disk, f32 here).
    let steps = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1)];
    for (i, &(e, t)) in steps.iter().enumerate() {
        let obs = |t: usize| (0..4).map(|j| (e as f64 * 100.0 + t as f64 + j as f64 / 3.0) as f32).collect::<Vec<_>>();
        assert_eq!(ds.observations.row(i), obs(t).as_slice(), "observation {i}");
        assert_eq!(ds.next_observations.row(i), obs(t + 1).as_slice(), "next observation {i}");
        // The pendulum's [-3, 3] actions, scaled into the agent's [-1, 1].
        let stored = ((t as f64 - 1.5) * 1.1) as f32;
        assert_eq!(ds.actions.row(i), [(f64::from(stored) / 3.0) as f32], "action {i}");
        assert_eq!(ds.rewards[i], (t + e) as f32, "reward {i}");
    }
    let stats = ds.episode_stats();
    assert_eq!((stats.episodes, stats.terminated, stats.timed_out, stats.unfinished_last), (3, 1, 1, true));
    // The fixture is a dataset the real `minari` loads, with the same steps.
    let j = minari_read(&root, "test/pendulum/mixed-v0");
    assert_eq!(j["lengths"], serde_json::json!([4, 3, 2]));
    assert_eq!(j["rewards"], serde_json::json!(ds.rewards.iter().map(|&r| f64::from(r)).collect::<Vec<_>>()));

    // `data inspect` finds it by id under $MINARI_DATASETS_PATH and names the env's version.
    let out = bin().args(["data", "inspect", "--json", "test/pendulum/mixed-v0"]).env(minari::ROOT_ENV, &root).output();
    let out = out.unwrap();
    assert_exit(&out, 0);
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((j["transitions"].as_u64(), j["episodes"].as_u64()), (Some(9), Some(3)));
    assert_eq!(j["task"], "invertedpendulum");
    assert_eq!(j["minari"]["env"]["version"], 5);
    assert_eq!(j["minari"]["episodes"], 3);
    assert!(j["minari"]["dynamics"].as_str().unwrap().contains("not the v2 classes we simulate"), "{}", j["minari"]);
    let keys: Vec<(&str, &str)> = j["keys"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| (k["key"].as_str().unwrap(), k["dtype"].as_str().unwrap()))
        .collect();
    for want in
        [("episode_0/observations", "float64"), ("episode_0/actions", "float32"), ("episode_0/terminations", "bool")]
    {
        assert!(keys.contains(&want), "{want:?} in {keys:?}");
    }
    // A v4 dataset is the v2 model on other bindings; a v2 one is ours.
    minari_style("InvertedPendulum-v4", &[(&root.join("v4/p-v0"), "ok")]);
    let out = bin().args(["data", "inspect"]).arg(root.join("v4/p-v0")).output().unwrap();
    assert_exit(&out, 0);
    assert!(String::from_utf8_lossy(&out.stdout).contains("InvertedPendulum-v4: the v2/v3 model"), "{}", stderr(&out));
    assert_eq!(GymEnv::parse("Walker2d-v2").map(|e| (e.task, e.version)), Some((Task::Walker2d, 2)));
    assert_eq!(GymEnv::parse("Hopper-v1"), None, "versions v2 to v5 only");
    // The env decides the task: a config asking for another one is refused.
    let err = Dataset::load(&dir, Some(Task::Hopper)).unwrap_err().to_string();
    assert!(err.contains("env_spec") && err.contains("InvertedPendulum-v5"), "{err}");
}

#[test]
fn malformed_minari_datasets_exit_2_naming_the_group_and_key() {
    let root = scratch("minari-bad");
    let cases = [
        ("no_truncations", ["main_data.hdf5", "episode_1/truncations", "missing"]),
        ("short_obs", ["main_data.hdf5", "episode_1/observations", "T + 1 rows, T = 3"]),
        ("wide_obs", ["main_data.hdf5", "episode_2/observations", "obs_dim 4"]),
        ("unknown_env", ["metadata.json", "env_spec", "Ant-v4"]),
        ("no_env_spec", ["metadata.json", "env_spec", "missing"]),
        ("action_range", ["metadata.json", "action_space", "[-3, 3]"]),
    ];
    let dirs: Vec<_> = cases.iter().map(|(case, _)| root.join(format!("{case}-v0"))).collect();
    let spoiled: Vec<(&Path, &str)> = dirs.iter().zip(&cases).map(|(d, (case, _))| (d.as_path(), *case)).collect();
    minari_style("InvertedPendulum-v5", &spoiled);
    for (dir, (case, want)) in dirs.iter().zip(cases) {
        let out = bin().args(["data", "inspect"]).arg(dir).output().unwrap();
        assert_exit(&out, 2);
        let err = stderr(&out);
        for w in want {
            assert!(err.contains(w), "{case}: `{w}` missing from: {err}");
        }
        // Training stages read through the same loader.
        assert!(Dataset::load(dir, Some(Task::InvertedPendulum)).is_err(), "{case}");
    }
    // A directory that is no dataset says what one looks like.
    let out = bin().args(["data", "inspect"]).arg(&root).output().unwrap();
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("a Minari dataset directory"), "{}", stderr(&out));
}

/// Reads the Minari dataset `id` under `root` with the real `minari.load_dataset` and prints its
/// episodes' arrays, flattened, as JSON (floats exactly: Python writes the shortest repr).
const MINARI_READ: &str = r#"
import sys, os, json, numpy as np
os.environ['MINARI_DATASETS_PATH'] = sys.argv[1]
import minari
d = minari.load_dataset(sys.argv[2])
eps = list(d.iterate_episodes())
cat = lambda f: np.concatenate([f(e) for e in eps]).tolist()
print(json.dumps({
    'episodes': d.total_episodes, 'steps': d.total_steps, 'env': d.spec.env_spec.id,
    'obs_dtype': str(eps[0].observations.dtype), 'act_dtype': str(eps[0].actions.dtype),
    'lengths': [len(e.rewards) for e in eps],
    'obs': cat(lambda e: e.observations[:-1]), 'next': cat(lambda e: e.observations[1:]),
    'actions': cat(lambda e: e.actions), 'rewards': cat(lambda e: e.rewards),
    'terminations': cat(lambda e: e.terminations), 'truncations': cat(lambda e: e.truncations),
    'qpos': cat(lambda e: e.infos['qpos']) if 'qpos' in eps[0].infos else None,
    'algorithm_name': d.storage.metadata.get('algorithm_name'),
    'ref': [d.storage.metadata.get('ref_min_score'), d.storage.metadata.get('ref_max_score')],
}))
"#;

fn minari_read(root: &Path, id: &str) -> serde_json::Value {
    let out = Command::new(python_with("minari")).arg("-c").arg(MINARI_READ).arg(root).arg(id).output().unwrap();
    assert!(out.status.success(), "minari failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The flattened rows of a table as f64.
fn rows(data: &[f32], cols: usize) -> serde_json::Value {
    data.chunks(cols).map(|r| r.iter().map(|&v| f64::from(v)).collect::<Vec<_>>()).collect()
}

/// A pendulum dataset of `n` transitions: episodes of 5 steps ending terminated, then truncated, with
/// actions over [-1, 1].
fn pendulum_dataset(n: usize) -> Dataset {
    let mut ds = Dataset::new(Task::InvertedPendulum);
    let obs = |i: usize| [i as f32 * 0.1, -(i as f32), 0.5, i as f32 / 7.0];
    for i in 0..n {
        let end = i % 5 == 4;
        ds.push(&Transition {
            observation: &obs(i),
            action: &[(i as f32 / n as f32) * 2.0 - 1.0],
            reward: 1.0,
            next_observation: &if end { obs(i + 1000) } else { obs(i + 1) },
            terminal: end && (i / 5) % 2 == 0,
            timeout: end && (i / 5) % 2 == 1,
            qpos: None,
            qvel: None,
            action_log_prob: None,
        })
        .unwrap();
    }
    ds.metadata.insert(meta::ALGORITHM, "sac").insert(meta::KIND, "medium").insert(meta::POLICY_STEPS, 500i64);
    ds
}

#[test]
fn the_minari_package_reads_back_what_we_write() {
    let root = scratch("minari-readback");
    // Hopper with infos, every flag, an unfinished tail (37 = 9 × 4 + 1).
    let ds = hopper_dataset(37);
    let id = "relce-test/hopper/mixed-v0";
    minari::write(&ds, &root.join(id), id).unwrap();
    let j = minari_read(&root, id);
    assert_eq!((j["episodes"].as_u64(), j["steps"].as_u64()), (Some(10), Some(37)));
    assert_eq!(j["env"], "Hopper-v4");
    assert_eq!((j["obs_dtype"].as_str(), j["act_dtype"].as_str()), (Some("float64"), Some("float32")));
    assert_eq!(j["obs"], rows(&ds.observations.data, 11));
    assert_eq!(j["next"], rows(&ds.next_observations.data, 11), "each episode's T + 1 observations");
    assert_eq!(j["actions"], rows(&ds.actions.data, 3), "hopper's actions are in [-1, 1] already");
    assert_eq!(j["rewards"], serde_json::json!(ds.rewards.iter().map(|&r| f64::from(r)).collect::<Vec<_>>()));
    assert_eq!(j["terminations"], serde_json::json!(ds.terminals));
    assert_eq!(j["truncations"], serde_json::json!(ds.timeouts));
    assert_eq!(j["qpos"], rows(&ds.qpos.as_ref().unwrap().data, 6));
    assert_eq!(j["algorithm_name"], "relce-gpu/sac (seed 42)");
    let (lo, hi) = Task::Hopper.score_reference();
    assert_eq!(j["ref"], serde_json::json!([lo, hi]), "D4RL's reference returns");

    // The pendulum's actions are stored in its own range [-3, 3].
    let ds = pendulum_dataset(23);
    let id = "relce-test/invertedpendulum/medium-v0";
    minari::write(&ds, &root.join(id), id).unwrap();
    let j = minari_read(&root, id);
    assert_eq!(j["lengths"], serde_json::json!([5, 5, 5, 5, 3]));
    let scaled: Vec<f64> = ds.actions.data.iter().map(|&a| f64::from((f64::from(a) * 3.0) as f32)).collect();
    let got: Vec<f64> = j["actions"].as_array().unwrap().iter().map(|r| r[0].as_f64().unwrap()).collect();
    assert_eq!(got, scaled);
    assert!(got.iter().any(|a| *a < -2.5) && got.iter().any(|a| *a > 2.5), "{got:?}");
    assert_eq!(j["algorithm_name"], "relce-gpu/sac (medium dataset, policy of 500 env steps)");
}

#[test]
fn d4rl_to_minari_and_back_keeps_every_array() {
    let dir = scratch("minari-convert");
    let mut ds = hopper_dataset(37);
    // An episode end no flag marks (row 5's next observation is not row 6's), as in D4RL's medium-replay.
    ds.next_observations.data[5 * 11] += 7.0;
    let a = dir.join("hopper-a.hdf5");
    ds.write(&a).unwrap();
    let convert = |from: &Path, to: &Path| bin().args(["data", "convert"]).arg(from).arg(to).output().unwrap();
    let m = dir.join("m/hopper-a-v0");
    let out = convert(&a, &m);
    assert_exit(&out, 0);
    assert!(String::from_utf8_lossy(&out.stdout).contains("Minari dataset `hopper-a-v0`"), "{}", stderr(&out));
    let b = dir.join("hopper-b.hdf5");
    assert_exit(&convert(&m, &b), 0);
    let (x, y) = (RawDataset::read(&a).unwrap(), RawDataset::read(&b).unwrap());
    let keys =
        |r: &RawDataset| r.keys.iter().map(|k| (k.key.clone(), k.shape.clone(), k.dtype.clone())).collect::<Vec<_>>();
    assert_eq!(keys(&x), keys(&y), "the same keys, shapes and dtypes");
    assert_eq!(x.observations, y.observations);
    assert_eq!(x.next_observations, y.next_observations);
    assert_eq!(x.actions, y.actions);
    assert_eq!(x.rewards, y.rewards);
    assert_eq!((&x.terminals, &x.timeouts), (&y.terminals, &y.timeouts));
    assert_eq!((&x.qpos, &x.qvel, &x.action_log_probs), (&y.qpos, &y.qvel, &y.action_log_probs));
    assert_eq!(x.metadata, y.metadata);
    assert_eq!(Dataset::load(&m, None).unwrap().notes.unflagged_breaks, 1, "the unflagged end split an episode");
    // OUT is never replaced unless asked.
    let out = convert(&m, &b);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("--overwrite"), "{}", stderr(&out));
    // The pendulum's ×3 then ÷3 is exact in f64 but not always back in float32: within one rounding.
    let p = dir.join("invertedpendulum-p.hdf5");
    pendulum_dataset(200).write(&p).unwrap();
    assert_exit(&convert(&p, &dir.join("m/p-v0")), 0);
    assert_exit(&convert(&dir.join("m/p-v0"), &dir.join("invertedpendulum-q.hdf5")), 0);
    let (x, y) = (RawDataset::read(&p).unwrap(), RawDataset::read(&dir.join("invertedpendulum-q.hdf5")).unwrap());
    assert_eq!((x.observations, x.rewards, x.terminals), (y.observations, y.rewards, y.terminals));
    for (u, v) in x.actions.data.iter().zip(&y.actions.data) {
        assert!((u - v).abs() <= f32::EPSILON * u.abs().max(f32::MIN_POSITIVE), "{u} vs {v}");
    }
}

/// A 100-step TD3+BC run on `files` in `dir/data`.
fn td3bc(dir: &Path, name: &str, files: &str) -> std::path::PathBuf {
    let cfg = dir.join(format!("{name}.toml"));
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"td3bc\"\nseed = 6\ndevice = \"cpu\"\n\
         data_dir = \"{}\"\nlog_interval = 10\ncheckpoint_interval = 100\nkeep_last = 2\n\n\
         [dataset]\nenv = \"invertedpendulum\"\nfiles = [{files}]\n\n\
         [td3bc]\nhidden = [16, 16]\nensemble = 3\nbatch = 32\n\n\
         [train]\nsteps = 100\neval_every = 100\neval_episodes = 1\n",
        dir.join("data").display()
    );
    std::fs::write(&cfg, text).unwrap();
    let run = dir.join(name);
    let out = bin().arg("td3bc").arg("--config").arg(&cfg).arg("--run-dir").arg(&run).output().unwrap();
    assert_exit(&out, 0);
    run
}

#[test]
fn collect_writes_minari_and_an_offline_stage_trains_from_it_as_from_d4rl() {
    let dir = scratch("minari-train");
    let cfg = dir.join("collect.toml");
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\nseed = 2\ndevice = \"cpu\"\ndata_dir = \"{}\"\n\n\
         [collect]\ndatasets = [\"random\"]\ntransitions = 600\n",
        dir.join("data").display()
    );
    std::fs::write(&cfg, text).unwrap();
    let out = bin().arg("collect").arg("--config").arg(&cfg).arg("--run-dir").arg(dir.join("collect")).output();
    assert_exit(&out.unwrap(), 0);
    // Both layouts by default; the Minari one loads in `minari` with MINARI_DATASETS_PATH = data_dir.
    let id = "relce-gpu/invertedpendulum/random-v0";
    assert!(dir.join("data/invertedpendulum-random.hdf5").is_file());
    let j = minari_read(&dir.join("data"), id);
    assert_eq!(j["steps"], 600);
    assert_eq!(j["algorithm_name"], "relce-gpu/uniform-random (random dataset, seed 2)");
    let d4rl = Dataset::load(&dir.join("data/invertedpendulum-random.hdf5"), None).unwrap();
    assert_eq!(j["rewards"], serde_json::json!(d4rl.rewards.iter().map(|&r| f64::from(r)).collect::<Vec<_>>()));
    // The same data in D4RL's schema: the Minari dataset converted (a pendulum action read back from
    // [-3, 3] is not always the collected float32; see the module docs of data::minari).
    let converted = dir.join("data/from-minari.hdf5");
    let out = bin().args(["data", "convert", id, "--data-dir"]).arg(dir.join("data")).arg(&converted).output();
    assert_exit(&out.unwrap(), 0);
    // Found by its id in run.data_dir, through the offline stages' one resolver.
    let from_minari = td3bc(&dir, "from-minari", &format!("\"{id}\""));
    let from_d4rl = td3bc(&dir, "from-d4rl", "\"from-minari.hdf5\"");
    for f in ["progress.csv", "eval.csv", "ckpt/step_0000000100/model.safetensors"] {
        assert_same_bytes(&from_minari.join(f), &from_d4rl.join(f));
    }
    let losses = std::fs::read_to_string(from_minari.join("progress.csv")).unwrap();
    assert!(losses.lines().count() >= 10 && losses.contains("losses/critic"), "{losses}");
}
