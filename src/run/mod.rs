//! Runs: the machinery every long job (collection, offline training, online training) shares, so that
//! no algorithm touches paths, file formats or signals. A job calls [`Run::open`] with its config type
//! and its metric list, gets back the run and the checkpoint to continue from (if any), and then owns
//! its loop, calling [`Run::log`], [`Run::log_eval`] and [`Run::end_step`] as it goes and
//! [`Run::finish`] at the end:
//!
//! ```text
//! let (mut run, ckpt) = Run::<MyConfig>::open(&args, system_info, &[names::LOSS_CRITIC, ...])?;
//! let mut agent = match ckpt { Some(c) => Agent::restore(run.config(), &c)?, None => Agent::new(run.config())? };
//! run.begin(total_steps);
//! for step in run.start_step() + 1..=total_steps {
//!     let loss = agent.update()?;                       // ALGO LOGIC
//!     if run.is_log_step(step) { run.log(step, &[(names::LOSS_CRITIC, loss)])?; }  // NaN → Diverged
//!     run.end_step(step, &agent)?;                       // checkpoint interval, signals → Interrupted
//! }
//! run.finish(total_steps, &agent)?;
//! ```
//!
//! `agent` implements [`Checkpointable`]. What the run owns: the run directory (locked while the run
//! is open, so no second process writes it), `config.toml` and `meta.json` ([`dir`]), the logs
//! ([`log`], [`tensorboard`]), checkpoints and resume ([`checkpoint`]), signals ([`signal`]), the
//! console ([`progress`]) and configs ([`config`]).
//!
//! [`Run::open`] only reads and checks (the config, the directory, the checkpoint and its log
//! offsets); it writes nothing in the run directory. The run starts with the first log row,
//! evaluation or checkpoint the job writes through it: then a fresh run writes its `config.toml`,
//! `meta.json` and logs, and a resumed one cuts its logs back and drops newer checkpoints. A job builds
//! or restores its state in between, so a start or resume that fails there (a missing dataset, a
//! checkpoint that does not fit) changes nothing, and a plain retry or `--resume auto` just works.

pub mod checkpoint;
pub mod config;
pub mod dir;
pub mod group;
pub mod log;
pub mod names;
pub mod progress;
pub mod signal;
pub mod tensorboard;

use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

pub use checkpoint::{Checkpoint, Checkpointable, NamedTensor, Snapshot};
pub use config::{DeviceChoice, Override, RunConfig, RunSection, Section, Validate, Validator};
pub use dir::SystemInfo;
pub use log::EvalEpisode;
pub use names::Metric;

use crate::error::{Error, Result};
use config::ConfigSource;
use dir::{BEST_DIR, CKPT_DIR, CONFIG_FILE, Meta, Session};
use log::{LogOffsets, Logs};
use progress::Progress;
use signal::Signals;

/// Environment variable that replaces the wall clock in the log files by a fixed one
/// (`wall_time = 1.7e9 + step / 1000` s; `perf/steps_per_sec` = 1000), so two runs' logs can be
/// compared byte for byte. For determinism tests; never set it for real runs.
pub const FIXED_CLOCK_ENV: &str = "RELCE_GPU_FIXED_CLOCK";

/// What a run command asks for (the CLI builds it from its flags): the config file, the overrides
/// in the order they apply, and whether to continue a run.
#[derive(Debug, Clone, Default)]
pub struct RunRequest {
    /// The run's config file. With `resume`, defaults to the run directory's `config.toml`.
    pub config: Option<PathBuf>,
    /// Config overrides, later ones winning.
    pub overrides: Vec<Override>,
    /// The run directory given on the command line (also in `overrides`): where `config.toml` is
    /// looked for when resuming without a config file.
    pub run_dir: Option<PathBuf>,
    /// Continue a run instead of starting one.
    pub resume: Option<Resume>,
    /// The seed group this run belongs to ([`group::run`] sets it); `None`: a run alone.
    pub member: Option<group::Member>,
}

