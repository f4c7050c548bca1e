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

use crate::algo::Dims;
use crate::algo::combo::dynamics::{DynamicsConfig, EnsembleDynamics, TrainReport};
use crate::algo::combo::rollout::{ActionSource, UniformActions};
use crate::algo::combo::{Combo, ComboConfig, ComboCounters};
use crate::algo::evaluation::{check_env, eval_rows, run_episodes};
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
use crate::run::signal;
use crate::run::{
    Checkpoint, Checkpointable, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, SystemInfo, Validate,
    Validator,
};

/// The offline job's config: `[run]`, `[dataset]`, `[dynamics]`, `[combo]`, `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineConfig {
    /// The common run section; `run.task` names the dataset, e.g. `hopper-medium-replay`.
    pub run: RunSection,
    pub dataset: DatasetSection,
    #[serde(default)]
    pub dynamics: DynamicsConfig,
    #[serde(default)]
    pub combo: ComboConfig,
    #[serde(default)]
    pub train: TrainSection,
}

/// `[dataset]`: which environment and which file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSection {
    /// Environment: hopper, walker2d, halfcheetah or invertedpendulum.
    pub env: String,
    /// Candidate datasets, relative to `run.data_dir` (or absolute): D4RL files, or Minari datasets by
    /// directory or id (also looked up under the Minari root); the first that exists is used.
    pub files: Vec<PathBuf>,
}

impl DatasetSection {
    /// The dataset: the first candidate that [`crate::data::locate`] finds (a D4RL file in `data_dir`,
    /// or a Minari dataset by directory or id, in `data_dir` or under the Minari root).
    pub fn path(&self, data_dir: &std::path::Path) -> Result<PathBuf> {
        self.files.iter().find_map(|f| crate::data::locate(f, data_dir)).ok_or_else(|| {
            let list: Vec<String> = self.files.iter().map(|f| format!("`{}`", f.display())).collect();
            Error::Input(format!(
                "dataset.files: none of {} exists in `{}` (nor as a Minari id under `{}`); generate ours with `relce-gpu collect --config configs/collect/{}.toml`, or put D4RL's file there",
                list.join(", "),
                data_dir.display(),
                crate::data::minari::root().display(),
                self.env
            ))
        })
    }

    /// The environment (validated by [`DatasetSection::validate`]).
    pub fn task(&self) -> Task {
        self.env.parse().expect("validated")
    }

    /// The rules of `[dataset]`, for every offline job's config.
    pub fn validate(&self, v: &mut Validator<'_>) {
        let env_ok = self.env.parse::<Task>().is_ok();
        v.rule("dataset.env", env_ok, "expected hopper, walker2d, halfcheetah or invertedpendulum");
        v.rule("dataset.files", !self.files.is_empty(), "expected at least one file name");
    }
}

/// `[train]`: the schedule (SPEC §5.3, §5.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSection {
    /// Epochs (count, ≥ 1).
    pub epochs: u64,
    /// Gradient steps per epoch (steps, ≥ 1).
    pub steps_per_epoch: u64,
    /// Deterministic evaluation episodes after each epoch (count, 1..=100).
    pub eval_episodes: usize,
    /// Gradient steps between model rollouts (steps, ≥ 1).
    pub rollout_freq: u64,
    /// Start states per rollout (rows, ≥ 1).
    pub rollout_batch: usize,
    /// Model steps per rollout (steps, 1..=1000).
    pub rollout_length: usize,
    /// Rollouts the model buffer holds (count, ≥ 1): capacity = batch × length × this.
    pub model_retain_epochs: usize,
    /// Roll out uniform random actions (ReLCE's choice) rather than policy samples (bool).
    pub uniform_rollout: bool,
}

impl Default for TrainSection {
    fn default() -> Self {
        TrainSection {
            epochs: 1000,
            steps_per_epoch: 1000,
            eval_episodes: 10,
            rollout_freq: 1000,
            rollout_batch: 50_000,
            rollout_length: 5,
            model_retain_epochs: 5,
            uniform_rollout: true,
        }
    }
}

