//! HDF5 files in D4RL's schema (see the `data` module docs), through `hdf5-metno` over the system
//! libhdf5. Reading takes every dtype D4RL and h5py use (f32 or f64 floats; flags as h5py's bool enum,
//! any integer or float 0/1; rewards and flags as (N) or (N, 1)) and turns every problem into an
//! [`Error::Dataset`] or [`Error::DatasetShape`] naming the file, the key, its shape and what was expected.
//! Reading also counts each float array's NaN and ±inf values ([`KeyInfo::non_finite`]) and
//! [`RawDataset::check_finite`] refuses them where training would read them.
//! Writing goes through a temporary file in the same directory: every libhdf5 error fails the write
//! (the file is flushed and closed explicitly, since libhdf5 keeps chunks cached until then), the file
//! is read back and compared with what was written, then fsync and rename publish it; on any failure
//! (a full disk) the temporary file is removed and nothing is published, so a reader never sees half
//! a file. This file does no statistics and no task logic beyond dimension checks.

use std::fs::File as StdFile;
use std::path::{Path, PathBuf};

use hdf5::file::FileCloseDegree;
use hdf5::types::{FixedAscii, FixedUnicode, TypeDescriptor, VarLenAscii, VarLenUnicode};
use serde::Serialize;

use super::{Dataset, LoadNotes, MetaValue, Metadata, Table, build_next_observations, meta, select, task_from_name};
use crate::env::Task;
use crate::error::{Error, Result, fmt_shape};

/// One HDF5 dataset of a file: its full key, shape and dtype (numpy's names: `float32`, `bool`, …).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KeyInfo {
    /// Path inside the file without the leading `/`, e.g. `infos/qpos`.
    pub key: String,
    /// Shape (empty for a scalar).
    pub shape: Vec<usize>,
    /// Element type.
    pub dtype: String,
    /// How many values are NaN or ±inf, for the float arrays the reader reads (observations, actions,
    /// rewards, next_observations, infos/qpos, infos/qvel, infos/action_log_probs); `None` for other keys.
    pub non_finite: Option<usize>,
}

/// A file's arrays as stored (rewards and flags squeezed to (N)), before the task check and before
/// missing `next_observations` are built. [`RawDataset::into_dataset`] makes the [`Dataset`].
#[derive(Debug, Clone)]
pub struct RawDataset {
    /// The file.
    pub path: PathBuf,
    /// Every HDF5 dataset in the file, in key order.
    pub keys: Vec<KeyInfo>,
    /// `observations` (N, obs_dim).
    pub observations: Table,
    /// `actions` (N, act_dim).
    pub actions: Table,
    /// `rewards` (N).
    pub rewards: Vec<f32>,
    /// `terminals` (N).
    pub terminals: Vec<bool>,
    /// `timeouts` (N).
    pub timeouts: Vec<bool>,
    /// `next_observations` (N, obs_dim), when the file has them.
    pub next_observations: Option<Table>,
    /// `infos/qpos` (N, nq).
    pub qpos: Option<Table>,
    /// `infos/qvel` (N, nv).
    pub qvel: Option<Table>,
    /// `infos/action_log_probs` (N).
    pub action_log_probs: Option<Vec<f32>>,
    /// Scalar `metadata/*` entries.
    pub metadata: Metadata,
}

/// The arrays training reads: [`RawDataset::check_finite`] refuses NaN and ±inf in them.
const TRAINED_ON: [&str; 4] = ["observations", "actions", "rewards", "next_observations"];

/// Most elements one array may claim (2^33, 32 GiB of f32); more means a corrupt header.
const MAX_ELEMENTS: usize = 1 << 33;

/// Largest fixed-length metadata string read in full (longer ones are cut).
type FixedStr = FixedAscii<4096>;
type FixedUtf8 = FixedUnicode<4096>;

pub(crate) fn dataset_err(path: &Path, key: &str, detail: impl Into<String>) -> Error {
    Error::Dataset { path: path.to_path_buf(), key: key.to_string(), detail: detail.into() }
}

pub(crate) fn shape_err(path: &Path, key: &str, got: &[usize], expected: impl Into<String>) -> Error {
    Error::DatasetShape { path: path.to_path_buf(), key: key.to_string(), got: got.to_vec(), expected: expected.into() }
}

/// Reads a whole file through one open handle (`minari.rs` reads its episode groups through it too).
pub(crate) struct Reader<'a> {
    pub(crate) path: &'a Path,
    pub(crate) file: hdf5::File,
}

