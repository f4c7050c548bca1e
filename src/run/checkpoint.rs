//! Checkpoints on disk: `ckpt/step_<10 digits>/` holding `model.safetensors` (named f32 tensors:
//! weights, targets, optimizer moments, dotted names like `actor.l0.weight`), `buffers.safetensors`
//! (optional large buffers: replay, trajectories) and `state.json` (format version, step, evaluation
//! score, log offsets, the run's resolved config, and the job's own serde state: counters, scalars, RNG
//! stream states). Writes are
//! atomic: everything goes into a hidden temporary directory, each file and the directory are fsynced,
//! then one `rename` publishes it, so a crash at any moment leaves either the old set of checkpoints or
//! the new one. A checkpoint of a step that already has one replaces it (a job may checkpoint twice at
//! one step with different state: collection after each dataset it writes): the old one is first
//! renamed aside, and [`remove_stale_temporaries`] puts it back if the writer died before the new one
//! was in place; files whose bytes did not change are hard-linked from it rather than written again.
//! Keeps the newest N plus the best by evaluation score; `best/` holds, in the same
//! layout, the state of a job that evaluates between its checkpoints at its best evaluation. Knows
//! nothing of what the tensors or the state mean.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::log::LogOffsets;
use crate::error::{Error, Result};

/// Version of the checkpoint layout and `state.json` envelope; bumped on incompatible changes.
/// 2: frozen parameters (Polyak targets, a loaded offline actor) carry no Adam moments.
pub const FORMAT_VERSION: u32 = 2;
/// The versions this build reads: a version-1 checkpoint's extra moments are simply never looked up.
const READABLE_VERSIONS: std::ops::RangeInclusive<u32> = 1..=FORMAT_VERSION;
/// Weights, targets and optimizer state.
pub const MODEL_FILE: &str = "model.safetensors";
/// Optional large buffers.
pub const BUFFERS_FILE: &str = "buffers.safetensors";
/// The JSON state.
pub const STATE_FILE: &str = "state.json";

/// A named f32 tensor on the host, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    /// Dotted name, e.g. `critic1.l2.bias` or `actor.l0.weight.adam_m`.
    pub name: String,
    /// Shape (row-major).
    pub shape: Vec<usize>,
    /// Elements; `shape.iter().product()` of them.
    pub data: Vec<f32>,
}

/// What a job hands over to be checkpointed.
#[derive(Debug, Clone, Default)]
pub struct Snapshot {
    /// The job's serde state (counters, learned scalars, scaler statistics, RNG stream states).
    pub state: serde_json::Value,
    /// Weights and optimizer tensors, always written.
    pub tensors: Vec<NamedTensor>,
    /// Large buffers, written when `run.checkpoint_buffers` is on.
    pub buffers: Vec<NamedTensor>,
}

impl Snapshot {
    /// A snapshot holding `state`, with no tensors yet.
    pub fn new<S: Serialize>(state: &S) -> Result<Self> {
        let state = serde_json::to_value(state)
            .map_err(|e| Error::Input(format!("checkpoint state is not serialisable: {e}")))?;
        Ok(Self { state, tensors: Vec::new(), buffers: Vec::new() })
    }

    /// Adds a weight/optimizer tensor.
    pub fn tensor(&mut self, name: impl Into<String>, shape: &[usize], data: &[f32]) -> &mut Self {
        self.tensors.push(NamedTensor { name: name.into(), shape: shape.to_vec(), data: data.to_vec() });
        self
    }

    /// Adds a large buffer.
    pub fn buffer(&mut self, name: impl Into<String>, shape: &[usize], data: &[f32]) -> &mut Self {
        self.buffers.push(NamedTensor { name: name.into(), shape: shape.to_vec(), data: data.to_vec() });
        self
    }
}

/// What a job implements so the run can checkpoint it; restoring is the job's own constructor,
/// which reads a [`Checkpoint`].
pub trait Checkpointable {
    /// Everything needed to continue exactly; `with_buffers` says whether the large buffers are wanted.
    /// `&mut self`: reading device tensors back needs the job's device.
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot>;
}

#[derive(Debug, Serialize, Deserialize)]
struct StateFile {
    format_version: u32,
    relce_gpu_version: String,
    step: u64,
    eval_score: Option<f64>,
    has_buffers: bool,
    logs: LogOffsets,
    /// The run's resolved config (its `config.toml`) when the checkpoint was written; absent in
    /// checkpoints of older versions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    config: Option<String>,
    state: serde_json::Value,
}

