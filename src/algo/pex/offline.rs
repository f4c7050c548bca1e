//! The IQL offline job (`relce-gpu iql --config configs/iql/<task>.toml`, SPEC §8.2), PEX's offline
//! phase: the dataset in a device buffer, one device program per gradient step (minibatch, V, Q,
//! Polyak, policy with a cosine-annealed rate), and every `train.eval_every` steps (and at the last)
//! `train.eval_episodes` deterministic episodes (the policy's mean) on nominal dynamics.
//!
//! Checkpoints hold the networks, Adam moments (their step counters drive the cosine schedule) and
//! the update's draw counter; the dataset is reloaded from its file, so a resumed run continues
//! exactly.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{IqlConfig, IqlNets, IqlStep, MeanActing};
use crate::algo::Dims;
use crate::algo::combo::offline::{DatasetSection, dataset_transitions};
use crate::algo::evaluation::{check_env, run_episodes};
use crate::algo::online::{eval_seed, log_evaluation};
use crate::algo::replay::{Minibatch, ReplayBuffer};
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::{Device, Program};
use crate::data::Dataset;
use crate::env::{EnvConfig, EpisodeSummary, Task};
use crate::error::Result;
use crate::run::names::{LOSS_ACTOR, LOSS_CRITIC, LOSS_VALUE, Q_MEAN};
use crate::run::signal;
use crate::run::{
    Checkpoint, Checkpointable, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, SystemInfo, Validate,
    Validator,
};

/// The IQL job's config: `[run]`, `[dataset]`, `[iql]`, `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IqlOfflineConfig {
    /// The common run section; `run.task` names the dataset, e.g. `hopper-medium-replay`.
    pub run: RunSection,
    pub dataset: DatasetSection,
    #[serde(default)]
    pub iql: IqlConfig,
    #[serde(default)]
    pub train: TrainSection,
}

/// `[train]`: the schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSection {
    /// Gradient steps (steps, 1..=4294967295; 1 000 000).
    pub steps: u64,
    /// Steps between evaluations (steps, ≥ 1; 10 000, PEX `eval_period`).
    pub eval_every: u64,
    /// Deterministic evaluation episodes (count, 1..=100; 10).
    pub eval_episodes: usize,
    /// Cosine-anneal the policy's rate to 0 over `steps` (bool; true, PEX `use_lr_scheduler`).
    pub cosine_lr: bool,
}

impl Default for TrainSection {
    fn default() -> Self {
        TrainSection { steps: 1_000_000, eval_every: 10_000, eval_episodes: 10, cosine_lr: true }
    }
}

impl Validate for TrainSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("steps", (1..=u64::from(u32::MAX)).contains(&self.steps), "expected 1..=4294967295 steps");
        v.rule("eval_every", self.eval_every >= 1, "expected ≥ 1 step");
        v.in_range("eval_episodes", self.eval_episodes, 1, 100);
    }
}

impl RunConfig for IqlOfflineConfig {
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
        v.section("iql", &self.iql);
        v.section("train", &self.train);
    }
}

impl IqlOfflineConfig {
    pub fn task(&self) -> Task {
        self.dataset.task()
    }

    /// The IQL section with the task's dimensions.
    pub fn iql_config(&self) -> IqlConfig {
        self.iql.clone().with_dims(Dims::of(self.task()))
    }
}

/// The JSON part of a checkpoint: `IqlNets::counters`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct IqlState {
    counters: Vec<u32>,
}

/// The job: the dataset buffer, networks, update program, acting.
pub struct Iql {
    pub device: Device,
    pub task: Task,
    pub nets: IqlNets,
    pub step: IqlStep,
    pub dataset: ReplayBuffer,
    acting: MeanActing,
    update: Program,
}

impl Checkpointable for Iql {
    fn snapshot(&mut self, _with_buffers: bool) -> Result<Snapshot> {
        let state = IqlState { counters: read_counters(&mut self.device, &self.nets.counters())? };
        let mut s = Snapshot::new(&state)?;
        let params: Vec<_> = self.nets.params().cloned().collect();
        save_params(&mut self.device, &mut s, &params)?;
        Ok(s)
    }
}