/// What [`Reader::find`] returns: the dataset, its shape and its dtype.
pub(crate) type Found = (hdf5::Dataset, Vec<usize>, TypeDescriptor);

impl Reader<'_> {
    /// The dataset at `key`, its shape and dtype; `None` when the key is absent.
    pub(crate) fn find(&self, key: &str) -> Result<Option<Found>> {
        // `link_exists` on a nested key needs every parent group to exist.
        let mut prefix = String::new();
        for part in key.split('/') {
            if !prefix.is_empty() {
                prefix.push('/');
            }
            prefix.push_str(part);
            if !self.file.link_exists(&prefix) {
                return Ok(None);
            }
        }
        let ds = self.file.dataset(key).map_err(|e| {
            dataset_err(self.path, key, format!("is not a readable HDF5 dataset (a group, or a corrupt file?): {e}"))
        })?;
        let dtype = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| dataset_err(self.path, key, format!("has an unsupported dtype: {e}")))?;
        let shape = ds.shape();
        Ok(Some((ds, shape, dtype)))
    }

    fn require(&self, key: &str) -> Result<Found> {
        self.find(key)?.ok_or_else(|| {
            dataset_err(
                self.path,
                key,
                "is missing (a D4RL file has observations, actions, rewards, terminals, timeouts)",
            )
        })
    }

    fn read_failed(&self, key: &str, shape: &[usize], dtype: &TypeDescriptor, e: hdf5::Error) -> Error {
        dataset_err(
            self.path,
            key,
            format!("reading {} {dtype} failed (truncated or corrupt file?): {e}", fmt_shape(shape)),
        )
    }

    /// Refuses shapes no real dataset has, which only a corrupt header claims (before allocating for them).
    fn plausible(&self, key: &str, shape: &[usize]) -> Result<()> {
        let elements = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
        match elements {
            Some(n) if n <= MAX_ELEMENTS => Ok(()),
            _ => Err(dataset_err(self.path, key, format!("claims shape {}: a corrupt header?", fmt_shape(shape)))),
        }
    }

    /// The values of a float array, row-major, as f32.
    fn floats(&self, key: &str, ds: &hdf5::Dataset, shape: &[usize], dtype: &TypeDescriptor) -> Result<Vec<f32>> {
        if !matches!(dtype, TypeDescriptor::Float(_)) {
            return Err(dataset_err(self.path, key, format!("has dtype {dtype}, expected float32 (or float64)")));
        }
        self.plausible(key, shape)?;
        ds.read_raw::<f32>().map_err(|e| self.read_failed(key, shape, dtype, e))
    }

    /// A 2-D float table of `n` rows (`n = None`: any).
    pub(crate) fn table(&self, key: &str, found: Found, n: Option<usize>) -> Result<Table> {
        let (ds, shape, dtype) = found;
        let rows = n.map(|n| n.to_string()).unwrap_or_else(|| "N".into());
        if shape.len() != 2 || shape[1] == 0 || n.is_some_and(|n| shape[0] != n) {
            return Err(shape_err(self.path, key, &shape, format!("({rows}, D) with D ≥ 1")));
        }
        Ok(Table { cols: shape[1], data: self.floats(key, &ds, &shape, &dtype)? })
    }

    /// A vector of `n` floats stored as (N) or (N, 1).
    pub(crate) fn vector(&self, key: &str, found: Found, n: usize) -> Result<Vec<f32>> {
        let (ds, shape, dtype) = found;
        check_vector_shape(self.path, key, &shape, n)?;
        self.floats(key, &ds, &shape, &dtype)
    }

    /// `n` flags stored as (N) or (N, 1): h5py's bool, any integer or float holding 0 or 1.
    fn flags(&self, key: &str, n: usize) -> Result<Vec<bool>> {
        self.flags_of(key, self.require(key)?, n)
    }

    /// The flags of a found dataset (see [`Reader::flags`]).
    pub(crate) fn flags_of(&self, key: &str, found: Found, n: usize) -> Result<Vec<bool>> {
        let (ds, shape, dtype) = found;
        check_vector_shape(self.path, key, &shape, n)?;
        self.plausible(key, &shape)?;
        let not_01 = |i: usize, v: String| {
            dataset_err(self.path, key, format!("row {i} holds {v}; a flag must be 0 or 1 (false or true)"))
        };
        match dtype {
            TypeDescriptor::Boolean => ds.read_raw::<bool>().map_err(|e| self.read_failed(key, &shape, &dtype, e)),
            TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) => {
                let v = ds.read_raw::<i64>().map_err(|e| self.read_failed(key, &shape, &dtype, e))?;
                v.iter()
                    .enumerate()
                    .map(|(i, &x)| match x {
                        0 => Ok(false),
                        1 => Ok(true),
                        _ => Err(not_01(i, x.to_string())),
                    })
                    .collect()
            }
            TypeDescriptor::Float(_) => {
                let v = ds.read_raw::<f64>().map_err(|e| self.read_failed(key, &shape, &dtype, e))?;
                v.iter()
                    .enumerate()
                    .map(|(i, &x)| {
                        if x == 0.0 {
                            Ok(false)
                        } else if x == 1.0 {
                            Ok(true)
                        } else {
                            Err(not_01(i, x.to_string()))
                        }
                    })
                    .collect()
            }
            other => {
                Err(dataset_err(self.path, key, format!("has dtype {other}, expected bool (or an integer/float 0/1)")))
            }
        }
    }

    /// Every HDF5 dataset under `group` (recursively), with shapes and dtypes.
    pub(crate) fn list(&self, group: &hdf5::Group, out: &mut Vec<KeyInfo>) -> Result<()> {
        let names = group.member_names().map_err(|e| dataset_err(self.path, &group.name(), format!("{e}")))?;
        for name in names {
            if let Ok(ds) = group.dataset(&name) {
                let dtype = ds.dtype().and_then(|t| t.to_descriptor()).map(|d| d.to_string());
                let key = ds.name().trim_start_matches('/').to_string();
                let dtype = dtype.unwrap_or_else(|_| "unsupported".into());
                out.push(KeyInfo { key, shape: ds.shape(), dtype, non_finite: None });
            } else if let Ok(sub) = group.group(&name) {
                self.list(&sub, out)?;
            }
        }
        Ok(())
    }

    /// The scalar strings and numbers under `metadata/` (a value that cannot be read is left out).
    fn metadata(&self, keys: &[KeyInfo]) -> Metadata {
        let mut out = Metadata::default();
        for info in keys.iter().filter(|k| k.key.starts_with("metadata/")) {
            if info.shape.iter().product::<usize>() != 1 {
                continue; // arrays such as policy weights
            }
            let Ok(ds) = self.file.dataset(&info.key) else { continue };
            let Ok(dtype) = ds.dtype().and_then(|t| t.to_descriptor()) else { continue };
            let value = match dtype {
                TypeDescriptor::VarLenUnicode => first(ds.read_raw::<VarLenUnicode>()).map(|s| s.as_str().into()),
                TypeDescriptor::VarLenAscii => first(ds.read_raw::<VarLenAscii>()).map(|s| s.as_str().into()),
                TypeDescriptor::FixedAscii(_) => first(ds.read_raw::<FixedStr>()).map(|s| s.as_str().into()),
                TypeDescriptor::FixedUnicode(_) => first(ds.read_raw::<FixedUtf8>()).map(|s| s.as_str().into()),
                TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) | TypeDescriptor::Boolean => {
                    first(ds.read_raw::<i64>()).map(MetaValue::Int)
                }
                TypeDescriptor::Float(_) => first(ds.read_raw::<f64>()).map(MetaValue::Float),
                _ => None,
            };
            if let Some(v) = value {
                out.0.insert(info.key["metadata/".len()..].to_string(), v);
            }
        }
        out
    }
}

