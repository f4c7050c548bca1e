//! `relce-gpu train --method M`: a method as one command. Three stages run in order, each a run of
//! its own job in a directory of the pipeline's run directory:
//!
//! 1. `dataset`: a dataset file already in `run.data_dir` (D4RL's, or one generated before) is used
//!    as it is; otherwise `relce-gpu collect` generates it; every method of the task shares it;
//! 2. `offline`: the method's offline job on that dataset (COMBO for ReLCE and Residual RNN SAC,
//!    TD3+BC for Adaptive BC, IQL for PEX);
//! 3. `online`: the method's online job from that offline run ([`METHODS`]).
//!
//! The methods trained from scratch online (RNN SAC, PEARL) have the online stage only.
//!
//! A stage's config is its base file plus the pipeline's `set` overrides and the pipeline's seed and
//! device, resolved and written as TOML; its directory is named by its job and a hash of that text
//! (`<job>-<hash>`, e.g. `combo-…`, `pex-…`). A stage whose directory holds `stage.json` finished and
//! is reused; one that was interrupted is resumed; a changed config gets a new directory (old ones are
//! never touched). Later stages name earlier stages' directories in their configs, so a change
//! upstream changes every hash below it. `stages.json` in the pipeline directory lists the stages of
//! every method run there (their job, method, directories and artifacts); the last stage ends with
//! the score table and the plots. A `train` holds the pipeline directory's lock (`.lock`, see
//! `run::dir::lock`) while it runs, so a second one on the same directory is refused (exit 2). A stop
//! signal ends the stage running (exit 3, as the stage's job does); the same `train` command then
//! continues it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::algo::adaptive_bc::offline::Td3BcRunConfig;
use crate::algo::adaptive_bc::online::AdaptiveBcConfig;
use crate::algo::collect::CollectConfig;
use crate::algo::combo::offline::OfflineConfig;
use crate::algo::pearl::online::PearlConfig;
use crate::algo::pex::offline::IqlOfflineConfig;
use crate::algo::pex::online::PexConfig;
use crate::algo::relce::RelceConfig;
use crate::algo::rnn_sac::online::{ResidualRnnSacConfig, RnnSacJobConfig};
use crate::error::{Error, Result};
use crate::files::write_atomic;
use crate::run::config::{self, ConfigSource, Override};
use crate::run::dir::CONFIG_FILE;
use crate::run::group::Member;
use crate::run::{DeviceChoice, Resume, RunConfig, RunRequest, RunSection};

/// The stages, in order.
pub const STAGES: [&str; 3] = ["dataset", "offline", "online"];

/// The file that marks a stage's directory finished.
pub const STAGE_MARKER: &str = "stage.json";

/// A job a stage runs: its `run.algo` (also its directory's prefix and its section in the pipeline
/// file), how a config of it resolves, its entry point, and the files of its run directory that
/// later stages and users read.
pub struct StageJob {
    pub algo: &'static str,
    /// What the score table calls its policy.
    pub label: &'static str,
    resolve: fn(&ConfigSource, &Path, &str) -> Result<Resolved>,
    run: fn(&RunRequest) -> Result<()>,
    artifacts: &'static [&'static str],
}

impl StageJob {
    const fn of<C: RunConfig>(
        algo: &'static str,
        label: &'static str,
        run: fn(&RunRequest) -> Result<()>,
        artifacts: &'static [&'static str],
    ) -> Self {
        StageJob { algo, label, resolve: resolve_as::<C>, run, artifacts }
    }
}

/// A method of `train --method`: its offline job (none for a method trained from scratch online)
/// and its online job.
pub struct Method {
    pub name: &'static str,
    pub offline: Option<StageJob>,
    pub online: StageJob,
}

/// COMBO: the offline stage of ReLCE and of Residual RNN SAC (one run serves both).
const COMBO: StageJob = StageJob::of::<OfflineConfig>(
    "combo",
    "COMBO",
    crate::algo::combo::offline::run,
    &["ckpt", crate::algo::combo::offline::DYNAMICS_FILE],
);

