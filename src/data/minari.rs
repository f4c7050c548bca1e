//! Minari datasets (Farama's successor of D4RL; the layout below checked against `minari` 0.5.4):
//! reading one into a [`Dataset`] and writing a [`Dataset`] as one. Locating a dataset by its id is
//! [`super::locate`]'s; this file knows the layout only.
//!
//! **Layout.** A dataset `<namespace>/<name>-v<N>` is the directory `<root>/<namespace>/<name>-v<N>/`
//! (root: `$MINARI_DATASETS_PATH`, default `~/.minari/datasets`, see [`root`]) holding `data/` with
//! - `metadata.json`: `dataset_id`, `total_episodes`, `total_steps`, `data_format` (`hdf5`),
//!   `observation_space` and `action_space` (each a JSON *string* of a Box: `type`, `dtype`, `shape`,
//!   `low`, `high`, with Python's `Infinity`), `env_spec` (a JSON string of Gymnasium's `EnvSpec`, whose
//!   `id` is e.g. `InvertedPendulum-v4`), `algorithm_name`, `minari_version`, optional `author`,
//!   `description`, `ref_min_score`, `ref_max_score`, `dataset_size` (MB);
//! - `main_data.hdf5`: one group `episode_<i>` per episode, i = 0 … total_episodes − 1, with
//!   attributes `id`, `total_steps` (and `seed`, reward statistics), datasets `observations`
//!   (T + 1, obs_dim; float64 from Gymnasium's MuJoCo envs), `actions` (T, act_dim; float32 in the
//!   env's own range), `rewards` (T), `terminations` (T), `truncations` (T) (bool), and a group `infos`.
//!
//! **Reading.** The task comes from `env_spec`'s id (Hopper, Walker2d, HalfCheetah, InvertedPendulum,
//! v2 … v5; [`GymEnv`]); dimensions and the action range are checked against it. Transitions pair
//! consecutive observations of one episode, so none crosses an episode boundary; terminations stay
//! `terminals`, truncations stay `timeouts`, an episode ending with neither (cut by a budget) keeps
//! neither and is counted in [`LoadNotes::unflagged_breaks`]. Actions are divided by the env's bound
//! ([`action_bound`]: 3 for InvertedPendulum, 1 for the others) into the agent's [−1, 1]. `infos/qpos`,
//! `infos/qvel` (T or T + 1 rows: the first T kept) and `infos/action_log_probs` are kept when every
//! episode has them. Observations (float64 on disk) become `f32`, as everything we train on. Every
//! problem is an [`Error::Dataset`] naming the file, the episode group and the key.
//!
//! **Writing** ([`write`]). Episodes split where a row is terminal or timed out, where the next row's
//! observation is not this row's next observation (an unflagged end), and at the last row. Actions are
//! multiplied back by the env's bound and stored as float32 (the env's action dtype): exact for the
//! [−1, 1] tasks, and within one float32 rounding for InvertedPendulum (×3 then ÷3 does not always give
//! back the same float32). Observations, rewards and `infos/*` are stored as float64 (exact for our
//! f32 values). The `env_spec` written is Gymnasium's `-v4` of the task: v4 is the v2/v3 model and
//! protocol, which we simulate, on the `mujoco` bindings (the v2 spec cannot be serialised: its entry
//! point is mujoco-py's). `algorithm_name` and `description` name the behaviour policy; our
//! `metadata/*` entries go whole into the `relce_gpu` object of `metadata.json`, so that a D4RL file
//! converted to Minari and back keeps them. The dataset is written into a temporary directory beside
//! its place, read back and compared, synced, and renamed into place; a failure leaves nothing there.

use std::fs::File as StdFile;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::{Map, Value, json};

use super::d4rl::{self, Found, Reader, dataset_err, shape_err};
use super::{Dataset, KeyInfo, LoadNotes, MetaValue, Metadata, Transition, meta};
use crate::env::Task;
use crate::error::{Error, Result};

/// The `minari` version whose layout is written (and that every test reads it back with).
pub const MINARI_VERSION: &str = "0.5.4";
/// Environment variable naming the root directory of Minari datasets.
pub const ROOT_ENV: &str = "MINARI_DATASETS_PATH";
/// Directory of a dataset holding its files.
pub const DATA_DIR: &str = "data";
/// The HDF5 file of the episodes.
pub const MAIN_FILE: &str = "main_data.hdf5";
/// The JSON file of the dataset's metadata.
pub const METADATA_FILE: &str = "metadata.json";
/// The `metadata.json` object holding relce-gpu's `metadata/*` entries.
pub const RELCE_KEY: &str = "relce_gpu";

