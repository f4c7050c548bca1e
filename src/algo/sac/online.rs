//! Online SAC in a MuJoCo task: N vectorised environments, uniform random actions for the warm-up,
//! then one stochastic action per environment step and `sac.updates_per_step` updates per step
//! (CleanRL's `learning_starts`/`policy_frequency` loop, with SAC's usual update-to-data ratio 1).
//! Truncated transitions bootstrap (their `terminated` is 0); terminated ones do not.
//! Evaluation: deterministic episodes (tanh of the mean) in a separate environment set. Nothing here
//! checkpoints: a stop signal ends training or an evaluation at its next step with `Error::Stopped`.

use crate::Result;
use crate::algo::evaluation::run_episodes;
use crate::algo::replay::Transitions;
use crate::algo::sac::{Sac, SacConfig, UpdateMetrics};
use crate::compute::Device;
use crate::compute::rng::HostStream;
use crate::env::{EnvConfig, EpisodeSummary, Task, VecEnv};
use crate::run::signal;

/// The schedule of one online SAC run.
#[derive(Clone, Debug)]
pub struct OnlineConfig {
    pub task: Task,
    pub seed: u64,
    /// Environment steps in all (summed over environments).
    pub total_steps: usize,
    /// Steps of uniform random actions before the policy acts and updates start.
    pub warmup_steps: usize,
    pub n_envs: usize,
    /// Evaluate every this many environment steps (0: never).
    pub eval_every: usize,
    pub eval_episodes: usize,
    pub sac: SacConfig,
}

impl OnlineConfig {
    /// SPEC defaults for `task`: one environment, 5k warm-up steps, UTD 1, 10 evaluation episodes.
    pub fn new(task: Task, seed: u64, total_steps: usize) -> Self {
        OnlineConfig {
            task,
            seed,
            total_steps,
            warmup_steps: 5_000,
            n_envs: 1,
            eval_every: 10_000,
            eval_episodes: 10,
            sac: SacConfig::new(task.obs_dim(), task.act_dim()),
        }
    }
}

/// One evaluation: the mean return of deterministic episodes at an environment step.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    pub step: usize,
    /// The seed of the evaluation's environments (`run_episodes`).
    pub seed: u64,
    /// Each episode, in environment order.
    pub episodes: Vec<EpisodeSummary>,
    pub mean_return: f64,
    pub mean_normalized: f64,
    /// Mean return of the training episodes finished since the previous evaluation.
    pub train_return: Option<f64>,
    /// The last update's losses and values (none before learning starts).
    pub metrics: Option<UpdateMetrics>,
}

/// What a run produced: its agent (with its replay buffer) and the learning curve.
pub struct OnlineResult {
    pub sac: Sac,
    /// Returns of every finished training episode, in order.
    pub train_returns: Vec<f64>,
    pub evaluations: Vec<Evaluation>,
}

/// The online loop's state: the agent, its environments and the host buffers reused every step.
/// [`OnlineSac::step`] is one vectorised step; [`train`] loops it, and dataset collection drives it
/// itself to record every transition.
pub struct OnlineSac {
    pub sac: Sac,
    pub envs: VecEnv,
    /// Uniform actions of the warm-up.
    pub warmup: HostStream,
    /// Environment steps taken (summed over environments).
    pub step: usize,
    warmup_steps: usize,
    obs: Vec<f32>,
    chunk: Transitions,
    actions64: Vec<f64>,
}

impl OnlineSac {
    /// The agent (initialised from `config.seed`) and `config.n_envs` freshly reset environments.
    pub fn new(device: &mut Device, config: &OnlineConfig) -> Result<OnlineSac> {
        let n = config.n_envs;
        let envs = VecEnv::new(config.task, &EnvConfig::default(), config.seed, n, n.min(2))?;
        let obs = envs.obs().iter().map(|&v| v as f32).collect();
        Ok(OnlineSac {
            sac: Sac::new(device, "sac", config.sac.clone(), config.seed)?,
            envs,
            warmup: HostStream::new(config.seed, "sac.warmup_actions"),
            step: 0,
            warmup_steps: config.warmup_steps,
            obs,
            chunk: Transitions::default(),
            actions64: Vec::with_capacity(n * config.task.act_dim()),
        })
    }