/// Every method, by name; the first is the default.
pub const METHODS: &[Method] = &[
    Method {
        name: "relce",
        offline: Some(COMBO),
        online: StageJob::of::<RelceConfig>("relce", "ReLCE", crate::algo::relce::run, &["eval.csv", "ckpt"]),
    },
    Method {
        name: "adaptive-bc",
        offline: Some(StageJob::of::<Td3BcRunConfig>(
            "td3bc",
            "TD3+BC",
            crate::algo::adaptive_bc::offline::run,
            &["ckpt"],
        )),
        online: StageJob::of::<AdaptiveBcConfig>(
            "adaptive-bc",
            "Adaptive BC",
            crate::algo::adaptive_bc::online::run,
            &["eval.csv", "ckpt"],
        ),
    },
    Method {
        name: "pex",
        offline: Some(StageJob::of::<IqlOfflineConfig>("iql", "IQL", crate::algo::pex::offline::run, &["ckpt"])),
        online: StageJob::of::<PexConfig>("pex", "PEX", crate::algo::pex::online::run, &["eval.csv", "ckpt"]),
    },
    Method {
        name: "rnn-sac",
        offline: None,
        online: StageJob::of::<RnnSacJobConfig>(
            "rnn-sac",
            "RNN SAC",
            crate::algo::rnn_sac::online::run,
            &["eval.csv", "ckpt"],
        ),
    },
    Method {
        name: "residual-rnn-sac",
        offline: Some(COMBO),
        online: StageJob::of::<ResidualRnnSacConfig>(
            "residual-rnn-sac",
            "Residual RNN SAC",
            crate::algo::rnn_sac::online::run_residual,
            &["eval.csv", "ckpt"],
        ),
    },
    Method {
        name: "pearl",
        offline: None,
        online: StageJob::of::<PearlConfig>("pearl", "PEARL", crate::algo::pearl::online::run, &["eval.csv", "ckpt"]),
    },
];

/// The method named `name`, or an error listing them.
pub fn method(name: &str) -> Result<&'static Method> {
    METHODS.iter().find(|m| m.name == name).ok_or_else(|| {
        let names: Vec<&str> = METHODS.iter().map(|m| m.name).collect();
        Error::Input(format!("method `{name}`: expected one of {}", names.join(", ")))
    })
}

/// The pipeline config (`run.algo = "train"`): where it runs, and each stage's base config and
/// overrides, one section per job (`[combo]`, `[relce]`, …: the sections of the methods not run are
/// read and checked but unused).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub run: PipelineRun,
    pub dataset: DatasetStage,
    /// COMBO, the offline stage of ReLCE and Residual RNN SAC (`[offline]` is read as this too, its
    /// earlier name).
    #[serde(default, alias = "offline")]
    pub combo: Stage,
    #[serde(default)]
    pub relce: Stage,
    /// TD3+BC, Adaptive BC's offline stage.
    #[serde(default)]
    pub td3bc: Stage,
    #[serde(default, rename = "adaptive-bc")]
    pub adaptive_bc: Stage,
    /// IQL, PEX's offline stage.
    #[serde(default)]
    pub iql: Stage,
    #[serde(default)]
    pub pex: Stage,
    #[serde(default, rename = "rnn-sac")]
    pub rnn_sac: Stage,
    /// Residual RNN SAC, on the COMBO stage.
    #[serde(default, rename = "residual-rnn-sac")]
    pub residual_rnn_sac: Stage,
    #[serde(default)]
    pub pearl: Stage,
}

impl TrainConfig {
    /// The pipeline file's section of the stage job `algo`.
    fn section(&self, algo: &str) -> &Stage {
        match algo {
            "combo" => &self.combo,
            "relce" => &self.relce,
            "td3bc" => &self.td3bc,
            "adaptive-bc" => &self.adaptive_bc,
            "iql" => &self.iql,
            "pex" => &self.pex,
            "rnn-sac" => &self.rnn_sac,
            "residual-rnn-sac" => &self.residual_rnn_sac,
            "pearl" => &self.pearl,
            _ => unreachable!("every job of METHODS has a section"),
        }
    }