/// A loaded checkpoint.
#[derive(Debug)]
pub struct Checkpoint {
    /// Its directory.
    pub dir: PathBuf,
    /// The global step it holds (steps completed).
    pub step: u64,
    /// The evaluation score recorded with it, if it was taken right after an evaluation.
    pub eval_score: Option<f64>,
    /// The log lengths at that step.
    pub logs: LogOffsets,
    /// The run's resolved config it was written with (`None`: written by an older relce-gpu).
    pub config: Option<String>,
    state: serde_json::Value,
    tensors: BTreeMap<String, NamedTensor>,
    buffers: Option<BTreeMap<String, NamedTensor>>,
}

impl Checkpoint {
    /// Loads and checks a checkpoint directory.
    pub fn load(dir: &Path) -> Result<Self> {
        let bad = |detail: String| Error::Checkpoint { path: dir.to_path_buf(), detail };
        let head = read_state(dir)?;
        let tensors = read_tensors(&dir.join(MODEL_FILE))?;
        let buffers = if head.has_buffers { Some(read_tensors(&dir.join(BUFFERS_FILE))?) } else { None };
        if head.step != step_of(dir).unwrap_or(head.step) {
            return Err(bad(format!("state.json says step {}, the directory name another", head.step)));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            step: head.step,
            eval_score: head.eval_score,
            logs: head.logs,
            config: head.config,
            state: head.state,
            tensors,
            buffers,
        })
    }

    /// The job's state, deserialised.
    pub fn state<S: DeserializeOwned>(&self) -> Result<S> {
        S::deserialize(&self.state).map_err(|e| Error::Checkpoint {
            path: self.dir.join(STATE_FILE),
            detail: format!("job state does not fit this job: {e}"),
        })
    }

    /// The names of the weight/optimizer tensors.
    pub fn tensor_names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The tensor `name`, checked to have `shape`.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        lookup(&self.tensors, &self.dir.join(MODEL_FILE), name, shape)
    }

    /// Whether the large buffers were checkpointed.
    pub fn has_buffers(&self) -> bool {
        self.buffers.is_some()
    }

    /// The buffer `name`, checked to have `shape`.
    pub fn buffer(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        match &self.buffers {
            Some(b) => lookup(b, &self.dir.join(BUFFERS_FILE), name, shape),
            None => Err(Error::Checkpoint {
                path: self.dir.clone(),
                detail: "holds no buffers (run.checkpoint_buffers was off)".into(),
            }),
        }
    }
}

fn lookup<'a>(map: &'a BTreeMap<String, NamedTensor>, file: &Path, name: &str, shape: &[usize]) -> Result<&'a [f32]> {
    let t = map
        .get(name)
        .ok_or_else(|| Error::Checkpoint { path: file.to_path_buf(), detail: format!("no tensor `{name}`") })?;
    if t.shape != shape {
        return Err(Error::Checkpoint {
            path: file.to_path_buf(),
            detail: format!("tensor `{name}` has shape {:?}, expected {shape:?}", t.shape),
        });
    }
    Ok(&t.data)
}

fn read_state(dir: &Path) -> Result<StateFile> {
    let path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io("reading", &path, e))?;
    let head: StateFile = serde_json::from_str(&text)
        .map_err(|e| Error::Checkpoint { path: path.clone(), detail: format!("not a relce-gpu state.json: {e}") })?;
    if !READABLE_VERSIONS.contains(&head.format_version) {
        return Err(Error::Checkpoint {
            path,
            detail: format!(
                "format version {} (this relce-gpu reads {} to {}); use the relce-gpu version that wrote it",
                head.format_version,
                READABLE_VERSIONS.start(),
                READABLE_VERSIONS.end()
            ),
        });
    }
    Ok(head)
}

fn read_tensors(path: &Path) -> Result<BTreeMap<String, NamedTensor>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io("reading", path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::Checkpoint { path: path.to_path_buf(), detail: format!("not a safetensors file: {e}") })?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(Error::Checkpoint {
                path: path.to_path_buf(),
                detail: format!("tensor `{name}` is {:?}, expected F32", view.dtype()),
            });
        }
        let data: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.insert(name.clone(), NamedTensor { name, shape: view.shape().to_vec(), data });
    }
    Ok(out)
}

