//! The run's log files and their fixed schemas: `progress.csv` (one row per log step: `step,epoch,
//! wall_time` then every declared metric, empty when not set), `metrics.jsonl` (the same row as one
//! JSON object, `null` when not set or not finite), `eval.csv` (one row per evaluation episode) and the
//! TensorBoard event file. Rows are written whole with one `write` each; a checkpoint records every
//! file's length, and a resume cuts the files back to those lengths, so a resumed run's logs are the
//! bytes an uninterrupted run writes. The lengths are checked before any file is cut: each must end
//! a whole row (record) past the header, or the resume is refused. Knows nothing of what the metrics
//! mean.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::names::Metric;
use super::tensorboard::{self, EventWriter};
use crate::error::{Error, Result};

/// File names inside the run directory.
pub const PROGRESS_CSV: &str = "progress.csv";
/// One JSON object per log step.
pub const METRICS_JSONL: &str = "metrics.jsonl";
/// One row per evaluation episode.
pub const EVAL_CSV: &str = "eval.csv";
/// The final evaluation of an online run (`eval.csv`'s schema), written whole at its last step; a
/// run started afresh or resumed before its last step holds none until it gets there.
pub const FINAL_EVAL_CSV: &str = "final_eval.csv";
/// The fixed header of `eval.csv`.
pub const EVAL_HEADER: &str = "step,episode,return,length,normalized,mass_ratio,damping_ratio,seed";
/// The leading columns of `progress.csv`, before the metrics.
pub const PROGRESS_LEADING: [&str; 3] = ["step", "epoch", "wall_time"];

/// The lengths of the log files at a checkpoint (bytes).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LogOffsets {
    /// `progress.csv` length.
    pub progress: u64,
    /// `metrics.jsonl` length.
    pub metrics: u64,
    /// `eval.csv` length.
    pub eval: u64,
    /// The TensorBoard event file's length, when TensorBoard is on (the run directory holds one
    /// event file; its name has the start time, host and pid, so it is not recorded here and
    /// state.json stays the same bytes across a resume).
    pub events: Option<u64>,
}

/// One evaluation episode, as written to `eval.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalEpisode {
    /// Index of the episode within this evaluation (0-based).
    pub episode: u64,
    /// Undiscounted return.
    pub ret: f64,
    /// Length (environment steps).
    pub length: u64,
    /// D4RL-normalised score ×100, when the task has reference scores.
    pub normalized: Option<f64>,
    /// Body-mass scale the episode ran under (1 = unperturbed), if perturbed.
    pub mass_ratio: Option<f64>,
    /// Joint-damping scale the episode ran under, if perturbed.
    pub damping_ratio: Option<f64>,
    /// The seed its environment was built from: with `episode`, that environment's index among
    /// the evaluation's, it names the episode's start state and dynamics.
    pub seed: Option<u64>,
}

/// Reads a run's `eval.csv` back: (step, episode) per row, in file order. Empty fields are `None`.
pub fn read_eval_csv(path: &Path) -> Result<Vec<(u64, EvalEpisode)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("reading", path, e))?;
    let mut lines = text.lines();
    if lines.next() != Some(EVAL_HEADER) {
        return Err(Error::Input(format!("{}: not an eval.csv (expected the header `{EVAL_HEADER}`)", path.display())));
    }
    let bad = |n: usize, what: &str| Error::Input(format!("{} line {}: {what}", path.display(), n + 2));
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 8 {
            return Err(bad(n, &format!("expected 8 fields, found {}", f.len())));
        }
        let num =
            |i: usize| -> Result<f64> { f[i].parse().map_err(|_| bad(n, &format!("field {} is not a number", i + 1))) };
        let opt = |i: usize| -> Result<Option<f64>> { if f[i].is_empty() { Ok(None) } else { num(i).map(Some) } };
        let int =
            |i: usize| -> Result<u64> { f[i].parse().map_err(|_| bad(n, &format!("field {} is not a count", i + 1))) };
        rows.push((
            int(0)?,
            EvalEpisode {
                episode: int(1)?,
                ret: num(2)?,
                length: int(3)?,
                normalized: opt(4)?,
                mass_ratio: opt(5)?,
                damping_ratio: opt(6)?,
                seed: if f[7].is_empty() { None } else { Some(int(7)?) },
            },
        ));
    }
    Ok(rows)
}