    /// The section of the stage `name`: `dataset` (the collect stage) or a stage job of [`METHODS`];
    /// `None` for any other name.
    pub fn stage_mut(&mut self, name: &str) -> Option<&mut Stage> {
        Some(match name {
            "dataset" => &mut self.dataset.generate,
            "combo" => &mut self.combo,
            "relce" => &mut self.relce,
            "td3bc" => &mut self.td3bc,
            "adaptive-bc" => &mut self.adaptive_bc,
            "iql" => &mut self.iql,
            "pex" => &mut self.pex,
            "rnn-sac" => &mut self.rnn_sac,
            "residual-rnn-sac" => &mut self.residual_rnn_sac,
            "pearl" => &mut self.pearl,
            _ => return None,
        })
    }
}

/// `[run]` of a pipeline: what every stage shares. `task` and `algo` are required.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineRun {
    /// The task, e.g. `hopper-medium-replay` (the dataset the offline agent learns from).
    pub task: String,
    /// Must be `train`.
    pub algo: String,
    /// The method whose stages run: `relce`, `adaptive-bc`, `pex`, `rnn-sac`, `residual-rnn-sac` or
    /// `pearl` (`--method` overrides it).
    pub method: String,
    /// Master seed of every stage (unitless).
    pub seed: u64,
    /// Seeds whose pipelines run together (`--seeds 0..10`), each the pipeline of its seed alone in
    /// its own directory (`<run_dir>/s<seed>`, or the seed's default one); empty: the pipeline of `seed`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub seeds: Vec<u64>,
    /// Device of every stage: `auto`, `gpu`, `software` or `cpu`.
    pub device: DeviceChoice,
    /// Where existing datasets are looked for (path).
    pub data_dir: PathBuf,
    /// Parent of the default pipeline directory (path).
    pub runs_root: PathBuf,
    /// The pipeline directory (path); empty: `<runs_root>/<task>__train__s<seed>`, the same for every
    /// invocation and method, so that finished stages (the shared dataset among them) are found again.
    pub run_dir: PathBuf,
}