/// Listing order: the schema's root keys as D4RL lists them, other root keys, `infos/*`, `metadata/*`, the rest.
fn key_order(key: &str) -> (usize, String) {
    const ROOT: [&str; 6] = ["observations", "actions", "rewards", "next_observations", "terminals", "timeouts"];
    let rank = match ROOT.iter().position(|k| *k == key) {
        Some(i) => i,
        None if !key.contains('/') => ROOT.len(),
        None if key.starts_with("infos/") => ROOT.len() + 1,
        None if key.starts_with("metadata/") => ROOT.len() + 2,
        None => ROOT.len() + 3,
    };
    (rank, key.to_string())
}

fn first<T>(values: hdf5::Result<Vec<T>>) -> Option<T> {
    values.ok().and_then(|v| v.into_iter().next())
}

fn check_vector_shape(path: &Path, key: &str, shape: &[usize], n: usize) -> Result<()> {
    match shape {
        [rows] | [rows, 1] if *rows == n => Ok(()),
        _ => Err(shape_err(path, key, shape, format!("({n},) or ({n}, 1), N from observations"))),
    }
}

impl RawDataset {
    /// Reads every array of a D4RL-schema file. Checks ranks, row counts and dtypes, not the task.
    pub fn read(path: &Path) -> Result<RawDataset> {
        let stat = std::fs::metadata(path).map_err(|e| Error::io("reading dataset", path, e))?;
        if stat.is_dir() {
            let what = "is a directory; expected an HDF5 file (a D4RL-schema dataset such as hopper-medium-v2.hdf5)";
            return Err(dataset_err(path, "", what));
        }
        let size = stat.len();
        let file = without_file_locks().open(path).map_err(|e| {
            let msg = e.to_string();
            let what = if msg.contains("truncated") {
                format!("the file is truncated ({size} bytes; cut off while downloading or writing?): {msg}")
            } else if msg.contains("signature") {
                format!("not an HDF5 file (no HDF5 signature in its {size} bytes; corrupt or another format?): {msg}")
            } else {
                format!("cannot be opened as HDF5 ({size} bytes): {msg}")
            };
            dataset_err(path, "", what)
        })?;
        let r = Reader { path, file };
        let mut keys = Vec::new();
        r.list(&r.file, &mut keys)?;
        keys.sort_by_cached_key(|k| key_order(&k.key));

        let observations = r.table("observations", r.require("observations")?, None)?;
        let n = observations.rows();
        if n == 0 {
            return Err(shape_err(path, "observations", &[0, observations.cols], "(N, D) with N ≥ 1 (no transitions)"));
        }
        let actions = r.table("actions", r.require("actions")?, Some(n))?;
        let rewards = r.vector("rewards", r.require("rewards")?, n)?;
        let terminals = r.flags("terminals", n)?;
        let timeouts = r.flags("timeouts", n)?;
        let optional_table = |key: &str| r.find(key)?.map(|f| r.table(key, f, Some(n))).transpose();
        let next_observations = optional_table("next_observations")?;
        if let Some(next) = &next_observations
            && next.cols != observations.cols
        {
            let got = [n, next.cols];
            return Err(shape_err(path, "next_observations", &got, fmt_shape(&[n, observations.cols])));
        }
        let qpos = optional_table("infos/qpos")?;
        let qvel = optional_table("infos/qvel")?;
        let action_log_probs =
            r.find("infos/action_log_probs")?.map(|f| r.vector("infos/action_log_probs", f, n)).transpose()?;
        let metadata = r.metadata(&keys);
        let mut raw = RawDataset {
            path: path.to_path_buf(),
            keys,
            observations,
            actions,
            rewards,
            terminals,
            timeouts,
            next_observations,
            qpos,
            qvel,
            action_log_probs,
            metadata,
        };
        let counts: Vec<(&str, usize)> = raw
            .float_arrays()
            .into_iter()
            .map(|(key, _, data)| (key, data.iter().filter(|v| !v.is_finite()).count()))
            .collect();
        for info in &mut raw.keys {
            info.non_finite = counts.iter().find(|(key, _)| *key == info.key).map(|&(_, count)| count);
        }
        Ok(raw)
    }