impl Validate for TrainSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("epochs", self.epochs >= 1, "expected ≥ 1 epoch");
        v.rule("steps_per_epoch", self.steps_per_epoch >= 1, "expected ≥ 1 step");
        v.in_range("eval_episodes", self.eval_episodes, 1, 100);
        v.rule("rollout_freq", self.rollout_freq >= 1, "expected ≥ 1 step");
        v.rule("rollout_batch", self.rollout_batch >= 1, "expected ≥ 1 start state");
        v.in_range("rollout_length", self.rollout_length, 1, 1000);
        v.rule("model_retain_epochs", self.model_retain_epochs >= 1, "expected ≥ 1 rollout");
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
        self.dataset.validate(v);
        v.section("dynamics", &self.dynamics);
        v.section("combo", &self.combo);
        v.section("train", &self.train);
    }
}

impl OfflineConfig {
    /// The environment of the dataset.
    pub fn task(&self) -> Task {
        self.dataset.task()
    }

    /// The dataset file: the first candidate that exists.
    pub fn dataset_path(&self) -> Result<PathBuf> {
        self.dataset.path(&self.run.data_dir)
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
        let piece = self.dynamics.config.spec.rollout_chunk.min(config.rollout_batch);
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
pub fn dataset_transitions(ds: &Dataset) -> Transitions {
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
    crate::files::write_atomic(path, text)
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
    let (total, mut job) = body(&mut run, ckpt).map_err(|e| run.stopped(e))?;
    run.finish(total, &mut job)?;
    Ok(())
}

/// The job in an open run, from the checkpoint `ckpt` if there is one. Everything it needs (device,
/// the evaluations' MuJoCo model, dataset, a reused ensemble) is opened before the dynamics are
/// trained, so bad input fails at once. Phases that cannot checkpoint mid-way (dataset load,
/// dynamics training, model rollouts, evaluations) stop with `Error::Stopped` on a signal. Returns the
/// last step and the job, for the final checkpoint.
fn body(run: &mut Run<OfflineConfig>, ckpt: Option<Checkpoint>) -> Result<(u64, Offline)> {
    let config = run.config().clone();
    let task = config.task();
    let mut device = crate::algo::open_device(run)?;
    let seed = config.run.seed;
    check_env(task, &EnvConfig::default())?;

    // ---- dataset
    let path = config.dataset_path()?;
    let dataset = Dataset::load(&path, Some(task))?;
    signal::check(|| format!("loading the dataset `{}`", path.display()))?;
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
    // A given artifact is copied into the run directory once the run has started (below).
    let copy_from = reuse.clone().filter(|p| *p != saved);
    let dynamics = match reuse {
        Some(p) => {
            let model = EnsembleDynamics::load(&mut device, "dynamics", &p, task.obs_dim(), task.act_dim(), seed)?;
            run.println(&format!("dynamics from {} (elites {:?})", p.display(), model.elites));
            model
        }
        None => {
            run.println("training the dynamics ensemble");
            let mut model = config.dynamics.init(&mut device, Dims::of(task), seed)?;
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
    let combo = config.combo.init(&mut device, Dims::of(task), &real, &model_buffer, seed)?;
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
    if ckpt.is_none() {
        // Dynamics training is the long phase a signal cannot checkpoint: keep its result at once,
        // so that a stop from here on resumes without training the ensemble again. This starts a run
        // that reused an artifact, so its copy in the run directory follows.
        run.checkpoint(0, &mut job)?;
    }
    if let Some(p) = copy_from {
        std::fs::copy(&p, &saved).map_err(|e| Error::io("copying the dynamics artifact to", &saved, e))?;
    }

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
            let episodes = run_episodes(
                &mut job.device,
                task,
                &EnvConfig::default(),
                eval_seed,
                t.eval_episodes,
                |d, o, _, _| job.combo.act(d, o, true),
            )?;
            let summary = run.log_eval(step, &eval_rows(&episodes, eval_seed))?;
            values.extend([(EVAL_RETURN, summary.mean_return), (NORMALIZED_RETURN, summary.score())]);
        }
        if !values.is_empty() {
            run.log(step, &values)?;
        }
        run.end_step(step, &mut job)?;
    }
    Ok((total, job))
}