/// How to continue a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Resume {
    /// The newest checkpoint of the run directory, or of the newest run of this task/algo/seed; a
    /// fresh start if there is none.
    Auto,
    /// A run directory or a checkpoint.
    Path(PathBuf),
}

/// Mean results of one evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalSummary {
    /// Mean return over the episodes.
    pub mean_return: f64,
    /// Mean normalised score, when every episode has one.
    pub mean_normalized: Option<f64>,
}

impl EvalSummary {
    /// The means of `episodes`.
    pub fn of(episodes: &[EvalEpisode]) -> EvalSummary {
        let n = episodes.len().max(1) as f64;
        let mean_return = episodes.iter().map(|e| e.ret).sum::<f64>() / n;
        let mean_normalized = episodes.iter().map(|e| e.normalized).sum::<Option<f64>>().map(|s| s / n);
        EvalSummary { mean_return, mean_normalized }
    }

    /// The score the best checkpoint is chosen by: the normalised score, else the return.
    pub fn score(&self) -> f64 {
        self.mean_normalized.unwrap_or(self.mean_return)
    }
}

#[derive(Debug, Clone, Copy)]
enum Clock {
    System,
    Fixed,
}

impl Clock {
    fn from_env() -> Self {
        match std::env::var(FIXED_CLOCK_ENV) {
            Ok(v) if !v.is_empty() && v != "0" => Clock::Fixed,
            _ => Clock::System,
        }
    }

    fn wall_time(self, step: u64) -> f64 {
        match self {
            Clock::System => SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0),
            Clock::Fixed => 1.7e9 + step as f64 / 1000.0,
        }
    }

    fn rate(self, steps: u64, since: Instant) -> f64 {
        match self {
            Clock::System => steps as f64 / since.elapsed().as_secs_f64().max(1e-9),
            Clock::Fixed => 1000.0,
        }
    }
}

/// An open run: its directory, config, logs, checkpoints and stop signals.
pub struct Run<C: RunConfig> {
    config: C,
    /// `config` as TOML, as in `config.toml`; each checkpoint records it.
    resolved: String,
    dir: PathBuf,
    /// The run directory's lock ([`dir::lock`]), held while the run is open.
    _lock: std::fs::File,
    /// Whether [`Run::open`] created the directory: a run that never starts removes it again.
    created: bool,
    ckpt_root: PathBuf,
    /// The job's metrics and `perf/steps_per_sec`, in column order.
    columns: Vec<Metric>,
    /// The open log files; `None` until the run starts (see `Run::start`).
    logs: Option<Logs>,
    /// The log lengths of the checkpoint resumed from, to cut the logs back to when the run starts.
    resumed: Option<LogOffsets>,
    /// `meta.json` as written when the run starts, and rewritten by [`Run::set_system`].
    meta: Meta,
    signals: Signals,
    progress: Option<Progress>,
    clock: Clock,
    start_step: u64,
    last_log: (u64, Instant),
    last_eval: Option<(u64, f64)>,
    epoch: Option<u64>,
    last_good: Option<PathBuf>,
    /// The step of the newest checkpoint (the start step before the first).
    last_checkpoint: u64,
    /// The group this run belongs to, and since when it holds its compute slot.
    member: Option<(group::Member, Instant)>,
}