/// The Minari root: `$MINARI_DATASETS_PATH`, else `~/.minari/datasets` (as `minari` itself).
pub fn root() -> PathBuf {
    match std::env::var_os(ROOT_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => std::env::var_os("HOME").map(PathBuf::from).unwrap_or_default().join(".minari").join("datasets"),
    }
}

/// The `data/` directory of the dataset at `path`, given as the dataset's directory or as its `data/`;
/// `None` when neither holds a `metadata.json` or a `main_data.hdf5`.
pub fn data_dir(path: &Path) -> Option<PathBuf> {
    let has_files = |d: &Path| d.join(METADATA_FILE).is_file() || d.join(MAIN_FILE).is_file();
    [path.join(DATA_DIR), path.to_path_buf()].into_iter().find(|d| has_files(d))
}

/// Gymnasium's bound of the task's actions (its `action_space` is [−bound, bound]; the agent's [−1, 1]
/// maps onto it linearly, as our environment maps onto the actuators' ctrlrange).
pub fn action_bound(task: Task) -> f64 {
    match task {
        Task::InvertedPendulum => 3.0,
        Task::Hopper | Task::Walker2d | Task::HalfCheetah => 1.0,
    }
}

/// The Gymnasium environment of a dataset (`env_spec`'s id), e.g. `Hopper-v5`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GymEnv {
    /// The id as written, e.g. `InvertedPendulum-v4`.
    pub id: String,
    /// Our task of the same robot.
    pub task: Task,
    /// The version N of `-vN` (2 … 5).
    pub version: u32,
}

/// The MuJoCo version we simulate with, as `2.2.2`.
fn mujoco_text() -> String {
    let v = crate::env::mujoco_version();
    format!("{}.{}.{}", v / 100, v / 10 % 10, v % 10)
}

/// Gymnasium's class names of the tasks.
fn gym_name(task: Task) -> &'static str {
    match task {
        Task::Hopper => "Hopper",
        Task::Walker2d => "Walker2d",
        Task::HalfCheetah => "HalfCheetah",
        Task::InvertedPendulum => "InvertedPendulum",
    }
}

impl GymEnv {
    /// The version we write (see the module docs).
    pub const WRITTEN_VERSION: u32 = 4;

    /// `Hopper-v5` → hopper, 5; `None` for another robot or a version outside 2 … 5.
    pub fn parse(id: &str) -> Option<GymEnv> {
        let (name, version) = id.rsplit_once("-v")?;
        let version: u32 = version.parse().ok().filter(|v| (2..=5).contains(v))?;
        let task = Task::ALL.into_iter().find(|t| gym_name(*t) == name)?;
        Some(GymEnv { id: id.to_string(), task, version })
    }

    /// The env of `task` at `version`.
    pub fn of(task: Task, version: u32) -> GymEnv {
        GymEnv { id: format!("{}-v{version}", gym_name(task)), task, version }
    }

    /// Where this version's dynamics differ from the gym v2 classes we simulate (from Gymnasium's
    /// version history of each environment).
    pub fn dynamics_note(&self) -> String {
        let v5 = match self.task {
            Task::Hopper => "healthy_reward only while healthy (v2–v4 paid it on the terminating step too)",
            Task::Walker2d => {
                "both feet have friction 1.9 (v2–v4: left 1.9, right 0.9), and healthy_reward only while healthy"
            }
            Task::HalfCheetah => "the v2 model and reward, on newer MuJoCo",
            Task::InvertedPendulum => "no reward on the terminating step (v2–v4 paid 1 there too)",
        };
        match self.version {
            2 | 3 => format!("{}: the model, reward and termination we simulate (gym v2 classes)", self.id),
            4 => format!(
                "{}: the v2/v3 model, reward and termination, on the `mujoco` bindings (≥ 2.1.3) instead of \
                 mujoco-py; we simulate the same model with MuJoCo {}: close, not bit-identical",
                self.id,
                mujoco_text()
            ),
            _ => format!(
                "{}: Gymnasium's v5 ({v5}; mujoco ≥ 2.3.3), not the v2 classes we simulate. A policy trained on \
                 it is evaluated in our v2 environment, and scores use D4RL's v2 reference returns",
                self.id
            ),
        }
    }

    /// Gymnasium's `EnvSpec.to_json()` of this env (as gymnasium 1.x writes it for the v4 MuJoCo envs).
    fn spec_json(&self) -> String {
        let module = match self.task {
            Task::Hopper => "hopper",
            Task::Walker2d => "walker2d",
            Task::HalfCheetah => "half_cheetah",
            Task::InvertedPendulum => "inverted_pendulum",
        };
        let threshold = match self.task {
            Task::Hopper => Value::from(3800.0),
            Task::Walker2d => Value::Null,
            Task::HalfCheetah => Value::from(4800.0),
            Task::InvertedPendulum => Value::from(950.0),
        };
        let spec = json!({
            "id": self.id,
            "entry_point": format!("gymnasium.envs.mujoco.{module}_v{}:{}Env", self.version, gym_name(self.task)),
            "reward_threshold": threshold,
            "nondeterministic": false,
            "max_episode_steps": crate::env::MAX_EPISODE_STEPS,
            "order_enforce": true,
            "disable_env_checker": false,
            "kwargs": {},
            "additional_wrappers": [],
            "vector_entry_point": null,
        });
        spec.to_string()
    }
}

