//! Task definitions: what each of the four Gym "v2" MuJoCo tasks observes, rewards and terminates on,
//! its reset noise, frame skip, model file and D4RL reference returns (SPEC.md §2 and §3). Pure functions
//! of states and actions, so tests can check them at exact thresholds; stepping the simulator, action
//! scaling and perturbations live in `environment.rs` and `perturb.rs`.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Episode length limit of every task (gym `TimeLimit`, `max_episode_steps = 1000`).
pub const MAX_EPISODE_STEPS: u32 = 1000;

/// One of the environments relce-gpu runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    /// Hopper-v2: 11-d observation, 3 actuators.
    Hopper,
    /// Walker2d-v2: 17-d observation, 6 actuators.
    Walker2d,
    /// HalfCheetah-v2: 17-d observation, 6 actuators, never terminates.
    HalfCheetah,
    /// InvertedPendulum-v2: 4-d observation, 1 actuator (ctrlrange [-3, 3]).
    InvertedPendulum,
}

/// How a task perturbs the initial state at reset (added to `qpos0` and zero velocity).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ResetNoise {
    /// `qpos += U(-a, a)`, then `qvel += U(-b, b)` (numpy draw order: all of qpos, then all of qvel).
    Uniform {
        /// Half-width for positions.
        qpos: f64,
        /// Half-width for velocities.
        qvel: f64,
    },
    /// `qpos += U(-a, a)`, then `qvel += s·N(0, 1)` (HalfCheetah).
    UniformNormal {
        /// Half-width for positions.
        qpos: f64,
        /// Standard deviation for velocities.
        qvel_std: f64,
    },
}

/// Mass/damping ratios of ReLCE's online phase (SPEC decision 3).
pub const RELCE_RATIOS: [f64; 5] = [0.75, 0.85, 1.0, 1.15, 1.25];
/// InvertedPendulum's mass ratios (SPEC decision 4).
pub const PENDULUM_MASS_RATIOS: [f64; 8] = [0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0];

impl Task {
    /// All tasks, in a fixed order.
    pub const ALL: [Task; 4] = [Task::Hopper, Task::Walker2d, Task::HalfCheetah, Task::InvertedPendulum];

