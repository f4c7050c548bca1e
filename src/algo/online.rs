//! The online protocol every online method runs (ReLCE, Adaptive BC, PEX, RNN SAC and its residual,
//! PEARL; SPEC §7.6 with Decisions 3–4), so that their scores compare: the same per-episode dynamics
//! draws of the training environment (`Env::new(task, config, seed, 0)`), the same evaluations and
//! schedule, the starting policy evaluated at step 0.
//!
//! Evaluations: each periodic one (step 0 and every `eval_every` steps) runs in environments seeded
//! with [`eval_seed_at`] (seed, step), so every evaluation draws fresh dynamics and initial states and
//! every method of a seed meets the same draws at the same step. At the end of the run the final
//! evaluation ([`Protocol::final_episodes`] episodes, `final_eval.csv`, the table's score) spreads its
//! episodes evenly over the training MDPs (the support of `online.perturbation`, see
//! [`PerturbationSpec::spread`]) with initial states from [`final_eval_seed`], which depends on the
//! seed only: common random numbers across methods.
//!
//! What is here: the `[online]` keys every method shares ([`Protocol`]), the offline run a method
//! starts from ([`OfflineRun`]), one training environment stepped with its episode in progress
//! ([`Stepper`]), an evaluation's log values ([`log_evaluation`]), the episode loop every method's
//! job runs ([`train`], driving an [`OnlineJob`]: the method's own action and update schedule) and
//! what `relce-gpu eval` needs of every method's job ([`Evaluable`], [`Policy`]). Checkpoints happen
//! at episode ends, where the environment's state is its random streams before the next reset.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::algo::replay::Transitions;
use crate::compute::rng::{key_of_seed, philox4x32_10, stream_id};
use crate::compute::{Device, DeviceChoice};
use crate::env::{Env, EnvConfig, EnvRngState, EpisodeSummary, PerturbationSpec, StepInfo, Task};
use crate::error::{Error, Result};
use crate::run::checkpoint::Choice;
use crate::run::log::FINAL_EVAL_CSV;
use crate::run::names::{
    EPISODE_DAMPING_RATIO, EPISODE_LENGTH, EPISODE_MASS_RATIO, EPISODIC_RETURN, EVAL_RETURN, FINAL_NORMALIZED_RETURN,
    NORMALIZED_RETURN,
};
use crate::run::signal;
use crate::run::{Checkpoint, Checkpointable, Metric, Run, RunConfig, RunRequest, Section, SystemInfo, Validate};

/// `[online]` of the baselines' online jobs (ReLCE's section has these keys and its own): the
/// interaction schedule and the dynamics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Protocol {
    /// Environment steps in all (steps, ≥ 1; 250 000, the paper's budget).
    pub total_steps: u64,
    /// Steps between evaluations (steps, ≥ 1; 10 000).
    pub eval_every: u64,
    /// Deterministic episodes per evaluation (count, 1..=100; 10).
    pub eval_episodes: usize,
    /// Dynamics of training and evaluation episodes: `random` (the task's training distribution),
    /// `nominal`, or fixed ratios such as `mass=1.5,damping=0.8`.
    pub perturbation: String,
    /// Deterministic episodes of the final evaluation, spread evenly over the training MDPs (count,
    /// 0..=1000, 0: none; 100: 4 for each of 25 (mass, damping) pairs).
    pub final_episodes: usize,
}

impl Default for Protocol {
    fn default() -> Self {
        Protocol {
            total_steps: 250_000,
            eval_every: 10_000,
            eval_episodes: 10,
            perturbation: "random".into(),
            final_episodes: 100,
        }
    }
}

impl Validate for Protocol {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("total_steps", self.total_steps >= 1, "expected ≥ 1 step");
        v.rule("eval_every", self.eval_every >= 1, "expected ≥ 1 step");
        v.in_range("eval_episodes", self.eval_episodes, 1, 100);
        v.in_range("final_episodes", self.final_episodes, 0, 1000);
    }
}

impl Protocol {
    /// The environments' dynamics: training and evaluation episodes draw from the same spec.
    pub fn env_config(&self, task: Task) -> Result<EnvConfig> {
        env_config(&self.perturbation, task)
    }

