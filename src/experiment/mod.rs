//! Experiments: a sweep of methods × tasks × seeds, declared in one file (`experiments/*.toml`) and
//! planned as one stage graph over the pipelines of `relce-gpu train` ([`crate::pipeline`]).
//!
//! Every (method, task, seed) is a pipeline run with the pipeline file of its task, placed in
//! `<runs_root>/<task>/s<seed>/`, so that the methods of a seed share their offline stage where they
//! start from the same one (ReLCE and Residual RNN SAC share COMBO's), and with one dataset seed for
//! every seed, so that a generated dataset is one per task (`<runs_root>/<task>/dataset-<hash>/`).
//! A stage is identified by its directory, so the plan deduplicates stages by it. Stages sort by level
//! (0 dataset, 1 offline, 2 online, 3 the evaluation sweeps of `[ood]`), and a stage's index in the
//! plan is its name everywhere: the Slurm array task ids, `sweep task --index`, the log file
//! `<dir>.log`.
//!
//! What is here: the file ([`Experiment`], [`read`]), the plan ([`plan`], [`SweepPlan`]), one stage
//! run in this process ([`run_task`], what both executors run), and the per-run state read back from
//! the run directories ([`status`]). The local executor is [`local`]; the Slurm one [`slurm`].

pub mod local;
pub mod slurm;
pub mod status;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::files::write_atomic;
use crate::pipeline::{self, METHODS, STAGE_MARKER};
use crate::run::DeviceChoice;
use crate::run::config::{self, ConfigSource};
use crate::run::group::Member;

/// The stage kinds, by level.
pub const LEVELS: [&str; 4] = ["dataset", "offline", "online", "ood"];

/// An experiment file as written.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExperimentFile {
    experiment: ExperimentSection,
    #[serde(default)]
    resources: Resources,
    /// Overrides of every run's stages, by stage job (`dataset`, `combo`, `relce`, …).
    #[serde(default)]
    set: BTreeMap<String, Vec<String>>,
    /// Per-task pipeline files and overrides.
    #[serde(default)]
    tasks: BTreeMap<String, TaskSection>,
    ood: Option<OodSection>,
}

/// `[experiment]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExperimentSection {
    /// The experiment's name (default: the file's stem).
    #[serde(default)]
    name: String,
    /// The methods (default: every method).
    #[serde(default)]
    methods: Vec<String>,
    tasks: Vec<String>,
    seeds: Vec<u64>,
    /// Device of every stage.
    #[serde(default)]
    device: DeviceChoice,
    /// Where the runs live (path, relative to the working directory; default `runs/<name>`).
    #[serde(default)]
    runs_root: PathBuf,
    /// The directory of the tasks' pipeline files `<task>.toml` (path, relative to the experiment
    /// file; default `../configs`).
    #[serde(default)]
    pipelines: Option<PathBuf>,
    /// Master seed of every generated dataset (one dataset per task, whatever the run's seed).
    #[serde(default)]
    dataset_seed: u64,
    /// The cost model of `sweep plan` (path, relative to the experiment file; see [`Rates`]).
    #[serde(default)]
    rates: Option<PathBuf>,
    /// Where D4RL's dataset files are looked for (path, relative to the working directory; default:
    /// the pipeline files' `run.data_dir`).
    #[serde(default)]
    data_dir: Option<PathBuf>,
    /// Stages of one level, job and task but different seeds that run together as one job, a seed
    /// group (count, 1..=1024; 1: every stage a job of its own).
    #[serde(default = "one")]
    seeds_per_job: usize,
}

fn one() -> usize {
    1
}

/// `[tasks.<task>]`: this task's pipeline file and overrides.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct TaskSection {
    /// The pipeline file (path, relative to the experiment file; default `<pipelines>/<task>.toml`).
    pipeline: Option<PathBuf>,
    /// Overrides of this task's stages, by stage job, after `[set]`'s.
    #[serde(default)]
    set: BTreeMap<String, Vec<String>>,
}

