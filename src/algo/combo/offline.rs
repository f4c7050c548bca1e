//! The offline job (`relce-gpu offline --config configs/offline/<task>.toml`): COMBO on a fixed dataset,
//! SPEC §5 top to bottom.
//!
//! 1. Load the dataset: the first of `dataset.files` found in `run.data_dir` (D4RL's file when the user
//!    has it, else ours from `relce-gpu collect`).
//! 2. The dynamics ensemble: loaded from `dynamics.path` (`--dynamics PATH`) or from the run directory
//!    when resuming, else trained on the whole dataset and saved as `dynamics.safetensors` in the run
//!    directory, with its per-epoch losses in `dynamics.csv`.
//! 3. Policy optimisation: every `rollout_freq` gradient steps (from step 0), `rollout_batch` start
//!    states from the dataset are rolled out `rollout_length` steps through the model into a FIFO model
//!    buffer of `model_retain_epochs` rollouts; each gradient step is one device program (128 real + 128
//!    model rows, CQL term, Polyak). After every epoch (`steps_per_epoch` steps), `eval_episodes`
//!    deterministic episodes on nominal dynamics give the normalised score.
//!
//! Checkpoints (last N plus the best by score) hold the networks, Adam moments, counters, random
//! streams and the model buffer, so a resumed run continues exactly.

use std::io::Write;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::algo::combo::dynamics::{DynamicsConfig, EnsembleDynamics, TrainReport};
use crate::algo::combo::rollout::{ActionSource, UniformActions};
use crate::algo::combo::{Combo, ComboConfig, ComboCounters};
use crate::algo::evaluation::{eval_rows, run_episodes};
use crate::algo::replay::{ReplayBuffer, Transitions};
use crate::algo::state::{read_counters, write_counters};
use crate::compute::Device;
use crate::compute::rng::HostStream;
use crate::data::Dataset;
use crate::env::{EnvConfig, Task};
use crate::error::{Error, Result};
use crate::run::names::{
    ALPHA, EVAL_RETURN, LOSS_ACTOR, LOSS_CQL, LOSS_CRITIC, LOSS_DYNAMICS, LOSS_DYNAMICS_HOLDOUT, NORMALIZED_RETURN,
    Q_MEAN,
};
use crate::run::{Checkpointable, Run, RunConfig, RunRequest, RunSection, Snapshot, SystemInfo, Validator};

/// The offline job's config: `[run]`, `[dataset]`, `[dynamics]`, `[combo]`, `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineConfig {
    /// The common run section; `run.task` names the dataset, e.g. `hopper-medium-replay`.
    pub run: RunSection,
    pub dataset: DatasetSection,
    #[serde(default)]
    pub dynamics: DynamicsSection,
    #[serde(default)]
    pub combo: ComboSection,
    #[serde(default)]
    pub train: TrainSection,
}

/// `[dataset]`: which environment and which file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSection {
    /// Environment: hopper, walker2d, halfcheetah or invertedpendulum.
    pub env: String,
    /// Candidate files, relative to `run.data_dir` (or absolute); the first that exists is used.
    pub files: Vec<PathBuf>,
}

/// `[dynamics]`: the ensemble (SPEC §5.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSection {
    /// A trained ensemble to reuse (path; empty: train one).
    #[serde(default)]
    pub path: PathBuf,
    /// Ensemble members (count, 1..=64).
    #[serde(default = "default_members")]
    pub members: usize,
    /// Elite members used in rollouts (count, 1..=members).
    #[serde(default = "default_elites")]
    pub elites: usize,
    /// Hidden widths (units).
    #[serde(default = "default_dynamics_hidden")]
    pub hidden: Vec<usize>,
    /// L2 weight decay per layer, hidden layers then output (len = hidden + 1).
    #[serde(default = "default_weight_decays")]
    pub weight_decays: Vec<f32>,
    /// Adam learning rate (> 0).
    #[serde(default = "default_dynamics_lr")]
    pub lr: f32,
    /// Minibatch rows per member (rows).
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// Upper bound on training epochs (epochs; 0: until early stopping).
    #[serde(default)]
    pub max_epochs: usize,
}