    /// The float arrays read, as (key, values per row, values): (N) vectors have 1 value per row.
    fn float_arrays(&self) -> Vec<(&'static str, usize, &[f32])> {
        let tables = [
            ("observations", Some(&self.observations)),
            ("actions", Some(&self.actions)),
            ("next_observations", self.next_observations.as_ref()),
            ("infos/qpos", self.qpos.as_ref()),
            ("infos/qvel", self.qvel.as_ref()),
        ];
        let vectors = [("rewards", Some(&self.rewards)), ("infos/action_log_probs", self.action_log_probs.as_ref())];
        let tables = tables.into_iter().filter_map(|(key, t)| t.map(|t| (key, t.cols, t.data.as_slice())));
        tables.chain(vectors.into_iter().filter_map(|(key, v)| v.map(|v| (key, 1, v.as_slice())))).collect()
    }

    /// Refuses NaN and ±inf in the arrays training reads (observations, actions, rewards,
    /// next_observations): the error names the first one's key, row and column (file rows, from 0),
    /// that key's count and the other keys' counts.
    pub fn check_finite(&self) -> Result<()> {
        let bad: Vec<(&str, usize, &[f32], usize)> = self
            .float_arrays()
            .into_iter()
            .filter(|(key, ..)| TRAINED_ON.contains(key))
            .map(|(key, cols, data)| (key, cols, data, data.iter().filter(|v| !v.is_finite()).count()))
            .filter(|&(.., count)| count > 0)
            .collect();
        let Some(&(key, cols, data, count)) = bad.first() else { return Ok(()) };
        let i = data.iter().position(|v| !v.is_finite()).expect("should exist: counted above");
        let at = if cols == 1 { format!("row {i}") } else { format!("row {}, column {}", i / cols, i % cols) };
        let others: Vec<String> = bad[1..].iter().map(|(key, .., count)| format!("{key} {count}")).collect();
        let also =
            if others.is_empty() { String::new() } else { format!("; non-finite values in {} too", others.join(", ")) };
        let detail = format!(
            "holds {count} non-finite values (NaN or ±inf), the first ({}) at {at} (rows from 0){also}; training \
             needs finite values (`data inspect` counts them per key)",
            data[i]
        );
        Err(dataset_err(&self.path, key, detail))
    }