/// `[resources]`: what one job of the sweep needs (the Slurm executor asks for it).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Resources {
    /// CPU cores per job (count, ≥ 1).
    pub cpus_per_job: usize,
    /// GPUs per job (count).
    pub gpus_per_job: usize,
    /// Wall-time limit per job, `HH:MM:SS` or Slurm's `D-HH:MM:SS`.
    pub time: String,
    /// Memory per job, Slurm's syntax (`16G`).
    pub mem: String,
    /// Slurm partition (empty: the cluster's default).
    pub partition: String,
}

impl Default for Resources {
    fn default() -> Self {
        Resources { cpus_per_job: 2, gpus_per_job: 0, time: "24:00:00".into(), mem: "16G".into(), partition: "".into() }
    }
}

/// `[ood]`: evaluation sweeps of every finished online run (`relce-gpu eval --sweep`), the
/// generalisation experiment.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OodSection {
    /// The factors swept (`mass`, `damping`, …).
    pub factors: Vec<String>,
    /// Episodes per value and policy (count, ≥ 1).
    pub episodes: usize,
    /// Values per factor (default: the factor's grid for the task).
    #[serde(default)]
    pub values: BTreeMap<String, Vec<f64>>,
}

/// An experiment, read and checked.
#[derive(Debug, Clone)]
pub struct Experiment {
    /// The experiment file as given.
    pub file: PathBuf,
    pub name: String,
    pub methods: Vec<String>,
    pub tasks: Vec<String>,
    pub seeds: Vec<u64>,
    pub device: DeviceChoice,
    /// Where every run of the sweep lives (absolute).
    pub runs_root: PathBuf,
    pub resources: Resources,
    /// How many stages one job runs together (`seeds_per_job`).
    pub seeds_per_job: usize,
    pub ood: Option<OodSection>,
    dataset_seed: u64,
    data_dir: Option<PathBuf>,
    /// The cost model, when the file names one.
    pub rates: Option<Rates>,
    /// The pipeline file of each task.
    pipelines: BTreeMap<String, PathBuf>,
    /// Per task, the overrides of each stage job (`[set]` then `[tasks.<task>.set]`).
    sets: BTreeMap<String, BTreeMap<String, Vec<String>>>,
}