impl<C: RunConfig> Run<C> {
    /// Resolves the config, locks the run directory (new, or continued with `--resume` with the config
    /// `config.toml` and the checkpoint were written with), checks that the checkpoint's log offsets
    /// fall on record boundaries, and installs the signal handlers. `metrics` are the job's metrics in
    /// column order (`perf/steps_per_sec` is added by the run). Returns the checkpoint to continue from.
    ///
    /// Nothing in the directory is written yet: the job builds (or restores) its state next, and the
    /// run starts with the first thing the job writes through it, so a start or resume that fails
    /// before that leaves the directory as it was.
    pub fn open(args: &RunRequest, system: SystemInfo, metrics: &[Metric]) -> Result<(Self, Option<Checkpoint>)> {
        let named = match &args.resume {
            Some(Resume::Path(p)) => Some(resume_target(p)?),
            _ => None,
        };
        let mut config: C = resolve_config(args, named.as_ref())?;
        if !config.run().seeds.is_empty() {
            return Err(Error::Input(format!(
                "run.seeds = {:?} asks for a group of runs, which `run::group::run` starts, not `Run::open`",
                config.run().seeds
            )));
        }
        let dir = choose_dir(config.run(), &format!("s{}", config.run().seed), args.resume.as_ref())?;
        let created = !dir.exists();
        // Before anything in the directory is looked at: another process may be writing it.
        let lock = dir::lock(&dir)?;
        // Left by a process killed while writing `config.toml` or `meta.json`: they would make the
        // directory look like files of no run.
        crate::files::remove_temporaries(&dir, None)?;
        // Before the newest checkpoint is chosen: this also puts back one that a killed rewrite of its
        // step had moved aside. `best/` (see `keep_best`) is kept as `ckpt/` is.
        for root in [dir.join(CKPT_DIR), dir.join(BEST_DIR)] {
            checkpoint::remove_stale_temporaries(&root)?;
        }
        config.run_mut().run_dir = dir.clone();
        let resolved = config::to_toml(&config)?;
        let ckpt = match choose_checkpoint(&dir, args.resume.as_ref(), named.and_then(|(_, c)| c))? {
            Some(path) => Some(load_checkpoint(&dir, &path, &resolved)?),
            None => None,
        };
        let mut columns = metrics.to_vec();
        if !columns.contains(&names::STEPS_PER_SEC) {
            columns.push(names::STEPS_PER_SEC);
        }
        if let Some(c) = &ckpt {
            Logs::check_reopen(&dir, &columns, &c.logs, &c.dir)?;
        }
        let start_step = ckpt.as_ref().map_or(0, |c| c.step);
        let meta = meta_for(&dir, config.run(), start_step, ckpt.is_some(), system)?;
        let run = Self {
            resolved,
            _lock: lock,
            created,
            ckpt_root: dir.join(CKPT_DIR),
            dir,
            columns,
            logs: None,
            resumed: ckpt.as_ref().map(|c| c.logs.clone()),
            meta,
            signals: Signals::install()?,
            progress: None,
            clock: Clock::from_env(),
            start_step,
            last_log: (start_step, Instant::now()),
            // A checkpoint written again at the resumed step keeps that step's evaluation score.
            last_eval: ckpt.as_ref().and_then(|c| c.eval_score.map(|score| (c.step, score))),
            epoch: None,
            last_good: ckpt.as_ref().map(|c| c.dir.clone()),
            last_checkpoint: start_step,
            member: args.member.clone().map(|m| (m, Instant::now())),
            config,
        };
        Ok((run, ckpt))
    }

    /// Starts the run, once, before the first thing the job writes through it (a log row, an
    /// evaluation, a checkpoint): a fresh run writes `config.toml`, `meta.json` and new logs (replacing
    /// those of a start that failed before its first step); a resumed one removes the checkpoints newer
    /// than the one it continues from, cuts the logs back to it and records the resume in `meta.json`.
    /// Returns the logs.
    fn start(&mut self) -> Result<&mut Logs> {
        let logs = match self.logs.take() {
            Some(logs) => logs,
            None => {
                // A fresh run's `config.toml` comes first: a directory holding anything else of a run
                // without it would be refused as files of no run.
                let logs = match &self.resumed {
                    Some(offsets) => self.cut_back(offsets)?,
                    None => self.write_fresh()?,
                };
                std::fs::create_dir_all(&self.ckpt_root)
                    .map_err(|e| Error::io("creating directory", &self.ckpt_root, e))?;
                dir::write_meta(&self.dir, &self.meta)?;
                logs
            }
        };
        Ok(self.logs.insert(logs))
    }