/// Writes `tensors` as a safetensors file at `path`, or hard-links `unchanged` there when that file
/// holds the same bytes (a replaced checkpoint's file: large buffers are then not written again).
fn write_tensors(path: &Path, tensors: &[NamedTensor], unchanged: Option<&Path>) -> Result<()> {
    let mut bytes: Vec<(String, Vec<u8>, &NamedTensor)> = Vec::with_capacity(tensors.len());
    for t in tensors {
        if t.shape.iter().product::<usize>() != t.data.len() {
            return Err(Error::Checkpoint {
                path: path.to_path_buf(),
                detail: format!(
                    "tensor `{}` has {} elements, its shape {:?} needs {}",
                    t.name,
                    t.data.len(),
                    t.shape,
                    t.shape.iter().product::<usize>()
                ),
            });
        }
        let raw: Vec<u8> = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes.push((t.name.clone(), raw, t));
    }
    let mut views = Vec::with_capacity(bytes.len());
    for (name, raw, t) in &bytes {
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, t.shape.clone(), raw)
            .map_err(|e| Error::Checkpoint { path: path.to_path_buf(), detail: format!("tensor `{name}`: {e}") })?;
        views.push((name.clone(), view));
    }
    // A single metadata entry keeps the header's bytes deterministic (safetensors keeps it in a HashMap).
    let meta = HashMap::from([("format".to_string(), format!("relce-gpu/{FORMAT_VERSION}"))]);
    let file = safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::Checkpoint { path: path.to_path_buf(), detail: format!("serialising: {e}") })?;
    drop(bytes);
    // The old file was fsynced when it was written; a failed link (a filesystem without them) writes.
    if let Some(old) = unchanged
        && same_bytes(old, &file)
        && std::fs::hard_link(old, path).is_ok()
    {
        return Ok(());
    }
    std::fs::write(path, &file).map_err(|e| Error::io("writing", path, e))?;
    fsync_file(path)
}

/// Whether the file at `path` holds exactly `bytes` (false when it cannot be read); reads in chunks,
/// so a large buffers file is not held in memory twice.
fn same_bytes(path: &Path, bytes: &[u8]) -> bool {
    use std::io::Read;
    let Ok(mut f) = File::open(path) else { return false };
    if f.metadata().map_or(true, |m| m.len() != bytes.len() as u64) {
        return false;
    }
    let mut chunk = vec![0u8; 1 << 20];
    let mut at = 0;
    while at < bytes.len() {
        let n = match f.read(&mut chunk) {
            Ok(0) | Err(_) => return false,
            Ok(n) => n.min(bytes.len() - at),
        };
        if chunk[..n] != bytes[at..at + n] {
            return false;
        }
        at += n;
    }
    true
}

fn fsync_file(path: &Path) -> Result<()> {
    File::open(path).and_then(|f| f.sync_all()).map_err(|e| Error::io("syncing", path, e))
}

fn fsync_dir(path: &Path) -> Result<()> {
    File::open(path).and_then(|f| f.sync_all()).map_err(|e| Error::io("syncing directory", path, e))
}

/// The directory name of the checkpoint at `step`.
pub fn dir_name(step: u64) -> String {
    format!("step_{step:010}")
}

/// The step of a checkpoint directory named by [`dir_name`].
pub fn step_of(dir: &Path) -> Option<u64> {
    let name = dir.file_name()?.to_str()?;
    let digits = name.strip_prefix("step_")?;
    if digits.len() == 10 && digits.bytes().all(|b| b.is_ascii_digit()) { digits.parse().ok() } else { None }
}

/// The complete checkpoints under `root`, oldest first.
pub fn list(root: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    if !root.exists() {
        return Ok(out);
    }
    for entry in std::fs::read_dir(root).map_err(|e| Error::io("listing", root, e))?.flatten() {
        let path = entry.path();
        if let Some(step) = step_of(&path)
            && path.is_dir()
        {
            out.push((step, path));
        }
    }
    out.sort();
    Ok(out)
}

/// The newest complete checkpoint under `root`.
pub fn latest(root: &Path) -> Result<Option<PathBuf>> {
    Ok(list(root)?.pop().map(|(_, p)| p))
}