/// What `data inspect` reports of a Minari dataset besides its transitions.
#[derive(Debug, Clone, Serialize)]
pub struct MinariInfo {
    /// The dataset's `data/` directory.
    pub data_dir: PathBuf,
    /// `dataset_id`.
    pub dataset_id: Option<String>,
    /// `env_spec`'s environment.
    pub env: GymEnv,
    /// How its dynamics differ from ours ([`GymEnv::dynamics_note`]).
    pub dynamics: String,
    /// Episode groups read.
    pub episodes: usize,
    /// `algorithm_name`.
    pub algorithm_name: Option<String>,
    /// `minari_version`.
    pub minari_version: Option<String>,
    /// The first episode's keys (`episode_0/…`), with shapes and dtypes.
    pub keys: Vec<KeyInfo>,
}

/// Python's `json.dumps` writes `Infinity`, `-Infinity` and `NaN` (Minari's observation spaces have
/// them); this turns each, outside strings, into a string so that standard JSON parses it.
fn python_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let (mut in_string, mut escaped) = (false, false);
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            out.push(c);
            in_string = escaped || c != '"';
            escaped = !escaped && c == '\\';
            rest = &rest[c.len_utf8()..];
            continue;
        }
        if let Some(token) = ["-Infinity", "Infinity", "NaN"].into_iter().find(|t| rest.starts_with(t)) {
            out.push('"');
            out.push_str(token);
            out.push('"');
            rest = &rest[token.len()..];
            continue;
        }
        in_string = c == '"';
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

fn parse_json(path: &Path, key: &str, text: &str) -> Result<Value> {
    serde_json::from_str(&python_json(text)).map_err(|e| dataset_err(path, key, format!("is not valid JSON: {e}")))
}

/// A number of a Box's bounds: a JSON number or Python's `Infinity`/`-Infinity` (made strings).
fn bound_value(v: &Value) -> Option<f64> {
    match v {
        Value::String(s) if s == "Infinity" => Some(f64::INFINITY),
        Value::String(s) if s == "-Infinity" => Some(f64::NEG_INFINITY),
        other => other.as_f64(),
    }
}

/// Checks a serialised Box space (`observation_space` or `action_space`) against `dim` values in
/// [−bound, bound] (`bound` `None`: any bounds).
fn check_space(path: &Path, key: &str, text: &str, dim: usize, bound: Option<f64>, task: Task) -> Result<()> {
    let space = parse_json(path, key, text)?;
    let bad = |detail: String| Err(dataset_err(path, key, detail));
    if space.get("type").and_then(Value::as_str) != Some("Box") {
        return bad(format!("is `{text}`, expected a Box space ({task} has a flat {dim}-value vector)"));
    }
    let shape: Option<Vec<u64>> =
        space.get("shape").and_then(Value::as_array).map(|a| a.iter().filter_map(Value::as_u64).collect());
    if shape.as_deref() != Some(&[dim as u64]) {
        return bad(format!("has shape {:?}, expected [{dim}] ({task})", space.get("shape")));
    }
    if let Some(bound) = bound {
        for (side, want) in [("low", -bound), ("high", bound)] {
            let values: Vec<Option<f64>> = space
                .get(side)
                .and_then(Value::as_array)
                .map(|a| a.iter().map(bound_value).collect())
                .unwrap_or_default();
            if values.len() != dim || values.iter().any(|v| *v != Some(want)) {
                return bad(format!(
                    "has {side} {:?}, expected {dim} × {want} ({task}'s action range is [{}, {bound}])",
                    space.get(side),
                    -bound
                ));
            }
        }
    }
    Ok(())
}