impl Default for PipelineRun {
    /// The defaults of a job's `[run]`, and the first method.
    fn default() -> Self {
        let run = RunSection::default();
        PipelineRun {
            task: run.task,
            algo: run.algo,
            method: METHODS[0].name.to_string(),
            seed: run.seed,
            seeds: Vec::new(),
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
    /// Candidate datasets in `run.data_dir` (D4RL files, Minari ids or directories, see
    /// `data::locate`); the first that exists is used.
    #[serde(default)]
    pub files: Vec<PathBuf>,
    /// Master seed of the collect stage (unitless; none: the pipeline's `run.seed`). A sweep sets
    /// one seed for every pipeline of a task, so that its seeds share one dataset.
    #[serde(default)]
    pub seed: Option<u64>,
    /// Where the collect stage's directory goes (path; empty: the pipeline directory).
    #[serde(default)]
    pub root: PathBuf,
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
    /// Overrides of the pipeline file, later ones winning (`--method` is one, of `run.method`).
    pub overrides: Vec<Override>,
    /// The seed group this pipeline is one of ([`run`] sets it for `run.seeds`); `None`: alone.
    pub member: Option<Member>,
}

/// What `stages.json` says about one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    /// `dataset`, `offline` or `online`.
    pub stage: String,
    /// The method of the `train` that ran or reused it (the dataset is every method's).
    pub method: String,
    /// The stage's job (`collect`, `combo`, `relce`, …; empty for a dataset found in place).
    pub algo: String,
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

/// One stage's resolved config: its TOML text as its run reads it, the hash of that text without
/// the run directory, and the directory it runs in.
struct Resolved {
    text: String,
    hash: String,
    dir: PathBuf,
}

/// Resolves `src` as a `C` and places it in `<root>/<name>-<hash>`.
fn resolve_as<C: RunConfig>(src: &ConfigSource, root: &Path, name: &str) -> Result<Resolved> {
    resolve_placed::<C>(src, root, name, |_, _| ())
}

/// [`resolve_as`], with `place` adjusting the config to its directory after the hash is taken.
fn resolve_placed<C: RunConfig>(
    src: &ConfigSource,
    root: &Path,
    name: &str,
    place: impl FnOnce(&mut C, &Path),
) -> Result<Resolved> {
    let mut config: C = config::resolve(src)?;
    config.run_mut().run_dir = PathBuf::new();
    let hash = config_hash(&config::to_toml(&config)?);
    let dir = root.join(format!("{name}-{hash}"));
    config.run_mut().run_dir = dir.clone();
    place(&mut config, &dir);
    Ok(Resolved { text: config::to_toml(&config)?, hash, dir })
}

/// The source of one stage: `base` (file text, or `default_text` when the stage names no file) with
/// the stage's overrides, then `seed` (the pipeline's, but for a dataset with its own), the
/// pipeline's device and `extra` (values the pipeline decides, as TOML).
fn stage_source(
    pipeline: &Path,
    name: &str,
    stage: &Stage,
    default_text: &str,
    extra: &[(&str, String)],
    run: &PipelineRun,
    seed: u64,
) -> Result<ConfigSource> {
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
    src.overrides.push(Override { key: "run.seed".into(), value: seed.to_string(), origin: origin("run.seed") });
    let device = toml::Value::try_from(run.device).expect("a device name").to_string();
    src.overrides.push(Override { key: "run.device".into(), value: device, origin: origin("run.device") });
    for (key, value) in extra {
        src.overrides.push(Override { key: key.to_string(), value: value.clone(), origin: origin(key) });
    }
    Ok(src)
}

/// Reads and checks the pipeline file, with command-line overrides.
pub fn read_pipeline(file: &Path, overrides: &[Override]) -> Result<TrainConfig> {
    let mut src = ConfigSource::read(file)?;
    src.overrides = overrides.to_vec();
    let merged: TrainConfig = config::resolve_plain(&src)?;
    let refuse =
        |key: &str, detail: String| Error::Config { file: file.to_path_buf(), line: None, key: key.into(), detail };
    if merged.run.algo != "train" {
        return Err(refuse("run.algo", format!("`{}`: a pipeline config has algo = \"train\"", merged.run.algo)));
    }
    method(&merged.run.method).map_err(|e| refuse("run.method", e.to_string()))?;
    Ok(merged)
}

/// Where the dataset comes from.
enum DatasetPlan {
    /// A file that exists in `run.data_dir`.
    Found(PathBuf),
    /// Generated by the collect stage into its directory, as this file.
    Generate(Resolved, PathBuf),
}

/// Every stage of a pipeline resolved, before anything runs or is written: a bad stage config is
/// reported here, with nothing on disk touched.
pub struct Plan {
    file: PathBuf,
    root: PathBuf,
    method: &'static Method,
    /// The dataset and offline stages: none for a method trained from scratch online.
    offline: Option<(DatasetPlan, Resolved)>,
    online: Resolved,
}

/// Resolves the pipeline in `file` (with command-line overrides) and every stage's config.
pub fn plan(file: &Path, overrides: &[Override]) -> Result<Plan> {
    plan_config(file, &read_pipeline(file, overrides)?)
}

/// Resolves every stage's config of `pipeline`, read from `file` ([`read_pipeline`]; stage files are
/// relative to it).
pub fn plan_config(file: &Path, pipeline: &TrainConfig) -> Result<Plan> {
    let run = &pipeline.run;
    let method = method(&run.method)?;
    let root = if run.run_dir.as_os_str().is_empty() {
        run.runs_root.join(format!("{}__train__s{}", run.task, run.seed))
    } else {
        run.run_dir.clone()
    };
    let offline = match &method.offline {
        Some(job) => Some(plan_offline(file, pipeline, &root, job)?),
        None => None,
    };
    let job = &method.online;
    let (default, extra) = match &offline {
        Some((_, stage)) => {
            let absolute = std::path::absolute(&stage.dir).map_err(|e| Error::io("resolving", &stage.dir, e))?;
            let default = format!(
                "[run]\ntask = {}\nalgo = {}\n[offline]\nrun_dir = \"\"\n",
                quoted(&run.task),
                quoted(job.algo)
            );
            (default, vec![("offline.run_dir", quoted(&absolute.to_string_lossy())), ("run.task", quoted(&run.task))])
        }
        None => {
            let default = format!("[run]\ntask = {}\nalgo = {}\n", quoted(&run.task), quoted(job.algo));
            (default, vec![("run.task", quoted(&run.task))])
        }
    };
    let src = stage_source(file, job.algo, pipeline.section(job.algo), &default, &extra, run, run.seed)?;
    let online = (job.resolve)(&src, &root, job.algo)?;
    Ok(Plan { file: file.to_path_buf(), root, method, offline, online })
}

/// The dataset stage and the offline stage of `job` on that dataset.
fn plan_offline(file: &Path, pipeline: &TrainConfig, root: &Path, job: &StageJob) -> Result<(DatasetPlan, Resolved)> {
    let run = &pipeline.run;
    let data = &pipeline.dataset;
    // A D4RL file or a Minari dataset (its id or directory), found as every dataset-reading stage finds it.
    let found = data.files.iter().find_map(|f| crate::data::locate(f, &run.data_dir));
    let dataset = match found {
        Some(path) => DatasetPlan::Found(path),
        None => {
            let extra = [
                ("collect.datasets", format!("[{}]", quoted(&data.kind))),
                ("collect.name", quoted(&data.env)),
                ("run.task", quoted(&data.env)),
            ];
            let default = format!("[run]\ntask = {}\nalgo = \"collect\"\n", quoted(&data.env));
            let seed = data.seed.unwrap_or(run.seed);
            let src = stage_source(file, "dataset", &data.generate, &default, &extra, run, seed)?;
            let dataset_root = if data.root.as_os_str().is_empty() { root } else { &data.root };
            let stage =
                resolve_placed::<CollectConfig>(&src, dataset_root, "dataset", |c, dir| c.run.data_dir = dir.into())?;
            let path = stage.dir.join(format!("{}-{}.hdf5", data.env, data.kind));
            DatasetPlan::Generate(stage, path)
        }
    };
    let dataset_path = match &dataset {
        DatasetPlan::Found(path) | DatasetPlan::Generate(_, path) => path,
    };
    let absolute = std::path::absolute(dataset_path).map_err(|e| Error::io("resolving", dataset_path, e))?;
    let files = toml::Value::Array(vec![toml::Value::String(absolute.to_string_lossy().into_owned())]).to_string();
    let extra = [("dataset.files", files), ("dataset.env", quoted(&data.env)), ("run.task", quoted(&run.task))];
    let default = format!(
        "[run]\ntask = {}\nalgo = {}\n[dataset]\nenv = {}\nfiles = []\n",
        quoted(&run.task),
        quoted(job.algo),
        quoted(&data.env)
    );
    let src = stage_source(file, job.algo, pipeline.section(job.algo), &default, &extra, run, run.seed)?;
    let offline = (job.resolve)(&src, root, job.algo)?;
    Ok((dataset, offline))
}

/// A stage of a [`Plan`] that runs (a dataset found in place is none): what a sweep schedules.
pub struct PlannedStage<'a> {
    /// `dataset`, `offline` or `online`.
    pub kind: &'static str,
    /// Its job (`collect`, `combo`, `relce`, …).
    pub algo: &'static str,
    resolved: &'a Resolved,
    job: fn(&RunRequest) -> Result<()>,
}

impl PlannedStage<'_> {
    /// Its run directory.
    pub fn dir(&self) -> &Path {
        &self.resolved.dir
    }

