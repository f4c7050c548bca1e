//! Online SAC in a MuJoCo task: N vectorised environments, uniform random actions for the warm-up,
//! then one stochastic action per environment step and `updates_per_step` updates per step
//! (CleanRL's `learning_starts`/`policy_frequency` loop, with SAC's usual update-to-data ratio 1).
//! Truncated transitions bootstrap (their `terminated` is 0); terminated ones do not.
//! Evaluation: deterministic episodes (tanh of the mean) in a separate environment set.

use crate::Result;
use crate::algo::sac::{Sac, SacConfig, Transitions, UpdateMetrics};
use crate::compute::Device;
use crate::compute::rng::HostStream;
use crate::env::{EnvConfig, Task, VecEnv};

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
    /// Gradient updates per vectorised step.
    pub updates_per_step: usize,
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
            updates_per_step: 1,
            eval_every: 10_000,
            eval_episodes: 10,
            sac: SacConfig::new(task.obs_dim(), task.act_dim()),
        }
    }
}

/// One evaluation: the mean return of deterministic episodes at an environment step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Evaluation {
    pub step: usize,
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

/// Runs online SAC; `on_eval` sees each evaluation as it happens (for progress lines).
pub fn train(device: &mut Device, config: &OnlineConfig, mut on_eval: impl FnMut(&Evaluation)) -> Result<OnlineResult> {
    let (task, n) = (config.task, config.n_envs);
    let (obs_dim, act_dim) = (task.obs_dim(), task.act_dim());
    let env_config = EnvConfig::default();
    let mut envs = VecEnv::new(task, &env_config, config.seed, n, n.min(2))?;
    let mut sac = Sac::new(device, "sac", config.sac.clone(), config.seed)?;
    let mut warmup = HostStream::new(config.seed, "sac.warmup_actions");
    let mut chunk = Transitions::default();
    let mut obs: Vec<f32> = envs.obs().iter().map(|&v| v as f32).collect();
    let (mut train_returns, mut evaluations) = (Vec::new(), Vec::new());
    let (mut step, mut reported) = (0, 0);
    // Host buffers reused every step: the chunk of new transitions and the f64 actions the envs take.
    let mut actions64 = Vec::with_capacity(n * act_dim);
    while step < config.total_steps {
        // ---- act: uniform during warm-up, then the stochastic policy
        chunk.clear();
        chunk.obs.extend_from_slice(&obs);
        if step < config.warmup_steps {
            chunk.action.extend((0..n * act_dim).map(|_| warmup.uniform(-1.0, 1.0)));
        } else {
            chunk.action.extend(sac.act(device, &obs, false)?);
        }
        actions64.clear();
        actions64.extend(chunk.action.iter().map(|&a| f64::from(a)));
        let result = envs.step(&actions64)?;

        // ---- store (s, a, r, s', terminated); s' of an ended episode is its final observation
        chunk.next_obs.extend(result.obs.iter().map(|&v| v as f32));
        for (env, final_obs) in result.final_obs {
            for (slot, &v) in chunk.next_obs[env * obs_dim..(env + 1) * obs_dim].iter_mut().zip(final_obs) {
                *slot = v as f32;
            }
        }
        chunk.reward.extend(result.reward.iter().map(|&r| r as f32));
        chunk.terminated.extend(result.terminated.iter().map(|&t| if t { 1.0 } else { 0.0 }));
        train_returns.extend(result.episodes.iter().map(|(_, e)| e.episode_return));
        obs.clear();
        obs.extend(result.obs.iter().map(|&v| v as f32));
        sac.buffer.push(device, &chunk)?;
        step += n;

        // ---- learn
        if step >= config.warmup_steps {
            for _ in 0..config.updates_per_step {
                sac.update(device)?;
            }
        }

        // ---- evaluate
        if config.eval_every > 0 && step % config.eval_every < n {
            let mut evaluation = evaluate(device, &mut sac, config, step)?;
            let recent = &train_returns[reported..];
            evaluation.train_return = (!recent.is_empty()).then(|| recent.iter().sum::<f64>() / recent.len() as f64);
            reported = train_returns.len();
            evaluation.metrics = if step >= config.warmup_steps { Some(sac.metrics(device)?) } else { None };
            on_eval(&evaluation);
            evaluations.push(evaluation);
        }
    }
    Ok(OnlineResult { sac, train_returns, evaluations })
}

/// Mean return of `config.eval_episodes` deterministic episodes in fresh environments seeded apart
/// from training (the evaluation stream is `seed + 1_000_003`).
pub fn evaluate(device: &mut Device, sac: &mut Sac, config: &OnlineConfig, step: usize) -> Result<Evaluation> {
    let task = config.task;
    let episodes = config.eval_episodes.max(1);
    let mut envs = VecEnv::new(task, &EnvConfig::default(), config.seed.wrapping_add(1_000_003), episodes, 2)?;
    let mut returns: Vec<Option<f64>> = vec![None; episodes];
    let mut obs: Vec<f32> = envs.obs().iter().map(|&v| v as f32).collect();
    while returns.iter().any(Option::is_none) {
        let actions: Vec<f64> = sac.act(device, &obs, true)?.iter().map(|&a| f64::from(a)).collect();
        let result = envs.step(&actions)?;
        for (env, summary) in result.episodes {
            returns[*env].get_or_insert(summary.episode_return);
        }
        obs = result.obs.iter().map(|&v| v as f32).collect();
    }
    let mean_return = returns.iter().map(|r| r.expect("every episode ended")).sum::<f64>() / episodes as f64;
    Ok(Evaluation {
        step,
        mean_return,
        mean_normalized: task.normalized_score(mean_return),
        train_return: None,
        metrics: None,
    })
}