/// Reads the Minari dataset at `path` (its directory or its `data/`); `task`, when given, must be the
/// one `env_spec` names. See the module docs.
pub fn read(path: &Path, task: Option<Task>) -> Result<(Dataset, MinariInfo)> {
    let data = data_dir(path).ok_or_else(|| {
        dataset_err(
            path,
            "",
            format!(
                "is a directory; expected an HDF5 file (a D4RL-schema dataset such as hopper-medium-v2.hdf5) or \
                 a Minari dataset directory (<namespace>/<name>-v<N>/ holding {DATA_DIR}/{METADATA_FILE} and \
                 {DATA_DIR}/{MAIN_FILE}): it holds neither"
            ),
        )
    })?;
    let meta_path = data.join(METADATA_FILE);
    let text = std::fs::read_to_string(&meta_path).map_err(|e| Error::io("reading Minari metadata", &meta_path, e))?;
    let json = parse_json(&meta_path, "", &text)?;
    let field = |key: &str| json.get(key).filter(|v| !v.is_null());
    let missing = |key: &str, what: &str| dataset_err(&meta_path, key, format!("is missing ({what})"));
    if let Some(format) = field("data_format").and_then(Value::as_str).filter(|f| *f != "hdf5") {
        let detail = format!(
            "is `{format}`; relce-gpu reads Minari's hdf5 format only (rewrite the dataset with data_format=\"hdf5\")"
        );
        return Err(dataset_err(&meta_path, "data_format", detail));
    }
    let spec_text = field("env_spec")
        .and_then(Value::as_str)
        .ok_or_else(|| missing("env_spec", "it names the Gymnasium env, hence the task"))?;
    let spec = parse_json(&meta_path, "env_spec", spec_text)?;
    let env_id = spec.get("id").and_then(Value::as_str).unwrap_or_default();
    let env = GymEnv::parse(env_id).ok_or_else(|| {
        let detail = format!(
            "names the env `{env_id}`; relce-gpu knows Hopper, Walker2d, HalfCheetah and InvertedPendulum, versions v2 to v5"
        );
        dataset_err(&meta_path, "env_spec", detail)
    })?;
    if let Some(t) = task.filter(|t| *t != env.task) {
        let detail = format!("names {} ({}), but the task asked for is {t}", env.id, env.task);
        return Err(dataset_err(&meta_path, "env_spec", detail));
    }
    let task = env.task;
    let bound = action_bound(task);
    if let Some(space) = field("observation_space").and_then(Value::as_str) {
        check_space(&meta_path, "observation_space", space, task.obs_dim(), None, task)?;
    }
    if let Some(space) = field("action_space").and_then(Value::as_str) {
        check_space(&meta_path, "action_space", space, task.act_dim(), Some(bound), task)?;
    }
    let episodes = field("total_episodes")
        .map(|v| {
            v.as_u64().ok_or_else(|| dataset_err(&meta_path, "total_episodes", format!("is {v}, expected a count")))
        })
        .transpose()?
        .ok_or_else(|| missing("total_episodes", "the episode groups are episode_0 … episode_<total_episodes − 1>"))?
        as usize;

    let main = data.join(MAIN_FILE);
    let stat = std::fs::metadata(&main).map_err(|e| Error::io("reading Minari episodes", &main, e))?;
    let file = d4rl::without_file_locks()
        .open(&main)
        .map_err(|e| dataset_err(&main, "", format!("cannot be opened as HDF5 ({} bytes): {e}", stat.len())))?;
    let r = Reader { path: &main, file };
    let mut ds = Dataset::new(task);
    let mut keys = Vec::new();
    for i in 0..episodes {
        let group = format!("episode_{i}");
        if !r.file.link_exists(&group) {
            let detail = format!("is missing ({METADATA_FILE} says total_episodes = {episodes})");
            return Err(dataset_err(&main, &group, detail));
        }
        if i == 0 {
            let g = r.file.group(&group).map_err(|e| dataset_err(&main, &group, format!("is not a group: {e}")))?;
            r.list(&g, &mut keys)?;
        }
        read_episode(&r, &group, task, bound, &mut ds)?;
    }
    if ds.is_empty() {
        return Err(dataset_err(&main, "", format!("has no transitions ({episodes} episodes, all of 0 steps)")));
    }
    let n = ds.len();
    let ends = ds.terminals.iter().zip(&ds.timeouts).map(|(a, b)| *a || *b);
    let unflagged = ends
        .take(n - 1)
        .enumerate()
        .filter(|&(i, e)| !e && ds.next_observations.row(i) != ds.observations.row(i + 1))
        .count();
    ds.notes =
        LoadNotes { file_rows: n, unflagged_breaks: unflagged, task_source: Some("env_spec"), ..LoadNotes::default() };
    let text_of = |key: &str| field(key).and_then(Value::as_str).map(str::to_string);
    ds.metadata = match field(RELCE_KEY).and_then(Value::as_object) {
        Some(ours) => metadata_of(ours),
        None => {
            let mut m = Metadata::default();
            if let Some(a) = text_of("algorithm_name") {
                m.insert(meta::ALGORITHM, a);
            }
            if let Some(id) = text_of("dataset_id") {
                m.insert(meta::NAME, id);
            }
            m.insert("minari/env_id", env.id.as_str());
            m
        }
    };
    ds.validate()?;
    let info = MinariInfo {
        data_dir: data,
        dataset_id: text_of("dataset_id"),
        dynamics: env.dynamics_note(),
        env,
        episodes,
        algorithm_name: text_of("algorithm_name"),
        minari_version: text_of("minari_version"),
        keys,
    };
    Ok((ds, info))
}

