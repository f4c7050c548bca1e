//! Termination functions for model rollouts (SPEC §6): whether an imagined next observation ends
//! the episode. They see only observations (the model has no qpos/qvel), so they mirror the real
//! environments' rules (`Task::is_terminated`) on the observation layout. Host-side and per row:
//! a rollout reads each step's next observations back anyway to drop terminated rows.

use crate::env::Task;

/// Whether `next_obs` (one row of `task.obs_dim()` values) ends the episode.
///
/// - hopper: not (all finite, |x| < 100 for every x of s'[1..], height s'[0] > 0.7, |angle s'[1]| < 0.2).
///   The released code takes the absolute value of the comparison, so its bound is one-sided; SPEC
///   decision 1 fixes it to |x| < 100.
/// - walker2d: not (all −100 < x < 100, 0.8 < s'[0] < 2.0, −1 < s'[1] < 1).
/// - halfcheetah: not all −100 < x < 100.
/// - invertedpendulum: not (all finite, |s'[1]| ≤ 0.2). The released code matches "pendulum" to a
///   never-terminating rule, but the real environment ends at |angle| > 0.2; a model that never
///   terminates would imagine recoveries the real pendulum cannot make, so SPEC decision 1 (fix bugs)
///   applies and the real rule is used.
///
/// NaN fails every comparison, so a non-finite row always terminates.
pub fn is_terminal(task: Task, next_obs: &[f32]) -> bool {
    debug_assert_eq!(next_obs.len(), task.obs_dim(), "one {task:?} observation per call");
    let within = |x: &f32| *x > -100.0 && *x < 100.0;
    match task {
        Task::Hopper => {
            let finite = next_obs.iter().all(|x| x.is_finite());
            let bounded = next_obs[1..].iter().all(|x| x.abs() < 100.0);
            let (height, angle) = (next_obs[0], next_obs[1]);
            !(finite && bounded && height > 0.7 && angle.abs() < 0.2)
        }
        Task::Walker2d => {
            let (height, angle) = (next_obs[0], next_obs[1]);
            !(next_obs.iter().all(within) && height > 0.8 && height < 2.0 && angle > -1.0 && angle < 1.0)
        }
        Task::HalfCheetah => !next_obs.iter().all(within),
        Task::InvertedPendulum => {
            let finite = next_obs.iter().all(|x| x.is_finite());
            !(finite && next_obs[1].abs() <= 0.2)
        }
    }
}