/// Reads and checks an experiment file: methods exist, seeds and tasks are given, each task has a
/// pipeline file, each overridden stage job exists.
pub fn read(file: &Path) -> Result<Experiment> {
    let src = ConfigSource::read(file)?;
    let parsed: ExperimentFile = config::resolve_plain(&src)?;
    let refuse =
        |key: &str, detail: String| Error::Config { file: file.to_path_buf(), line: None, key: key.into(), detail };
    let e = parsed.experiment;
    let methods: Vec<String> =
        if e.methods.is_empty() { METHODS.iter().map(|m| m.name.to_string()).collect() } else { e.methods };
    for m in &methods {
        pipeline::method(m).map_err(|err| refuse("experiment.methods", err.to_string()))?;
    }
    if e.tasks.is_empty() {
        return Err(refuse("experiment.tasks", "expected at least one task, e.g. [\"hopper-medium-replay\"]".into()));
    }
    if e.seeds.is_empty() {
        return Err(refuse("experiment.seeds", "expected at least one seed, e.g. [0, 1, 2]".into()));
    }
    for (key, list) in [("experiment.methods", &methods), ("experiment.tasks", &e.tasks)] {
        if let Some(twice) = list.iter().enumerate().find(|(i, x)| list[..*i].contains(x)) {
            return Err(refuse(key, format!("`{}` is listed twice", twice.1)));
        }
    }
    if let Some(twice) = e.seeds.iter().enumerate().find(|(i, x)| e.seeds[..*i].contains(x)) {
        return Err(refuse("experiment.seeds", format!("seed {} is listed twice", twice.1)));
    }
    if !(1..=1024).contains(&e.seeds_per_job) {
        return Err(refuse("experiment.seeds_per_job", format!("expected 1..=1024, got {}", e.seeds_per_job)));
    }
    if parsed.resources.cpus_per_job == 0 {
        return Err(refuse("resources.cpus_per_job", "expected ≥ 1".into()));
    }
    if let Some(ood) = &parsed.ood {
        if ood.factors.is_empty() || ood.episodes == 0 {
            return Err(refuse("ood", "expected at least one factor and episodes ≥ 1".into()));
        }
        if let Some(f) = ood.values.keys().find(|f| !ood.factors.contains(f)) {
            return Err(refuse(&format!("ood.values.{f}"), format!("`{f}` is not in ood.factors")));
        }
    }
    let name = if e.name.is_empty() {
        file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "experiment".into())
    } else {
        e.name
    };
    let base = file.parent().unwrap_or(Path::new("."));
    let pipelines_dir = base.join(e.pipelines.unwrap_or_else(|| PathBuf::from("../configs")));
    if let Some(task) = parsed.tasks.keys().find(|t| !e.tasks.contains(t)) {
        return Err(refuse(&format!("tasks.{task}"), format!("`{task}` is not in experiment.tasks")));
    }
    let mut pipelines = BTreeMap::new();
    let mut sets = BTreeMap::new();
    for task in &e.tasks {
        let section = parsed.tasks.get(task);
        let pipeline = match section.and_then(|s| s.pipeline.as_ref()) {
            Some(p) => base.join(p),
            None => pipelines_dir.join(format!("{task}.toml")),
        };
        if !pipeline.is_file() {
            return Err(refuse(
                &format!("tasks.{task}.pipeline"),
                format!(
                    "no pipeline file `{}` for task `{task}`: write one (see configs/<task>.toml) or name it with \
                     [tasks.{task}] pipeline = \"…\"",
                    pipeline.display()
                ),
            ));
        }
        pipelines.insert(task.clone(), pipeline);
        let mut task_sets = parsed.set.clone();
        for (job, list) in section.map(|s| &s.set).into_iter().flatten() {
            task_sets.entry(job.clone()).or_default().extend(list.iter().cloned());
        }
        sets.insert(task.clone(), task_sets);
    }
    let rates = e.rates.map(|r| Rates::read(&base.join(r))).transpose()?;
    let runs_root = if e.runs_root.as_os_str().is_empty() { Path::new("runs").join(&name) } else { e.runs_root };
    let runs_root = std::path::absolute(&runs_root).map_err(|err| Error::io("resolving", &runs_root, err))?;
    Ok(Experiment {
        file: file.to_path_buf(),
        name,
        methods,
        tasks: e.tasks,
        seeds: e.seeds,
        device: e.device,
        runs_root,
        resources: parsed.resources,
        seeds_per_job: e.seeds_per_job,
        ood: parsed.ood,
        dataset_seed: e.dataset_seed,
        data_dir: e.data_dir,
        rates,
        pipelines,
        sets,
    })
}

/// Where a stage comes from: stage `position` of pipeline `pipeline`, or the evaluation sweeps of a
/// run.
#[derive(Debug, Clone, Copy)]
enum Source {
    Pipeline { pipeline: usize, position: usize },
    Ood { run: usize },
}

