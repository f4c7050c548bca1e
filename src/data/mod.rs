//! Offline datasets in D4RL's schema: the in-memory [`Dataset`] (flat row-major `f32` tables and `bool`
//! flags), its validation against a task's dimensions, how a file's rows become transitions, and where
//! a named dataset is found ([`locate`], for D4RL files and Minari datasets alike). HDF5 reading and
//! writing live in `d4rl.rs`, Minari's layout in `minari.rs`, episode statistics in `stats.rs`. This module knows nothing
//! of how a dataset was generated (that is the collector's) and computes no learning quantity.
//!
//! **Schema** (D4RL v2 locomotion, SPEC §3): at the file root `observations` (N, obs_dim) f32,
//! `actions` (N, act_dim) f32, `rewards` (N) or (N, 1), `terminals` (N) (true only for a real
//! termination, e.g. falling), `timeouts` (N) (true at the 1000-step cut: truncation, which
//! bootstraps), optionally `next_observations` (N, obs_dim), `infos/qpos`, `infos/qvel`,
//! `infos/action_log_probs` and `metadata/*`. `terminals` and `timeouts` stay two separate flags.
//!
//! **Files without `next_observations`.** As D4RL's `qlearning_dataset` builds them: the next
//! observation of row i is row i + 1. A time-out row is dropped (its next row starts another episode,
//! and a truncation must bootstrap from a real next state), and so is the file's last row (nothing
//! follows it), whatever their terminal flags say. A terminal row stays a done transition: its next
//! observation is the next episode's first state, which no target uses because a termination
//! bootstraps nothing (a dynamics model fitted to every transition does see that jump). The kept row
//! before a dropped time-out, or before a dropped terminal last row, becomes its episode's last and
//! is marked as a time-out (truncation: its next observation is real), which keeps episode boundaries
//! where they were. [`LoadNotes`] counts what was dropped.
//!
//! **Loading for training** ([`Dataset::load`]) refuses NaN and ±inf in observations, actions, rewards
//! and next_observations, and a file that leaves no transitions; `data inspect` reads the same files
//! through [`RawDataset`] and reports both instead.

pub mod d4rl;
pub mod minari;
pub mod stats;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::env::Task;
use crate::error::{Error, Result};

pub use d4rl::{KeyInfo, RawDataset};
pub use stats::{EpisodeStats, Summary};

/// Default directory of datasets (the `[run] data_dir` config value; `.gitignore` keeps it out of git).
pub const DEFAULT_DATA_DIR: &str = "data";

/// Version of the layout relce-gpu writes (`metadata/format_version`).
pub const FORMAT_VERSION: i64 = 1;

/// Metadata keys relce-gpu writes (each stored as `metadata/<key>`). The writer adds
/// [`meta::VERSION`], [`meta::FORMAT_VERSION`], [`meta::TASK`] and [`meta::TRANSITIONS`] itself.
pub mod meta {
    /// Algorithm that made the behaviour policy, e.g. `sac` (`random` for uniform actions). D4RL's own key.
    pub const ALGORITHM: &str = "algorithm";
    /// Dataset kind: `random`, `medium`, `medium-replay`, `expert` or `replay`.
    pub const KIND: &str = "kind";
    /// Dataset name, e.g. `hopper-medium`.
    pub const NAME: &str = "name";
    /// Task name, e.g. `hopper` (read back to find the task when no `--task` is given).
    pub const TASK: &str = "task";
    /// Master seed of the generating run.
    pub const SEED: &str = "seed";
    /// Environment steps the behaviour policy was trained for.
    pub const POLICY_STEPS: &str = "policy_steps";
    /// Mean return of the behaviour policy in its own evaluation.
    pub const BEHAVIOUR_RETURN: &str = "behaviour_return";
    /// D4RL-normalised score (×100) of the behaviour policy in its own evaluation.
    pub const BEHAVIOUR_SCORE: &str = "behaviour_score";
    /// Transitions in the file.
    pub const TRANSITIONS: &str = "transitions";
    /// relce-gpu version that wrote the file.
    pub const VERSION: &str = "relce_gpu_version";
    /// Layout version (see [`super::FORMAT_VERSION`]).
    pub const FORMAT_VERSION: &str = "format_version";
    /// MuJoCo version the data was simulated with.
    pub const MUJOCO_VERSION: &str = "mujoco_version";
    /// Git commit of the writing binary, when known.
    pub const GIT_COMMIT: &str = "git_commit";
}