    /// A resumed run's files, back to the checkpoint of [`Run::start_step`] with `offsets`.
    fn cut_back(&self, offsets: &LogOffsets) -> Result<Logs> {
        for root in [&self.ckpt_root, &self.dir.join(BEST_DIR)] {
            for removed in checkpoint::remove_newer_than(root, self.start_step)? {
                eprintln!("removed checkpoint `{}`: newer than the one resumed from", removed.display());
            }
        }
        Logs::reopen(&self.dir, &self.columns, offsets)
    }

    /// A fresh run's `config.toml` and logs.
    fn write_fresh(&self) -> Result<Logs> {
        crate::files::write_atomic(&self.dir.join(CONFIG_FILE), &self.resolved)?;
        let wall_time = self.clock.wall_time(0);
        let host = dir::host_name();
        let tensorboard = self.config.run().tensorboard.then_some((wall_time, host.as_str()));
        let mut logs = Logs::create(&self.dir, &self.columns, tensorboard)?;
        logs.text(wall_time, "hyperparameters", &log::hyperparameter_table(&self.resolved)?)?;
        Ok(logs)
    }

    /// Records the system the run computes on in `meta.json` (for jobs that choose their device
    /// from the resolved config, after [`Run::open`]).
    pub fn set_system(&mut self, system: SystemInfo) -> Result<()> {
        self.meta.system = system;
        match self.logs {
            Some(_) => dir::write_meta(&self.dir, &self.meta),
            None => Ok(()),
        }
    }

    /// The resolved config (`run.run_dir` is the directory in use).
    pub fn config(&self) -> &C {
        &self.config
    }

    /// The run directory. Files a job writes there itself belong to a started run: write them after
    /// the first log row or checkpoint, so that a start failing before it leaves none behind.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The group this run is a seed of, if any.
    pub fn member(&self) -> Option<&group::Member> {
        self.member.as_ref().map(|(m, _)| m)
    }

    /// The step the run continues from (0 for a fresh run): the loop's next step is this + 1.
    pub fn start_step(&self) -> u64 {
        self.start_step
    }

    /// Starts the console progress for a run of `total` steps.
    pub fn begin(&mut self, total: u64) {
        let label = self.member.as_ref().map(|(m, _)| m.label.clone());
        self.progress = Some(Progress::new(self.start_step, total, self.config.run().console_interval_s, label));
        self.last_log = (self.start_step, Instant::now());
    }

    /// Whether `step` is a log step (a multiple of `run.log_interval`).
    pub fn is_log_step(&self, step: u64) -> bool {
        step.is_multiple_of(self.config.run().log_interval)
    }

    /// Sets the epoch written with the following log rows (`None`: empty).
    pub fn set_epoch(&mut self, epoch: Option<u64>) {
        self.epoch = epoch;
    }

    /// Prints a line to the console without breaking the progress bar (a group's run: after its label).
    pub fn println(&self, text: &str) {
        match (&self.progress, &self.member) {
            (Some(p), _) => p.println(text),
            (None, Some((m, _))) => eprintln!("{}: {text}", m.label),
            (None, None) => eprintln!("{text}"),
        }
    }

    /// Moves the progress bar to `step` without checkpointing or looking at signals.
    pub fn advance(&mut self, step: u64) {
        if let Some(p) = &mut self.progress {
            p.step(step);
        }
        if let Some((m, since)) = &mut self.member {
            m.step_boundary(since);
        }
    }