    /// Its resolved config, as its run reads it (TOML).
    pub fn config_text(&self) -> &str {
        &self.resolved.text
    }

    /// Whether it finished (its directory holds `stage.json`).
    pub fn finished(&self) -> bool {
        self.resolved.dir.join(STAGE_MARKER).is_file()
    }

    /// Runs it (or resumes it, or finds it finished), as one of a seed group when `member` says so:
    /// see [`run`]. Returns `ran` or `reused`.
    pub fn run(&self, member: Option<&Member>) -> Result<&'static str> {
        run_stage(self.kind, self.algo, self.resolved, true, self.job, member)
    }
}

impl Plan {
    /// The pipeline directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The method.
    pub fn method(&self) -> &'static Method {
        self.method
    }

    /// The stages that run, in order (the last is the online one).
    pub fn stages(&self) -> Vec<PlannedStage<'_>> {
        let mut stages = Vec::new();
        if let (Some((dataset, offline)), Some(job)) = (&self.offline, &self.method.offline) {
            if let DatasetPlan::Generate(resolved, _) = dataset {
                let job = crate::algo::collect::run;
                stages.push(PlannedStage { kind: "dataset", algo: "collect", resolved, job });
            }
            stages.push(PlannedStage { kind: "offline", algo: job.algo, resolved: offline, job: job.run });
        }
        let job = &self.method.online;
        stages.push(PlannedStage { kind: "online", algo: job.algo, resolved: &self.online, job: job.run });
        stages
    }

    /// What the score table and plots call the method's policies.
    pub fn labels(&self) -> crate::report::Labels {
        let method = self.method;
        crate::report::Labels { offline: method.offline.as_ref().map(|j| j.label), online: method.online.label }
    }

    /// Each stage's resolved config as TOML under a `# stage <name>: <dir>` line (`config print`).
    pub fn describe(&self) -> Result<String> {
        let mut text =
            format!("# pipeline {} → {} (method {})\n", self.file.display(), self.root.display(), self.method.name);
        if let (Some((dataset, o)), Some(job)) = (&self.offline, &self.method.offline) {
            match dataset {
                DatasetPlan::Found(path) => text.push_str(&format!("\n# stage dataset: {} (found)\n", path.display())),
                DatasetPlan::Generate(stage, _) => {
                    text.push_str(&format!("\n# stage dataset: {}\n{}", stage.dir.display(), stage.text));
                }
            }
            text.push_str(&format!("\n# stage offline ({}): {}\n{}", job.algo, o.dir.display(), o.text));
        }
        let (r, online) = (&self.online, self.method.online.algo);
        text.push_str(&format!("\n# stage online ({online}): {}\n{}", r.dir.display(), r.text));
        Ok(text)
    }
}