/// One stage of the sweep.
#[derive(Debug, Clone)]
pub struct SweepStage {
    /// Its position in [`SweepPlan::stages`] (Slurm's array task id, `sweep task --index`).
    pub index: usize,
    /// 0 dataset, 1 offline, 2 online, 3 ood (see [`LEVELS`]).
    pub level: usize,
    /// `dataset`, `offline`, `online` or `ood`.
    pub kind: &'static str,
    /// Its job: `collect`, `combo`, `relce`, …, or `eval` for the evaluation sweeps.
    pub algo: String,
    /// Its run directory (for `ood`: `<online run>/ood`, which holds its lock and marker).
    pub dir: PathBuf,
    /// The stages it needs finished.
    pub deps: Vec<usize>,
    /// Whether it had finished when planned.
    pub done: bool,
    /// Its estimated wall time on one job's resources (seconds), when the experiment's rates cover
    /// its job.
    pub cost_s: Option<f64>,
    /// The first stage of the job it runs in (itself when alone): `sweep task --index` names jobs
    /// by their first stage, whose log is the job's.
    pub job: usize,
    /// Its task.
    pub task: String,
    source: Source,
    /// The directory beside which the job's log is (its first stage's).
    log_dir: PathBuf,
}

impl SweepStage {
    /// The console output of its job's task: `<dir>.log` of the job's first stage.
    pub fn log_path(&self) -> PathBuf {
        sibling(&self.log_dir, "log")
    }

    /// What its task wrote when it failed: `<dir>.failed`.
    pub fn failure_path(&self) -> PathBuf {
        sibling(&self.dir, "failed")
    }

    /// Whether it has finished now.
    pub fn finished(&self) -> bool {
        self.dir.join(STAGE_MARKER).is_file()
    }
}

/// `<dir>.<ext>` beside `dir`.
fn sibling(dir: &Path, ext: &str) -> PathBuf {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dir.with_file_name(format!("{name}.{ext}"))
}

/// One run of the sweep: a method on a task with a seed, and its stages in order.
#[derive(Debug, Clone)]
pub struct SweepRun {
    pub method: String,
    pub task: String,
    pub seed: u64,
    /// The index of its online stage.
    pub online: usize,
    /// Its stages in order (shared ones included).
    pub stages: Vec<usize>,
}

/// The plan of an experiment: every stage, deduplicated, sorted by level, and every run.
pub struct SweepPlan {
    pub stages: Vec<SweepStage>,
    pub runs: Vec<SweepRun>,
    pipelines: Vec<pipeline::Plan>,
    ood: Option<OodSection>,
    /// Where every stage runs (`experiment.device`): a job's seeds share one device there.
    device: DeviceChoice,
}

impl SweepPlan {
    /// The stage indices of each level, in order (levels without stages left out).
    pub fn levels(&self) -> Vec<Vec<usize>> {
        (0..LEVELS.len())
            .map(|level| self.stages.iter().filter(|s| s.level == level).map(|s| s.index).collect::<Vec<_>>())
            .filter(|l| !l.is_empty())
            .collect()
    }

    /// The stage `index`, or an error naming the plan's range.
    pub fn stage(&self, index: usize) -> Result<&SweepStage> {
        self.stages.get(index).ok_or_else(|| {
            Error::Input(format!(
                "--index {index}: the experiment has stages 0..{} (`sweep plan` lists them)",
                self.stages.len()
            ))
        })
    }

    /// The stages of the job whose first stage is `job`, in order (just `job` when it runs alone).
    pub fn members(&self, job: usize) -> Vec<usize> {
        self.stages.iter().filter(|s| s.job == job).map(|s| s.index).collect()
    }

    /// The first stage of every job, in order.
    pub fn jobs(&self) -> Vec<usize> {
        self.stages.iter().filter(|s| s.job == s.index).map(|s| s.index).collect()
    }

    /// The stages the job of `job` needs finished, outside the job.
    pub fn job_deps(&self, job: usize) -> Vec<usize> {
        let members = self.members(job);
        let mut deps: Vec<usize> =
            members.iter().flat_map(|&m| self.stages[m].deps.clone()).filter(|d| !members.contains(d)).collect();
        deps.sort_unstable();
        deps.dedup();
        deps
    }

    /// The online run directory of `run`.
    pub fn online_dir(&self, run: &SweepRun) -> &Path {
        &self.stages[run.online].dir
    }
}