    /// Writes one log row at `step` (every declared metric not in `values` stays empty), then fails
    /// with [`Error::Diverged`] if any value is NaN or infinite.
    pub fn log(&mut self, step: u64, values: &[(Metric, f64)]) -> Result<()> {
        let columns = self.columns.clone();
        let mut row = vec![None; columns.len()];
        for (metric, value) in values {
            let i = columns.iter().position(|c| c == metric).ok_or_else(|| {
                Error::Input(format!("metric `{}` was not declared when the run was opened", metric.name))
            })?;
            row[i] = Some(*value);
        }
        if let Some(i) = columns.iter().position(|c| *c == names::STEPS_PER_SEC)
            && row[i].is_none()
        {
            row[i] = Some(self.clock.rate(step.saturating_sub(self.last_log.0), self.last_log.1));
        }
        self.last_log = (step, Instant::now());
        let (epoch, wall_time) = (self.epoch, self.clock.wall_time(step));
        self.start()?.row(step, epoch, wall_time, &row)?;
        if let Some(p) = &mut self.progress {
            let summary: Vec<String> =
                columns.iter().zip(&row).filter_map(|(c, v)| v.map(|v| format!("{}={v:.4}", c.name))).collect();
            p.logged(step, &summary.join(" "));
        }
        for (metric, value) in values {
            self.check_finite(step, metric.name, *value)?;
        }
        Ok(())
    }

    /// Writes one `eval.csv` row per episode and returns the means; a checkpoint written at this
    /// step carries the summary's score for the best-checkpoint choice.
    pub fn log_eval(&mut self, step: u64, episodes: &[EvalEpisode]) -> Result<EvalSummary> {
        self.start()?.eval(step, episodes)?;
        let summary = EvalSummary::of(episodes);
        self.last_eval = Some((step, summary.score()));
        Ok(summary)
    }

    /// Writes `episodes` at `step` as the whole of `file` in the run directory, with `eval.csv`'s
    /// columns, atomically (e.g. [`log::FINAL_EVAL_CSV`]), and returns the means; unlike
    /// [`Run::log_eval`] it plays no part in the best-checkpoint choice.
    pub fn write_eval_file(&mut self, file: &str, step: u64, episodes: &[EvalEpisode]) -> Result<EvalSummary> {
        self.start()?;
        log::write_eval_csv(&self.dir.join(file), step, episodes)?;
        Ok(EvalSummary::of(episodes))
    }

    /// Fails with [`Error::Diverged`] naming `name` unless `value` is finite.
    pub fn check_finite(&self, step: u64, name: &str, value: f64) -> Result<()> {
        if value.is_finite() {
            return Ok(());
        }
        Err(Error::Diverged { metric: name.to_string(), step, value, last_good: self.last_good.clone() })
    }

    /// Fails with [`Error::Diverged`] naming the tensor unless all its elements are finite.
    pub fn check_tensor(&self, step: u64, name: &str, values: &[f32]) -> Result<()> {
        match values.iter().find(|v| !v.is_finite()) {
            Some(v) => self.check_finite(step, name, f64::from(*v)),
            None => Ok(()),
        }
    }

    /// Call after each step, or after each step at which the job can be checkpointed (a job whose state
    /// is only restorable at episode ends calls it there): checkpoints when a multiple of
    /// `run.checkpoint_interval` was reached since the last checkpoint, and on a stop signal writes a
    /// checkpoint and returns [`Error::Interrupted`]. Steps in between only advance the progress bar
    /// ([`Run::advance`]).
    pub fn end_step(&mut self, step: u64, job: &mut impl Checkpointable) -> Result<()> {
        self.advance(step);
        if let Some(signal) = self.signals.pending() {
            let checkpoint = self.checkpoint(step, job)?;
            if let Some(p) = &mut self.progress {
                p.finish();
            }
            return Err(Error::Interrupted { signal: signal.to_string(), step, checkpoint });
        }
        let interval = self.config.run().checkpoint_interval;
        if interval > 0 && step / interval > self.last_checkpoint / interval {
            self.checkpoint(step, job)?;
        }
        Ok(())
    }

    /// Names the run's newest checkpoint in an [`Error::Stopped`] raised by [`signal::check`] inside a
    /// phase that cannot checkpoint; other errors pass through. A job maps the error of its body with it.
    pub fn stopped(&self, err: Error) -> Error {
        match err {
            Error::Stopped { signal, phase, last_checkpoint: None } => {
                Error::Stopped { signal, phase, last_checkpoint: self.last_good.clone() }
            }
            other => other,
        }
    }