    /// The task's name on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            Task::Hopper => "hopper",
            Task::Walker2d => "walker2d",
            Task::HalfCheetah => "halfcheetah",
            Task::InvertedPendulum => "invertedpendulum",
        }
    }

    /// The MJCF file in the models directory.
    pub fn model_file(self) -> &'static str {
        match self {
            Task::Hopper => "hopper.xml",
            Task::Walker2d => "walker2d.xml",
            Task::HalfCheetah => "half_cheetah.xml",
            Task::InvertedPendulum => "inverted_pendulum.xml",
        }
    }

    /// MuJoCo steps per environment step.
    pub fn frame_skip(self) -> usize {
        match self {
            Task::Hopper | Task::Walker2d => 4,
            Task::HalfCheetah => 5,
            Task::InvertedPendulum => 2,
        }
    }

    /// Observation size.
    pub fn obs_dim(self) -> usize {
        match self {
            Task::Hopper => 11,
            Task::Walker2d | Task::HalfCheetah => 17,
            Task::InvertedPendulum => 4,
        }
    }

    /// Action size (= number of actuators).
    pub fn act_dim(self) -> usize {
        match self {
            Task::Hopper => 3,
            Task::Walker2d | Task::HalfCheetah => 6,
            Task::InvertedPendulum => 1,
        }
    }

    /// Reset noise (SPEC §2: 5e-3 uniform for hopper/walker2d, 0.1 uniform/normal for halfcheetah,
    /// 0.01 uniform for the pendulum).
    pub fn reset_noise(self) -> ResetNoise {
        match self {
            Task::Hopper | Task::Walker2d => ResetNoise::Uniform { qpos: 5e-3, qvel: 5e-3 },
            Task::HalfCheetah => ResetNoise::UniformNormal { qpos: 0.1, qvel_std: 0.1 },
            Task::InvertedPendulum => ResetNoise::Uniform { qpos: 0.01, qvel: 0.01 },
        }
    }

    /// The observation for a state: hopper/walker2d `qpos[1..] ++ clip(qvel, -10, 10)`, halfcheetah
    /// `qpos[1..] ++ qvel`, pendulum `qpos ++ qvel`. `out` must have `obs_dim()` elements.
    pub fn observe(self, qpos: &[f64], qvel: &[f64], out: &mut [f64]) {
        let (pos, clip) = match self {
            Task::Hopper | Task::Walker2d => (&qpos[1..], true),
            Task::HalfCheetah => (&qpos[1..], false),
            Task::InvertedPendulum => (qpos, false),
        };
        let (head, tail) = out.split_at_mut(pos.len());
        head.copy_from_slice(pos);
        for (o, &v) in tail.iter_mut().zip(qvel) {
            *o = if clip { v.clamp(-10.0, 10.0) } else { v };
        }
    }

    /// The step reward from the root x before and after the step, the step duration `dt` and the control
    /// actually applied (`ctrl`, after scaling and clipping: what gym's raw env receives).
    pub fn reward(self, x_before: f64, x_after: f64, dt: f64, ctrl: &[f64]) -> f64 {
        let ctrl_sq: f64 = ctrl.iter().map(|a| a * a).sum();
        match self {
            Task::Hopper | Task::Walker2d => (x_after - x_before) / dt + 1.0 - 1e-3 * ctrl_sq,
            Task::HalfCheetah => -0.1 * ctrl_sq + (x_after - x_before) / dt,
            Task::InvertedPendulum => 1.0,
        }
    }

    /// Whether the state ends the episode (strict inequalities, as gym's v2 classes):
    /// - hopper: not (all of qpos, qvel finite, |qpos[2..]| and |qvel| < 100, height qpos[1] > 0.7,
    ///   |angle qpos[2]| < 0.2);
    /// - walker2d: not (0.8 < height < 2.0 and -1 < angle < 1);
    /// - halfcheetah: never;
    /// - pendulum: the observation is not finite or |qpos[1]| > 0.2.
    pub fn is_terminated(self, qpos: &[f64], qvel: &[f64]) -> bool {
        match self {
            Task::Hopper => {
                let finite = qpos.iter().chain(qvel).all(|v| v.is_finite());
                let bounded = qpos[2..].iter().chain(qvel).all(|v| v.abs() < 100.0);
                let (height, angle) = (qpos[1], qpos[2]);
                !(finite && bounded && height > 0.7 && angle.abs() < 0.2)
            }
            Task::Walker2d => {
                let (height, angle) = (qpos[1], qpos[2]);
                !(height > 0.8 && height < 2.0 && angle > -1.0 && angle < 1.0)
            }
            Task::HalfCheetah => false,
            Task::InvertedPendulum => {
                let finite = qpos.iter().chain(qvel).all(|v| v.is_finite());
                !(finite && qpos[1].abs() <= 0.2)
            }
        }
    }

    /// D4RL reference returns `(min, max)` (SPEC §3; pendulum: 0 and 1000, SPEC decision 4).
    pub fn score_reference(self) -> (f64, f64) {
        match self {
            Task::Hopper => (-20.272305, 3234.3),
            Task::Walker2d => (1.629008, 4592.3),
            Task::HalfCheetah => (-280.178953, 12135.0),
            Task::InvertedPendulum => (0.0, 1000.0),
        }
    }

    /// D4RL-normalised score: `100 · (return − min) / (max − min)`.
    pub fn normalized_score(self, episode_return: f64) -> f64 {
        let (min, max) = self.score_reference();
        100.0 * (episode_return - min) / (max - min)
    }

    /// Geoms whose capsule length the `foot` perturbation scales (empty: not defined for the task).
    pub fn foot_geoms(self) -> &'static [&'static str] {
        match self {
            Task::Hopper => &["foot_geom"],
            Task::Walker2d => &["foot_geom", "foot_left_geom"],
            Task::HalfCheetah | Task::InvertedPendulum => &[],
        }
    }

    /// Per-episode mass ratios of the online phase.
    pub fn training_mass_ratios(self) -> &'static [f64] {
        match self {
            Task::InvertedPendulum => &PENDULUM_MASS_RATIOS,
            _ => &RELCE_RATIOS,
        }
    }

    /// Per-episode damping ratios of the online phase (pendulum: damping not perturbed).
    pub fn training_damping_ratios(self) -> &'static [f64] {
        match self {
            Task::InvertedPendulum => &[1.0],
            _ => &RELCE_RATIOS,
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = Error;

    /// Parses a task name (`hopper`, `walker2d`, `halfcheetah`, `invertedpendulum`; `half_cheetah`,
    /// `inverted_pendulum` and any letter case are accepted too).
    fn from_str(s: &str) -> Result<Task> {
        let key: String = s.chars().filter(|c| *c != '_' && *c != '-').collect::<String>().to_ascii_lowercase();
        Task::ALL.into_iter().find(|t| t.name() == key).ok_or_else(|| Error::Env {
            task: s.to_string(),
            detail: format!("unknown task; expected one of {}", Task::ALL.map(Task::name).join(", ")),
        })
    }
}