fn default_members() -> usize {
    7
}
fn default_elites() -> usize {
    5
}
fn default_dynamics_hidden() -> Vec<usize> {
    vec![200; 4]
}
fn default_weight_decays() -> Vec<f32> {
    vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]
}
fn default_dynamics_lr() -> f32 {
    1e-3
}
fn default_batch() -> usize {
    256
}

impl Default for DynamicsSection {
    fn default() -> Self {
        DynamicsSection {
            path: PathBuf::new(),
            members: default_members(),
            elites: default_elites(),
            hidden: default_dynamics_hidden(),
            weight_decays: default_weight_decays(),
            lr: default_dynamics_lr(),
            batch: default_batch(),
            max_epochs: 0,
        }
    }
}

/// `[combo]`: conservative policy optimisation (SPEC §5.4, §5.6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComboSection {
    /// Hidden widths of actor and critics (units).
    #[serde(default = "default_combo_hidden")]
    pub hidden: Vec<usize>,
    /// Rows per gradient step, real and model together (rows).
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// Share of the batch from the dataset (in (0, 1)).
    #[serde(default = "default_real_ratio")]
    pub real_ratio: f32,
    #[serde(default = "default_actor_lr")]
    pub actor_lr: f32,
    #[serde(default = "default_critic_lr")]
    pub critic_lr: f32,
    #[serde(default = "default_actor_lr")]
    pub alpha_lr: f32,
    #[serde(default = "default_gamma")]
    pub gamma: f32,
    #[serde(default = "default_tau")]
    pub tau: f32,
    /// β, the weight of the conservative term (≥ 0).
    #[serde(default = "default_cql_weight")]
    pub cql_weight: f32,
    /// T of T·logsumexp(Q/T) (> 0).
    #[serde(default = "default_cql_temperature")]
    pub cql_temperature: f32,
    /// R: actions per state from each of π(s), π(s′), U(−1, 1) (count, 1..=100).
    #[serde(default = "default_repeats")]
    pub num_repeat_actions: usize,
}

fn default_combo_hidden() -> Vec<usize> {
    vec![256; 3]
}
fn default_real_ratio() -> f32 {
    0.5
}
fn default_actor_lr() -> f32 {
    1e-4
}
fn default_critic_lr() -> f32 {
    3e-4
}
fn default_gamma() -> f32 {
    0.99
}
fn default_tau() -> f32 {
    0.005
}
fn default_cql_weight() -> f32 {
    5.0
}
fn default_cql_temperature() -> f32 {
    1.0
}
fn default_repeats() -> usize {
    10
}

impl Default for ComboSection {
    fn default() -> Self {
        ComboSection {
            hidden: default_combo_hidden(),
            batch: default_batch(),
            real_ratio: default_real_ratio(),
            actor_lr: default_actor_lr(),
            critic_lr: default_critic_lr(),
            alpha_lr: default_actor_lr(),
            gamma: default_gamma(),
            tau: default_tau(),
            cql_weight: default_cql_weight(),
            cql_temperature: default_cql_temperature(),
            num_repeat_actions: default_repeats(),
        }
    }
}

/// `[train]`: the schedule (SPEC §5.3, §5.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    /// Epochs (count, ≥ 1).
    #[serde(default = "default_epochs")]
    pub epochs: u64,
    /// Gradient steps per epoch (steps, ≥ 1).
    #[serde(default = "default_steps_per_epoch")]
    pub steps_per_epoch: u64,
    /// Deterministic evaluation episodes after each epoch (count, 1..=100).
    #[serde(default = "default_eval_episodes")]
    pub eval_episodes: usize,
    /// Gradient steps between model rollouts (steps, ≥ 1).
    #[serde(default = "default_steps_per_epoch")]
    pub rollout_freq: u64,
    /// Start states per rollout (rows, ≥ 1).
    #[serde(default = "default_rollout_batch")]
    pub rollout_batch: usize,
    /// Model steps per rollout (steps, 1..=1000).
    #[serde(default = "default_rollout_length")]
    pub rollout_length: usize,
    /// Rollouts the model buffer holds (count, ≥ 1): capacity = batch × length × this.
    #[serde(default = "default_retain")]
    pub model_retain_epochs: usize,
    /// Roll out uniform random actions (ReLCE's choice) rather than policy samples (bool).
    #[serde(default = "default_true")]
    pub uniform_rollout: bool,
}