/// The `eval.csv` rows of `episodes` at `step`, one line each.
fn eval_rows_text(step: u64, episodes: &[EvalEpisode]) -> String {
    let opt = |v: Option<f64>| v.map(csv_f64).unwrap_or_default();
    let mut text = String::new();
    for e in episodes {
        text.push_str(&format!(
            "{step},{},{},{},{},{},{},{}\n",
            e.episode,
            csv_f64(e.ret),
            e.length,
            opt(e.normalized),
            opt(e.mass_ratio),
            opt(e.damping_ratio),
            e.seed.map(|s| s.to_string()).unwrap_or_default()
        ));
    }
    text
}

/// Writes a whole file of `eval.csv`'s schema at `path` (header, then `episodes` at `step`),
/// atomically: an evaluation written once rather than appended row by row (e.g. [`FINAL_EVAL_CSV`]).
pub fn write_eval_csv(path: &Path, step: u64, episodes: &[EvalEpisode]) -> Result<()> {
    crate::files::write_atomic(path, format!("{EVAL_HEADER}\n{}", eval_rows_text(step, episodes)))
}

/// The progress.csv header for these metrics.
pub fn progress_header(columns: &[Metric]) -> String {
    let mut h: Vec<&str> = PROGRESS_LEADING.to_vec();
    h.extend(columns.iter().map(|m| m.name));
    h.join(",")
}

struct LogFile {
    file: File,
    path: PathBuf,
    len: u64,
}

impl LogFile {
    fn create(path: PathBuf, header: Option<&str>) -> Result<Self> {
        let file = File::create(&path).map_err(|e| Error::io("creating", &path, e))?;
        let mut f = Self { file, path, len: 0 };
        if let Some(h) = header {
            f.write(&format!("{h}\n"))?;
        }
        Ok(f)
    }

    /// Opens the file at `path` cut back to `len` bytes (checked by [`Logs::check_reopen`]).
    fn reopen(path: PathBuf, len: u64) -> Result<Self> {
        let file = OpenOptions::new().append(true).open(&path).map_err(|e| Error::io("opening", &path, e))?;
        file.set_len(len).map_err(|e| Error::io("truncating", &path, e))?;
        Ok(Self { file, path, len })
    }

    fn write(&mut self, text: &str) -> Result<()> {
        self.file.write_all(text.as_bytes()).map_err(|e| Error::io("writing", &self.path, e))?;
        self.len += text.len() as u64;
        Ok(())
    }

    fn sync(&self) -> Result<()> {
        self.file.sync_data().map_err(|e| Error::io("syncing", &self.path, e))
    }
}

/// The open log files of a run.
pub struct Logs {
    columns: Vec<Metric>,
    progress: LogFile,
    metrics: LogFile,
    eval: LogFile,
    events: Option<EventWriter>,
}

impl Logs {
    /// Starts fresh logs in `dir` (replacing any there, old event files included).
    pub fn create(dir: &Path, columns: &[Metric], tensorboard: Option<(f64, &str)>) -> Result<Self> {
        remove_event_files(dir)?;
        remove_final_eval(dir)?;
        let progress = LogFile::create(dir.join(PROGRESS_CSV), Some(&progress_header(columns)))?;
        let metrics = LogFile::create(dir.join(METRICS_JSONL), None)?;
        let eval = LogFile::create(dir.join(EVAL_CSV), Some(EVAL_HEADER))?;
        let events = match tensorboard {
            Some((wall_time, host)) => Some(EventWriter::create(dir, wall_time, host)?),
            None => None,
        };
        Ok(Self { columns: columns.to_vec(), progress, metrics, eval, events })
    }

    /// Writes `text` (markdown) under `tag` to the TensorBoard events at step 0, when they are written.
    pub fn text(&mut self, wall_time: f64, tag: &str, text: &str) -> Result<()> {
        match &mut self.events {
            Some(events) => events.text(0, wall_time, tag, text),
            None => Ok(()),
        }
    }