/// A row-major 2-D `f32` array: `rows × cols` values.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Table {
    /// Values per row.
    pub cols: usize,
    /// `rows · cols` values, row after row.
    pub data: Vec<f32>,
}

impl Table {
    /// An empty table with `cols` columns.
    pub fn new(cols: usize) -> Self {
        Table { cols, data: Vec::new() }
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.data.len().checked_div(self.cols).unwrap_or(0)
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// The rows whose `keep` flag is set.
    pub(crate) fn select_rows(&self, keep: &[bool]) -> Table {
        let data = self.data.chunks(self.cols.max(1)).zip(keep).filter(|(_, k)| **k).flat_map(|(r, _)| r).copied();
        Table { cols: self.cols, data: data.collect() }
    }
}

/// One `metadata/*` value: a string or a number.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum MetaValue {
    /// Text (written as a variable-length UTF-8 string).
    Str(String),
    /// Integer (written as i64).
    Int(i64),
    /// Real number (written as f64).
    Float(f64),
}

impl std::fmt::Display for MetaValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MetaValue::Str(s) => f.write_str(s),
            MetaValue::Int(i) => write!(f, "{i}"),
            MetaValue::Float(x) => write!(f, "{x}"),
        }
    }
}

impl From<&str> for MetaValue {
    fn from(s: &str) -> Self {
        MetaValue::Str(s.to_string())
    }
}
impl From<String> for MetaValue {
    fn from(s: String) -> Self {
        MetaValue::Str(s)
    }
}
impl From<i64> for MetaValue {
    fn from(v: i64) -> Self {
        MetaValue::Int(v)
    }
}
impl From<u64> for MetaValue {
    fn from(v: u64) -> Self {
        MetaValue::Int(i64::try_from(v).unwrap_or(i64::MAX))
    }
}
impl From<usize> for MetaValue {
    fn from(v: usize) -> Self {
        MetaValue::Int(i64::try_from(v).unwrap_or(i64::MAX))
    }
}
impl From<f64> for MetaValue {
    fn from(v: f64) -> Self {
        MetaValue::Float(v)
    }
}

/// The `metadata/*` entries of a file, by key relative to `metadata/` (nested groups join with `/`).
/// Only scalar strings and numbers are kept; arrays (e.g. D4RL's policy weights) are listed by
/// [`RawDataset::keys`] but not read.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
#[serde(transparent)]
pub struct Metadata(pub BTreeMap<String, MetaValue>);

impl Metadata {
    /// Sets `key` (relative to `metadata/`, e.g. `seed`) to `value`.
    pub fn insert(&mut self, key: &str, value: impl Into<MetaValue>) -> &mut Self {
        self.0.insert(key.to_string(), value.into());
        self
    }

    /// The value of `key`.
    pub fn get(&self, key: &str) -> Option<&MetaValue> {
        self.0.get(key)
    }

    /// The value of `key` when it is a string.
    pub fn get_str(&self, key: &str) -> Option<&str> {
        match self.0.get(key) {
            Some(MetaValue::Str(s)) => Some(s),
            _ => None,
        }
    }

    /// The value of `key` when it is a number.
    pub fn get_f64(&self, key: &str) -> Option<f64> {
        match self.0.get(key) {
            Some(MetaValue::Int(i)) => Some(*i as f64),
            Some(MetaValue::Float(x)) => Some(*x),
            _ => None,
        }
    }

    /// Entries in key order.
    pub fn iter(&self) -> impl Iterator<Item = (&String, &MetaValue)> {
        self.0.iter()
    }
}

/// How a file's rows became the dataset's transitions.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct LoadNotes {
    /// Rows in the file.
    pub file_rows: usize,
    /// `next_observations` was missing and was built from the next row (see the module docs).
    pub built_next_observations: bool,
    /// Rows dropped because their next observation is not in the file: time-outs and the file's last row.
    pub dropped_rows: usize,
    /// How many of the dropped rows were terminal (a time-out flagged terminal too, or a terminal last row).
    pub dropped_terminals: usize,
    /// Rows with neither flag whose `next_observations` differ from the next row's observation: episode
    /// ends the file does not flag (D4RL issue #162, medium-replay). Statistics do not split there.
    pub unflagged_breaks: usize,
    /// Where the task came from: `given`, `metadata` or `file name`; `None` when no task was found
    /// (dimensions were then taken from the file, and no score can be given).
    pub task_source: Option<&'static str>,
}