/// Appends the transitions of episode group `group` to `ds`.
fn read_episode(r: &Reader<'_>, group: &str, task: Task, bound: f64, ds: &mut Dataset) -> Result<()> {
    let path = r.path;
    let key = |k: &str| format!("{group}/{k}");
    let need = |k: &str| -> Result<Found> {
        r.find(&key(k))?.ok_or_else(|| {
            dataset_err(
                path,
                &key(k),
                "is missing (a Minari episode has observations, actions, rewards, terminations, truncations)",
            )
        })
    };
    let actions = need("actions")?;
    let steps = match actions.1.as_slice() {
        [t, _] => *t,
        other => return Err(shape_err(path, &key("actions"), other, format!("(T, {}) ({task})", task.act_dim()))),
    };
    let actions = r.table(&key("actions"), actions, Some(steps))?;
    if actions.cols != task.act_dim() {
        let expected = format!("({steps}, {}) ({task}: act_dim {})", task.act_dim(), task.act_dim());
        return Err(shape_err(path, &key("actions"), &[steps, actions.cols], expected));
    }
    let obs = need("observations")?;
    if obs.1.len() != 2 || obs.1[0] != steps + 1 || obs.1[1] != task.obs_dim() {
        let expected = format!(
            "({}, {}): T + 1 rows, T = {steps} from actions ({task}: obs_dim {})",
            steps + 1,
            task.obs_dim(),
            task.obs_dim()
        );
        return Err(shape_err(path, &key("observations"), &obs.1, expected));
    }
    let obs = r.table(&key("observations"), obs, Some(steps + 1))?;
    let vector_shape = |k: &str, found: &Found| -> Result<()> {
        match found.1.as_slice() {
            [t] | [t, 1] if *t == steps => Ok(()),
            other => Err(shape_err(path, &key(k), other, format!("({steps},): T = {steps} from actions"))),
        }
    };
    let rewards = need("rewards")?;
    vector_shape("rewards", &rewards)?;
    let rewards = r.vector(&key("rewards"), rewards, steps)?;
    let mut flags = Vec::new();
    for k in ["terminations", "truncations"] {
        let found = need(k)?;
        vector_shape(k, &found)?;
        flags.push(r.flags_of(&key(k), found, steps)?);
    }
    for (k, values, cols) in
        [("observations", &obs.data, obs.cols), ("actions", &actions.data, actions.cols), ("rewards", &rewards, 1)]
    {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            let detail =
                format!("holds a non-finite value ({}) at step {}; training needs finite values", values[i], i / cols);
            return Err(dataset_err(path, &key(k), detail));
        }
    }
    // Optional per-step infos: kept when the dataset's first episode has them (then every one must).
    let first = ds.is_empty();
    let mut infos = Vec::new();
    for (k, recorded) in [
        ("infos/qpos", ds.qpos.is_some()),
        ("infos/qvel", ds.qvel.is_some()),
        ("infos/action_log_probs", ds.action_log_probs.is_some()),
    ] {
        let found = r.find(&key(k))?;
        let table = match found {
            Some(f) if first || recorded => {
                let rows = f.1.first().copied().unwrap_or(0);
                if rows != steps && rows != steps + 1 {
                    let expected = format!("T = {steps} or T + 1 rows");
                    return Err(shape_err(path, &key(k), &f.1, expected));
                }
                let mut t = if f.1.len() == 1 {
                    super::Table { cols: 1, data: r.vector(&key(k), f, rows)? }
                } else {
                    r.table(&key(k), f, Some(rows))?
                };
                t.data.truncate(steps * t.cols);
                Some(t)
            }
            None if recorded => {
                return Err(dataset_err(path, &key(k), "is missing (episode_0 has it: every episode must)"));
            }
            _ => None,
        };
        infos.push(table);
    }
    let action: Vec<f32> = actions.data.iter().map(|&a| (f64::from(a) / bound) as f32).collect();
    let act_dim = task.act_dim();
    fn row(table: &Option<super::Table>, t: usize) -> Option<&[f32]> {
        table.as_ref().map(|x| &x.data[t * x.cols..(t + 1) * x.cols])
    }
    for t in 0..steps {
        ds.push(&Transition {
            observation: obs.row(t),
            action: &action[t * act_dim..(t + 1) * act_dim],
            reward: rewards[t],
            next_observation: obs.row(t + 1),
            terminal: flags[0][t],
            timeout: flags[1][t],
            qpos: row(&infos[0], t),
            qvel: row(&infos[1], t),
            action_log_prob: row(&infos[2], t).map(|v| v[0]),
        })
        .map_err(|e| dataset_err(path, group, e.to_string()))?;
    }
    Ok(())
}