/// Runs the pipeline (or one stage of it) and prints the final table; with `run.seeds`, the pipeline
/// of every seed ([`run_seeds`]).
pub fn run(args: &TrainRequest) -> Result<()> {
    let file = args.config.clone().unwrap_or_else(quickstart_config);
    if args.member.is_none() {
        let pipeline = read_pipeline(&file, &args.overrides)?;
        if !pipeline.run.seeds.is_empty() {
            return run_seeds(args, &file, &pipeline.run);
        }
    }
    let plan = plan(&file, &args.overrides)?;
    let (root, method) = (&plan.root, plan.method);
    let only = args.stage.as_deref();
    let member = args.member.as_ref();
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
    eprintln!("pipeline {} → {} (method {})", file.display(), root.display(), method.name);
    let mut records: Vec<StageRecord> = Vec::new();
    let record = |stage: &str, algo: &str, dir: PathBuf, hash: &str, status: &str, artifacts: Vec<PathBuf>| {
        let (stage, method, algo, hash, status) = (stage.into(), method.name.into(), algo.into(), hash.into(), status);
        StageRecord { stage, method, algo, dir, hash, status: status.into(), artifacts }
    };

    match (&plan.offline, &method.offline) {
        (Some((dataset, offline)), Some(job)) => {
            match dataset {
                DatasetPlan::Found(path) => {
                    eprintln!("stage dataset: using {}", path.display());
                    let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
                    records.push(record("dataset", "", dir, "", "found", vec![path.clone()]));
                }
                DatasetPlan::Generate(stage, path) => {
                    let status =
                        run_stage("dataset", "collect", stage, wanted("dataset"), crate::algo::collect::run, member)?;
                    records.push(record(
                        "dataset",
                        "collect",
                        stage.dir.clone(),
                        &stage.hash,
                        status,
                        vec![path.clone()],
                    ));
                }
            }
            if wanted("offline") {
                needs("dataset", &records)?;
            }
            let status = run_stage("offline", job.algo, offline, wanted("offline"), job.run, member)?;
            let artifacts = job.artifacts.iter().map(|a| offline.dir.join(a)).collect();
            records.push(record("offline", job.algo, offline.dir.clone(), &offline.hash, status, artifacts));
            if wanted("online") {
                needs("offline", &records)?;
            }
        }
        _ => {
            if let Some(stage) = only.filter(|&s| s != "online") {
                return Err(Error::Input(format!(
                    "--stage {stage}: method `{}` trains from scratch online; its only stage is `online`",
                    method.name
                )));
            }
        }
    }

    let (online, job) = (&plan.online, &method.online);
    let status = run_stage("online", job.algo, online, wanted("online"), job.run, member)?;
    let mut artifacts: Vec<PathBuf> = job.artifacts.iter().map(|a| online.dir.join(a)).collect();
    let best = online.dir.join(crate::run::dir::BEST_DIR);
    if best.is_dir() {
        artifacts.push(best);
    }
    let labels = plan.labels();
    if status != "pending" {
        // A reused stage's plots are left as they are (its directory is never written to again),
        // unless they are missing.
        let plots = ["svg", "png"].map(|ext| online.dir.join(crate::report::LEARNING_CURVE).with_extension(ext));
        if status == "ran" || !plots.iter().all(|p| p.is_file()) {
            artifacts.extend(crate::report::learning_curve(&online.dir, &labels)?);
        } else {
            artifacts.extend(plots);
        }
    }
    records.push(record("online", job.algo, online.dir.clone(), &online.hash, status, artifacts));
    write_listing(root, method, records)?;
    if status != "pending" {
        let perturbation = online_perturbation(&online.text)?;
        eprint!("{}", crate::report::score_table(&online.dir, &perturbation, &labels)?);
        eprintln!("stages and artifacts: {}", root.join("stages.json").display());
    }
    Ok(())
}