/// One transition, for building a dataset row by row (see [`Dataset::push`]).
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    /// Observation before the action (obs_dim values).
    pub observation: &'a [f32],
    /// Action in the agent's scale [-1, 1] (act_dim values).
    pub action: &'a [f32],
    /// Reward of the step.
    pub reward: f32,
    /// Observation after the action (obs_dim values).
    pub next_observation: &'a [f32],
    /// The step ended the episode by a real termination (no bootstrap).
    pub terminal: bool,
    /// The step was cut by the time limit (truncation: bootstraps).
    pub timeout: bool,
    /// MuJoCo `qpos` before the action (`infos/qpos`), if recorded.
    pub qpos: Option<&'a [f32]>,
    /// MuJoCo `qvel` before the action (`infos/qvel`), if recorded.
    pub qvel: Option<&'a [f32]>,
    /// Log-probability of the action under the behaviour policy (`infos/action_log_probs`), if recorded.
    pub action_log_prob: Option<f32>,
}

/// An offline dataset: N transitions with their flags, optional MuJoCo states and metadata.
/// Invariant (checked by [`Dataset::validate`]): every table and vector has N rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// The task, when known (then `observations.cols == task.obs_dim()` and so on).
    pub task: Option<Task>,
    /// `observations` (N, obs_dim).
    pub observations: Table,
    /// `actions` (N, act_dim).
    pub actions: Table,
    /// `rewards` (N).
    pub rewards: Vec<f32>,
    /// `next_observations` (N, obs_dim).
    pub next_observations: Table,
    /// `terminals` (N): real terminations.
    pub terminals: Vec<bool>,
    /// `timeouts` (N): time-limit truncations.
    pub timeouts: Vec<bool>,
    /// `infos/qpos` (N, nq).
    pub qpos: Option<Table>,
    /// `infos/qvel` (N, nv).
    pub qvel: Option<Table>,
    /// `infos/action_log_probs` (N).
    pub action_log_probs: Option<Vec<f32>>,
    /// `metadata/*` scalars.
    pub metadata: Metadata,
    /// How the file's rows became these transitions (default for datasets built in memory).
    pub notes: LoadNotes,
}

impl Dataset {
    /// An empty dataset of `task`'s dimensions, to [`push`](Self::push) transitions into.
    pub fn new(task: Task) -> Self {
        Self::with_dims(Some(task), task.obs_dim(), task.act_dim())
    }

    /// An empty dataset of the given dimensions.
    pub fn with_dims(task: Option<Task>, obs_dim: usize, act_dim: usize) -> Self {
        Dataset {
            task,
            observations: Table::new(obs_dim),
            actions: Table::new(act_dim),
            rewards: Vec::new(),
            next_observations: Table::new(obs_dim),
            terminals: Vec::new(),
            timeouts: Vec::new(),
            qpos: None,
            qvel: None,
            action_log_probs: None,
            metadata: Metadata::default(),
            notes: LoadNotes::default(),
        }
    }

    /// Reads a D4RL-schema HDF5 file (D4RL's own or one relce-gpu wrote) and checks it against `task`;
    /// `None`: the task named by `metadata/task` or by the file name's prefix (`hopper-medium-v2.hdf5`),
    /// else dimensions from the file. See the module docs for files without `next_observations`.
    /// Refuses what training cannot use: NaN or ±inf values ([`RawDataset::check_finite`]) and a file
    /// whose rows leave no transition.
    /// A directory is read as a Minari dataset ([`minari::read`]: its task from `env_spec`, which `task`
    /// must match).
    pub fn load(path: &Path, task: Option<Task>) -> Result<Dataset> {
        if path.is_dir() {
            return minari::read(path, task).map(|(ds, _)| ds);
        }
        let raw = RawDataset::read(path)?;
        raw.check_finite()?;
        let ds = raw.into_dataset(task)?;
        if ds.is_empty() {
            // Only a file without next_observations gets here: `RawDataset::read` refuses 0 rows.
            let detail = format!(
                "has no usable transitions: none of its {} rows has a next observation (no next_observations \
                 key; time-outs and the last row are dropped, see `data inspect`)",
                ds.notes.file_rows
            );
            return Err(Error::Dataset { path: path.to_path_buf(), key: String::new(), detail });
        }
        Ok(ds)
    }