    /// Rows in the file.
    pub fn rows(&self) -> usize {
        self.rewards.len()
    }

    /// The task: `task` if given, else `metadata/task`, else the file name's prefix, with where it came from.
    pub fn resolve_task(&self, task: Option<Task>) -> Result<Option<(Task, &'static str)>> {
        if let Some(t) = task {
            return Ok(Some((t, "given")));
        }
        if let Some(name) = self.metadata.get_str(meta::TASK) {
            let t: Task = name.parse().map_err(|_| {
                dataset_err(&self.path, "metadata/task", format!("names an unknown task `{name}` (pass --task)"))
            })?;
            return Ok(Some((t, "metadata")));
        }
        Ok(task_from_name(&self.path.to_string_lossy()).map(|t| (t, "file name")))
    }

    /// Checks the arrays against the task (see [`RawDataset::resolve_task`]) and builds the dataset;
    /// without `next_observations` they are built as the `data` module docs say.
    pub fn into_dataset(self, task: Option<Task>) -> Result<Dataset> {
        let resolved = self.resolve_task(task)?;
        let n = self.rows();
        if let Some((task, source)) = resolved {
            let hint = if source == "given" { String::new() } else { format!("; task {task} from the {source}") };
            let dims = [
                ("observations", self.observations.cols, task.obs_dim(), "obs_dim"),
                ("actions", self.actions.cols, task.act_dim(), "act_dim"),
            ];
            for (key, got, want, what) in dims {
                if got != want {
                    let expected = format!("({n}, {want}) ({task}: {what} {want}{hint})");
                    return Err(shape_err(&self.path, key, &[n, got], expected));
                }
            }
        }
        let mut notes = LoadNotes {
            file_rows: n,
            built_next_observations: self.next_observations.is_none(),
            task_source: resolved.map(|(_, s)| s),
            ..LoadNotes::default()
        };
        let mut ds = Dataset {
            task: resolved.map(|(t, _)| t),
            observations: self.observations,
            actions: self.actions,
            rewards: self.rewards,
            next_observations: Table::default(),
            terminals: self.terminals,
            timeouts: self.timeouts,
            qpos: self.qpos,
            qvel: self.qvel,
            action_log_probs: self.action_log_probs,
            metadata: self.metadata,
            notes: LoadNotes::default(),
        };
        match self.next_observations {
            Some(next) => {
                let ends = ds.terminals.iter().zip(&ds.timeouts).map(|(a, b)| *a || *b);
                notes.unflagged_breaks = ends
                    .take(n - 1)
                    .enumerate()
                    .filter(|&(i, e)| !e && next.row(i) != ds.observations.row(i + 1))
                    .count();
                ds.next_observations = next;
            }
            None => {
                let (keep, next, timeouts) = build_next_observations(&ds.observations, &ds.terminals, &ds.timeouts);
                notes.dropped_rows = keep.iter().filter(|k| !**k).count();
                notes.dropped_terminals = ds.terminals.iter().zip(&keep).filter(|(t, k)| **t && !**k).count();
                ds.observations = ds.observations.select_rows(&keep);
                ds.actions = ds.actions.select_rows(&keep);
                ds.rewards = select(&ds.rewards, &keep);
                ds.terminals = select(&ds.terminals, &keep);
                ds.timeouts = timeouts;
                ds.next_observations = next;
                ds.qpos = ds.qpos.map(|t| t.select_rows(&keep));
                ds.qvel = ds.qvel.map(|t| t.select_rows(&keep));
                ds.action_log_probs = ds.action_log_probs.map(|v| select(&v, &keep));
            }
        }
        ds.notes = notes;
        Ok(ds)
    }
}