    /// The final evaluation's environments: one per episode, each fixed at its element of the
    /// perturbation's support spread over `final_episodes` (the training MDPs' grid for `random`,
    /// the one perturbation of `nominal` or fixed ratios).
    pub fn final_env_config(&self, task: Task) -> Result<EnvConfig> {
        let mut config = self.env_config(task)?;
        config.per_env = config.perturbation.spread(self.final_episodes);
        Ok(config)
    }

    /// Whether `step` (counted from 1) ends with an evaluation: every `eval_every` steps and at the last.
    pub fn evaluates(&self, step: u64) -> bool {
        step.is_multiple_of(self.eval_every) || step == self.total_steps
    }
}

/// The environment config of `online.perturbation` = `text` for `task`.
pub fn env_config(text: &str, task: Task) -> Result<EnvConfig> {
    let perturbation =
        PerturbationSpec::parse(text, task).map_err(|e| Error::Input(format!("online.perturbation: {e}")))?;
    Ok(EnvConfig { perturbation, ..EnvConfig::default() })
}

/// The environment seed of evaluations, apart from training's (`seed`): the offline jobs' (every
/// evaluation alike) and the base of the online jobs' [`eval_seed_at`].
pub fn eval_seed(seed: u64) -> u64 {
    seed.wrapping_add(1_000_003)
}

/// The environment seed of an online run's evaluation at `step` (0: the starting policy's), a hash
/// of ([`eval_seed`], step): fresh perturbations and initial states every evaluation, the same for
/// every method of `seed` at that step.
pub fn eval_seed_at(seed: u64, step: u64) -> u64 {
    derived_seed(eval_seed(seed), "online.eval", step)
}

/// The environment seed of an online run's final evaluation (its initial states; the perturbations
/// are the grid's): of the seed only, so that every method of a seed meets the same episodes.
pub fn final_eval_seed(seed: u64) -> u64 {
    derived_seed(seed, "online.final_eval", 0)
}

/// Member `index` of the family of seeds `stream` of `seed`: one Philox block of the pair.
fn derived_seed(seed: u64, stream: &str, index: u64) -> u64 {
    let block = philox4x32_10([index as u32, (index >> 32) as u32, stream_id(stream), 0], key_of_seed(seed));
    u64::from(block[0]) | (u64::from(block[1]) << 32)
}

/// `[offline]` of every online job: the finished offline run it starts from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineSection {
    /// The offline run's directory (path): its `config.toml` names the task and dataset, its newest
    /// checkpoint holds the networks the online job starts from.
    pub run_dir: PathBuf,
}

/// An online job's run in `dir` as the checkpoint `choice` names left it: its config, the job built
/// by `new` on `device` (`None`: the run's own), and the checkpoint's step.
pub fn open_run<C: RunConfig, J>(
    dir: &Path,
    device: Option<DeviceChoice>,
    choice: Choice,
    new: impl FnOnce(&C, Device, Option<&Checkpoint>) -> Result<J>,
) -> Result<(C, J, u64)> {
    let src = crate::run::config::ConfigSource::read(&dir.join(crate::run::dir::CONFIG_FILE))?;
    let config: C = crate::run::config::resolve(&src)?;
    let (step, ckpt_dir) = crate::run::checkpoint::choose(dir, choice)?;
    let device = Device::new(device.unwrap_or(config.run().device))?;
    let job = new(&config, device, Some(&Checkpoint::load(&ckpt_dir)?))?;
    Ok((config, job, step))
}

/// A finished offline run an online job starts from: its config (of type `C`, e.g. COMBO's, TD3+BC's
/// or IQL's) and its newest checkpoint.
pub struct OfflineRun<C> {
    pub config: C,
    pub checkpoint: PathBuf,
}

impl<C: RunConfig> OfflineRun<C> {
    /// Reads `<dir>/config.toml` as a `C` and finds the newest checkpoint; `command` names the job
    /// that makes such runs (for the error messages).
    pub fn open(dir: &Path, command: &str) -> Result<OfflineRun<C>> {
        let config_path = dir.join(crate::run::dir::CONFIG_FILE);
        if !config_path.is_file() {
            return Err(Error::Input(format!(
                "offline.run_dir `{}`: no config.toml there; point it at a finished `relce-gpu {command}` run",
                dir.display()
            )));
        }
        let src = crate::run::config::ConfigSource::read(&config_path)?;
        let config: C = crate::run::config::resolve(&src)?;
        let checkpoint = crate::run::checkpoint::latest(&dir.join(crate::run::dir::CKPT_DIR))?.ok_or_else(|| {
            Error::Input(format!(
                "offline.run_dir `{}`: holds no checkpoint; finish the {command} run first",
                dir.display()
            ))
        })?;
        Ok(OfflineRun { config, checkpoint })
    }
}