    /// One step of every environment: act (uniform during warm-up, then the stochastic policy), store
    /// (s, a, r, s', terminated) in the replay buffer (s' of an ended episode is its final
    /// observation), then update. Returns the stored transitions, the truncation flags and the
    /// episodes that ended.
    pub fn step(&mut self, device: &mut Device) -> Result<StepRecord<'_>> {
        let (n, act_dim, obs_dim) = (self.envs.len(), self.envs.task().act_dim(), self.envs.task().obs_dim());
        let chunk = &mut self.chunk;
        chunk.clear();
        chunk.obs.extend_from_slice(&self.obs);
        if self.step < self.warmup_steps {
            chunk.action.extend((0..n * act_dim).map(|_| self.warmup.uniform(-1.0, 1.0)));
        } else {
            chunk.action.extend(self.sac.act(device, &self.obs, false)?);
        }
        self.actions64.clear();
        self.actions64.extend(chunk.action.iter().map(|&a| f64::from(a)));
        let result = self.envs.step(&self.actions64)?;
        chunk.next_obs.extend(result.obs.iter().map(|&v| v as f32));
        for (env, final_obs) in result.final_obs {
            for (slot, &v) in chunk.next_obs[env * obs_dim..(env + 1) * obs_dim].iter_mut().zip(final_obs) {
                *slot = v as f32;
            }
        }
        chunk.reward.extend(result.reward.iter().map(|&r| r as f32));
        chunk.terminated.extend(result.terminated.iter().map(|&t| if t { 1.0 } else { 0.0 }));
        self.obs.clear();
        self.obs.extend(result.obs.iter().map(|&v| v as f32));
        self.sac.buffer.push(device, chunk)?;
        self.step += n;
        if self.step >= self.warmup_steps {
            for _ in 0..self.sac.config.updates_per_step {
                self.sac.update(device)?;
            }
        }
        Ok(StepRecord { transitions: &self.chunk, truncated: result.truncated, episodes: result.episodes })
    }

    /// Re-reads the environments' observations (after their state was set from a checkpoint).
    pub fn sync_obs(&mut self) {
        self.obs.clear();
        self.obs.extend(self.envs.obs().iter().map(|&v| v as f32));
    }
}

/// What one [`OnlineSac::step`] stored.
pub struct StepRecord<'a> {
    pub transitions: &'a Transitions,
    /// Per environment: the time limit cut its episode at this step.
    pub truncated: &'a [bool],
    /// (environment, summary) of each episode that ended at this step.
    pub episodes: &'a [(usize, EpisodeSummary)],
}

/// Runs online SAC; `on_eval` sees each evaluation as it happens (for progress lines). A stop signal
/// ends it at the next step (or evaluation step) with [`crate::Error::Stopped`].
pub fn train(device: &mut Device, config: &OnlineConfig, mut on_eval: impl FnMut(&Evaluation)) -> Result<OnlineResult> {
    let mut online = OnlineSac::new(device, config)?;
    let (mut train_returns, mut evaluations) = (Vec::new(), Vec::new());
    let mut reported = 0;
    while online.step < config.total_steps {
        // No checkpoints: a signal ends the run at the next step.
        signal::check(|| format!("online SAC training (step {})", online.step))?;
        let record = online.step(device)?;
        train_returns.extend(record.episodes.iter().map(|(_, e)| e.episode_return));
        let step = online.step;
        if config.eval_every > 0 && step % config.eval_every < config.n_envs {
            let mut evaluation = evaluate(device, &mut online.sac, config, step)?;
            let recent = &train_returns[reported..];
            evaluation.train_return = (!recent.is_empty()).then(|| recent.iter().sum::<f64>() / recent.len() as f64);
            reported = train_returns.len();
            evaluation.metrics = if step >= config.warmup_steps { Some(online.sac.metrics(device)?) } else { None };
            on_eval(&evaluation);
            evaluations.push(evaluation);
        }
    }
    Ok(OnlineResult { sac: online.sac, train_returns, evaluations })
}

/// Mean return of `config.eval_episodes` deterministic episodes in fresh environments seeded apart
/// from training (the evaluation stream is `seed + 1_000_003`). A stop signal ends it with
/// [`crate::Error::Stopped`] (see `run_episodes`).
pub fn evaluate(device: &mut Device, sac: &mut Sac, config: &OnlineConfig, step: usize) -> Result<Evaluation> {
    let task = config.task;
    let episodes = config.eval_episodes.max(1);
    let seed = config.seed.wrapping_add(1_000_003);
    let summaries = run_episodes(device, task, &EnvConfig::default(), seed, episodes, |device, obs, _, _| {
        sac.act(device, obs, true)
    })?;
    let mean_return = summaries.iter().map(|s| s.episode_return).sum::<f64>() / episodes as f64;
    Ok(Evaluation {
        step,
        seed,
        episodes: summaries,
        mean_return,
        mean_normalized: task.normalized_score(mean_return),
        train_return: None,
        metrics: None,
    })
}