/// Plans `exp`: resolves every run's pipeline and stage configs (nothing is written). A stage's
/// config error names the run it belongs to.
pub fn plan(exp: &Experiment) -> Result<SweepPlan> {
    let mut pipelines = Vec::new();
    let mut stages: Vec<SweepStage> = Vec::new();
    let mut runs = Vec::new();
    let mut by_dir: BTreeMap<PathBuf, usize> = BTreeMap::new();
    for task in &exp.tasks {
        let file = &exp.pipelines[task];
        for &seed in &exp.seeds {
            for method in &exp.methods {
                let context = |e: Error| {
                    Error::Input(format!(
                        "experiment {}, run {method} on {task} with seed {seed}: {e}",
                        exp.file.display()
                    ))
                };
                let mut config = pipeline::read_pipeline(file, &[]).map_err(context)?;
                config.run.method = method.clone();
                config.run.seed = seed;
                config.run.device = exp.device;
                config.run.run_dir = exp.runs_root.join(task).join(format!("s{seed}"));
                config.dataset.seed = Some(exp.dataset_seed);
                config.dataset.root = exp.runs_root.join(task);
                if let Some(dir) = &exp.data_dir {
                    config.run.data_dir = dir.clone();
                }
                for (job, list) in &exp.sets[task] {
                    let stage = config.stage_mut(job).ok_or_else(|| Error::Config {
                        file: exp.file.clone(),
                        line: None,
                        key: format!("set.{job}"),
                        detail: format!("`{job}` is not a stage job: expected one of {}", stage_jobs().join(", ")),
                    })?;
                    stage.set.extend(list.iter().cloned());
                }
                let plan = pipeline::plan_config(file, &config).map_err(context)?;
                let mut own = Vec::new();
                for (position, stage) in plan.stages().iter().enumerate() {
                    let index = *by_dir.entry(stage.dir().to_path_buf()).or_insert_with(|| {
                        stages.push(SweepStage {
                            index: stages.len(),
                            level: LEVELS.iter().position(|&k| k == stage.kind).expect("a pipeline stage kind"),
                            kind: stage.kind,
                            algo: stage.algo.to_string(),
                            dir: stage.dir().to_path_buf(),
                            deps: own.last().copied().into_iter().collect(),
                            done: stage.finished(),
                            cost_s: exp.rates.as_ref().and_then(|r| r.cost(stage.algo, stage.config_text())),
                            job: 0,
                            task: task.clone(),
                            source: Source::Pipeline { pipeline: pipelines.len(), position },
                            log_dir: stage.dir().to_path_buf(),
                        });
                        stages.len() - 1
                    });
                    own.push(index);
                }
                let online = *own.last().expect("every pipeline has an online stage");
                if exp.ood.is_some() {
                    let dir = stages[online].dir.join("ood");
                    stages.push(SweepStage {
                        index: stages.len(),
                        level: 3,
                        kind: "ood",
                        algo: "eval".into(),
                        done: dir.join(STAGE_MARKER).is_file(),
                        cost_s: None,
                        log_dir: dir.clone(),
                        dir,
                        deps: vec![online],
                        job: 0,
                        task: task.clone(),
                        source: Source::Ood { run: runs.len() },
                    });
                    own.push(stages.len() - 1);
                }
                pipelines.push(plan);
                runs.push(SweepRun { method: method.clone(), task: task.clone(), seed, online, stages: own });
            }
        }
    }
    // By level, keeping the order of first appearance within a level; indices follow.
    let mut order: Vec<usize> = (0..stages.len()).collect();
    order.sort_by_key(|&i| stages[i].level);
    let mut new_index = vec![0; stages.len()];
    for (new, &old) in order.iter().enumerate() {
        new_index[old] = new;
    }
    let mut sorted: Vec<SweepStage> = order.iter().map(|&old| stages[old].clone()).collect();
    for s in &mut sorted {
        s.index = new_index[s.index];
        for d in &mut s.deps {
            *d = new_index[*d];
        }
    }
    for r in &mut runs {
        r.online = new_index[r.online];
        for s in &mut r.stages {
            *s = new_index[*s];
        }
    }
    // Jobs: the stages of one level, job and task, `seeds_per_job` at a time in plan order.
    let mut kinds: BTreeMap<(usize, String, String), Vec<usize>> = BTreeMap::new();
    for s in &sorted {
        kinds.entry((s.level, s.algo.clone(), s.task.clone())).or_default().push(s.index);
    }
    for members in kinds.values() {
        for chunk in members.chunks(exp.seeds_per_job) {
            let log_dir = sorted[chunk[0]].dir.clone();
            for &m in chunk {
                sorted[m].job = chunk[0];
                sorted[m].log_dir = log_dir.clone();
            }
        }
    }
    Ok(SweepPlan { stages: sorted, runs, pipelines, ood: exp.ood.clone(), device: exp.device })
}

