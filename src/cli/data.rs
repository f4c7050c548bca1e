//! The dataset commands: `data inspect FILE` prints a D4RL-schema HDF5 file's keys, shapes and dtypes,
//! its transitions, episodes, return statistics and D4RL-normalised score, and how it loads. Parsing and
//! printing only; reading and statistics are `crate::data`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Subcommand};
use serde::Serialize;

use crate::data::{DEFAULT_DATA_DIR, EpisodeStats, KeyInfo, LoadNotes, Metadata, RawDataset, Summary, resolve_path};
use crate::env::Task;
use crate::error::fmt_shape;

/// `relce-gpu data …`
#[derive(Debug, Args)]
pub struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Debug, Subcommand)]
enum DataCommand {
    /// Print a dataset file's keys, shapes, dtypes, episodes, return statistics and normalised score.
    Inspect(InspectArgs),
}

#[derive(Debug, Args)]
struct InspectArgs {
    /// The HDF5 file; a bare name such as `hopper-medium-v2` is also looked up in the data directory
    /// (with and without `.hdf5`).
    file: PathBuf,
    /// Task (hopper, walker2d, halfcheetah, invertedpendulum); default: `metadata/task`, else the file
    /// name's prefix.
    #[arg(long)]
    task: Option<String>,
    /// Directory where bare dataset names are looked up.
    #[arg(long, default_value = DEFAULT_DATA_DIR)]
    data_dir: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// What `data inspect --json` prints.
#[derive(Debug, Serialize)]
struct Report {
    file: PathBuf,
    bytes: u64,
    task: Option<Task>,
    task_source: Option<&'static str>,
    keys: Vec<KeyInfo>,
    /// Statistics of the file's rows as stored.
    #[serde(flatten)]
    stats: EpisodeStats,
    /// The returns as D4RL-normalised scores (×100); `null` without a task.
    normalized: Option<Summary>,
    metadata: Metadata,
    /// How the rows load as transitions (`Dataset::load`).
    loaded: Loaded,
}

#[derive(Debug, Serialize)]
struct Loaded {
    transitions: usize,
    #[serde(flatten)]
    notes: LoadNotes,
}

/// Runs a `data` subcommand.
pub fn run(args: DataArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        DataCommand::Inspect(a) => inspect(a),
    }
}

fn inspect(args: InspectArgs) -> anyhow::Result<ExitCode> {
    let task: Option<Task> = args.task.as_deref().map(str::parse).transpose()?;
    let path = resolve_path(&args.file, &args.data_dir);
    let raw = RawDataset::read(&path)?;
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let keys = raw.keys.clone();
    let stats = EpisodeStats::compute(&raw.rewards, &raw.terminals, &raw.timeouts);
    let dataset = raw.into_dataset(task)?;
    let report = Report {
        file: path,
        bytes,
        task: dataset.task,
        task_source: dataset.notes.task_source,
        keys,
        normalized: dataset.task.and_then(|t| stats.normalized(t)),
        stats,
        metadata: dataset.metadata.clone(),
        loaded: Loaded { transitions: dataset.len(), notes: dataset.notes.clone() },
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", render(&report));
    }
    Ok(ExitCode::SUCCESS)
}

fn render(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "file          {} ({})", r.file.display(), fmt_bytes(r.bytes));
    let _ = match (r.task, r.task_source) {
        (Some(t), Some(src)) => {
            writeln!(s, "task          {t} (from the {})", if src == "given" { "--task flag" } else { src })
        }
        _ => writeln!(s, "task          unknown (pass --task for shape checks and a normalised score)"),
    };
    let _ = writeln!(s, "keys");
    let width = r.keys.iter().map(|k| k.key.len()).max().unwrap_or(0);
    let swidth = r.keys.iter().map(|k| fmt_shape(&k.shape).len()).max().unwrap_or(0);
    for k in &r.keys {
        let bad = match k.non_finite {
            Some(n) if n > 0 => format!("  warning: {n} NaN/inf values (training refuses this file)"),
            _ => String::new(),
        };
        let _ = writeln!(s, "  {:width$}  {:swidth$}  {}{bad}", k.key, fmt_shape(&k.shape), k.dtype);
    }
    let st = &r.stats;
    let _ = writeln!(s, "transitions   {}", st.transitions);
    let unfinished = if st.unfinished_last { ", 1 unfinished at the end" } else { "" };
    let _ = writeln!(
        s,
        "episodes      {} ({} terminated, {} timed out{unfinished})",
        st.episodes, st.terminated, st.timed_out
    );
    if let Some(l) = st.length {
        let _ = writeln!(s, "length        mean {:.1}  min {}  max {}", l.mean, l.min, l.max);
    }
    if let Some(ret) = st.r#return {
        let _ = writeln!(s, "return        {}", summary(&ret));
    }
    match (r.normalized, r.task) {
        (Some(n), Some(task)) => {
            let (min, max) = task.score_reference();
            let _ = writeln!(s, "normalized    {}  (D4RL refs for {task}: min {min}, max {max})", summary(&n));
        }
        _ => {
            let _ = writeln!(s, "normalized    n/a (no task)");
        }
    }
    if !r.metadata.0.is_empty() {
        let _ = writeln!(s, "metadata");
        let width = r.metadata.iter().map(|(k, _)| k.len()).max().unwrap_or(0);
        for (k, v) in r.metadata.iter() {
            let _ = writeln!(s, "  {k:width$}  {v}");
        }
    }
    let n = &r.loaded.notes;
    if n.built_next_observations {
        let _ = writeln!(
            s,
            "loads as      {} transitions (no next_observations: built from the next row as D4RL's qlearning_dataset \
             does; time-outs and the file's last row have none: {} rows dropped, {} of them terminal; terminal rows \
             stay done transitions)",
            r.loaded.transitions, n.dropped_rows, n.dropped_terminals
        );
    } else {
        let _ = writeln!(s, "loads as      {} transitions (next_observations from the file)", r.loaded.transitions);
    }
    if n.unflagged_breaks > 0 {
        let _ = writeln!(
            s,
            "warning       {} rows have neither flag but a next observation other than the next row: episode ends \
             the file does not flag (D4RL issue #162); the episode statistics above merge those episodes",
            n.unflagged_breaks
        );
    }
    s
}

fn summary(x: &Summary) -> String {
    format!("mean {:.3}  std {:.3}  min {:.3}  max {:.3}", x.mean, x.std, x.min, x.max)
}

fn fmt_bytes(n: u64) -> String {
    match n {
        0..1_000 => format!("{n} B"),
        1_000..1_000_000 => format!("{:.1} kB", n as f64 / 1e3),
        1_000_000..1_000_000_000 => format!("{:.1} MB", n as f64 / 1e6),
        _ => format!("{:.2} GB", n as f64 / 1e9),
    }
}