    /// Checks, reading only, that [`Logs::reopen`] can continue the logs in `dir` with `columns` from
    /// `checkpoint`, whose log lengths are `offsets`: `progress.csv` has these columns, and each length
    /// is within its file, past its header, at the end of a row (of a TensorBoard record). Refuses
    /// otherwise, naming the file, the length and what to do.
    pub fn check_reopen(dir: &Path, columns: &[Metric], offsets: &LogOffsets, checkpoint: &Path) -> Result<()> {
        let progress = dir.join(PROGRESS_CSV);
        let header = progress_header(columns);
        let found = first_line(&progress)?;
        if found.trim_end() != header {
            return Err(Error::RunDir {
                path: dir.to_path_buf(),
                detail: format!(
                    "progress.csv has columns `{}`, this job logs `{header}`; resume with the same job",
                    found.trim_end()
                ),
            });
        }
        let mut files = vec![
            (progress, offsets.progress, row_problem(&dir.join(PROGRESS_CSV), offsets.progress, true)?),
            (dir.join(METRICS_JSONL), offsets.metrics, row_problem(&dir.join(METRICS_JSONL), offsets.metrics, false)?),
            (dir.join(EVAL_CSV), offsets.eval, row_problem(&dir.join(EVAL_CSV), offsets.eval, true)?),
        ];
        if let Some(len) = offsets.events {
            let events = the_event_file(dir)?;
            let problem = tensorboard::record_problem(&events, len)?;
            files.push((events, len, problem));
        }
        match files.into_iter().find_map(|(file, offset, problem)| problem.map(|p| (file, offset, p))) {
            None => Ok(()),
            Some((file, offset, problem)) => Err(Error::Checkpoint {
                path: checkpoint.to_path_buf(),
                detail: format!(
                    "records `{}` at byte {offset}, which is {problem}: the log was changed after the checkpoint \
                     was written. Resume from an older checkpoint (`--resume {}/ckpt/step_…`), or start a new run",
                    file.display(),
                    dir.display()
                ),
            }),
        }
    }

    /// Reopens the logs in `dir`, cut back to a checkpoint's `offsets` (checked by [`Logs::check_reopen`]).
    pub fn reopen(dir: &Path, columns: &[Metric], offsets: &LogOffsets) -> Result<Self> {
        let progress = LogFile::reopen(dir.join(PROGRESS_CSV), offsets.progress)?;
        let metrics = LogFile::reopen(dir.join(METRICS_JSONL), offsets.metrics)?;
        let eval = LogFile::reopen(dir.join(EVAL_CSV), offsets.eval)?;
        let events = match offsets.events {
            Some(len) => Some(EventWriter::reopen(&the_event_file(dir)?, len)?),
            None => None,
        };
        Ok(Self { columns: columns.to_vec(), progress, metrics, eval, events })
    }

    /// Writes one log row; `values[i]` belongs to the `i`-th of the columns the logs were opened with.
    pub fn row(&mut self, step: u64, epoch: Option<u64>, wall_time: f64, values: &[Option<f64>]) -> Result<()> {
        debug_assert_eq!(values.len(), self.columns.len());
        let epoch_csv = epoch.map(|e| e.to_string()).unwrap_or_default();
        let mut csv = format!("{step},{epoch_csv},{}", csv_f64(wall_time));
        let epoch_json = epoch.map(|e| e.to_string()).unwrap_or_else(|| "null".to_string());
        let mut json = format!("{{\"step\":{step},\"epoch\":{epoch_json},\"wall_time\":{}", json_f64(wall_time));
        let mut scalars = Vec::new();
        for (metric, value) in self.columns.iter().zip(values) {
            csv.push(',');
            json.push_str(&format!(",\"{}\":", metric.name));
            match value {
                Some(v) => {
                    csv.push_str(&csv_f64(*v));
                    json.push_str(&json_f64(*v));
                    scalars.push((metric.name, *v as f32));
                }
                None => json.push_str("null"),
            }
        }
        csv.push('\n');
        json.push_str("}\n");
        self.progress.write(&csv)?;
        self.metrics.write(&json)?;
        if let Some(events) = &mut self.events {
            events.scalars(step as i64, wall_time, &scalars)?;
        }
        Ok(())
    }

    /// Writes one `eval.csv` row per episode.
    pub fn eval(&mut self, step: u64, episodes: &[EvalEpisode]) -> Result<()> {
        self.eval.write(&eval_rows_text(step, episodes))
    }

    /// Flushes every file to the disk (before a checkpoint records the offsets).
    pub fn sync(&self) -> Result<()> {
        self.progress.sync()?;
        self.metrics.sync()?;
        self.eval.sync()?;
        if let Some(e) = &self.events {
            e.sync()?;
        }
        Ok(())
    }

    /// The current file lengths.
    pub fn offsets(&self) -> LogOffsets {
        LogOffsets {
            progress: self.progress.len,
            metrics: self.metrics.len,
            eval: self.eval.len,
            events: self.events.as_ref().map(EventWriter::len),
        }
    }
}