/// `metadata.json`'s `relce_gpu` object as `metadata/*` entries (strings and numbers; others skipped).
fn metadata_of(object: &Map<String, Value>) -> Metadata {
    let mut m = Metadata::default();
    for (k, v) in object {
        let value = match v {
            Value::String(s) => MetaValue::Str(s.clone()),
            Value::Number(x) => match x.as_i64() {
                Some(i) => MetaValue::Int(i),
                None => MetaValue::Float(x.as_f64().unwrap_or(f64::NAN)),
            },
            _ => continue,
        };
        m.0.insert(k.clone(), value);
    }
    m
}

// ---------------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------------

/// Whether `name` is a Minari dataset name `<name>-v<N>` (its id's last part).
pub fn is_versioned_name(name: &str) -> bool {
    name.rsplit_once("-v")
        .is_some_and(|(base, v)| !base.is_empty() && !v.is_empty() && v.bytes().all(|b| b.is_ascii_digit()))
}

/// The episodes of `ds`: (first row, rows) each; see the module docs for where they split.
fn episodes(ds: &Dataset) -> Vec<(usize, usize)> {
    let n = ds.len();
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    let mut out = Vec::new();
    let mut start = 0;
    for i in 0..n {
        let end = ds.terminals[i]
            || ds.timeouts[i]
            || i + 1 == n
            || !same(ds.next_observations.row(i), ds.observations.row(i + 1));
        if end {
            out.push((start, i + 1 - start));
            start = i + 1;
        }
    }
    out
}

/// The float32 stored for the agent's action `a`: in the env's range [−bound, bound].
fn env_action(a: f32, bound: f64) -> f32 {
    (f64::from(a) * bound) as f32
}