/// The pipelines of `run.seeds` together, as a seed group runs its runs (`run::group`): each is the
/// pipeline of its seed alone, in `<run_dir>/s<seed>` (or that seed's default directory). Dataset
/// stages that seeds share (one `[dataset] seed`) run first, once each; then every seed's stages.
fn run_seeds(args: &TrainRequest, file: &Path, run: &PipelineRun) -> Result<()> {
    let requests: Vec<TrainRequest> = run
        .seeds
        .iter()
        .map(|&seed| {
            let mut overrides = args.overrides.clone();
            overrides.extend([
                Override { key: "run.seeds".into(), value: "[]".into(), origin: "the seeds' group".into() },
                Override { key: "run.seed".into(), value: seed.to_string(), origin: "the seeds' group".into() },
            ]);
            if !run.run_dir.as_os_str().is_empty() {
                let dir = run.run_dir.join(crate::run::group::member_dir(seed));
                overrides.push(Override::string("run.run_dir", &dir.to_string_lossy(), "the seeds' group".into()));
            }
            TrainRequest { config: Some(file.to_path_buf()), stage: args.stage.clone(), overrides, member: None }
        })
        .collect();
    let mut shared = Vec::new();
    let mut firsts = Vec::new();
    for (i, r) in requests.iter().enumerate() {
        if let Some((DatasetPlan::Generate(stage, _), _)) = &plan(file, &r.overrides)?.offline
            && !shared.contains(&stage.dir)
        {
            shared.push(stage.dir.clone());
            firsts.push(i);
        }
    }
    let together = |members: &[usize], stage: Option<&str>| -> Result<()> {
        let labels: Vec<String> = members.iter().map(|&i| format!("s{}", run.seeds[i])).collect();
        let results = crate::run::group::run_concurrently(&labels, Vec::new(), |k, member| {
            let r = &requests[members[k]];
            let stage = stage.map(str::to_string).or(r.stage.clone());
            crate::pipeline::run(&TrainRequest { stage, member: Some(member.clone()), ..r.clone() })
        });
        crate::run::group::all_finished(
            members.iter().map(|&i| format!("seed {}", run.seeds[i])),
            results,
            format!("the pipelines of seeds {:?}", run.seeds),
            "the same `relce-gpu train` command continues them (finished stages are reused)".into(),
        )
    };
    if firsts.len() < requests.len() && args.stage.as_deref().is_none_or(|s| s == "dataset") {
        together(&firsts, Some("dataset"))?;
    }
    together(&(0..requests.len()).collect::<Vec<_>>(), None)
}