    /// Writes the checkpoint of `step` now (atomically), then drops old ones. Refuses, with
    /// [`Error::Diverged`], a snapshot whose tensors are not finite: the last good checkpoint stays.
    pub fn checkpoint(&mut self, step: u64, job: &mut impl Checkpointable) -> Result<PathBuf> {
        let with_buffers = self.config.run().checkpoint_buffers;
        let snapshot = self.finite_snapshot(step, job, with_buffers)?;
        let logs = self.start()?;
        logs.sync()?;
        let offsets = logs.offsets();
        let score = self.last_eval.filter(|(s, _)| *s == step).map(|(_, v)| v);
        let dir =
            checkpoint::write(&self.ckpt_root, step, score, &offsets, &snapshot, with_buffers, Some(&self.resolved))?;
        checkpoint::prune(&self.ckpt_root, self.config.run().keep_last)?;
        self.last_good = Some(dir.clone());
        self.last_checkpoint = step;
        Ok(dir)
    }

    /// For a job that evaluates between the steps it can checkpoint at (ReLCE evaluates mid-episode):
    /// after [`Run::log_eval`] at `step`, keeps the job's state in `best/` when this evaluation's
    /// score beats every earlier one of the run (ties keep the earlier), in place of the previous
    /// best. It holds no buffers: it is for evaluating (`eval --checkpoint best`), not for resuming.
    pub fn keep_best(&mut self, step: u64, job: &mut impl Checkpointable) -> Result<()> {
        let Some((_, score)) = self.last_eval.filter(|(s, _)| *s == step) else {
            return Ok(());
        };
        let root = self.dir.join(BEST_DIR);
        if checkpoint::best(&root)?.is_some_and(|(_, best, _)| score <= best) {
            return Ok(());
        }
        let snapshot = self.finite_snapshot(step, job, false)?;
        let offsets = self.start()?.offsets();
        checkpoint::write(&root, step, Some(score), &offsets, &snapshot, false, Some(&self.resolved))?;
        checkpoint::prune(&root, 0)?;
        Ok(())
    }

    /// The job's snapshot, refused with [`Error::Diverged`] unless every tensor is finite.
    fn finite_snapshot(&self, step: u64, job: &mut impl Checkpointable, with_buffers: bool) -> Result<Snapshot> {
        let snapshot = job.snapshot(with_buffers)?;
        for t in &snapshot.tensors {
            self.check_tensor(step, &t.name, &t.data)?;
        }
        Ok(snapshot)
    }

    /// Ends the run at `step`: a final checkpoint, and the console's last line.
    pub fn finish(mut self, step: u64, job: &mut impl Checkpointable) -> Result<PathBuf> {
        let dir = self.checkpoint(step, job)?;
        if let Some(p) = &mut self.progress {
            p.finish();
        }
        self.println(&format!("run finished at step {step}: {}", self.dir.display()));
        Ok(dir)
    }
}

impl<C: RunConfig> Drop for Run<C> {
    /// A run that never started leaves no directory behind that `open` created for it (its lock file
    /// is all it holds); there is nothing to report if that fails, the directory is merely left.
    fn drop(&mut self) {
        if self.logs.is_none() && self.created {
            let _ = std::fs::remove_file(self.dir.join(dir::LOCK_FILE));
            let _ = std::fs::remove_dir(&self.dir);
        }
    }
}

/// The config a run request names (`--resume PATH` sets `run.run_dir` to the run directory of `named`,
/// see [`resume_target`]).
fn resolve_config<C: RunConfig>(args: &RunRequest, named: Option<&(PathBuf, Option<PathBuf>)>) -> Result<C> {
    let run_dir = named.map(|(dir, _)| dir).or(args.run_dir.as_ref());
    let file = match (&args.config, run_dir) {
        (Some(f), _) => f.clone(),
        (None, Some(d)) if args.resume.is_some() => d.join(CONFIG_FILE),
        _ => {
            return Err(Error::Input(
                "--config FILE is required (or --resume with --run-dir DIR or a checkpoint path)".into(),
            ));
        }
    };
    let mut src = ConfigSource::read(&file)?;
    src.overrides = args.overrides.clone();
    if let Some((dir, _)) = named {
        let d = dir.to_string_lossy();
        src.overrides.push(Override::string("run.run_dir", &d, format!("--resume {d}")));
    }
    config::resolve(&src)
}

