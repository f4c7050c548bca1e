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

pub mod checkpoint;
pub mod config;
pub mod dir;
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
use log::Logs;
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
    ckpt_root: PathBuf,
    logs: Logs,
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
}

impl<C: RunConfig> Run<C> {
    /// Resolves the config, locks and prepares the run directory (new, or continued with `--resume`
    /// with the config `config.toml` and the checkpoint were written with), opens the logs and
    /// installs the signal handlers. `metrics` are the job's metrics in column order
    /// (`perf/steps_per_sec` is added by the run). Returns the checkpoint to continue from.
    pub fn open(args: &RunRequest, system: SystemInfo, metrics: &[Metric]) -> Result<(Self, Option<Checkpoint>)> {
        let resume = &args.resume;
        let path_target = match resume {
            Some(Resume::Path(p)) => Some(resume_target(p)?),
            _ => None,
        };
        let hinted_dir = match &path_target {
            Some((dir, _)) => Some(dir.clone()),
            None => args.run_dir.clone(),
        };
        let file = match (&args.config, &hinted_dir, resume) {
            (Some(f), _, _) => f.clone(),
            (None, Some(d), Some(_)) => d.join(CONFIG_FILE),
            _ => {
                return Err(Error::Input(
                    "--config FILE is required (or --resume with --run-dir DIR or a checkpoint path)".into(),
                ));
            }
        };
        let mut src = ConfigSource::read(&file)?;
        src.overrides = args.overrides.clone();
        if let Some((dir, _)) = &path_target {
            let d = dir.to_string_lossy();
            src.overrides.push(Override::string("run.run_dir", &d, format!("--resume {d}")));
        }
        let mut config: C = config::resolve(&src)?;

        let section = config.run().clone();
        let dir = match resume {
            _ if !section.run_dir.as_os_str().is_empty() => section.run_dir.clone(),
            Some(Resume::Auto) => {
                match dir::newest_auto_dir(&section.runs_root, &section.task, &section.algo, section.seed)? {
                    Some(d) => d,
                    None => dir::new_auto_dir(&section.runs_root, &section.task, &section.algo, section.seed),
                }
            }
            _ => dir::new_auto_dir(&section.runs_root, &section.task, &section.algo, section.seed),
        };
        // Before anything in the directory is looked at: another process may be writing it.
        let lock = dir::lock(&dir)?;
        let continuing = match resume {
            None => {
                if holds_files(&dir) {
                    return Err(Error::RunDir {
                        path: dir,
                        detail:
                            "exists and is not empty; pass `--resume auto` to continue it, or choose another --run-dir"
                                .into(),
                    });
                }
                false
            }
            Some(Resume::Auto) => {
                let continuing = dir.join(CONFIG_FILE).exists();
                if !continuing && holds_files(&dir) {
                    return Err(Error::RunDir {
                        path: dir,
                        detail: "is not empty and holds no run (no config.toml); choose another --run-dir".into(),
                    });
                }
                continuing
            }
            Some(Resume::Path(_)) => true,
        };
        config.run_mut().run_dir = dir.clone();
        let resolved = config::to_toml(&config)?;
        if continuing {
            check_same_config(&dir, &resolved)?;
        }

        let ckpt_root = dir.join(CKPT_DIR);
        std::fs::create_dir_all(&ckpt_root).map_err(|e| Error::io("creating directory", &ckpt_root, e))?;
        // `best/` (see `keep_best`) is cleaned and cut back on resume as `ckpt/` is.
        let roots = [ckpt_root.clone(), dir.join(BEST_DIR)];
        for root in &roots {
            checkpoint::remove_stale_temporaries(root)?;
        }

        let ckpt_dir = match (&path_target, continuing) {
            (Some((_, Some(c))), _) => Some(c.clone()),
            (_, true) => checkpoint::latest(&ckpt_root)?,
            (_, false) => None,
        };
        if path_target.as_ref().is_some_and(|t| t.1.is_none()) && ckpt_dir.is_none() {
            return Err(Error::RunDir { path: dir, detail: "holds no complete checkpoint to resume from".into() });
        }
        let ckpt = ckpt_dir.as_deref().map(Checkpoint::load).transpose()?;
        if let Some(c) = &ckpt {
            check_checkpoint_config(&dir, c, &resolved)?;
        }

        let mut columns = metrics.to_vec();
        if !columns.contains(&names::STEPS_PER_SEC) {
            columns.push(names::STEPS_PER_SEC);
        }
        let clock = Clock::from_env();
        let host = dir::host_name();
        let start_step = ckpt.as_ref().map_or(0, |c| c.step);
        let mut session = Session::now(start_step);
        session.argv = std::env::args().collect();
        let logs = match &ckpt {
            Some(c) => {
                for root in &roots {
                    for removed in checkpoint::remove_newer_than(root, c.step)? {
                        eprintln!("removed checkpoint `{}`: newer than the one resumed from", removed.display());
                    }
                }
                let logs = Logs::reopen(&dir, &columns, &c.logs)?;
                let mut meta = dir::read_meta(&dir)?;
                meta.resumes.push(session);
                meta.system = system;
                dir::write_meta(&dir, &meta)?;
                logs
            }
            None => {
                std::fs::create_dir_all(&dir).map_err(|e| Error::io("creating directory", &dir, e))?;
                dir::write_atomic(&dir.join(CONFIG_FILE), &resolved)?;
                let mut logs =
                    Logs::create(&dir, &columns, section.tensorboard.then(|| (clock.wall_time(0), host.as_str())))?;
                logs.text(clock.wall_time(0), "hyperparameters", &log::hyperparameter_table(&resolved)?)?;
                let meta = Meta {
                    relce_gpu_version: env!("CARGO_PKG_VERSION").to_string(),
                    git_commit: dir::GIT_COMMIT.to_string(),
                    task: section.task.clone(),
                    algo: section.algo.clone(),
                    seed: section.seed,
                    system,
                    started: session,
                    resumes: Vec::new(),
                };
                dir::write_meta(&dir, &meta)?;
                logs
            }
        };
        let last_good = ckpt.as_ref().map(|c| c.dir.clone());
        let run = Self {
            config,
            resolved,
            dir,
            _lock: lock,
            ckpt_root,
            logs,
            signals: Signals::install()?,
            progress: None,
            clock,
            start_step,
            last_log: (start_step, Instant::now()),
            // A checkpoint written again at the resumed step keeps that step's evaluation score.
            last_eval: ckpt.as_ref().and_then(|c| c.eval_score.map(|score| (c.step, score))),
            epoch: None,
            last_good,
            last_checkpoint: start_step,
        };
        Ok((run, ckpt))
    }