/// Prefix of a temporary directory: a checkpoint being written or being deleted.
const TMP_PREFIX: &str = ".tmp-";
/// Prefix of a checkpoint moved aside while a new one of its step replaces it (see [`write`]).
const REPLACED_PREFIX: &str = ".replaced-";

/// Cleans up after a writer that died: removes temporary directories, and puts back a checkpoint that
/// was moved aside to be replaced when its replacement never got into place (else removes it).
pub fn remove_stale_temporaries(root: &Path) -> Result<()> {
    if !root.exists() {
        return Ok(());
    }
    let mut entries: Vec<(String, PathBuf)> = std::fs::read_dir(root)
        .map_err(|e| Error::io("listing", root, e))?
        .flatten()
        .map(|e| (e.file_name().to_string_lossy().into_owned(), e.path()))
        .collect();
    entries.sort();
    for (name, path) in entries {
        if name.starts_with(TMP_PREFIX) {
            std::fs::remove_dir_all(&path).map_err(|e| Error::io("removing", &path, e))?;
        } else if let Some(rest) = name.strip_prefix(REPLACED_PREFIX) {
            // `.replaced-step_<10 digits>-<pid>`.
            let original = root.join(rest.rsplit_once('-').map_or(rest, |(step, _)| step));
            if step_of(&original).is_some() && !original.exists() {
                std::fs::rename(&path, &original).map_err(|e| Error::io("restoring checkpoint", &original, e))?;
                fsync_dir(root)?;
            } else {
                std::fs::remove_dir_all(&path).map_err(|e| Error::io("removing", &path, e))?;
            }
        }
    }
    Ok(())
}

/// Writes `snapshot` as the checkpoint of `step` under `root`, atomically, with the run's resolved
/// `config` (the TOML text resume compares with). The caller has checked the tensors are finite.
/// Returns the checkpoint's directory. An existing checkpoint of the same step is replaced: at every
/// moment `step_N` is either the old checkpoint, the new one, or (between two renames) the old one
/// under a `.replaced-` name that [`remove_stale_temporaries`] renames back.
pub fn write(
    root: &Path,
    step: u64,
    eval_score: Option<f64>,
    logs: &LogOffsets,
    snapshot: &Snapshot,
    with_buffers: bool,
    config: Option<&str>,
) -> Result<PathBuf> {
    let final_dir = root.join(dir_name(step));
    std::fs::create_dir_all(root).map_err(|e| Error::io("creating directory", root, e))?;
    let tmp = root.join(format!("{TMP_PREFIX}{}-{}", dir_name(step), std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io("removing", &tmp, e))?;
    }
    std::fs::create_dir(&tmp).map_err(|e| Error::io("creating directory", &tmp, e))?;

    let replacing = final_dir.is_dir();
    let unchanged = |file: &str| replacing.then(|| final_dir.join(file));
    write_tensors(&tmp.join(MODEL_FILE), &snapshot.tensors, unchanged(MODEL_FILE).as_deref())?;
    let has_buffers = with_buffers && !snapshot.buffers.is_empty();
    if has_buffers {
        write_tensors(&tmp.join(BUFFERS_FILE), &snapshot.buffers, unchanged(BUFFERS_FILE).as_deref())?;
    }
    let head = StateFile {
        format_version: FORMAT_VERSION,
        relce_gpu_version: env!("CARGO_PKG_VERSION").to_string(),
        step,
        eval_score,
        has_buffers,
        logs: logs.clone(),
        config: config.map(str::to_string),
        state: snapshot.state.clone(),
    };
    let state_path = tmp.join(STATE_FILE);
    let json = serde_json::to_string_pretty(&head).map_err(|e| Error::Input(format!("checkpoint state: {e}")))? + "\n";
    std::fs::write(&state_path, json).map_err(|e| Error::io("writing", &state_path, e))?;
    fsync_file(&state_path)?;
    fsync_dir(&tmp)?;

    let replaced = root.join(format!("{REPLACED_PREFIX}{}-{}", dir_name(step), std::process::id()));
    if replacing {
        std::fs::rename(&final_dir, &replaced).map_err(|e| Error::io("moving aside checkpoint", &final_dir, e))?;
        fsync_dir(root)?;
    }
    std::fs::rename(&tmp, &final_dir).map_err(|e| Error::io("publishing checkpoint", &final_dir, e))?;
    fsync_dir(root)?;
    if replacing {
        std::fs::remove_dir_all(&replaced).map_err(|e| Error::io("removing", &replaced, e))?;
    }
    Ok(final_dir)
}