/// The run (or group) directory: `run.run_dir`, else for `--resume auto` the newest of this
/// task/algo and `tag` (`s<seed>`, a group's `g<seeds>`), else a new one.
fn choose_dir(section: &RunSection, tag: &str, resume: Option<&Resume>) -> Result<PathBuf> {
    if !section.run_dir.as_os_str().is_empty() {
        return Ok(section.run_dir.clone());
    }
    let prefix = dir::name_prefix(&section.task, &section.algo, tag);
    let newest = match resume {
        Some(Resume::Auto) => dir::newest_auto_dir(&section.runs_root, &prefix)?,
        _ => None,
    };
    Ok(newest.unwrap_or_else(|| dir::new_auto_dir(&section.runs_root, &prefix)))
}

/// The checkpoint the run continues from (`None`: a fresh start): `named` (from `--resume
/// CHECKPOINT`), else with `--resume` the newest in `dir`. Refuses a directory that holds something
/// this request must not replace: files of no run, or (without `--resume`) a run that got to a step.
fn choose_checkpoint(dir: &Path, resume: Option<&Resume>, named: Option<PathBuf>) -> Result<Option<PathBuf>> {
    let latest = checkpoint::latest(&dir.join(CKPT_DIR))?;
    let refuse = |detail: &str| Err(Error::RunDir { path: dir.to_path_buf(), detail: detail.into() });
    match resume {
        Some(Resume::Path(_)) => match named.or(latest) {
            Some(c) => Ok(Some(c)),
            None => refuse("holds no complete checkpoint to resume from"),
        },
        _ if !dir.join(CONFIG_FILE).exists() && holds_files(dir) => {
            refuse("is not empty and holds no run (no config.toml); choose another --run-dir")
        }
        None if latest.is_some() || log::has_rows(dir)? => {
            refuse("exists and is not empty; pass `--resume auto` to continue it, or choose another --run-dir")
        }
        // A run that failed before its first step or checkpoint has nothing to continue: it starts over.
        None => Ok(None),
        Some(Resume::Auto) => Ok(latest),
    }
}

/// Loads the checkpoint at `path` of the run in `dir`, refusing one written with another config than
/// `resolved`, or whose run's `config.toml` differs from `resolved`.
fn load_checkpoint(dir: &Path, path: &Path, resolved: &str) -> Result<Checkpoint> {
    check_same_config(dir, resolved)?;
    let ckpt = Checkpoint::load(path)?;
    check_checkpoint_config(dir, &ckpt, resolved)?;
    Ok(ckpt)
}

/// `meta.json` for a run starting at `step`: a new one, or the resumed run's with this session added.
fn meta_for(dir: &Path, section: &RunSection, step: u64, resumed: bool, system: SystemInfo) -> Result<Meta> {
    let session = Session::now(step);
    if resumed {
        let mut meta = dir::read_meta(dir)?;
        meta.resumes.push(session);
        return Ok(Meta { system, ..meta });
    }
    Ok(Meta {
        relce_gpu_version: env!("CARGO_PKG_VERSION").to_string(),
        git_commit: dir::GIT_COMMIT.to_string(),
        task: section.task.clone(),
        algo: section.algo.clone(),
        seed: section.seed,
        system,
        started: session,
        resumes: Vec::new(),
    })
}

/// Whether `dir` holds anything besides its lock file.
fn holds_files(dir: &Path) -> bool {
    std::fs::read_dir(dir).map(|mut it| it.any(|e| e.is_ok_and(|e| e.file_name() != dir::LOCK_FILE))).unwrap_or(false)
}

