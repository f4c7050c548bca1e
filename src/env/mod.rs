//! MuJoCo environments: Hopper, Walker2d, HalfCheetah and InvertedPendulum with the semantics of the Gym
//! "v2" classes D4RL uses (SPEC.md §2), per-episode dynamics perturbation (SPEC decisions 3-5), and
//! vectorised stepping with automatic reset.
//!
//! - `ffi`: the MuJoCo 2.2.2 C binding and its safe [`Model`] / [`Simulation`] owners (the crate's only
//!   `unsafe`);
//! - [`task`]: observation, reward, termination, reset noise, frame skip, D4RL reference scores;
//! - [`perturb`]: mass/damping/friction ratios and foot length, drawn per episode or fixed;
//! - [`environment`]: one environment's episode protocol; [`vec_env`]: N of them on a thread pool;
//! - Random streams (reset noise, perturbation draws) are `compute::rng::HostStream`s with ids
//!   `ENV_STREAM_BASE + 2i` and `+ 2i + 1` for environment i.
//!
//! Models are MJCF files found in the models directory: the `--models-dir` argument where a command
//! takes one, else `$RELCE_MODELS_DIR`, else this crate's `models/`.

pub mod environment;
#[allow(unsafe_code)]
mod ffi;
pub mod perturb;
pub mod task;
mod threads;
pub mod vec_env;

use std::path::{Path, PathBuf};

pub use crate::compute::rng::HostStream;
pub use environment::{
    ENV_STREAM_BASE, Env, EnvRngState, EpisodeSummary, POLICY_STREAM, Step, StepInfo, load_task_model,
};
pub use ffi::{
    Integrator, MUJOCO_INCLUDE_DIR, MUJOCO_VERSION, Model, Simulation, StructLayout, c_layout, mujoco_version,
};
pub use perturb::{Nominal, Perturbation, PerturbationSpec, Ratio};
pub use task::{MAX_EPISODE_STEPS, Task};
pub use vec_env::{VecEnv, VecStep};

/// Environment variable that overrides the default models directory.
pub const MODELS_DIR_VAR: &str = "RELCE_MODELS_DIR";

/// Where models are read from and how episodes are perturbed.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvConfig {
    /// Models directory; `None`: `$RELCE_MODELS_DIR`, else the crate's `models/`.
    pub models_dir: Option<PathBuf>,
    /// Perturbation of each episode.
    pub perturbation: PerturbationSpec,
    /// Fixed perturbations of environments 0, 1, … of a vectorised environment, one each (empty:
    /// every environment draws from `perturbation`); their foot ratio is `perturbation`'s, since the
    /// environments share one model. Evaluations over a fixed grid of dynamics use it.
    pub per_env: Vec<Perturbation>,
}

impl EnvConfig {
    /// The perturbation spec of environment `index`: fixed at `per_env[index]` when `per_env` is set.
    pub fn spec_of(&self, index: usize) -> PerturbationSpec {
        match self.per_env.get(index) {
            Some(&p) => PerturbationSpec::fixed(p),
            None => self.perturbation.clone(),
        }
    }
}

impl Default for EnvConfig {
    /// Crate models, nominal dynamics.
    fn default() -> EnvConfig {
        EnvConfig { models_dir: None, perturbation: PerturbationSpec::nominal(), per_env: Vec::new() }
    }
}

/// The models directory: `explicit` if given, else `$RELCE_MODELS_DIR` if set, else this crate's `models/`.
pub fn models_dir(explicit: Option<&Path>) -> PathBuf {
    if let Some(dir) = explicit {
        return dir.to_path_buf();
    }
    match std::env::var_os(MODELS_DIR_VAR) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => Path::new(env!("CARGO_MANIFEST_DIR")).join("models"),
    }
}

/// The MJCF file of `task` in the models directory (see [`models_dir`]).
pub fn model_path(task: Task, explicit_dir: Option<&Path>) -> PathBuf {
    models_dir(explicit_dir).join(task.model_file())
}