/// The training environment and its episode in progress: observation in f32, the streams to restore
/// before the next reset, and the episode's transitions so far.
pub struct Stepper {
    pub env: Env,
    /// The environment's streams before the next reset (checkpointed at episode ends).
    pub env_rng: EnvRngState,
    obs: Vec<f32>,
    obs64: Vec<f64>,
    action64: Vec<f64>,
    /// This episode's transitions, in order (`terminated` 1 only where the task ended it).
    pub episode: Transitions,
}

impl Stepper {
    /// `env` before its first reset.
    pub fn new(env: Env) -> Self {
        let o = env.task().obs_dim();
        Stepper {
            env_rng: env.rng_state().clone(),
            env,
            obs: vec![0.0; o],
            obs64: vec![0.0; o],
            action64: Vec::new(),
            episode: Transitions::default(),
        }
    }

    /// Starts an episode from the saved streams (a new perturbation and initial state).
    pub fn reset(&mut self) {
        self.env.set_rng_state(self.env_rng.clone());
        let first = self.env.reset();
        self.obs.clear();
        self.obs.extend(first.iter().map(|&v| v as f32));
        self.episode.clear();
    }

    /// The current observation.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// One environment step with `action` (in [−1, 1]); the transition joins `episode`.
    pub fn step(&mut self, action: &[f32]) -> Result<StepInfo> {
        self.action64.clear();
        self.action64.extend(action.iter().map(|&a| f64::from(a)));
        let info = self.env.step_into(&self.action64, &mut self.obs64)?;
        let e = &mut self.episode;
        e.obs.extend_from_slice(&self.obs);
        e.action.extend_from_slice(action);
        e.reward.push(info.reward as f32);
        self.obs.clear();
        self.obs.extend(self.obs64.iter().map(|&v| v as f32));
        e.next_obs.extend_from_slice(&self.obs);
        e.terminated.push(f32::from(u8::from(info.terminated)));
        Ok(info)
    }

    /// The episode that just ended: its summary and transitions; the streams are kept for the next reset.
    pub fn finish(&mut self) -> (EpisodeSummary, Transitions) {
        self.env_rng = self.env.rng_state().clone();
        (self.env.episode_summary(), std::mem::take(&mut self.episode))
    }
}

/// An evaluation's log values: the mean return ([`EVAL_RETURN`]) and the normalised score ([`NORMALIZED_RETURN`]).
pub type EvalValues = [(Metric, f64); 2];

/// Logs an evaluation's episodes (run with `seed`) as `eval.csv` rows at `step` and returns the log
/// row's values: the mean return and the normalised score.
pub fn log_evaluation<C: RunConfig>(
    run: &mut Run<C>,
    step: u64,
    episodes: &[EpisodeSummary],
    seed: u64,
) -> Result<EvalValues> {
    let summary = run.log_eval(step, &crate::algo::evaluation::eval_rows(episodes, seed))?;
    Ok([(EVAL_RETURN, summary.mean_return), (NORMALIZED_RETURN, summary.score())])
}

/// The step-0 evaluation of `policy` (the method's starting point) in the environments of evaluation
/// 0 ([`eval_seed_at`]), logged as `eval.csv` rows: its episodes and log values (see [`log_evaluation`]).
pub fn evaluate_start<C: RunConfig>(
    run: &mut Run<C>,
    job: &mut impl Evaluable,
    policy: Policy,
    protocol: &Protocol,
    seed: u64,
) -> Result<(Vec<EpisodeSummary>, EvalValues)> {
    let (env_config, eval_seed) = (protocol.env_config(job.task())?, eval_seed_at(seed, 0));
    let episodes = job.evaluate_in(policy, &env_config, eval_seed, protocol.eval_episodes)?;
    let values = log_evaluation(run, 0, &episodes, eval_seed)?;
    Ok((episodes, values))
}

