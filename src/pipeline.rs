//! `relce-gpu train`: the whole method as one command. Three stages run in order, each a run of
//! its own job in a directory of the pipeline's run directory:
//!
//! 1. `dataset`: a dataset file already in `run.data_dir` (D4RL's, or one generated before) is used
//!    as it is; otherwise `relce-gpu collect` generates it;
//! 2. `offline`: COMBO on that dataset (`relce-gpu offline`);
//! 3. `relce`: online adaptation from the COMBO policy (`relce-gpu relce`).
//!
//! A stage's config is its base file plus the pipeline's `set` overrides and the pipeline's seed and
//! device, resolved and written as TOML; its directory is named by a hash of that text
//! (`<stage>-<hash>`). A stage whose directory holds `stage.json` finished and is reused; one that
//! was interrupted is resumed; a changed config gets a new directory (old ones are never touched).
//! Later stages name earlier stages' directories in their configs, so a change upstream changes
//! every hash below it. `stages.json` in the pipeline directory lists the stages, their
//! directories and artifacts; the last stage ends with the score table and the plots. A `train`
//! holds the pipeline directory's lock (`.lock`, see `run::dir::lock`) while it runs, so a second
//! one on the same directory is refused (exit 2). A stop signal ends the stage running (exit 3, as
//! the stage's job does); the same `train` command then continues it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::algo::collect::CollectConfig;
use crate::algo::combo::offline::OfflineConfig;
use crate::algo::relce::RelceConfig;
use crate::error::{Error, Result};
use crate::files::write_atomic;
use crate::run::config::{self, ConfigSource, Override};
use crate::run::dir::CONFIG_FILE;
use crate::run::{DeviceChoice, Resume, RunConfig, RunRequest, RunSection};

/// The stages, in order.
pub const STAGES: [&str; 3] = ["dataset", "offline", "relce"];

/// The pipeline config (`run.algo = "train"`): where it runs, and each stage's base config and
/// overrides.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub run: PipelineRun,
    pub dataset: DatasetStage,
    pub offline: Stage,
    #[serde(default)]
    pub relce: Stage,
}

/// `[run]` of a pipeline: what every stage shares. `task` and `algo` are required.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineRun {
    /// The task, e.g. `hopper-medium-replay` (the dataset the offline agent learns from).
    pub task: String,
    /// Must be `train`.
    pub algo: String,
    /// Master seed of every stage (unitless).
    pub seed: u64,
    /// Device of every stage: `auto`, `gpu`, `software` or `cpu`.
    pub device: DeviceChoice,
    /// Where existing datasets are looked for (path).
    pub data_dir: PathBuf,
    /// Parent of the default pipeline directory (path).
    pub runs_root: PathBuf,
    /// The pipeline directory (path); empty: `<runs_root>/<task>__train__s<seed>`, the same for every
    /// invocation so that finished stages are found again.
    pub run_dir: PathBuf,
}

impl Default for PipelineRun {
    /// The defaults of a job's `[run]`.
    fn default() -> Self {
        let run = RunSection::default();
        PipelineRun {
            task: run.task,
            algo: run.algo,
            seed: run.seed,
            device: run.device,
            data_dir: run.data_dir,
            runs_root: run.runs_root,
            run_dir: run.run_dir,
        }
    }
}

/// A stage: a base config file (relative to the pipeline config) and overrides on it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// The stage's base config (path; empty: the job's defaults).
    #[serde(default)]
    pub config: PathBuf,
    /// Overrides, `section.key=value` as with `--set`.
    #[serde(default)]
    pub set: Vec<String>,
}

/// `[dataset]`: the file to use if it exists, else how to generate it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetStage {
    /// Environment: hopper, walker2d, halfcheetah or invertedpendulum.
    pub env: String,
    /// The kind `collect` generates when no file is found (`replay`, `medium-replay`, …).
    pub kind: String,
    /// Candidate files in `run.data_dir`; the first that exists is used.
    #[serde(default)]
    pub files: Vec<PathBuf>,
    /// The collect config and overrides that generate the dataset.
    #[serde(flatten)]
    pub generate: Stage,
}

/// What `relce-gpu train` asks for (the CLI builds it from its flags).
#[derive(Debug, Clone, Default)]
pub struct TrainRequest {
    /// The pipeline config; `None`: the quickstart ([`quickstart_config`]).
    pub config: Option<PathBuf>,
    /// Run only this stage (one of [`STAGES`]); the stages before it must have finished.
    pub stage: Option<String>,
    /// Overrides of the pipeline file, later ones winning.
    pub overrides: Vec<Override>,
}

