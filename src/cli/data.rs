//! The dataset commands: `data inspect FILE` prints a dataset's keys, shapes and dtypes, its
//! transitions, episodes, return statistics and D4RL-normalised score, and how it loads (a D4RL-schema
//! HDF5 file, or a Minari dataset with its Gymnasium env and how that env's dynamics differ from ours);
//! `data convert IN OUT` rewrites a dataset in the other layout. Parsing and printing only; reading,
//! writing and statistics are `crate::data`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Subcommand};
use serde::Serialize;

use crate::data::minari::{self, MinariInfo};
use crate::data::{
    DEFAULT_DATA_DIR, Dataset, EpisodeStats, KeyInfo, LoadNotes, Metadata, RawDataset, Summary, resolve_path,
};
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
    /// Print a dataset's keys, shapes, dtypes, episodes, return statistics and normalised score.
    Inspect(InspectArgs),
    /// Convert a dataset between D4RL's schema (one .hdf5 file) and Minari's layout, either way.
    Convert(ConvertArgs),
}

#[derive(Debug, Args)]
struct ConvertArgs {
    /// The dataset to read: a D4RL .hdf5 file or a Minari dataset (its directory, or its id such as
    /// `mujoco/hopper/medium-v0` under $MINARI_DATASETS_PATH, default ~/.minari/datasets); bare names
    /// are also looked up in the data directory.
    input: PathBuf,
    /// What to write: a path ending in `.hdf5` is a D4RL file; a path starting with `/` or `.` is a
    /// Minari dataset directory `<…>/<name>-v<N>`; anything else is a Minari id
    /// (`<namespace>/<name>-v<N>`), written under the Minari root.
    output: PathBuf,
    /// Task of a D4RL input (default: `metadata/task`, else the file name's prefix).
    #[arg(long)]
    task: Option<String>,
    /// Directory where bare dataset names are looked up.
    #[arg(long, default_value = DEFAULT_DATA_DIR)]
    data_dir: PathBuf,
    /// Replace OUT when it exists.
    #[arg(long)]
    overwrite: bool,
}

#[derive(Debug, Args)]
struct InspectArgs {
    /// The HDF5 file or Minari dataset directory; a bare name such as `hopper-medium-v2` is also looked
    /// up in the data directory (with and without `.hdf5`), and a Minari id such as
    /// `mujoco/hopper/medium-v0` under $MINARI_DATASETS_PATH (default ~/.minari/datasets).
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
    /// A Minari dataset's id, env (with how its dynamics differ from ours) and episodes; `null` for a
    /// D4RL file.
    minari: Option<MinariInfo>,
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
        DataCommand::Convert(a) => convert(a),
    }
}

fn inspect(args: InspectArgs) -> anyhow::Result<ExitCode> {
    let task: Option<Task> = args.task.as_deref().map(str::parse).transpose()?;
    let path = resolve_path(&args.file, &args.data_dir);
    if path.is_dir() {
        return inspect_minari(&path, task, args.json);
    }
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
        minari: None,
    };
    print_report(&report, args.json)
}

fn print_report(report: &Report, json: bool) -> anyhow::Result<ExitCode> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{}", render(report));
    }
    Ok(ExitCode::SUCCESS)
}

/// `data inspect` of a Minari dataset: statistics of its transitions (its episodes end at its flags).
fn inspect_minari(path: &Path, task: Option<Task>, json: bool) -> anyhow::Result<ExitCode> {
    let (dataset, info) = minari::read(path, task)?;
    let bytes = std::fs::metadata(info.data_dir.join(minari::MAIN_FILE)).map(|m| m.len()).unwrap_or(0);
    let stats = dataset.episode_stats();
    let report = Report {
        file: info.data_dir.clone(),
        bytes,
        task: dataset.task,
        task_source: dataset.notes.task_source,
        keys: info.keys.clone(),
        normalized: dataset.task.and_then(|t| stats.normalized(t)),
        stats,
        metadata: dataset.metadata.clone(),
        loaded: Loaded { transitions: dataset.len(), notes: dataset.notes.clone() },
        minari: Some(info),
    };
    print_report(&report, json)
}

/// `data convert IN OUT`: reads IN as `Dataset::load` does and writes OUT in the layout its form names.
fn convert(args: ConvertArgs) -> anyhow::Result<ExitCode> {
    let task: Option<Task> = args.task.as_deref().map(str::parse).transpose()?;
    let input = resolve_path(&args.input, &args.data_dir);
    let dataset = Dataset::load(&input, task)?;
    let out = args.output;
    let to_d4rl = out.extension().is_some_and(|e| e == "hdf5");
    let (dest, id) = if to_d4rl {
        (out.clone(), None)
    } else {
        let text = out.to_string_lossy().into_owned();
        let is_path = out.is_absolute() || text.starts_with('.');
        let root = minari::root();
        let dest = if is_path { out.clone() } else { root.join(&out) };
        // The id is the path below the Minari root (as `minari.load_dataset` finds it), else the name.
        let id = match dest.strip_prefix(&root) {
            Ok(rel) => rel.to_string_lossy().into_owned(),
            Err(_) => dest.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        };
        (dest, Some(id))
    };
    if dest.exists() && !args.overwrite {
        anyhow::bail!(crate::Error::Input(format!(
            "data convert: `{}` exists; move it away, or pass --overwrite to replace it",
            dest.display()
        )));
    }
    match &id {
        None => dataset.write(&dest)?,
        Some(id) => minari::write(&dataset, &dest, id)?,
    }
    let layout = match &id {
        None => "D4RL-schema file".to_string(),
        Some(id) => format!("Minari dataset `{id}`"),
    };
    println!(
        "wrote {} ({layout}): {} transitions, {} episodes, from `{}`",
        dest.display(),
        dataset.len(),
        dataset.episode_stats().episodes,
        input.display()
    );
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
    if let Some(m) = &r.minari {
        let id = m.dataset_id.as_deref().unwrap_or("(no dataset_id)");
        let version = m.minari_version.as_deref().unwrap_or("?");
        let _ = writeln!(s, "format        Minari dataset {id} (minari {version}), {} episodes", m.episodes);
        let _ = writeln!(s, "env           {}", m.dynamics);
        if let Some(a) = &m.algorithm_name {
            let _ = writeln!(s, "algorithm     {a}");
        }
    }
    let _ = writeln!(s, "{}", if r.minari.is_some() { "keys (of episode_0)" } else { "keys" });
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
    if r.minari.is_some() {
        let _ = writeln!(
            s,
            "loads as      {} transitions (consecutive observations within each episode; actions scaled into [-1, 1])",
            r.loaded.transitions
        );
    } else if n.built_next_observations {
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