/// The final evaluation at the last step (`step`): `protocol.final_episodes` episodes of the
/// online policy over the training MDPs' grid ([`Protocol::final_env_config`], initial states from
/// [`final_eval_seed`]), written whole to `final_eval.csv`; returns its mean score's log value (for
/// the last step's row). A stop signal during it stops the run before it is written, and the resume
/// (from a checkpoint before the last step) redoes it.
fn final_evaluation<C: RunConfig>(
    run: &mut Run<C>,
    job: &mut impl Evaluable,
    protocol: &Protocol,
    seed: u64,
    step: u64,
) -> Result<Option<(Metric, f64)>> {
    if protocol.final_episodes == 0 {
        return Ok(None);
    }
    let (env_config, eval_seed) = (protocol.final_env_config(job.task())?, final_eval_seed(seed));
    run.println(&format!(
        "final evaluation: {} episodes over the {} MDPs of `{}`",
        protocol.final_episodes,
        env_config.perturbation.support().len(),
        protocol.perturbation
    ));
    let episodes = job.evaluate_in(Policy::Online, &env_config, eval_seed, protocol.final_episodes)?;
    let rows = crate::algo::evaluation::eval_rows(&episodes, eval_seed);
    let summary = run.write_eval_file(FINAL_EVAL_CSV, step, &rows)?;
    run.println(&format!("final evaluation: normalised score {:.1} ({FINAL_EVAL_CSV})", summary.score()));
    Ok(Some((FINAL_NORMALIZED_RETURN, summary.score())))
}

/// The metrics every online job logs after its own: a training episode's (see [`episode_values`]),
/// an evaluation's (see [`log_evaluation`]) and the final evaluation's.
pub const PROTOCOL_METRICS: [Metric; 7] = [
    EPISODIC_RETURN,
    EPISODE_LENGTH,
    EPISODE_MASS_RATIO,
    EPISODE_DAMPING_RATIO,
    EVAL_RETURN,
    NORMALIZED_RETURN,
    FINAL_NORMALIZED_RETURN,
];

/// The log values of a finished training episode: its return, length and dynamics.
pub fn episode_values(summary: &EpisodeSummary) -> [(Metric, f64); 4] {
    [
        (EPISODIC_RETURN, summary.episode_return),
        (EPISODE_LENGTH, f64::from(summary.length)),
        (EPISODE_MASS_RATIO, summary.perturbation.mass),
        (EPISODE_DAMPING_RATIO, summary.perturbation.damping),
    ]
}

/// The end of one environment step of an online job: the step's log row (when it has values), then,
/// after an evaluation, `best/` (after the row, so that `best/` records the logs up to it; before an
/// episode that ended is stored, so that it holds the state of this step), then the progress line.
pub fn end_env_step<C: RunConfig>(
    run: &mut Run<C>,
    step: u64,
    values: &[(Metric, f64)],
    evaluated: bool,
    job: &mut impl Checkpointable,
) -> Result<()> {
    if !values.is_empty() {
        run.log(step, values)?;
    }
    if evaluated {
        run.keep_best(step, job)?;
    }
    run.advance(step);
    Ok(())
}

/// A method's online job as [`train`] drives it: its training episodes, step by step; its online
/// policy's evaluations are [`Evaluable::evaluate_in`]'s.
pub trait OnlineJob: Checkpointable + Evaluable {
    /// Training episodes finished so far.
    fn episodes(&self) -> u64;
    /// Starts a training episode (the environment reset from its saved streams).
    fn begin_episode(&mut self) -> Result<()>;
    /// Training step `step + 1`: the action, the environment step and the method's updates, in the
    /// method's order; when `log` is set and an update has run, its metrics join `values`.
    fn train_step(&mut self, step: u64, log: bool, values: &mut Vec<(Metric, f64)>) -> Result<StepInfo>;
    /// A line for the run's output after a step, once, when the method has something to say (e.g.
    /// why its updates wait).
    fn take_note(&mut self) -> Option<String> {
        None
    }
    /// The log values of the training episode whose last step this was (into `values`): its
    /// summary's ([`episode_values`]) and whatever the method does at an episode's end.
    fn end_episode_values(&mut self, values: &mut Vec<(Metric, f64)>) -> Result<()>;
    /// After that step's (the `step`th's) log row: the episode joins the method's buffers and is
    /// counted, and the method runs what it runs at episode ends (its updates, for some), with the
    /// values of a second log row at `step` into `values`.
    fn store_episode(&mut self, step: u64, values: &mut Vec<(Metric, f64)>) -> Result<()>;
}

