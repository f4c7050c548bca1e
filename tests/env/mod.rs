//! Tests of `relce_gpu::env` (issue 3): the MuJoCo binding, the models against SPEC.md §2, the task
//! semantics, perturbations, vectorised stepping and the `env`/`rollout`/`bench env` commands.

mod cli;
mod errors;
mod ffi_layout;
mod models;
mod perturb;
mod rng;
mod tasks;
mod vec_env;

use relce_gpu::env::{Env, EnvConfig, PerturbationSpec, Task};

/// A nominal environment of `task`, reset, with env index 0.
pub fn env(task: Task, seed: u64) -> Env {
    env_with(task, PerturbationSpec::nominal(), seed)
}

/// An environment of `task` under `spec`, reset.
pub fn env_with(task: Task, spec: PerturbationSpec, seed: u64) -> Env {
    let config = EnvConfig { models_dir: None, perturbation: spec, per_env: Vec::new() };
    let mut env = Env::new(task, &config, seed, 0).expect("should build the environment");
    env.reset();
    env
}

/// Asserts `|a - b| <= tol` elementwise, printing the first mismatch.
pub fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    if let Some((i, (g, w))) =
        got.iter().zip(want).enumerate().find(|(_, (g, w))| (*g - *w).abs().is_nan() || (*g - *w).abs() > tol)
    {
        panic!("{what}[{i}]: got {g}, want {w} (tol {tol}); got {got:?}, want {want:?}");
    }
}