    /// Writes the dataset to `path` atomically (temporary file in the same directory, flush and close
    /// with every libhdf5 error checked, read back and compared, fsync, rename; on failure nothing is
    /// published and the temporary file is removed), adding `metadata/relce_gpu_version`, `format_version`, `task` and `transitions`.
    pub fn write(&self, path: &Path) -> Result<()> {
        d4rl::write(self, path)
    }

    /// Number of transitions N.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Whether there are no transitions.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Observation size.
    pub fn obs_dim(&self) -> usize {
        self.observations.cols
    }

    /// Action size.
    pub fn act_dim(&self) -> usize {
        self.actions.cols
    }

    /// Appends one transition. The first transition decides whether `qpos`/`qvel`/`action_log_prob` are
    /// recorded; later ones must agree, and sizes must match the dataset's dimensions.
    pub fn push(&mut self, t: &Transition<'_>) -> Result<()> {
        let n = self.len();
        let size = |what: &str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(Error::Input(format!("dataset push: transition {n}: `{what}` has {got} values, expected {want}")))
            }
        };
        size("observation", t.observation.len(), self.obs_dim())?;
        size("next_observation", t.next_observation.len(), self.obs_dim())?;
        size("action", t.action.len(), self.act_dim())?;
        let optional = |what: &str, present: bool, recorded: bool| {
            if n > 0 && present != recorded {
                Err(Error::Input(format!(
                    "dataset push: transition {n}: `{what}` is {} but earlier transitions {} it",
                    if present { "given" } else { "missing" },
                    if recorded { "have" } else { "lack" }
                )))
            } else {
                Ok(())
            }
        };
        optional("qpos", t.qpos.is_some(), self.qpos.is_some())?;
        optional("qvel", t.qvel.is_some(), self.qvel.is_some())?;
        optional("action_log_prob", t.action_log_prob.is_some(), self.action_log_probs.is_some())?;
        for (what, values, table) in [("qpos", t.qpos, &mut self.qpos), ("qvel", t.qvel, &mut self.qvel)] {
            if let Some(v) = values {
                let table = table.get_or_insert_with(|| Table::new(v.len()));
                size(what, v.len(), table.cols)?;
                table.data.extend_from_slice(v);
            }
        }
        if let Some(lp) = t.action_log_prob {
            self.action_log_probs.get_or_insert_with(Vec::new).push(lp);
        }
        self.observations.data.extend_from_slice(t.observation);
        self.actions.data.extend_from_slice(t.action);
        self.next_observations.data.extend_from_slice(t.next_observation);
        self.rewards.push(t.reward);
        self.terminals.push(t.terminal);
        self.timeouts.push(t.timeout);
        Ok(())
    }

    /// Transition `i` (panics when `i ≥ len`).
    pub fn transition(&self, i: usize) -> Transition<'_> {
        Transition {
            observation: self.observations.row(i),
            action: self.actions.row(i),
            reward: self.rewards[i],
            next_observation: self.next_observations.row(i),
            terminal: self.terminals[i],
            timeout: self.timeouts[i],
            qpos: self.qpos.as_ref().map(|t| t.row(i)),
            qvel: self.qvel.as_ref().map(|t| t.row(i)),
            action_log_prob: self.action_log_probs.as_ref().map(|v| v[i]),
        }
    }

    /// Checks that every table has N rows of the right width (and the task's dimensions, when known).
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let bad = |key: &str, detail: String| Err(Error::Input(format!("dataset: `{key}`: {detail}")));
        if let Some(task) = self.task
            && (self.obs_dim() != task.obs_dim() || self.act_dim() != task.act_dim())
        {
            let (got, want) = ((self.obs_dim(), self.act_dim()), (task.obs_dim(), task.act_dim()));
            return bad("observations/actions", format!("dimensions {got:?} do not match {task} {want:?}"));
        }
        let tables = [
            ("observations", Some(&self.observations)),
            ("actions", Some(&self.actions)),
            ("next_observations", Some(&self.next_observations)),
            ("infos/qpos", self.qpos.as_ref()),
            ("infos/qvel", self.qvel.as_ref()),
        ];
        for (key, table) in tables {
            if let Some(t) = table
                && (t.cols == 0 || t.data.len() != n * t.cols)
            {
                return bad(key, format!("{} values, expected {n} rows of {} (N from rewards)", t.data.len(), t.cols));
            }
        }
        if self.next_observations.cols != self.obs_dim() {
            return bad(
                "next_observations",
                format!("{} columns, expected {}", self.next_observations.cols, self.obs_dim()),
            );
        }
        let vectors = [
            ("terminals", Some(self.terminals.len())),
            ("timeouts", Some(self.timeouts.len())),
            ("infos/action_log_probs", self.action_log_probs.as_ref().map(Vec::len)),
        ];
        for (key, len) in vectors {
            if let Some(len) = len.filter(|&l| l != n) {
                return bad(key, format!("{len} values, expected {n} (N from rewards)"));
            }
        }
        Ok(())
    }

    /// Episode statistics of the transitions (episodes split at `terminals | timeouts`).
    pub fn episode_stats(&self) -> EpisodeStats {
        EpisodeStats::compute(&self.rewards, &self.terminals, &self.timeouts)
    }
}

