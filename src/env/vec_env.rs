//! Vectorised stepping: N environments of one task stepped in parallel, with automatic reset.
//!
//! Environment `i` always has its own seeded streams (`Env::new(.., seed, i)`) and its own MuJoCo model
//! and data, and the environments share nothing while stepping; the work split only decides which thread
//! runs which environments, so every result is identical whatever the thread count. When an episode ends,
//! its final observation is returned separately and the environment is reset in the same call, so `obs`
//! always holds the observation the next action is for.

use super::EnvConfig;
use super::environment::{Env, EnvRngState, EpisodeSummary, StepInfo, load_task_model};
use super::task::Task;
use super::threads::WorkerPool;
use crate::error::Result;

/// What [`VecEnv::step`] returns; slices are indexed by environment (observations: `env × obs_dim`).
#[derive(Debug)]
pub struct VecStep<'a> {
    /// Observations for the next action (after auto-reset where an episode ended).
    pub obs: &'a [f64],
    /// Rewards of this step.
    pub reward: &'a [f64],
    /// Episode ended by the task.
    pub terminated: &'a [bool],
    /// Episode cut by the time limit.
    pub truncated: &'a [bool],
    /// `(env, final observation)` for every episode that ended on this step, by env index.
    pub final_obs: &'a [(usize, Vec<f64>)],
    /// `(env, summary)` for every episode that ended on this step, by env index.
    pub episodes: &'a [(usize, EpisodeSummary)],
}

/// N environments stepped on a pool of threads.
#[derive(Debug)]
pub struct VecEnv {
    task: Task,
    envs: Vec<Env>,
    pool: WorkerPool<EnvJob>,
    obs: Vec<f64>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    final_obs: Vec<(usize, Vec<f64>)>,
    episodes: Vec<(usize, EpisodeSummary)>,
}

/// One environment's share of a step, moved to whichever thread runs it and back.
struct EnvJob {
    env: Env,
    action: Vec<f64>,
    obs: Vec<f64>,
    outcome: Option<Result<Outcome>>,
}

impl EnvJob {
    fn step(&mut self) {
        self.outcome = Some(step_one(&mut self.env, &self.action, &mut self.obs));
    }
}

/// The outcome of one environment's step and, if its episode ended, the final observation and summary.
struct Outcome {
    info: StepInfo,
    ended: Option<(Vec<f64>, EpisodeSummary)>,
}

impl VecEnv {
    /// `n_envs` environments of `task` for a run with `seed` (the MJCF is compiled once and copied), stepped
    /// on `threads` threads (1: on the caller's thread); environment `i` runs under
    /// [`EnvConfig::spec_of`] `i` (`config.per_env`, when set, has one perturbation per environment).
    /// Every environment is reset.
    pub fn new(task: Task, config: &EnvConfig, seed: u64, n_envs: usize, threads: usize) -> Result<VecEnv> {
        config.perturbation.validate(task)?;
        let bad = |detail: String| crate::Error::Env { task: task.name().into(), detail };
        if n_envs == 0 || threads == 0 {
            return Err(bad(format!("need at least one environment and one thread (got {n_envs} and {threads})")));
        }
        if !config.per_env.is_empty() && config.per_env.len() != n_envs {
            return Err(bad(format!(
                "{} fixed perturbations given for {n_envs} environments (one each, or none)",
                config.per_env.len()
            )));
        }
        if let Some(p) = config.per_env.iter().find(|p| p.foot != config.perturbation.foot) {
            return Err(bad(format!(
                "a fixed perturbation has foot ratio {} but the environments share the model of foot ratio {}",
                p.foot, config.perturbation.foot
            )));
        }
        let model = load_task_model(task, config, config.perturbation.foot)?;
        let mut envs = Vec::with_capacity(n_envs);
        for i in 0..n_envs {
            let index = u32::try_from(i).expect("should have fewer than 2^31 environments");
            envs.push(Env::from_model(task, model.try_clone()?, config.spec_of(i), seed, index)?);
        }
        let obs_dim = task.obs_dim();
        let mut obs = vec![0.0; n_envs * obs_dim];
        for (env, o) in envs.iter_mut().zip(obs.chunks_mut(obs_dim)) {
            o.copy_from_slice(env.reset());
        }
        Ok(VecEnv {
            task,
            envs,
            pool: WorkerPool::new(threads.min(n_envs)),
            obs,
            reward: vec![0.0; n_envs],
            terminated: vec![false; n_envs],
            truncated: vec![false; n_envs],
            final_obs: Vec::new(),
            episodes: Vec::new(),
        })
    }