// ---------------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------------

/// Rows per HDF5 chunk of the written arrays (compressed with deflate where libhdf5 has it).
const CHUNK_ROWS: usize = 16_384;

/// Writes `ds` to `path` atomically; see [`Dataset::write`].
pub(crate) fn write(ds: &Dataset, path: &Path) -> Result<()> {
    ds.validate()?;
    if ds.is_empty() {
        return Err(Error::Input(format!(
            "dataset `{}`: refusing to write a dataset of no transitions",
            path.display()
        )));
    }
    let mut metadata = ds.metadata.clone();
    metadata.insert(meta::VERSION, env!("CARGO_PKG_VERSION"));
    metadata.insert(meta::FORMAT_VERSION, super::FORMAT_VERSION);
    metadata.insert(meta::TRANSITIONS, ds.len());
    if let Some(task) = ds.task {
        metadata.insert(meta::TASK, task.name());
    }

    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if path.file_name().is_none() {
        return Err(Error::Input(format!("dataset path `{}` has no file name", path.display())));
    }
    let tmp = crate::files::temporary(path);
    let result =
        write_file(ds, &metadata, &tmp, path).and_then(|()| verify(ds, &metadata, &tmp, path)).and_then(|()| {
            StdFile::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| Error::io("syncing", &tmp, e))?;
            std::fs::rename(&tmp, path).map_err(|e| Error::io("publishing dataset", path, e))?;
            StdFile::open(&dir).and_then(|f| f.sync_all()).map_err(|e| Error::io("syncing directory", &dir, e))
        });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Opens and creates HDF5 files without HDF5's file locks. Our files are written whole under a
/// temporary name and renamed, so no reader sees one being written; and the locks fail where
/// `flock` is missing (network filesystems on clusters) or held by another process through an
/// inherited descriptor (HDF5 opens without close-on-exec, so a child process started meanwhile
/// keeps the lock: seen as "unable to lock file, errno = 11" in the parallel test suite).
pub(crate) fn without_file_locks() -> hdf5::FileBuilder {
    let mut builder = hdf5::File::with_options();
    builder.with_fapl(|fapl| fapl.file_locking(false));
    builder
}

fn write_file(ds: &Dataset, metadata: &Metadata, tmp: &Path, path: &Path) -> Result<()> {
    let fail = |key: &str| {
        let key = key.to_string();
        move |e: hdf5::Error| dataset_err(path, &key, format!("writing (through `{}`) failed: {e}", tmp.display()))
    };
    let mut builder = without_file_locks();
    // Closing then closes every object still open and flushes it, and reports what fails.
    builder.with_fapl(|fapl| fapl.fclose_degree(FileCloseDegree::Strong));
    let file = builder.create(tmp).map_err(fail(""))?;
    let infos = if ds.qpos.is_some() || ds.qvel.is_some() || ds.action_log_probs.is_some() {
        Some(file.create_group("infos").map_err(fail("infos"))?)
    } else {
        None
    };
    let tables = [
        ("observations", Some(&ds.observations)),
        ("actions", Some(&ds.actions)),
        ("next_observations", Some(&ds.next_observations)),
        ("infos/qpos", ds.qpos.as_ref()),
        ("infos/qvel", ds.qvel.as_ref()),
    ];
    for (key, table) in tables {
        let Some(table) = table else { continue };
        let view = ndarray::ArrayView2::from_shape((table.rows(), table.cols), &table.data)
            .expect("should match: Dataset::validate checked the sizes");
        let (group, name) = match key.strip_prefix("infos/") {
            Some(leaf) => (infos.as_ref().expect("should exist: created when any infos/* key is present"), leaf),
            None => (&*file, key),
        };
        put(group, name, view).map_err(fail(key))?;
    }
    put(&file, "rewards", ds.rewards.as_slice().into()).map_err(fail("rewards"))?;
    put(&file, "terminals", ds.terminals.as_slice().into()).map_err(fail("terminals"))?;
    put(&file, "timeouts", ds.timeouts.as_slice().into()).map_err(fail("timeouts"))?;
    if let (Some(lp), Some(infos)) = (&ds.action_log_probs, &infos) {
        put(infos, "action_log_probs", lp.as_slice().into()).map_err(fail("infos/action_log_probs"))?;
    }

    let meta_group = file.create_group("metadata").map_err(fail("metadata"))?;
    for (key, value) in metadata.iter() {
        let full = format!("metadata/{key}");
        let mut group = meta_group.clone();
        let mut parts: Vec<&str> = key.split('/').collect();
        let leaf = parts.pop().unwrap_or_default();
        for part in parts {
            group = match group.group(part) {
                Ok(g) => g,
                Err(_) => group.create_group(part).map_err(fail(&full))?,
            };
        }
        match value {
            MetaValue::Str(s) => {
                let v: VarLenUnicode =
                    s.parse().map_err(|e| dataset_err(path, &full, format!("is not storable text: {e}")))?;
                group.new_dataset::<VarLenUnicode>().create(leaf).and_then(|d| d.write_scalar(&v))
            }
            MetaValue::Int(i) => group.new_dataset::<i64>().create(leaf).and_then(|d| d.write_scalar(i)),
            MetaValue::Float(x) => group.new_dataset::<f64>().create(leaf).and_then(|d| d.write_scalar(x)),
        }
        .map_err(fail(&full))?;
    }
    // libhdf5 keeps chunks and metadata cached: most of the file is written here, where a full disk shows.
    drop((infos, meta_group));
    file.flush().map_err(fail(""))?;
    file.close().map_err(fail(""))
}