/// The task a dataset name starts with: `hopper-medium-v2` → hopper, `halfcheetah_expert-v2.hdf5` →
/// halfcheetah, `invertedpendulum-replay` → invertedpendulum (`_`/`-` inside a task name are ignored,
/// so `inverted_pendulum-replay` works too). `None` when no task name is a prefix.
pub fn task_from_name(name: &str) -> Option<Task> {
    let stem = Path::new(name).file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let key: String = stem.chars().filter(|c| *c != '_' && *c != '-').collect::<String>().to_ascii_lowercase();
    Task::ALL.into_iter().find(|t| key.starts_with(t.name()))
}

/// Where the dataset `name` is, for every command and stage that reads one (the one resolver): the
/// first that exists of `<data_dir>/<name>`, `<data_dir>/<name>.hdf5` and `<Minari root>/<name>` (a
/// Minari id such as `mujoco/hopper/medium-v0`, under `$MINARI_DATASETS_PATH`, default
/// `~/.minari/datasets`: [`minari::root`]). An absolute `name` is itself. A file is a D4RL-schema
/// dataset, a directory a Minari one ([`Dataset::load`]).
pub fn locate(name: &Path, data_dir: &Path) -> Option<PathBuf> {
    let with_ext = data_dir.join(format!("{}.hdf5", name.display()));
    [data_dir.join(name), with_ext, minari::root().join(name)].into_iter().find(|p| p.exists())
}

/// The dataset a user means by `name` on the command line: `name` itself when it exists, else
/// [`locate`]'s, else `name` unchanged (so the error names what was asked for).
pub fn resolve_path(name: &Path, data_dir: &Path) -> PathBuf {
    if name.exists() {
        return name.to_path_buf();
    }
    locate(name, data_dir).unwrap_or_else(|| name.to_path_buf())
}

/// Builds `next_observations` for a file without them (see the module docs): returns which rows to keep
/// and, for the kept rows, the next observation, with the new episode ends marked as timeouts.
pub(crate) fn build_next_observations(
    observations: &Table,
    terminals: &[bool],
    timeouts: &[bool],
) -> (Vec<bool>, Table, Vec<bool>) {
    let n = terminals.len();
    let keep: Vec<bool> = (0..n).map(|i| i + 1 < n && !timeouts[i]).collect();
    let mut next = Table::new(observations.cols);
    let mut new_timeouts = Vec::with_capacity(n);
    for i in (0..n).filter(|&i| keep[i]) {
        next.data.extend_from_slice(observations.row(i + 1));
        // Row i + 1 ends an episode by a flag and is dropped: row i, unless it terminates itself, is
        // now the episode's last, cut short with a real next observation. (Row i + 1 being the file's
        // unflagged last row leaves the episode unfinished, as it was.)
        let next_dropped_end = timeouts[i + 1] || (i + 2 == n && terminals[i + 1]);
        new_timeouts.push(!terminals[i] && next_dropped_end);
    }
    (keep, next, new_timeouts)
}

/// The kept elements of `v`.
pub(crate) fn select<T: Copy>(v: &[T], keep: &[bool]) -> Vec<T> {
    v.iter().zip(keep).filter(|(_, k)| **k).map(|(x, _)| *x).collect()
}