    /// Records the system the run computes on in `meta.json` (for jobs that choose their device
    /// from the resolved config, after [`Run::open`]).
    pub fn set_system(&mut self, system: SystemInfo) -> Result<()> {
        let mut meta = dir::read_meta(&self.dir)?;
        meta.system = system;
        dir::write_meta(&self.dir, &meta)
    }

    /// The resolved config (`run.run_dir` is the directory in use).
    pub fn config(&self) -> &C {
        &self.config
    }

    /// The run directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The step the run continues from (0 for a fresh run): the loop's next step is this + 1.
    pub fn start_step(&self) -> u64 {
        self.start_step
    }

    /// Starts the console progress for a run of `total` steps.
    pub fn begin(&mut self, total: u64) {
        self.progress = Some(Progress::new(self.start_step, total, self.config.run().console_interval_s));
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

    /// Prints a line to the console without breaking the progress bar.
    pub fn println(&self, text: &str) {
        match &self.progress {
            Some(p) => p.println(text),
            None => eprintln!("{text}"),
        }
    }

    /// Moves the progress bar to `step` without checkpointing or looking at signals.
    pub fn advance(&mut self, step: u64) {
        if let Some(p) = &mut self.progress {
            p.step(step);
        }
    }

    /// Writes one log row at `step` (every declared metric not in `values` stays empty), then fails
    /// with [`Error::Diverged`] if any value is NaN or infinite.
    pub fn log(&mut self, step: u64, values: &[(Metric, f64)]) -> Result<()> {
        let columns = self.logs.columns().to_vec();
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
        self.logs.row(step, self.epoch, self.clock.wall_time(step), &row)?;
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
        self.logs.eval(step, episodes)?;
        let n = episodes.len().max(1) as f64;
        let mean_return = episodes.iter().map(|e| e.ret).sum::<f64>() / n;
        let mean_normalized = episodes.iter().map(|e| e.normalized).sum::<Option<f64>>().map(|s| s / n);
        let summary = EvalSummary { mean_return, mean_normalized };
        self.last_eval = Some((step, summary.score()));
        Ok(summary)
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
        if let Some(p) = &mut self.progress {
            p.step(step);
        }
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
        self.logs.sync()?;
        let score = self.last_eval.filter(|(s, _)| *s == step).map(|(_, v)| v);
        let dir = checkpoint::write(
            &self.ckpt_root,
            step,
            score,
            &self.logs.offsets(),
            &snapshot,
            with_buffers,
            Some(&self.resolved),
        )?;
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
        checkpoint::write(&root, step, Some(score), &self.logs.offsets(), &snapshot, false, Some(&self.resolved))?;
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
        eprintln!("run finished at step {step}: {}", self.dir.display());
        Ok(dir)
    }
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