/// `algorithm_name`: relce-gpu, the behaviour policy's algorithm and, when known, its kind and steps.
fn algorithm_name(m: &Metadata) -> String {
    let algorithm = m.get_str(meta::ALGORITHM).unwrap_or("unknown");
    let mut s = format!("relce-gpu/{algorithm}");
    let details: Vec<String> = [
        m.get_str(meta::KIND).map(|k| format!("{k} dataset")),
        m.get(meta::POLICY_STEPS).map(|v| format!("policy of {v} env steps")),
        m.get(meta::SEED).map(|v| format!("seed {v}")),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !details.is_empty() {
        s.push_str(&format!(" ({})", details.join(", ")));
    }
    s
}

/// A serialised Box space of `dim` values in [low, high] (Python's JSON: `Infinity` for ±∞).
fn box_space(dtype: &str, dim: usize, low: f64, high: f64) -> String {
    let number = |x: f64| {
        if x.is_infinite() {
            if x > 0.0 { "Infinity".to_string() } else { "-Infinity".to_string() }
        } else {
            format!("{x:?}")
        }
    };
    let list = |x: f64| vec![number(x); dim].join(", ");
    format!(
        r#"{{"type": "Box", "dtype": "{dtype}", "shape": [{dim}], "low": [{}], "high": [{}]}}"#,
        list(low),
        list(high)
    )
}

/// Writes `ds` as the Minari dataset `dataset_id` in the directory `dest` (`<…>/<name>-v<N>`, which gets
/// `data/`), atomically (see the module docs); an existing dataset there is replaced.
pub fn write(ds: &Dataset, dest: &Path, dataset_id: &str) -> Result<()> {
    ds.validate()?;
    let task = ds.task.ok_or_else(|| {
        Error::Input(format!("Minari dataset `{}`: the dataset has no task (pass --task)", dest.display()))
    })?;
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    if !is_versioned_name(&name) || !dataset_id.ends_with(&name) {
        return Err(Error::Input(format!(
            "Minari dataset `{}`: expected a directory named <name>-v<N> (e.g. hopper-medium-v0) ending the id `{dataset_id}`",
            dest.display()
        )));
    }
    if ds.is_empty() {
        return Err(Error::Input(format!(
            "Minari dataset `{}`: refusing to write a dataset of no transitions",
            dest.display()
        )));
    }
    let parent = match dest.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| Error::io("creating directory", &parent, e))?;
    crate::files::remove_temporaries(&parent, Some(&name))?;
    crate::files::remove_temporaries(&parent, Some(&format!("{name}.old")))?;
    let tmp = crate::files::temporary(dest);
    let result = write_into(ds, task, &tmp, dest, dataset_id).and_then(|()| publish(&tmp, dest, &parent));
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn sync(path: &Path) -> Result<()> {
    StdFile::open(path).and_then(|f| f.sync_all()).map_err(|e| Error::io("syncing", path, e))
}

/// Renames the finished temporary directory to `dest` (moving an older dataset there aside first, and
/// removing it after) and syncs the parent directory.
fn publish(tmp: &Path, dest: &Path, parent: &Path) -> Result<()> {
    let name = dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let old = crate::files::temporary(&dest.with_file_name(format!("{name}.old")));
    let replacing = dest.exists();
    if replacing {
        std::fs::rename(dest, &old).map_err(|e| Error::io("moving the older dataset aside", dest, e))?;
    }
    std::fs::rename(tmp, dest).map_err(|e| Error::io("publishing Minari dataset", dest, e))?;
    if replacing {
        std::fs::remove_dir_all(&old).map_err(|e| Error::io("removing the older dataset", &old, e))?;
    }
    sync(parent)
}

fn write_into(ds: &Dataset, task: Task, tmp: &Path, dest: &Path, dataset_id: &str) -> Result<()> {
    let data = tmp.join(DATA_DIR);
    std::fs::create_dir_all(&data).map_err(|e| Error::io("creating directory", &data, e))?;
    let main = data.join(MAIN_FILE);
    let episodes = episodes(ds);
    write_episodes(ds, task, &episodes, &main, dest)?;
    // Read back with our reader before anything is published: the arrays must be what was meant.
    let bound = action_bound(task);
    let env = GymEnv::of(task, GymEnv::WRITTEN_VERSION);
    let mut metadata = ds.metadata.clone();
    metadata.insert(meta::VERSION, env!("CARGO_PKG_VERSION"));
    metadata.insert(meta::FORMAT_VERSION, super::FORMAT_VERSION);
    metadata.insert(meta::TRANSITIONS, ds.len());
    metadata.insert(meta::TASK, task.name());
    let relce: Map<String, Value> =
        metadata.iter().map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or(Value::Null))).collect();
    let (min, max) = task.score_reference();
    let size_mb = std::fs::metadata(&main).map(|m| (m.len() as f64 / 1e5).round() / 10.0).unwrap_or(0.0);
    let description = format!(
        "{} transitions of {} generated by relce-gpu {} ({}) in its simulation of the gym v2 {} class \
         (MuJoCo {}); actions in the env's range, observations float64. D4RL's reference returns as ref_min/max_score.",
        ds.len(),
        metadata.get_str(meta::NAME).unwrap_or(task.name()),
        env!("CARGO_PKG_VERSION"),
        algorithm_name(&metadata),
        gym_name(task),
        mujoco_text()
    );
    let json = json!({
        "dataset_id": dataset_id,
        "total_episodes": episodes.len(),
        "total_steps": ds.len(),
        "data_format": "hdf5",
        "observation_space": box_space("float64", task.obs_dim(), f64::NEG_INFINITY, f64::INFINITY),
        "action_space": box_space("float32", task.act_dim(), -bound, bound),
        "env_spec": env.spec_json(),
        "algorithm_name": algorithm_name(&metadata),
        "author": ["relce-gpu"],
        "code_permalink": format!("relce-gpu {} (git {})", env!("CARGO_PKG_VERSION"), crate::run::dir::GIT_COMMIT),
        "description": description,
        "minari_version": MINARI_VERSION,
        "ref_min_score": min,
        "ref_max_score": max,
        "dataset_size": size_mb,
        RELCE_KEY: relce,
    });
    let meta_path = data.join(METADATA_FILE);
    let text = serde_json::to_string_pretty(&json).map_err(|e| Error::Input(format!("Minari metadata: {e}")))?;
    crate::files::write_atomic(&meta_path, text)?;
    verify(ds, bound, tmp, dest)?;
    sync(&main)?;
    sync(&data)?;
    sync(tmp)
}