fn default_epochs() -> u64 {
    1000
}
fn default_steps_per_epoch() -> u64 {
    1000
}
fn default_eval_episodes() -> usize {
    10
}
fn default_rollout_batch() -> usize {
    50_000
}
fn default_rollout_length() -> usize {
    5
}
fn default_retain() -> usize {
    5
}
fn default_true() -> bool {
    true
}

impl Default for TrainSection {
    fn default() -> Self {
        TrainSection {
            epochs: default_epochs(),
            steps_per_epoch: default_steps_per_epoch(),
            eval_episodes: default_eval_episodes(),
            rollout_freq: default_steps_per_epoch(),
            rollout_batch: default_rollout_batch(),
            rollout_length: default_rollout_length(),
            model_retain_epochs: default_retain(),
            uniform_rollout: true,
        }
    }
}

impl RunConfig for OfflineConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        let env_ok = self.dataset.env.parse::<Task>().is_ok();
        v.rule("dataset.env", env_ok, "expected hopper, walker2d, halfcheetah or invertedpendulum");
        v.rule("dataset.files", !self.dataset.files.is_empty(), "expected at least one file name");
        let d = &self.dynamics;
        v.in_range("dynamics.members", d.members, 1, 64);
        v.in_range("dynamics.elites", d.elites, 1, d.members.max(1));
        v.rule("dynamics.hidden", !d.hidden.is_empty(), "expected at least one hidden layer");
        v.rule(
            "dynamics.weight_decays",
            d.weight_decays.len() == d.hidden.len() + 1,
            format_args!("expected {} values: one per hidden layer plus the output layer", d.hidden.len() + 1),
        );
        v.in_range_open_low("dynamics.lr", f64::from(d.lr), 0.0, 1.0);
        v.in_range("dynamics.batch", d.batch, 1, 65536);
        let c = &self.combo;
        v.rule("combo.hidden", !c.hidden.is_empty(), "expected at least one hidden layer");
        v.in_range("combo.batch", c.batch, 2, 65536);
        let real_ok = c.real_ratio > 0.0 && c.real_ratio < 1.0 && (c.batch as f32 * c.real_ratio) as usize >= 1;
        v.rule("combo.real_ratio", real_ok, "expected a share in (0, 1) leaving real and model rows");
        for (key, lr) in
            [("combo.actor_lr", c.actor_lr), ("combo.critic_lr", c.critic_lr), ("combo.alpha_lr", c.alpha_lr)]
        {
            v.in_range_open_low(key, f64::from(lr), 0.0, 1.0);
        }
        v.in_range_open_low("combo.gamma", f64::from(c.gamma), 0.0, 1.0);
        v.in_range_open_low("combo.tau", f64::from(c.tau), 0.0, 1.0);
        v.rule("combo.cql_weight", c.cql_weight >= 0.0, "expected ≥ 0");
        v.rule("combo.cql_temperature", c.cql_temperature > 0.0, "expected > 0");
        v.in_range("combo.num_repeat_actions", c.num_repeat_actions, 1, 100);
        let t = &self.train;
        v.rule("train.epochs", t.epochs >= 1, "expected ≥ 1 epoch");
        v.rule("train.steps_per_epoch", t.steps_per_epoch >= 1, "expected ≥ 1 step");
        v.in_range("train.eval_episodes", t.eval_episodes, 1, 100);
        v.rule("train.rollout_freq", t.rollout_freq >= 1, "expected ≥ 1 step");
        v.rule("train.rollout_batch", t.rollout_batch >= 1, "expected ≥ 1 start state");
        v.in_range("train.rollout_length", t.rollout_length, 1, 1000);
        v.rule("train.model_retain_epochs", t.model_retain_epochs >= 1, "expected ≥ 1 rollout");
    }
}