/// Deletes a checkpoint so that a crash midway never leaves a half-deleted one that looks complete:
/// one `rename` first turns it into a temporary (which `remove_stale_temporaries` also cleans up).
fn discard(root: &Path, dir: &Path) -> Result<()> {
    let name = dir.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let doomed = root.join(format!("{TMP_PREFIX}discard-{name}-{}", std::process::id()));
    std::fs::rename(dir, &doomed).map_err(|e| Error::io("retiring checkpoint", dir, e))?;
    fsync_dir(root)?;
    std::fs::remove_dir_all(&doomed).map_err(|e| Error::io("removing", &doomed, e))
}

/// The checkpoint under `root` with the highest evaluation score (ties: the earliest): its step,
/// score and directory; `None` when no checkpoint has a score.
pub fn best(root: &Path) -> Result<Option<(u64, f64, PathBuf)>> {
    let mut best: Option<(u64, f64, PathBuf)> = None;
    for (step, dir) in list(root)? {
        if let Some(score) = read_state(&dir).ok().and_then(|h| h.eval_score)
            && best.as_ref().is_none_or(|(_, b, _)| score > *b)
        {
            best = Some((step, score, dir));
        }
    }
    Ok(best)
}

/// Deletes checkpoints except the newest `keep_last` and the best by evaluation score (ties: the
/// earliest). Returns the best one's directory, if any checkpoint has a score.
pub fn prune(root: &Path, keep_last: usize) -> Result<Option<PathBuf>> {
    let all = list(root)?;
    let best = best(root)?;
    let keep_from = all.len().saturating_sub(keep_last);
    for (i, (step, dir)) in all.iter().enumerate() {
        let is_best = best.as_ref().is_some_and(|(s, _, _)| s == step);
        if i < keep_from && !is_best {
            discard(root, dir)?;
        }
    }
    Ok(best.map(|(_, _, dir)| dir))
}

/// Which checkpoint of a run to open: the newest, the one of a step, or the best evaluation's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Choice {
    Newest,
    Step(u64),
    /// The state a job kept at its best evaluation (`best/`, see `Run::keep_best`).
    Best,
}

impl std::str::FromStr for Choice {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "best" => Ok(Choice::Best),
            _ => s.parse().map(Choice::Step).map_err(|_| format!("`{s}`: expected a step (a number) or `best`")),
        }
    }
}

/// The step and directory of the checkpoint `choice` names in the run directory `run_dir`, or an
/// error listing what the run holds.
pub fn choose(run_dir: &Path, choice: Choice) -> Result<(u64, PathBuf)> {
    let root = run_dir.join(super::dir::CKPT_DIR);
    let checkpoints = list(&root)?;
    match choice {
        Choice::Newest => checkpoints
            .last()
            .cloned()
            .ok_or_else(|| Error::Input(format!("--run `{}`: holds no checkpoint yet", run_dir.display()))),
        Choice::Step(step) => checkpoints.iter().find(|(s, _)| *s == step).cloned().ok_or_else(|| {
            let steps: Vec<String> = checkpoints.iter().map(|(s, _)| s.to_string()).collect();
            Error::Input(format!(
                "--checkpoint {step}: `{}` holds checkpoints at steps {}; pass one of them, or `best`",
                root.display(),
                steps.join(", ")
            ))
        }),
        Choice::Best => {
            let best_root = run_dir.join(super::dir::BEST_DIR);
            best(&best_root)?.map(|(step, _, dir)| (step, dir)).ok_or_else(|| {
                Error::Input(format!(
                    "--checkpoint best: `{}` holds no evaluated checkpoint (the run has not evaluated yet, or \
                     was trained by a relce-gpu that did not keep its best evaluation); pass a step of `{}`",
                    best_root.display(),
                    root.display()
                ))
            })
        }
    }
}

/// Removes checkpoints newer than `step` (when a run resumes from an older one, they belong to the
/// abandoned continuation).
pub fn remove_newer_than(root: &Path, step: u64) -> Result<Vec<PathBuf>> {
    let mut removed = Vec::new();
    for (s, dir) in list(root)? {
        if s > step {
            discard(root, &dir)?;
            removed.push(dir);
        }
    }
    Ok(removed)
}