/// Writes `stages.json`: the stages of `method` just run and, from the listing there before, those
/// of every other method (the dataset stage, shared, as this run saw it, or as the last run that
/// had one saw it).
fn write_listing(root: &Path, method: &Method, records: Vec<StageRecord>) -> Result<()> {
    let path = root.join("stages.json");
    let earlier = read_listing(&path).unwrap_or_default();
    let (mut dataset, own): (Vec<StageRecord>, Vec<StageRecord>) =
        records.into_iter().partition(|r| r.stage == "dataset");
    let (earlier_dataset, others): (Vec<StageRecord>, Vec<StageRecord>) = earlier
        .into_iter()
        .filter(|r| r.method != method.name || r.stage == "dataset")
        .partition(|r| r.stage == "dataset");
    if dataset.is_empty() {
        dataset = earlier_dataset;
    }
    let listing: Vec<StageRecord> = dataset.into_iter().chain(others).chain(own).collect();
    write_atomic(&path, serde_json::to_string_pretty(&listing).expect("records serialise"))
}

/// The records of a pipeline directory's `stages.json`.
pub fn read_listing(path: &Path) -> Result<Vec<StageRecord>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("reading", path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Input(format!("{}: not a stage listing ({e})", path.display())))
}

/// `online.perturbation` of a resolved online config (every online job has the key).
fn online_perturbation(text: &str) -> Result<String> {
    let value: toml::Value = toml::from_str(text).map_err(|e| Error::Input(format!("a resolved stage config: {e}")))?;
    Ok(value.get("online").and_then(|o| o.get("perturbation")).and_then(|p| p.as_str()).unwrap_or("nominal").into())
}

fn quoted(text: &str) -> String {
    toml::Value::String(text.to_string()).to_string()
}

/// Runs one stage unless it finished before: writes its resolved config next to its directory, runs
/// (or resumes) the job there, then marks it finished with `stage.json`. Returns the status.
fn run_stage(
    name: &str,
    algo: &str,
    stage: &Resolved,
    wanted: bool,
    job: fn(&RunRequest) -> Result<()>,
    member: Option<&Member>,
) -> Result<&'static str> {
    let done = stage.dir.join(STAGE_MARKER);
    if done.is_file() {
        eprintln!("stage {name} ({algo}): config unchanged, reusing {}", stage.dir.display());
        return Ok("reused");
    }
    if !wanted {
        return Ok("pending");
    }
    let file = stage.dir.with_extension("toml");
    // A dataset stage's `[dataset] root` may not exist yet.
    if let Some(parent) = file.parent() {
        std::fs::create_dir_all(parent).map_err(|e| Error::io("creating directory", parent, e))?;
    }
    write_atomic(&file, &stage.text)?;
    // A signal that came while the previous stage finished stops here, before this one starts.
    crate::run::signal::check(|| format!("the pipeline, before stage {name}"))?;
    let resuming = stage.dir.join(CONFIG_FILE).is_file();
    eprintln!("stage {name} ({algo}): {} in {}", if resuming { "resuming" } else { "running" }, stage.dir.display());
    let args =
        RunRequest { config: Some(file), resume: Some(Resume::Auto), member: member.cloned(), ..RunRequest::default() };
    job(&args).inspect_err(|e| {
        if matches!(e, Error::Interrupted { .. } | Error::Stopped { .. }) {
            eprintln!(
                "stage {name} stopped: run the same `relce-gpu train` command again to continue (finished stages \
                 are reused, this one resumes with `--resume auto`)"
            );
        }
    })?;
    let marker = serde_json::json!({ "stage": name, "algo": algo, "hash": stage.hash, "finished": crate::run::dir::utc_iso(crate::run::dir::unix_now()) });
    write_atomic(&done, serde_json::to_string_pretty(&marker).expect("json"))?;
    Ok("ran")
}