impl OfflineConfig {
    /// The environment of the dataset.
    pub fn task(&self) -> Task {
        self.dataset.env.parse().expect("validated")
    }

    /// The dataset file: the first candidate that exists.
    pub fn dataset_path(&self) -> Result<PathBuf> {
        let candidates: Vec<PathBuf> = self.dataset.files.iter().map(|f| self.run.data_dir.join(f)).collect();
        candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
            let list: Vec<String> = candidates.iter().map(|p| format!("`{}`", p.display())).collect();
            Error::Input(format!(
                "dataset.files: none of {} exists; generate ours with `relce-gpu collect --config configs/collect/{}.toml`, or put D4RL's file there",
                list.join(", "),
                self.dataset.env
            ))
        })
    }

    fn dynamics_config(&self) -> DynamicsConfig {
        let task = self.task();
        let d = &self.dynamics;
        let mut c = DynamicsConfig::new(task.obs_dim(), task.act_dim());
        c.members = d.members;
        c.elites = d.elites;
        c.hidden = d.hidden.clone();
        c.weight_decays = d.weight_decays.clone();
        c.lr = d.lr;
        c.batch = d.batch;
        c.max_epochs = (d.max_epochs > 0).then_some(d.max_epochs);
        c
    }

    /// The COMBO agent this config trains.
    pub fn combo_config(&self) -> ComboConfig {
        let task = self.task();
        let c = &self.combo;
        let mut out = ComboConfig::new(task.obs_dim(), task.act_dim());
        out.hidden = c.hidden.clone();
        out.batch = c.batch;
        out.real_ratio = c.real_ratio;
        out.actor_lr = c.actor_lr;
        out.critic_lr = c.critic_lr;
        out.alpha_lr = c.alpha_lr;
        out.gamma = c.gamma;
        out.tau = c.tau;
        out.cql_weight = c.cql_weight;
        out.cql_temperature = c.cql_temperature;
        out.num_repeat_actions = c.num_repeat_actions;
        out
    }
}

/// The name of the trained ensemble in the run directory.
pub const DYNAMICS_FILE: &str = "dynamics.safetensors";
const MODEL_BUFFER: &str = "model_buffer";

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct OfflineState {
    counters: ComboCounters,
    rollout_stream: HostStream,
    actions: HostStream,
    noise_counter: u32,
    model_ring: (usize, usize),
}

/// The job: dataset buffers, model, agent.
struct Offline {
    device: Device,
    task: Task,
    dataset_obs: Vec<f32>,
    model_buffer: ReplayBuffer,
    dynamics: EnsembleDynamics,
    combo: Combo,
    actions: UniformActions,
}

impl Checkpointable for Offline {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let state = OfflineState {
            counters: self.combo.counters(&mut self.device)?,
            rollout_stream: self.dynamics.rollout_stream.clone(),
            actions: self.actions.stream.clone(),
            noise_counter: read_counters(&mut self.device, &[self.dynamics.noise_counter])?[0],
            model_ring: self.model_buffer.ring(),
        };
        let mut s = Snapshot::new(&state)?;
        self.combo.snapshot_tensors(&mut self.device, &mut s)?;
        if with_buffers {
            self.model_buffer.save(&mut self.device, &mut s, MODEL_BUFFER)?;
        }
        Ok(s)
    }
}

/// Rollout actions from the policy being trained (`train.uniform_rollout = false`), acted in
/// pieces of the model's rollout chunk (at most the rollout batch) so that shrinking row counts
/// reuse one acting program.
struct PolicyActions<'a> {
    combo: &'a mut Combo,
    piece: usize,
}

