//! One environment: a task, its own MuJoCo simulation, its perturbation spec and its two random streams
//! (reset noise, perturbation draws). It owns the Gym-v2 episode protocol: reset (perturb, `mj_resetData`,
//! noise, `mj_forward`), action handling (clip to [-1, 1], map to ctrlrange, NaN is an error), `frame_skip`
//! MuJoCo steps per env step, reward, termination, and the 1000-step truncation. Batching over many
//! environments is `vec_env.rs`'s job.

use serde::{Deserialize, Serialize};

use super::ffi::{Model, Simulation};
use super::perturb::{Nominal, Perturbation, PerturbationSpec, scale_foot_mjcf};
use super::task::{MAX_EPISODE_STEPS, ResetNoise, Task};
use super::{EnvConfig, model_path};
use crate::compute::rng::HostStream;
use crate::error::{Error, Result};

/// Random stream ids used by environments: env `i` uses `ENV_STREAM_BASE + 2i` for reset noise and
/// `ENV_STREAM_BASE + 2i + 1` for perturbation draws, so they never meet streams of other subsystems
/// (which use ids below the base) that share the run's seed.
pub const ENV_STREAM_BASE: u32 = 0x4000_0000;

/// Random stream of the command line's random policies (`rollout --policy random`, `bench env`'s
/// actions): below [`ENV_STREAM_BASE`], so it never meets env streams.
pub const POLICY_STREAM: u32 = 0x3000_0000;

/// Loads the task's model from the models directory, with the foot length of `foot` (1: the file as is).
pub fn load_task_model(task: Task, config: &EnvConfig, foot: f64) -> Result<Model> {
    let path = model_path(task, config.models_dir.as_deref());
    if foot == 1.0 {
        return Model::from_xml_file(&path);
    }
    let xml = std::fs::read_to_string(&path).map_err(|e| Error::Model {
        path: path.clone(),
        detail: if e.kind() == std::io::ErrorKind::NotFound { "model file not found".into() } else { e.to_string() },
    })?;
    let edited = scale_foot_mjcf(&xml, task.foot_geoms(), foot)
        .map_err(|detail| Error::Model { path: path.clone(), detail: format!("cannot scale the foot: {detail}") })?;
    Model::from_xml_str(&edited, &path)
}

/// What one environment step returned.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Step {
    /// Observation after the step.
    pub obs: Vec<f64>,
    /// Reward of the step.
    pub reward: f64,
    /// The task ended (fall, pole down): do not bootstrap.
    pub terminated: bool,
    /// The 1000-step limit cut the episode (and it did not terminate on that step): bootstrap.
    pub truncated: bool,
    /// Action components that were outside [-1, 1] (or infinite) and were clipped.
    pub clipped: u32,
}

/// Step outcome without the observation (written into a caller's buffer).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Reward of the step.
    pub reward: f64,
    /// The task ended.
    pub terminated: bool,
    /// The time limit cut the episode.
    pub truncated: bool,
    /// Action components clipped on this step.
    pub clipped: u32,
}

/// Summary of a finished episode (for logs and evaluation tables).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeSummary {
    /// The environment's episode counter (0 for its first episode).
    pub episode: u64,
    /// Sum of rewards.
    pub episode_return: f64,
    /// D4RL-normalised score of the return.
    pub normalized_score: f64,
    /// Number of steps.
    pub length: u32,
    /// Ended by termination.
    pub terminated: bool,
    /// Ended by the time limit.
    pub truncated: bool,
    /// The dynamics it ran under.
    pub perturbation: Perturbation,
    /// Action components clipped during the episode.
    pub clipped_actions: u64,
}

/// The random-stream state of an environment (for checkpoints).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvRngState {
    /// Reset-noise stream.
    pub reset: HostStream,
    /// Perturbation-draw stream.
    pub perturb: HostStream,
}

/// A single environment.
#[derive(Debug)]
pub struct Env {
    task: Task,
    sim: Simulation,
    nominal: Nominal,
    spec: PerturbationSpec,
    current: Perturbation,
    rng: EnvRngState,
    dt: f64,
    ctrlrange: Vec<[f64; 2]>,
    obs: Vec<f64>,
    t: u32,
    episode: u64,
    episode_return: f64,
    episode_clipped: u64,
    /// Set when an episode ended; stepping then needs a reset first.
    done: bool,
    /// How the last step ended the episode (both false while it runs).
    terminated: bool,
    truncated: bool,
    /// Reset has been called at least once.
    started: bool,
}

impl Env {
    /// Builds environment `index` of a run with `seed`: loads the task's model (rebuilt with the spec's
    /// foot length when it is not 1) and seeds its streams; its perturbation spec is
    /// [`EnvConfig::spec_of`] `index`. Call [`Env::reset`] before stepping.
    pub fn new(task: Task, config: &EnvConfig, seed: u64, index: u32) -> Result<Env> {
        let spec = config.spec_of(index as usize);
        spec.validate(task)?;
        let model = load_task_model(task, config, spec.foot)?;
        Env::from_model(task, model, spec, seed, index)
    }