    /// Steps every environment with its slice of `actions` (`env × act_dim`, agent scale [-1, 1]).
    /// A wrong length or a NaN action is an error naming the lowest-index environment concerned, and
    /// then no environment is stepped.
    pub fn step(&mut self, actions: &[f64]) -> Result<VecStep<'_>> {
        let (n, act_dim, obs_dim) = (self.envs.len(), self.task.act_dim(), self.task.obs_dim());
        if actions.len() != n * act_dim {
            return Err(crate::Error::Env {
                task: self.task.name().into(),
                detail: format!("got {} action values for {n} environments × {act_dim}", actions.len()),
            });
        }
        for (i, (env, action)) in self.envs.iter().zip(actions.chunks(act_dim)).enumerate() {
            env.check_action(action).map_err(|e| match e {
                crate::Error::Env { task, detail } => {
                    crate::Error::Env { task, detail: format!("environment {i}: {detail}") }
                }
                other => other,
            })?;
        }
        let jobs: Vec<EnvJob> = std::mem::take(&mut self.envs)
            .into_iter()
            .zip(actions.chunks(act_dim))
            .map(|(env, action)| EnvJob { env, action: action.to_vec(), obs: vec![0.0; obs_dim], outcome: None })
            .collect();
        let jobs = self.pool.run(jobs, EnvJob::step);
        let mut outcomes = Vec::with_capacity(n);
        for (i, job) in jobs.into_iter().enumerate() {
            self.obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(&job.obs);
            self.envs.push(job.env);
            outcomes.push(job.outcome);
        }
        self.final_obs.clear();
        self.episodes.clear();
        for (i, outcome) in outcomes.into_iter().enumerate() {
            let outcome = outcome.expect("should have stepped every environment")?;
            self.reward[i] = outcome.info.reward;
            self.terminated[i] = outcome.info.terminated;
            self.truncated[i] = outcome.info.truncated;
            if let Some((last, summary)) = outcome.ended {
                self.final_obs.push((i, last));
                self.episodes.push((i, summary));
            }
        }
        Ok(VecStep {
            obs: &self.obs,
            reward: &self.reward,
            terminated: &self.terminated,
            truncated: &self.truncated,
            final_obs: &self.final_obs,
            episodes: &self.episodes,
        })
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }
    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }
    /// Whether there are no environments (never: construction requires one).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    /// Threads stepping the environments.
    pub fn threads(&self) -> usize {
        self.pool.threads()
    }
    /// Current observations (`env × obs_dim`).
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }
    /// The environments (read-only: positions, perturbations, random-stream states).
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }
    /// Every environment's random-stream state, by index (for checkpoints).
    pub fn rng_states(&self) -> Vec<EnvRngState> {
        self.envs.iter().map(|e| e.rng_state().clone()).collect()
    }
    /// Restores the random streams saved by [`VecEnv::rng_states`]; the next resets continue those streams.
    pub fn set_rng_states(&mut self, states: Vec<EnvRngState>) -> Result<()> {
        if states.len() != self.envs.len() {
            return Err(crate::Error::Env {
                task: self.task.name().into(),
                detail: format!("{} random-stream states for {} environments", states.len(), self.envs.len()),
            });
        }
        for (env, state) in self.envs.iter_mut().zip(states) {
            env.set_rng_state(state);
        }
        Ok(())
    }
    /// Sets environment `env`'s positions and velocities (see [`Env::set_state`]) and its observation.
    pub fn set_state(&mut self, env: usize, qpos: &[f64], qvel: &[f64]) -> Result<()> {
        let obs_dim = self.task.obs_dim();
        let obs = self.envs[env].set_state(qpos, qvel)?;
        self.obs[env * obs_dim..(env + 1) * obs_dim].copy_from_slice(obs);
        Ok(())
    }
}

fn step_one(env: &mut Env, action: &[f64], obs: &mut [f64]) -> Result<Outcome> {
    let info = env.step_into(action, obs)?;
    let ended = if info.terminated || info.truncated {
        let summary = env.episode_summary();
        let last = obs.to_vec();
        obs.copy_from_slice(env.reset());
        Some((last, summary))
    } else {
        None
    };
    Ok(Outcome { info, ended })
}