/// Whether the logs in `dir` hold a row (a run that got to a step); missing files hold none.
pub fn has_rows(dir: &Path) -> Result<bool> {
    for (name, header) in [(PROGRESS_CSV, true), (METRICS_JSONL, false), (EVAL_CSV, true)] {
        let path = dir.join(name);
        if !path.exists() {
            continue;
        }
        let len = std::fs::metadata(&path).map_err(|e| Error::io("reading", &path, e))?.len();
        let header_len = if header { first_line(&path)?.len() as u64 } else { 0 };
        if len > header_len {
            return Ok(true);
        }
    }
    Ok(false)
}

/// The first line of `path`, with its newline if it has one.
fn first_line(path: &Path) -> Result<String> {
    let mut line = String::new();
    let file = File::open(path).map_err(|e| Error::io("opening", path, e))?;
    BufReader::new(file.take(1 << 20)).read_line(&mut line).map_err(|e| Error::io("reading", path, e))?;
    Ok(line)
}

/// What is wrong with cutting the rows (lines) of `path` back to `offset` bytes, if anything: past the
/// end, inside the header line (when the file has one), or in the middle of a line.
fn row_problem(path: &Path, offset: u64, header: bool) -> Result<Option<String>> {
    let mut file = File::open(path).map_err(|e| Error::io("opening", path, e))?;
    let len = file.metadata().map_err(|e| Error::io("reading", path, e))?.len();
    if offset > len {
        return Ok(Some(format!("past its end ({len} bytes)")));
    }
    let header_len = if header { first_line(path)?.len() as u64 } else { 0 };
    if offset < header_len {
        return Ok(Some(format!("inside its header (bytes 0 to {header_len})")));
    }
    if offset == 0 {
        return Ok(None);
    }
    let mut before = [0u8];
    file.seek(SeekFrom::Start(offset - 1))
        .and_then(|_| file.read_exact(&mut before))
        .map_err(|e| Error::io("reading", path, e))?;
    Ok((before[0] != b'\n')
        .then(|| format!("in the middle of a line ({len} bytes; byte {} is no newline)", offset - 1)))
}

fn event_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io("listing", dir, e))?;
    let mut out: Vec<PathBuf> = entries
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("events.out.tfevents."))
        .map(|e| e.path())
        .collect();
    out.sort();
    Ok(out)
}

fn the_event_file(dir: &Path) -> Result<PathBuf> {
    let mut files = event_files(dir)?;
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => Err(Error::RunDir { path: dir.to_path_buf(), detail: "the TensorBoard event file is missing".into() }),
        _ => Err(Error::RunDir {
            path: dir.to_path_buf(),
            detail: format!("holds {} TensorBoard event files, a run writes one; move the others away", files.len()),
        }),
    }
}

fn remove_event_files(dir: &Path) -> Result<()> {
    for path in event_files(dir)? {
        std::fs::remove_file(&path).map_err(|e| Error::io("removing", &path, e))?;
    }
    Ok(())
}

/// Removes `dir`'s final evaluation, if any: a run started afresh, or resumed before its end, writes
/// it again at the end, so that a finished run's file is its own last evaluation's.
pub fn remove_final_eval(dir: &Path) -> Result<()> {
    let path = dir.join(FINAL_EVAL_CSV);
    match std::fs::remove_file(&path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io("removing", &path, e)),
        _ => Ok(()),
    }
}

/// The resolved config (`config.toml`'s text) as a markdown table of `|section.key|value|` rows
/// (values as TOML), for TensorBoard's text plugin, as CleanRL logs its hyper-parameters.
pub fn hyperparameter_table(resolved: &str) -> Result<String> {
    fn rows(prefix: &str, table: &toml::Table, out: &mut String) {
        for (key, value) in table {
            let name = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
            match value {
                toml::Value::Table(t) => rows(&name, t, out),
                v => out.push_str(&format!("|{name}|{}|\n", v.to_string().replace('|', "\\|"))),
            }
        }
    }
    let table: toml::Table =
        toml::from_str(resolved).map_err(|e| Error::Input(format!("the resolved config does not parse: {e}")))?;
    let mut out = String::from("|param|value|\n|-|-|\n");
    rows("", &table, &mut out);
    Ok(out)
}

/// A number for CSV: Rust's shortest round-trip form; `NaN`, `inf`, `-inf` as pandas reads them.
pub fn csv_f64(v: f64) -> String {
    if v.is_nan() { "NaN".to_string() } else { format!("{v}") }
}

/// A number for JSON; not-finite values become `null` (JSON has no NaN).
pub fn json_f64(v: f64) -> String {
    if v.is_finite() {
        serde_json::Number::from_f64(v).map(|n| n.to_string()).unwrap_or_else(|| "null".into())
    } else {
        "null".to_string()
    }
}