    /// Builds an environment on an already loaded model (which must be the task's model, foot length as
    /// in `spec`). Used by the vectorised environment to compile the MJCF once.
    pub fn from_model(task: Task, model: Model, spec: PerturbationSpec, seed: u64, index: u32) -> Result<Env> {
        spec.validate(task)?;
        let bad = |detail: String| Error::Env { task: task.name().into(), detail };
        if model.nu() != task.act_dim() || model.nq() + model.nv() - task.obs_dim() != first_obs_index(task) {
            return Err(bad(format!(
                "the model (nq {}, nv {}, nu {}) does not fit the task (obs {}, act {})",
                model.nq(),
                model.nv(),
                model.nu(),
                task.obs_dim(),
                task.act_dim()
            )));
        }
        let ctrlrange: Vec<[f64; 2]> = model.actuator_ctrlrange().chunks(2).map(|r| [r[0], r[1]]).collect();
        if let Some(r) = ctrlrange.iter().find(|r| r[0].partial_cmp(&r[1]) != Some(std::cmp::Ordering::Less)) {
            return Err(bad(format!("actuator ctrlrange [{}, {}] is empty", r[0], r[1])));
        }
        let dt = model.timestep() * task.frame_skip() as f64;
        let sim = Simulation::new(model)?;
        let nominal = Nominal::capture(&sim);
        let stream = ENV_STREAM_BASE + 2 * index;
        Ok(Env {
            task,
            sim,
            nominal,
            spec,
            current: Perturbation::NOMINAL,
            rng: EnvRngState {
                reset: HostStream::with_id(seed, stream),
                perturb: HostStream::with_id(seed, stream + 1),
            },
            dt,
            ctrlrange,
            obs: vec![0.0; task.obs_dim()],
            t: 0,
            episode: 0,
            episode_return: 0.0,
            episode_clipped: 0,
            done: true,
            terminated: false,
            truncated: false,
            started: false,
        })
    }

    /// Starts a new episode: draws its perturbation, writes it into the model from the nominal values,
    /// resets the state (what `mj_resetData` resets, see [`Simulation::reset_state`]), adds the task's
    /// reset noise, runs `mj_forward`, and returns the first observation.
    pub fn reset(&mut self) -> &[f64] {
        if self.started {
            self.episode += 1;
        }
        self.started = true;
        self.current = self.spec.draw(&mut self.rng.perturb);
        self.nominal.apply(&mut self.sim, &self.current);
        self.sim.reset_state();
        // numpy's draw order: every qpos component, then every qvel component
        let rng = &mut self.rng.reset;
        let noise = self.task.reset_noise();
        let (ResetNoise::Uniform { qpos: half, .. } | ResetNoise::UniformNormal { qpos: half, .. }) = noise;
        for q in self.sim.qpos_mut() {
            *q += rng.uniform_f64(-half, half);
        }
        for v in self.sim.qvel_mut() {
            *v += match noise {
                ResetNoise::Uniform { qvel, .. } => rng.uniform_f64(-qvel, qvel),
                ResetNoise::UniformNormal { qvel_std, .. } => qvel_std * rng.normal_f64(),
            };
        }
        self.sim.forward();
        self.t = 0;
        self.episode_return = 0.0;
        self.episode_clipped = 0;
        self.done = false;
        self.terminated = false;
        self.truncated = false;
        self.task.observe(self.sim.qpos(), self.sim.qvel(), &mut self.obs);
        &self.obs
    }