impl ActionSource for PolicyActions<'_> {
    fn actions(&mut self, device: &mut Device, obs: &[f32], _rows: usize) -> Result<Vec<f32>> {
        let combo = &mut *self.combo;
        combo.acting.act_in_pieces(device, &combo.nets.actor, obs, false, self.piece)
    }
}

impl Offline {
    /// Fills the model buffer with one rollout from random dataset states.
    fn rollout(&mut self, config: &TrainSection) -> Result<()> {
        let piece = self.dynamics.config.rollout_chunk.min(config.rollout_batch);
        let mut policy = PolicyActions { combo: &mut self.combo, piece };
        let actions: &mut dyn ActionSource = if config.uniform_rollout { &mut self.actions } else { &mut policy };
        let (transitions, _) = self.dynamics.rollout(
            &mut self.device,
            self.task,
            &self.dataset_obs,
            config.rollout_batch,
            config.rollout_length,
            actions,
        )?;
        self.model_buffer.push(&mut self.device, &transitions)
    }
}

/// The dataset's transitions in replay-buffer form; time-outs bootstrap (only `terminals` end).
fn dataset_transitions(ds: &Dataset) -> Transitions {
    Transitions {
        obs: ds.observations.data.clone(),
        action: ds.actions.data.clone(),
        reward: ds.rewards.clone(),
        next_obs: ds.next_observations.data.clone(),
        terminated: ds.terminals.iter().map(|&t| f32::from(u8::from(t))).collect(),
    }
}

/// Writes the ensemble's per-epoch losses as `dynamics.csv` (atomically, via the run's writer).
fn write_dynamics_csv(path: &std::path::Path, report: &TrainReport) -> Result<()> {
    let mut text = Vec::new();
    let members = report.best_holdout.len();
    let header: Vec<String> = (0..members).map(|m| format!("holdout_{m}")).collect();
    writeln!(text, "epoch,train_loss,holdout_elites,{}", header.join(",")).expect("writing to memory");
    for e in &report.epochs {
        let holdout: Vec<String> = e.holdout.iter().map(|h| h.to_string()).collect();
        writeln!(text, "{},{},{},{}", e.epoch, e.train_loss, e.holdout_elites, holdout.join(","))
            .expect("writing to memory");
    }
    crate::run::dir::write_atomic(path, text)
}