/// The cost model of `sweep plan`: per stage job, seconds per unit of work, where a unit is the
/// product of config keys of the stage's resolved config (`"online.total_steps" = 0.01`,
/// `"train.epochs*train.steps_per_epoch" = 0.03`). A stage's cost is the sum over its job's entries.
/// The shipped files say which machine and benches they were measured with.
#[derive(Debug, Clone, PartialEq)]
pub struct Rates {
    pub file: PathBuf,
    jobs: BTreeMap<String, BTreeMap<String, f64>>,
}

impl Rates {
    fn read(file: &Path) -> Result<Rates> {
        let text = std::fs::read_to_string(file).map_err(|e| Error::io("reading rates", file, e))?;
        let jobs: BTreeMap<String, BTreeMap<String, f64>> = toml::from_str(&text).map_err(|e| Error::Config {
            file: file.to_path_buf(),
            line: None,
            key: "rates".into(),
            detail: format!("expected `[job]` tables of `\"section.key*section.key\" = seconds` ({e})"),
        })?;
        Ok(Rates { file: file.to_path_buf(), jobs })
    }

    /// The seconds a stage of `algo` with this resolved config takes; `None` when the job has no
    /// rates or a key is missing from the config.
    fn cost(&self, algo: &str, config_text: &str) -> Option<f64> {
        let config: toml::Value = toml::from_str(config_text).ok()?;
        let value = |key: &str| -> Option<f64> {
            let v = key.trim().split('.').try_fold(&config, |v, part| v.get(part))?;
            v.as_float().or_else(|| v.as_integer().map(|i| i as f64))
        };
        self.jobs
            .get(algo)?
            .iter()
            .map(|(keys, seconds)| Some(seconds * keys.split('*').map(value).product::<Option<f64>>()?))
            .sum()
    }
}

/// The stage jobs an experiment's `[set]` may name.
fn stage_jobs() -> Vec<&'static str> {
    let mut jobs = vec!["dataset"];
    for job in METHODS.iter().flat_map(|m| m.offline.iter().chain([&m.online])) {
        if !jobs.contains(&job.algo) {
            jobs.push(job.algo);
        }
    }
    jobs
}

/// Runs the job whose first stage is `index` in this process (what `sweep task` and both executors
/// run): its one stage, or its stages together as a seed group (`seeds_per_job`, see
/// `run::group::run_concurrently`; on wgpu they share one device, `Device::group`), after checking
/// that every stage they need has finished.
pub fn run_task(plan: &SweepPlan, index: usize) -> Result<()> {
    let stage = plan.stage(index)?;
    if stage.job != index {
        return Err(Error::Input(format!(
            "stage {index} runs in the job of stage {} (experiment.seeds_per_job): run `sweep task --index {}`",
            stage.job, stage.job
        )));
    }
    let members = plan.members(index);
    if members.len() == 1 {
        return run_stage(plan, index, None);
    }
    let labels: Vec<String> = members.iter().map(|m| format!("stage {m}")).collect();
    let devices = crate::compute::Device::group(plan.device, members.len())?;
    let results =
        crate::run::group::run_concurrently(&labels, devices, |k, member| run_stage(plan, members[k], Some(member)));
    crate::run::group::all_finished(
        labels,
        results,
        format!("the job of stages {members:?}"),
        format!("`sweep task --index {index}` (or the executor again) continues them"),
    )
}