/// For `--resume PATH`: (the run directory, the checkpoint directory if PATH names one).
fn resume_target(path: &Path) -> Result<(PathBuf, Option<PathBuf>)> {
    if path.join(checkpoint::STATE_FILE).is_file() {
        let run_dir = path.parent().and_then(Path::parent).ok_or_else(|| Error::Checkpoint {
            path: path.to_path_buf(),
            detail: "is not inside a run directory's ckpt/".into(),
        })?;
        return Ok((run_dir.to_path_buf(), Some(path.to_path_buf())));
    }
    if path.join(CONFIG_FILE).is_file() {
        return Ok((path.to_path_buf(), None));
    }
    Err(Error::Input(format!(
        "--resume `{}`: neither a checkpoint (ckpt/step_*/ with state.json) nor a run directory (with config.toml)",
        path.display()
    )))
}

/// Keys whose change does not change what the run computes.
const RESUMABLE_KEYS: [&str; 3] = ["run.device", "run.run_dir", "run.console_interval_s"];

fn check_same_config(dir: &Path, resolved: &str) -> Result<()> {
    let path = dir.join(CONFIG_FILE);
    let stored = std::fs::read_to_string(&path).map_err(|e| Error::io("reading", &path, e))?;
    let diffs = config_diffs(dir, &stored, resolved)?;
    if diffs.is_empty() {
        return Ok(());
    }
    Err(Error::RunDir {
        path: dir.to_path_buf(),
        detail: format!(
            "the config differs from the run's config.toml: {}; resume with the same config, or start a new run",
            diffs.join(", ")
        ),
    })
}

/// Refuses to resume from a checkpoint written with another config (`config.toml` edited by hand);
/// a checkpoint of an older relce-gpu, which records no config, is not checked.
fn check_checkpoint_config(dir: &Path, ckpt: &Checkpoint, resolved: &str) -> Result<()> {
    let Some(written_with) = &ckpt.config else {
        return Ok(());
    };
    let diffs = config_diffs(dir, written_with, resolved)?;
    if diffs.is_empty() {
        return Ok(());
    }
    let name = ckpt.dir.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    Err(Error::RunDir {
        path: dir.to_path_buf(),
        detail: format!(
            "config.toml differs from the one checkpoint {name} was written with: {}; restore config.toml, or start \
             a new run",
            diffs.join(", ")
        ),
    })
}

/// The keys (outside [`RESUMABLE_KEYS`]) whose values differ between two configs, as
/// "`key` was OLD, now NEW".
fn config_diffs(dir: &Path, old: &str, new: &str) -> Result<Vec<String>> {
    let flat = |text: &str| -> Result<Vec<(String, String)>> {
        let table: toml::Table = toml::from_str(text).map_err(|e| Error::RunDir {
            path: dir.to_path_buf(),
            detail: format!("config.toml is not readable: {}", e.message()),
        })?;
        let mut out = Vec::new();
        flatten("", &toml::Value::Table(table), &mut out);
        Ok(out)
    };
    let (old, new) = (flat(old)?, flat(new)?);
    let mut keys: Vec<&String> = old.iter().chain(&new).map(|(k, _)| k).collect();
    keys.sort();
    keys.dedup();
    let get = |v: &[(String, String)], k: &str| {
        v.iter().find(|(x, _)| x == k).map(|(_, v)| v.clone()).unwrap_or_else(|| "(unset)".into())
    };
    Ok(keys
        .into_iter()
        .filter(|k| !RESUMABLE_KEYS.contains(&k.as_str()))
        .filter(|k| get(&old, k) != get(&new, k))
        .map(|k| format!("`{k}` was {}, now {}", get(&old, k), get(&new, k)))
        .collect())
}

fn flatten(prefix: &str, value: &toml::Value, out: &mut Vec<(String, String)>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        other => out.push((prefix.to_string(), other.to_string())),
    }
}
