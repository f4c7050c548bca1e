//! Evaluation episodes shared by every algorithm: N environments (nominal or perturbed) run one
//! episode each under a policy given as a closure, and the episodes become `eval.csv` rows. An
//! evaluation cannot checkpoint mid-way: a stop signal ends it at the next environment step with
//! [`crate::Error::Stopped`], and a resume redoes it from the last checkpoint.

use crate::Result;
use crate::compute::Device;
use crate::env::{EnvConfig, EpisodeSummary, Task, VecEnv};
use crate::run::EvalEpisode;
use crate::run::signal;

/// Runs one episode in each of `episodes` environments of `task` (seeded with `seed`, dynamics as
/// `env_config` draws them), acting with `act(device, observations, episode steps, rewards) → actions`
/// on all unfinished and finished environments at once (a finished one starts a new episode that is
/// not counted). Episode steps are each environment's steps taken in its current episode (0 after a
/// reset) and rewards the reward of its last step (0 after a reset), for policies that keep a
/// per-episode context. Fails with [`crate::Error::Stopped`] at the step after
/// a stop signal.
pub fn run_episodes(
    device: &mut Device,
    task: Task,
    env_config: &EnvConfig,
    seed: u64,
    episodes: usize,
    mut act: impl FnMut(&mut Device, &[f32], &[u32], &[f32]) -> Result<Vec<f32>>,
) -> Result<Vec<EpisodeSummary>> {
    let mut envs = VecEnv::new(task, env_config, seed, episodes, episodes.min(2))?;
    let mut summaries: Vec<Option<EpisodeSummary>> = vec![None; episodes];
    let mut obs: Vec<f32> = envs.obs().iter().map(|&v| v as f32).collect();
    let mut rewards = vec![0.0_f32; episodes];
    while summaries.iter().any(Option::is_none) {
        signal::check(|| format!("an evaluation ({episodes} episodes of {})", task.name()))?;
        let steps: Vec<u32> = envs.envs().iter().map(|e| e.episode_step()).collect();
        let actions: Vec<f64> = act(device, &obs, &steps, &rewards)?.iter().map(|&a| f64::from(a)).collect();
        let result = envs.step(&actions)?;
        for (env, summary) in result.episodes {
            summaries[*env].get_or_insert_with(|| summary.clone());
        }
        obs.clear();
        obs.extend(result.obs.iter().map(|&v| v as f32));
        for (reward, &r) in rewards.iter_mut().zip(result.reward) {
            *reward = r as f32;
        }
        for (env, _) in result.episodes {
            rewards[*env] = 0.0;
        }
    }
    Ok(summaries.into_iter().map(|s| s.expect("every episode ended")).collect())
}

/// The `eval.csv` rows of `episodes`, run by `run_episodes` with `seed` (the perturbation each ran
/// under included).
pub fn eval_rows(episodes: &[EpisodeSummary], seed: u64) -> Vec<EvalEpisode> {
    episodes
        .iter()
        .enumerate()
        .map(|(i, e)| EvalEpisode {
            episode: i as u64,
            ret: e.episode_return,
            length: u64::from(e.length),
            normalized: Some(e.normalized_score),
            mass_ratio: Some(e.perturbation.mass),
            damping_ratio: Some(e.perturbation.damping),
            seed: Some(seed),
        })
        .collect()
}

/// Loads the MuJoCo model the evaluations of `task` under `env_config` will use, so that a missing or
/// broken model fails a job before it trains rather than at its first evaluation.
pub fn check_env(task: Task, env_config: &EnvConfig) -> Result<()> {
    VecEnv::new(task, env_config, 0, 1, 1).map(drop)
}