/// What `stages.json` says about one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    pub stage: String,
    /// The stage's run directory (or, for a dataset found in place, the file's directory).
    pub dir: PathBuf,
    /// Hash of the resolved stage config (empty for a dataset found in place).
    pub hash: String,
    /// `found`, `reused`, `ran` or `pending`.
    pub status: String,
    /// The files later stages and users read.
    pub artifacts: Vec<PathBuf>,
}

/// The quickstart config shipped with the crate.
pub fn quickstart_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join("quickstart.toml")
}

/// FNV-1a, 64 bits, as 16 hex digits: a stable name for a config text.
fn config_hash(text: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// One stage's resolved config: the job's type, its TOML text without the run directory (hashed)
/// and the directory it runs in.
struct Resolved<C> {
    config: C,
    hash: String,
    dir: PathBuf,
}

/// Resolves `base` (file text, or `default_text` when the stage names no file) with the stage's
/// overrides, then the pipeline's seed and device and `extra` (values the pipeline decides, as TOML).
fn resolve_stage<C: RunConfig>(
    pipeline: &Path,
    root: &Path,
    name: &str,
    stage: &Stage,
    default_text: &str,
    extra: &[(&str, String)],
    run: &PipelineRun,
) -> Result<Resolved<C>> {
    let mut src = if stage.config.as_os_str().is_empty() {
        ConfigSource::from_text(pipeline, default_text)
    } else {
        let file = pipeline.parent().unwrap_or(Path::new(".")).join(&stage.config);
        ConfigSource::read(&file).map_err(|e| Error::Input(format!("{}: {name}.config: {e}", pipeline.display())))?
    };
    for set in &stage.set {
        let key = set.split('=').next().unwrap_or_default().trim();
        if ["run.seed", "run.device", "run.run_dir"].contains(&key) {
            return Err(Error::Input(format!(
                "{}: {name}.set `{set}`: the pipeline decides `{key}` for every stage; set it in the pipeline's [run]",
                pipeline.display()
            )));
        }
        let mut o =
            Override::parse_set(set).map_err(|e| Error::Input(format!("{}: {name}.set: {e}", pipeline.display())))?;
        o.origin = format!("{}: {name}.set `{set}`", pipeline.display());
        src.overrides.push(o);
    }
    let origin = |key: &str| format!("{}: the pipeline's {key}", pipeline.display());
    src.overrides.push(Override { key: "run.seed".into(), value: run.seed.to_string(), origin: origin("run.seed") });
    let device = toml::Value::try_from(run.device).expect("a device name").to_string();
    src.overrides.push(Override { key: "run.device".into(), value: device, origin: origin("run.device") });
    for (key, value) in extra {
        src.overrides.push(Override { key: key.to_string(), value: value.clone(), origin: origin(key) });
    }
    let mut config: C = config::resolve(&src)?;
    config.run_mut().run_dir = PathBuf::new();
    let hash = config_hash(&config::to_toml(&config)?);
    let dir = root.join(format!("{name}-{hash}"));
    config.run_mut().run_dir = dir.clone();
    Ok(Resolved { config, hash, dir })
}

/// Reads and checks the pipeline file, with command-line overrides.
fn read_pipeline(file: &Path, overrides: &[Override]) -> Result<TrainConfig> {
    let mut src = ConfigSource::read(file)?;
    src.overrides = overrides.to_vec();
    let merged: TrainConfig = config::resolve_plain(&src)?;
    if merged.run.algo != "train" {
        return Err(Error::Config {
            file: file.to_path_buf(),
            line: None,
            key: "run.algo".into(),
            detail: format!("`{}`: a pipeline config has algo = \"train\"", merged.run.algo),
        });
    }
    Ok(merged)
}

/// Where the dataset comes from.
enum DatasetPlan {
    /// A file that exists in `run.data_dir`.
    Found(PathBuf),
    /// Generated by the collect stage into its directory, as this file.
    Generate(Box<Resolved<CollectConfig>>, PathBuf),
}

/// Every stage of a pipeline resolved, before anything runs or is written: a bad stage config is
/// reported here, with nothing on disk touched.
pub struct Plan {
    file: PathBuf,
    root: PathBuf,
    dataset: DatasetPlan,
    offline: Resolved<OfflineConfig>,
    relce: Resolved<RelceConfig>,
}

/// Resolves the pipeline in `file` (with command-line overrides) and every stage's config.
pub fn plan(file: &Path, overrides: &[Override]) -> Result<Plan> {
    let pipeline = read_pipeline(file, overrides)?;
    let run = &pipeline.run;
    let root = if run.run_dir.as_os_str().is_empty() {
        run.runs_root.join(format!("{}__train__s{}", run.task, run.seed))
    } else {
        run.run_dir.clone()
    };
    let data = &pipeline.dataset;
    let found = data.files.iter().map(|f| run.data_dir.join(f)).find(|p| p.is_file());
    let dataset = match found {
        Some(path) => DatasetPlan::Found(path),
        None => {
            let extra = [
                ("collect.datasets", format!("[{}]", quoted(&data.kind))),
                ("collect.name", quoted(&data.env)),
                ("run.task", quoted(&data.env)),
            ];
            let default = format!("[run]\ntask = {}\nalgo = \"collect\"\n", quoted(&data.env));
            let mut stage: Resolved<CollectConfig> =
                resolve_stage(file, &root, "dataset", &data.generate, &default, &extra, run)?;
            stage.config.run.data_dir = stage.dir.clone();
            let path = stage.dir.join(format!("{}-{}.hdf5", data.env, data.kind));
            DatasetPlan::Generate(Box::new(stage), path)
        }
    };
    let dataset_path = match &dataset {
        DatasetPlan::Found(path) | DatasetPlan::Generate(_, path) => path,
    };
    let absolute = std::path::absolute(dataset_path).map_err(|e| Error::io("resolving", dataset_path, e))?;
    let files = toml::Value::Array(vec![toml::Value::String(absolute.to_string_lossy().into_owned())]).to_string();
    let extra = [("dataset.files", files), ("dataset.env", quoted(&data.env)), ("run.task", quoted(&run.task))];
    let default = format!(
        "[run]\ntask = {}\nalgo = \"combo\"\n[dataset]\nenv = {}\nfiles = []\n",
        quoted(&run.task),
        quoted(&data.env)
    );
    let offline: Resolved<OfflineConfig> =
        resolve_stage(file, &root, "offline", &pipeline.offline, &default, &extra, run)?;
    let absolute = std::path::absolute(&offline.dir).map_err(|e| Error::io("resolving", &offline.dir, e))?;
    let extra = [("offline.run_dir", quoted(&absolute.to_string_lossy())), ("run.task", quoted(&run.task))];
    let default = format!("[run]\ntask = {}\nalgo = \"relce\"\n[offline]\nrun_dir = \"\"\n", quoted(&run.task));
    let relce: Resolved<RelceConfig> = resolve_stage(file, &root, "relce", &pipeline.relce, &default, &extra, run)?;
    Ok(Plan { file: file.to_path_buf(), root, dataset, offline, relce })
}

impl Plan {
    /// Each stage's resolved config as TOML under a `# stage <name>: <dir>` line (`config print`).
    pub fn describe(&self) -> Result<String> {
        let mut text = format!("# pipeline {} → {}\n", self.file.display(), self.root.display());
        match &self.dataset {
            DatasetPlan::Found(path) => text.push_str(&format!("\n# stage dataset: {} (found)\n", path.display())),
            DatasetPlan::Generate(stage, _) => {
                text.push_str(&format!(
                    "\n# stage dataset: {}\n{}",
                    stage.dir.display(),
                    config::to_toml(&stage.config)?
                ));
            }
        }
        let (o, r) = (&self.offline, &self.relce);
        text.push_str(&format!("\n# stage offline: {}\n{}", o.dir.display(), config::to_toml(&o.config)?));
        text.push_str(&format!("\n# stage relce: {}\n{}", r.dir.display(), config::to_toml(&r.config)?));
        Ok(text)
    }
}

/// Runs the pipeline (or one stage of it) and prints the final table.
pub fn run(args: &TrainRequest) -> Result<()> {
    let file = args.config.clone().unwrap_or_else(quickstart_config);
    let plan = plan(&file, &args.overrides)?;
    let root = &plan.root;
    let only = args.stage.as_deref();
    let wanted = |stage: &str| only.is_none_or(|s| s == stage);
    let needs = |stage: &str, records: &[StageRecord]| -> Result<()> {
        match records.iter().find(|r| r.stage == stage) {
            Some(r) if r.status != "pending" => Ok(()),
            _ => Err(Error::Input(format!(
                "stage `{stage}` has not finished in {}: run `relce-gpu train --config {}` without --stage, or with --stage {stage} first",
                root.display(),
                file.display()
            ))),
        }
    };
    // One `train` at a time in a pipeline directory (each stage's run also locks its own directory).
    let _lock = crate::run::dir::lock(root)?;
    // From here a signal stops the pipeline with exit 3 (between stages, or inside a stage's job).
    crate::run::signal::Signals::install()?;
    eprintln!("pipeline {} → {}", file.display(), root.display());
    let mut records: Vec<StageRecord> = Vec::new();

    match &plan.dataset {
        DatasetPlan::Found(path) => {
            eprintln!("stage dataset: using {}", path.display());
            let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
            records.push(record("dataset", dir, "", "found", vec![path.clone()]));
        }
        DatasetPlan::Generate(stage, path) => {
            let status = run_stage(root, "dataset", stage, wanted("dataset"), crate::algo::collect::run)?;
            records.push(record("dataset", stage.dir.clone(), &stage.hash, status, vec![path.clone()]));
        }
    }

    let offline = &plan.offline;
    if wanted("offline") {
        needs("dataset", &records)?;
    }
    let status = run_stage(root, "offline", offline, wanted("offline"), crate::algo::combo::offline::run)?;
    let offline_artifacts =
        vec![offline.dir.join("ckpt"), offline.dir.join(crate::algo::combo::offline::DYNAMICS_FILE)];
    records.push(record("offline", offline.dir.clone(), &offline.hash, status, offline_artifacts));

    let relce = &plan.relce;
    if wanted("relce") {
        needs("offline", &records)?;
    }
    let status = run_stage(root, "relce", relce, wanted("relce"), crate::algo::relce::run)?;
    let mut artifacts = vec![relce.dir.join("eval.csv"), relce.dir.join("ckpt")];
    let best = relce.dir.join(crate::run::dir::BEST_DIR);
    if best.is_dir() {
        artifacts.push(best);
    }
    if status != "pending" {
        // A reused stage's plots are left as they are (its directory is never written to again),
        // unless they are missing.
        let plots = ["svg", "png"].map(|ext| relce.dir.join(crate::report::LEARNING_CURVE).with_extension(ext));
        if status == "ran" || !plots.iter().all(|p| p.is_file()) {
            artifacts.extend(crate::report::learning_curve(&relce.dir)?);
        } else {
            artifacts.extend(plots);
        }
    }
    records.push(record("relce", relce.dir.clone(), &relce.hash, status, artifacts));
    let listing = serde_json::to_string_pretty(&records).expect("records serialise");
    write_atomic(&root.join("stages.json"), &listing)?;
    if status != "pending" {
        eprint!("{}", crate::report::score_table(&relce.dir, &relce.config.online.perturbation)?);
        eprintln!("stages and artifacts: {}", root.join("stages.json").display());
    }
    Ok(())
}

fn quoted(text: &str) -> String {
    toml::Value::String(text.to_string()).to_string()
}

fn record(stage: &str, dir: PathBuf, hash: &str, status: &str, artifacts: Vec<PathBuf>) -> StageRecord {
    StageRecord { stage: stage.into(), dir, hash: hash.into(), status: status.into(), artifacts }
}

/// Runs one stage unless it finished before: writes its resolved config next to its directory, runs
/// (or resumes) the job there, then marks it finished with `stage.json`. Returns the status.
fn run_stage<C: RunConfig>(
    root: &Path,
    name: &str,
    stage: &Resolved<C>,
    wanted: bool,
    job: fn(&RunRequest) -> Result<()>,
) -> Result<&'static str> {
    let done = stage.dir.join("stage.json");
    if done.is_file() {
        eprintln!("stage {name}: config unchanged, reusing {}", stage.dir.display());
        return Ok("reused");
    }
    if !wanted {
        return Ok("pending");
    }
    let file = root.join(format!("{name}-{}.toml", stage.hash));
    write_atomic(&file, &config::to_toml(&stage.config)?)?;
    // A signal that came while the previous stage finished stops here, before this one starts.
    crate::run::signal::check(|| format!("the pipeline, before stage {name}"))?;
    let resuming = stage.dir.join(CONFIG_FILE).is_file();
    eprintln!("stage {name}: {} in {}", if resuming { "resuming" } else { "running" }, stage.dir.display());
    let args = RunRequest { config: Some(file), resume: Some(Resume::Auto), ..RunRequest::default() };
    job(&args).inspect_err(|e| {
        if matches!(e, Error::Interrupted { .. } | Error::Stopped { .. }) {
            eprintln!(
                "stage {name} stopped: run the same `relce-gpu train` command again to continue (finished stages \
                 are reused, this one resumes with `--resume auto`)"
            );
        }
    })?;
    let marker = serde_json::json!({ "stage": name, "hash": stage.hash, "finished": crate::run::dir::utc_iso(crate::run::dir::unix_now()) });
    write_atomic(&done, serde_json::to_string_pretty(&marker).expect("json"))?;
    Ok("ran")
}