/// Runs stage `index` of `plan` in this process (as one of a seed group when `member` says so):
/// refuses when a stage it needs has not finished; a finished stage is left as it is. A failure other than a
/// stop signal is recorded in `<dir>.failed` (removed when the stage next starts), so that `sweep
/// status` reads it whichever executor ran the stage.
fn run_stage(plan: &SweepPlan, index: usize, member: Option<&Member>) -> Result<()> {
    let stage = plan.stage(index)?;
    if let Some(missing) = stage.deps.iter().map(|&d| &plan.stages[d]).find(|d| !d.finished()) {
        return Err(Error::Input(format!(
            "stage {index} ({} {}) needs stage {} ({} {}, {}) finished first; it has not{}",
            stage.kind,
            stage.algo,
            missing.index,
            missing.kind,
            missing.algo,
            missing.dir.display(),
            if missing.failure_path().is_file() {
                format!(": it failed, see {}", missing.log_path().display())
            } else {
                String::new()
            }
        )));
    }
    if stage.finished() {
        eprintln!("stage {index} ({} {}): finished already, in {}", stage.kind, stage.algo, stage.dir.display());
        return Ok(());
    }
    let failure = stage.failure_path();
    if failure.is_file() {
        std::fs::remove_file(&failure).map_err(|e| Error::io("removing", &failure, e))?;
    }
    eprintln!("stage {index} ({} {}) of {}", stage.kind, stage.algo, stage.dir.display());
    let result = match stage.source {
        Source::Pipeline { pipeline, position } => {
            let plan = &plan.pipelines[pipeline];
            let planned = &plan.stages()[position];
            planned.run(member).and_then(|_| {
                if stage.kind == "online" {
                    crate::report::learning_curve(&stage.dir, &plan.labels())?;
                }
                Ok(())
            })
        }
        Source::Ood { run } => run_ood(plan, stage, &plan.runs[run]),
    };
    if let Err(e) = &result
        && !matches!(e, Error::Interrupted { .. } | Error::Stopped { .. })
    {
        let record = serde_json::json!({
            "stage": index,
            "error": e.to_string(),
            "time": crate::run::dir::utc_iso(crate::run::dir::unix_now()),
        });
        write_atomic(&failure, serde_json::to_string_pretty(&record).expect("json"))?;
    }
    result
}

/// The evaluation sweeps of `[ood]` on a finished online run: `eval --sweep` of each factor on its
/// newest checkpoint (the files land in the online run's directory), then the stage's marker.
fn run_ood(plan: &SweepPlan, stage: &SweepStage, run: &SweepRun) -> Result<()> {
    let ood = plan.ood.as_ref().expect("an ood stage comes from [ood]");
    let _lock = crate::run::dir::lock(&stage.dir)?;
    let target = crate::eval::Target {
        dir: plan.online_dir(run),
        device: None,
        checkpoint: crate::run::checkpoint::Choice::Newest,
    };
    for factor in &ood.factors {
        crate::run::signal::check(|| format!("the evaluation sweeps of {}", stage.dir.display()))?;
        crate::eval::sweep(target, factor, ood.values.get(factor).map(Vec::as_slice), ood.episodes)?;
    }
    let marker = serde_json::json!({ "stage": "ood", "factors": ood.factors, "finished": crate::run::dir::utc_iso(crate::run::dir::unix_now()) });
    write_atomic(&stage.dir.join(STAGE_MARKER), serde_json::to_string_pretty(&marker).expect("json"))
}