fn write_episodes(ds: &Dataset, task: Task, episodes: &[(usize, usize)], main: &Path, dest: &Path) -> Result<()> {
    let fail = |key: String| {
        move |e: hdf5::Error| dataset_err(dest, &key, format!("writing `{}` failed: {e}", main.display()))
    };
    let mut builder = d4rl::without_file_locks();
    builder.with_fapl(|fapl| fapl.fclose_degree(hdf5::file::FileCloseDegree::Strong));
    let file = builder.create(main).map_err(fail(String::new()))?;
    let bound = action_bound(task);
    let (obs_dim, act_dim) = (task.obs_dim(), task.act_dim());
    for (id, &(start, rows)) in episodes.iter().enumerate() {
        let name = format!("episode_{id}");
        let g = file.create_group(&name).map_err(fail(name.clone()))?;
        let rng = start..start + rows;
        let mut obs: Vec<f64> =
            ds.observations.data[start * obs_dim..(start + rows) * obs_dim].iter().map(|&v| f64::from(v)).collect();
        obs.extend(ds.next_observations.row(start + rows - 1).iter().map(|&v| f64::from(v)));
        let actions: Vec<f32> =
            ds.actions.data[start * act_dim..(start + rows) * act_dim].iter().map(|&a| env_action(a, bound)).collect();
        let rewards: Vec<f64> = ds.rewards[rng.clone()].iter().map(|&r| f64::from(r)).collect();
        let key = |k: &str| format!("{name}/{k}");
        let table =
            |v: &[f64], cols: usize| ndarray::ArrayView2::from_shape((v.len() / cols, cols), v).map(|a| a.to_owned());
        let obs = table(&obs, obs_dim).expect("should fit: rows + 1 observations");
        d4rl::put(&g, "observations", obs.view()).map_err(fail(key("observations")))?;
        let actions = ndarray::ArrayView2::from_shape((rows, act_dim), &actions).expect("should fit: rows actions");
        d4rl::put(&g, "actions", actions).map_err(fail(key("actions")))?;
        d4rl::put(&g, "rewards", rewards.as_slice().into()).map_err(fail(key("rewards")))?;
        d4rl::put(&g, "terminations", (&ds.terminals[rng.clone()]).into()).map_err(fail(key("terminations")))?;
        d4rl::put(&g, "truncations", (&ds.timeouts[rng.clone()]).into()).map_err(fail(key("truncations")))?;
        let infos = g.create_group("infos").map_err(fail(key("infos")))?;
        for (k, t) in [("qpos", ds.qpos.as_ref()), ("qvel", ds.qvel.as_ref())] {
            if let Some(t) = t {
                let v: Vec<f64> =
                    t.data[start * t.cols..(start + rows) * t.cols].iter().map(|&x| f64::from(x)).collect();
                let v = table(&v, t.cols).expect("should fit: rows states");
                d4rl::put(&infos, k, v.view()).map_err(fail(key(&format!("infos/{k}"))))?;
            }
        }
        if let Some(lp) = &ds.action_log_probs {
            let v: Vec<f64> = lp[rng.clone()].iter().map(|&x| f64::from(x)).collect();
            d4rl::put(&infos, "action_log_probs", v.as_slice().into()).map_err(fail(key("infos/action_log_probs")))?;
        }
        let sum: f64 = rewards.iter().sum();
        let mean = sum / rows as f64;
        let std = (rewards.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / rows as f64).sqrt();
        let ints = [("id", id as i64), ("total_steps", rows as i64)];
        for (k, v) in ints {
            g.new_attr::<i64>().create(k).and_then(|a| a.write_scalar(&v)).map_err(fail(key(k)))?;
        }
        let max = rewards.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let min = rewards.iter().copied().fold(f64::INFINITY, f64::min);
        for (k, v) in [
            ("rewards_sum", sum),
            ("rewards_mean", mean),
            ("rewards_std", std),
            ("rewards_max", max),
            ("rewards_min", min),
        ] {
            g.new_attr::<f64>().create(k).and_then(|a| a.write_scalar(&v)).map_err(fail(key(k)))?;
        }
    }
    file.flush().map_err(fail(String::new()))?;
    file.close().map_err(fail(String::new()))
}

/// Reads the written temporary dataset back and compares it with `ds`, bit for bit (actions as the
/// reader makes them from what was stored).
fn verify(ds: &Dataset, bound: f64, tmp: &Path, dest: &Path) -> Result<()> {
    let unreadable =
        |e: Error| dataset_err(dest, "", format!("the written `{}` does not read back: {e}", tmp.display()));
    let (back, _) = read(tmp, ds.task).map_err(unreadable)?;
    let differs = |key: &str| {
        Err(dataset_err(dest, key, format!("reads back from `{}` other than it was written", tmp.display())))
    };
    let bits = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    let actions: Vec<f32> = ds.actions.data.iter().map(|&a| (f64::from(env_action(a, bound)) / bound) as f32).collect();
    let tables = [
        ("observations", &back.observations.data, &ds.observations.data),
        ("next_observations", &back.next_observations.data, &ds.next_observations.data),
        ("actions", &back.actions.data, &actions),
        ("rewards", &back.rewards, &ds.rewards),
    ];
    for (key, got, want) in tables {
        if !bits(got, want) {
            return differs(key);
        }
    }
    if back.terminals != ds.terminals || back.timeouts != ds.timeouts {
        return differs("terminations");
    }
    if back.qpos != ds.qpos || back.qvel != ds.qvel || back.action_log_probs != ds.action_log_probs {
        return differs("infos");
    }
    Ok(())
}