/// Runs the offline job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    let metrics = [
        LOSS_CRITIC,
        LOSS_CQL,
        LOSS_ACTOR,
        ALPHA,
        Q_MEAN,
        LOSS_DYNAMICS,
        LOSS_DYNAMICS_HOLDOUT,
        EVAL_RETURN,
        NORMALIZED_RETURN,
    ];
    let (mut run, ckpt) = Run::<OfflineConfig>::open(args, SystemInfo::default(), &metrics)?;
    let config = run.config().clone();
    let task = config.task();
    let mut device = Device::new(config.run.device)?;
    device.announce();
    let info = device.info();
    run.set_system(SystemInfo {
        backend: info.backend.clone(),
        adapter: info.adapter.clone(),
        driver: info.driver.clone(),
        mujoco_version: Some(crate::env::mujoco_version().to_string()),
        ..SystemInfo::default()
    })?;
    let seed = config.run.seed;

    // ---- dataset
    let path = config.dataset_path()?;
    let dataset = Dataset::load(&path, Some(task))?;
    run.println(&format!("dataset {}: {} transitions", path.display(), dataset.len()));
    let mut real = ReplayBuffer::new(&mut device, "real", dataset.len(), task.obs_dim(), task.act_dim())?;
    real.push(&mut device, &dataset_transitions(&dataset))?;

    // ---- dynamics: reuse, or train and save
    let saved = run.dir().join(DYNAMICS_FILE);
    let reuse = if !config.dynamics.path.as_os_str().is_empty() {
        Some(config.dynamics.path.clone())
    } else if ckpt.is_some() {
        Some(saved.clone())
    } else {
        None
    };
    let dynamics = match reuse {
        Some(p) => {
            let model = EnsembleDynamics::load(&mut device, "dynamics", &p, task.obs_dim(), task.act_dim(), seed)?;
            run.println(&format!("dynamics from {} (elites {:?})", p.display(), model.elites));
            if p != saved {
                std::fs::copy(&p, &saved).map_err(|e| Error::io("copying the dynamics artifact to", &saved, e))?;
            }
            model
        }
        None => {
            run.println("training the dynamics ensemble");
            let mut model = EnsembleDynamics::new(&mut device, "dynamics", config.dynamics_config(), seed)?;
            let report = model.train(&mut device, &dataset)?;
            let last = report.epochs.last().expect("at least one epoch");
            run.println(&format!(
                "dynamics: {} epochs, holdout (elites) {:.5}, elites {:?}",
                report.epochs.len(),
                last.holdout_elites,
                report.elites
            ));
            run.log(
                0,
                &[(LOSS_DYNAMICS, f64::from(last.train_loss)), (LOSS_DYNAMICS_HOLDOUT, f64::from(last.holdout_elites))],
            )?;
            write_dynamics_csv(&run.dir().join("dynamics.csv"), &report)?;
            model.save(&mut device, &saved)?;
            model
        }
    };

    // ---- the agent and the model buffer
    let t = &config.train;
    let capacity = t.rollout_batch * t.rollout_length * t.model_retain_epochs;
    let mut model_buffer = ReplayBuffer::new(&mut device, MODEL_BUFFER, capacity, task.obs_dim(), task.act_dim())?;
    let combo = Combo::new(&mut device, "combo", config.combo_config(), &real, &model_buffer, seed)?;
    let mut actions = UniformActions::new(seed, "combo.rollout_actions", task.act_dim());
    let mut dynamics = dynamics;
    if let Some(c) = &ckpt {
        let state: OfflineState = c.state()?;
        combo.restore(&mut device, c, &state.counters)?;
        model_buffer.restore(&mut device, c, MODEL_BUFFER, state.model_ring)?;
        dynamics.rollout_stream = state.rollout_stream;
        write_counters(&mut device, &[dynamics.noise_counter], &[state.noise_counter])?;
        actions.stream = state.actions;
    }
    let mut job = Offline {
        device,
        task,
        dataset_obs: dataset.observations.data.clone(),
        model_buffer,
        dynamics,
        combo,
        actions,
    };
    drop(dataset);

    // ---- conservative policy optimisation
    let total = t.epochs * t.steps_per_epoch;
    run.begin(total);
    let eval_seed = seed.wrapping_add(1_000_003);
    for step in run.start_step() + 1..=total {
        if (step - 1).is_multiple_of(t.rollout_freq) {
            job.rollout(t)?;
        }
        job.combo.update(&mut job.device)?;
        let epoch = step.div_ceil(t.steps_per_epoch);
        run.set_epoch(Some(epoch));
        let mut values = Vec::new();
        if run.is_log_step(step) {
            let m = job.combo.metrics(&mut job.device)?;
            values.extend([
                (LOSS_CRITIC, f64::from(m.td_loss)),
                (LOSS_CQL, f64::from(m.conservative)),
                (LOSS_ACTOR, f64::from(m.actor_loss)),
                (ALPHA, f64::from(m.alpha)),
                (Q_MEAN, f64::from(m.q_real)),
            ]);
        }
        if step.is_multiple_of(t.steps_per_epoch) {
            let episodes =
                run_episodes(&mut job.device, task, &EnvConfig::default(), eval_seed, t.eval_episodes, |d, o, _| {
                    job.combo.act(d, o, true)
                })?;
            let summary = run.log_eval(step, &eval_rows(&episodes, eval_seed))?;
            values.extend([(EVAL_RETURN, summary.mean_return), (NORMALIZED_RETURN, summary.score())]);
        }
        if !values.is_empty() {
            run.log(step, &values)?;
        }
        run.end_step(step, &mut job)?;
    }
    run.finish(total, &mut job)?;
    Ok(())
}