/// Runs an online job to completion (or until a signal or divergence stops it): opens the run of
/// `args` with the method's own `metrics` followed by [`PROTOCOL_METRICS`], runs `body` in it (a
/// failure is recorded as the run's stop) and finishes it with the job's final checkpoint.
pub fn run_job<C: RunConfig, J: Checkpointable>(
    args: &RunRequest,
    metrics: &[Metric],
    body: impl FnOnce(&mut Run<C>, Option<&Checkpoint>) -> Result<(u64, J)>,
) -> Result<()> {
    let metrics: Vec<Metric> = metrics.iter().copied().chain(PROTOCOL_METRICS).collect();
    let (mut run, ckpt) = Run::<C>::open(args, SystemInfo::default(), &metrics)?;
    let (step, mut job) = body(&mut run, ckpt.as_ref()).map_err(|e| run.stopped(e))?;
    run.finish(step, &mut job)?;
    Ok(())
}

/// Runs `job`'s training episodes from the run's start step to `protocol.total_steps`: each step's
/// values (update metrics, an evaluation every `eval_every` steps and at the last, the final
/// evaluation at the last, the episode's values at its end) in one log row, a checkpoint after every
/// episode. A run resumed before its last step holds no `final_eval.csv` until it gets there.
/// Evaluations are seeded from the run's `seed` ([`eval_seed_at`], [`final_eval_seed`]). A signal
/// stops it at the next environment step ([`crate::Error::Stopped`]). Returns the last step.
pub fn train<C: RunConfig>(run: &mut Run<C>, job: &mut impl OnlineJob, protocol: &Protocol, seed: u64) -> Result<u64> {
    let env_config = protocol.env_config(job.task())?;
    let mut step = run.start_step();
    if step < protocol.total_steps {
        crate::run::log::remove_final_eval(run.dir())?;
    }
    let mut values = Vec::new();
    while step < protocol.total_steps {
        job.begin_episode()?;
        let ended = loop {
            // Mid-episode the job cannot checkpoint (its state is restorable at episode ends only).
            signal::check(|| format!("training episode {} (step {})", job.episodes() + 1, step + 1))?;
            values.clear();
            let info = job.train_step(step, run.is_log_step(step + 1), &mut values)?;
            step += 1;
            if let Some(note) = job.take_note() {
                run.println(&note);
            }
            let evaluates = protocol.evaluates(step);
            if evaluates {
                let eval_seed = eval_seed_at(seed, step);
                let episodes = job.evaluate_in(Policy::Online, &env_config, eval_seed, protocol.eval_episodes)?;
                values.extend(log_evaluation(run, step, &episodes, eval_seed)?);
            }
            if step == protocol.total_steps {
                values.extend(final_evaluation(run, job, protocol, seed, step)?);
            }
            let episode_ends = info.terminated || info.truncated;
            if episode_ends {
                job.end_episode_values(&mut values)?;
            }
            end_env_step(run, step, &values, evaluates, job)?;
            if episode_ends {
                break true;
            }
            if step >= protocol.total_steps {
                break false;
            }
        };
        if !ended {
            break;
        }
        values.clear();
        job.store_episode(step, &mut values)?;
        if !values.is_empty() {
            run.log(step, &values)?;
        }
        run.end_step(step, job)?;
    }
    Ok(step)
}

/// An online method's job as `relce-gpu eval` uses it: the task, the device, and deterministic
/// episodes of either policy in environments of a given config (every method implements it).
pub trait Evaluable {
    fn task(&self) -> Task;
    fn device(&self) -> &Device;
    /// Whether the method starts from an offline policy (`Policy::Offline`); a method trained from
    /// scratch online has none.
    fn has_offline_policy(&self) -> bool {
        true
    }
    /// `episodes` deterministic episodes of `policy`, one per environment of `env_config` seeded with
    /// `seed`.
    fn evaluate_in(
        &mut self,
        policy: Policy,
        env_config: &EnvConfig,
        seed: u64,
        episodes: usize,
    ) -> Result<Vec<EpisodeSummary>>;
}

/// Which policy acts in an evaluation of an online method's run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Policy {
    /// The frozen offline policy alone (the method's starting point).
    Offline,
    /// The method's online policy, deterministic.
    Online,
}