/// Reads the written temporary file back with our reader and compares every array, bit for bit, and
/// the metadata with what was written: a file libhdf5 reported written but that does not read back
/// whole is never published.
fn verify(ds: &Dataset, metadata: &Metadata, tmp: &Path, path: &Path) -> Result<()> {
    let unreadable =
        |e: Error| dataset_err(path, "", format!("the written `{}` does not read back: {e}", tmp.display()));
    let back = RawDataset::read(tmp).map_err(unreadable)?;
    let written = RawDataset {
        path: tmp.to_path_buf(),
        keys: Vec::new(),
        observations: ds.observations.clone(),
        actions: ds.actions.clone(),
        rewards: ds.rewards.clone(),
        terminals: ds.terminals.clone(),
        timeouts: ds.timeouts.clone(),
        next_observations: Some(ds.next_observations.clone()),
        qpos: ds.qpos.clone(),
        qvel: ds.qvel.clone(),
        action_log_probs: ds.action_log_probs.clone(),
        metadata: metadata.clone(),
    };
    let differs = |key: &str| {
        Err(dataset_err(path, key, format!("reads back from `{}` other than it was written", tmp.display())))
    };
    // Bit for bit, so that a NaN compares equal to itself; no copies of the arrays.
    let same_bits =
        |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    let (got, want) = (back.float_arrays(), written.float_arrays());
    if got.len() != want.len() {
        return differs("");
    }
    for ((key, cols, data), (_, want_cols, want_data)) in got.into_iter().zip(want) {
        if cols != want_cols || !same_bits(data, want_data) {
            return differs(key);
        }
    }
    if back.terminals != written.terminals {
        return differs("terminals");
    }
    if back.timeouts != written.timeouts {
        return differs("timeouts");
    }
    // Debug text, so that a NaN value compares equal to itself.
    if format!("{:?}", back.metadata) != format!("{:?}", written.metadata) {
        return differs("metadata");
    }
    Ok(())
}

/// Writes one array, chunked by [`CHUNK_ROWS`] rows, with shuffle + deflate (level 4) when libhdf5 has
/// deflate (Debian's has).
pub(crate) fn put<T: hdf5::H5Type, D: ndarray::Dimension>(
    group: &hdf5::Group,
    name: &str,
    data: ndarray::ArrayView<'_, T, D>,
) -> hdf5::Result<()> {
    let mut chunk = data.shape().to_vec();
    chunk[0] = chunk[0].min(CHUNK_ROWS);
    let mut builder = group.new_dataset_builder().with_data(data).chunk(chunk);
    if hdf5::filters::deflate_available() {
        builder = builder.shuffle().deflate(4);
    }
    builder.create(name).map(|_| ())
}