    /// Sets the state like gym's `set_state` (positions, velocities, then `mj_forward`) and returns the
    /// observation. The episode's step count and perturbation are unchanged.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64]> {
        let (nq, nv) = (self.sim.model().nq(), self.sim.model().nv());
        if qpos.len() != nq || qvel.len() != nv {
            return Err(self.error(format!(
                "set_state got {} positions and {} velocities, expected {nq} and {nv}",
                qpos.len(),
                qvel.len()
            )));
        }
        self.sim.qpos_mut().copy_from_slice(qpos);
        self.sim.qvel_mut().copy_from_slice(qvel);
        self.sim.forward();
        self.task.observe(self.sim.qpos(), self.sim.qvel(), &mut self.obs);
        Ok(&self.obs)
    }

    /// Steps with an agent action in [-1, 1] (see [`Env::step_into`]) and returns an owned result.
    pub fn step(&mut self, action: &[f64]) -> Result<Step> {
        let mut obs = vec![0.0; self.task.obs_dim()];
        let info = self.step_into(action, &mut obs)?;
        Ok(Step {
            obs,
            reward: info.reward,
            terminated: info.terminated,
            truncated: info.truncated,
            clipped: info.clipped,
        })
    }

    /// Steps with an agent action and writes the next observation into `obs`.
    ///
    /// Each component is clipped to [-1, 1] (out-of-range and infinite values are counted in
    /// `clipped`), mapped linearly to the actuator's ctrlrange as D4RL's `NormalizedBoxEnv` does
    /// (`lb + (a + 1)/2·(ub − lb)`, then clipped to [lb, ub]), and held for `frame_skip` MuJoCo steps.
    /// A NaN component, a wrong action length, or a step after the episode ended is an error that leaves
    /// the environment unchanged.
    pub fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<StepInfo> {
        self.check_action(action)?;
        if obs.len() != self.task.obs_dim() {
            return Err(self.error(format!(
                "observation buffer has {} elements, expected {}",
                obs.len(),
                self.task.obs_dim()
            )));
        }
        let step_no = self.t + 1;
        let mut clipped = 0;
        for ((ctrl, &a), &[lb, ub]) in self.sim.ctrl_mut().iter_mut().zip(action).zip(&self.ctrlrange) {
            let c = a.clamp(-1.0, 1.0);
            clipped += u32::from(c != a);
            *ctrl = (lb + (c + 1.0) * 0.5 * (ub - lb)).clamp(lb, ub);
        }
        let x_before = self.sim.qpos()[0];
        for _ in 0..self.task.frame_skip() {
            self.sim.step();
        }
        let (qpos, qvel) = (self.sim.qpos(), self.sim.qvel());
        let reward = self.task.reward(x_before, qpos[0], self.dt, self.sim.ctrl());
        let terminated = self.task.is_terminated(qpos, qvel);
        self.t = step_no;
        let truncated = !terminated && self.t >= MAX_EPISODE_STEPS;
        self.task.observe(qpos, qvel, &mut self.obs);
        obs.copy_from_slice(&self.obs);
        self.episode_return += reward;
        self.episode_clipped += u64::from(clipped);
        self.done = terminated || truncated;
        self.terminated = terminated;
        self.truncated = truncated;
        Ok(StepInfo { reward, terminated, truncated, clipped })
    }

    /// Checks that `action` can be applied now: the episode is running, the length is the task's action
    /// size, and no component is NaN (the error names the component and the episode step).
    pub fn check_action(&self, action: &[f64]) -> Result<()> {
        let step_no = self.t + 1;
        if self.done {
            return Err(self.error(if self.started {
                format!("step after the episode ended (at step {}): call reset first", self.t)
            } else {
                "step before the first reset".into()
            }));
        }
        if action.len() != self.task.act_dim() {
            return Err(self.error(format!(
                "action has {} components, expected {} (episode step {step_no})",
                action.len(),
                self.task.act_dim()
            )));
        }
        if let Some(i) = action.iter().position(|a| a.is_nan()) {
            return Err(
                self.error(format!("action component {i} is NaN at episode step {step_no} (episode {})", self.episode))
            );
        }
        Ok(())
    }

    fn error(&self, detail: String) -> Error {
        Error::Env { task: self.task.name().into(), detail }
    }

    /// The summary of the current (or just finished) episode.
    pub fn episode_summary(&self) -> EpisodeSummary {
        EpisodeSummary {
            episode: self.episode,
            episode_return: self.episode_return,
            normalized_score: self.task.normalized_score(self.episode_return),
            length: self.t,
            terminated: self.terminated,
            truncated: self.truncated,
            perturbation: self.current,
            clipped_actions: self.episode_clipped,
        }
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }
    /// The current observation.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }
    /// The simulation (model and state), read-only.
    pub fn sim(&self) -> &Simulation {
        &self.sim
    }
    /// Positions.
    pub fn qpos(&self) -> &[f64] {
        self.sim.qpos()
    }
    /// Velocities.
    pub fn qvel(&self) -> &[f64] {
        self.sim.qvel()
    }
    /// The nominal parameters perturbations are applied to.
    pub fn nominal(&self) -> &Nominal {
        &self.nominal
    }
    /// The perturbation of the current episode.
    pub fn perturbation(&self) -> Perturbation {
        self.current
    }
    /// The perturbation spec.
    pub fn perturbation_spec(&self) -> &PerturbationSpec {
        &self.spec
    }
    /// Steps taken in the current episode.
    pub fn episode_step(&self) -> u32 {
        self.t
    }
    /// Whether the current episode has ended (terminated or truncated); stepping needs a reset.
    pub fn is_done(&self) -> bool {
        self.done
    }
    /// Duration of one env step: timestep × frame skip.
    pub fn dt(&self) -> f64 {
        self.dt
    }
    /// The random streams' state.
    pub fn rng_state(&self) -> &EnvRngState {
        &self.rng
    }
    /// Restores the random streams (from a checkpoint).
    pub fn set_rng_state(&mut self, state: EnvRngState) {
        self.rng = state;
    }
}

/// Index of the first qpos element in the observation layout (hopper/walker2d/halfcheetah drop the
/// root x; the pendulum keeps everything): `nq + nv − obs_dim`.
fn first_obs_index(task: Task) -> usize {
    match task {
        Task::InvertedPendulum => 0,
        _ => 1,
    }
}