impl Iql {
    /// Networks from `config.run.seed`, the dataset `dataset` in a device buffer, the update program;
    /// or all of it as `ckpt` left it.
    pub fn new(
        config: &IqlOfflineConfig,
        mut device: Device,
        dataset: &Dataset,
        ckpt: Option<&Checkpoint>,
    ) -> Result<Iql> {
        let (task, seed, iql) = (config.task(), config.run.seed, config.iql_config());
        let mut buffer = ReplayBuffer::new(&mut device, "iql.dataset", dataset.len(), task.obs_dim(), task.act_dim())?;
        buffer.push(&mut device, &dataset_transitions(dataset))?;
        let cosine = config.train.cosine_lr.then_some(config.train.steps as u32);
        let nets = IqlNets::new(&mut device, &iql, seed, "iql.policy", cosine)?;
        let batch = Minibatch::new(&mut device, "iql.batch", iql.batch, task.obs_dim(), task.act_dim())?;
        let step = IqlStep::new(&mut device, "iql.update", &nets, &iql, &batch)?;
        let update = device.program("iql.update", |b| {
            batch.record_sample(b, &buffer, nets.update_counter, seed, "iql.minibatch")?;
            step.record(b, &nets, &batch)
        })?;
        if let Some(c) = ckpt {
            let state: IqlState = c.state()?;
            let params: Vec<_> = nets.params().cloned().collect();
            load_params(&mut device, c, &params)?;
            write_counters(&mut device, &nets.counters(), &state.counters)?;
        }
        Ok(Iql { device, task, nets, step, dataset: buffer, acting: MeanActing::default(), update })
    }

    /// Queues one update (one submission; nothing read back).
    pub fn update(&mut self) -> Result<()> {
        self.device.run(&self.update)
    }

    /// `episodes` deterministic episodes (the policy's mean) under `env_config`, seeded with `seed`.
    pub fn evaluate(&mut self, env_config: &EnvConfig, seed: u64, episodes: usize) -> Result<Vec<EpisodeSummary>> {
        let (acting, policy) = (&mut self.acting, &self.nets.policy);
        run_episodes(&mut self.device, self.task, env_config, seed, episodes, |d, obs, _, _| acting.act(d, policy, obs))
    }
}

/// Runs the IQL job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    let metrics = [
        LOSS_VALUE,
        LOSS_CRITIC,
        LOSS_ACTOR,
        Q_MEAN,
        crate::run::names::EVAL_RETURN,
        crate::run::names::NORMALIZED_RETURN,
    ];
    let (mut run, ckpt) = Run::<IqlOfflineConfig>::open(args, SystemInfo::default(), &metrics)?;
    let (total, mut job) = body(&mut run, ckpt.as_ref()).map_err(|e| run.stopped(e))?;
    run.finish(total, &mut job)?;
    Ok(())
}

/// Loads the dataset of `config` (the first of `dataset.files` in `run.data_dir`).
pub fn load_dataset(config: &IqlOfflineConfig, data_dir: &Path) -> Result<Dataset> {
    let path = config.dataset.path(data_dir)?;
    let dataset = Dataset::load(&path, Some(config.task()))?;
    signal::check(|| format!("loading the dataset `{}`", path.display()))?;
    Ok(dataset)
}

fn body(run: &mut Run<IqlOfflineConfig>, ckpt: Option<&Checkpoint>) -> Result<(u64, Iql)> {
    let config = run.config().clone();
    let task = config.task();
    let device = crate::algo::open_device(run)?;
    check_env(task, &EnvConfig::default())?;
    let dataset = load_dataset(&config, &config.run.data_dir)?;
    run.println(&format!("dataset: {} transitions", dataset.len()));
    let mut job = Iql::new(&config, device, &dataset, ckpt)?;
    drop(dataset);
    let t = &config.train;
    run.begin(t.steps);
    let seed = eval_seed(config.run.seed);
    for step in run.start_step() + 1..=t.steps {
        job.update()?;
        let mut values = Vec::new();
        if run.is_log_step(step) {
            let m = job.step.metrics(&mut job.device)?;
            values.extend([
                (LOSS_VALUE, f64::from(m.value_loss)),
                (LOSS_CRITIC, f64::from(m.critic_loss)),
                (LOSS_ACTOR, f64::from(m.policy_loss)),
                (Q_MEAN, f64::from(m.q)),
            ]);
        }
        if step.is_multiple_of(t.eval_every) || step == t.steps {
            let episodes = job.evaluate(&EnvConfig::default(), seed, t.eval_episodes)?;
            values.extend(log_evaluation(run, step, &episodes, seed)?);
        }
        if !values.is_empty() {
            run.log(step, &values)?;
        }
        run.end_step(step, &mut job)?;
    }
    Ok((t.steps, job))
}
