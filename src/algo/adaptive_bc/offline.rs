//! The TD3+BC pre-training job (`relce-gpu td3bc --config configs/td3bc/<task>.toml`, SPEC §8.1):
//! the whole dataset in a device replay buffer (time-outs bootstrap: only `terminals` end), then
//! `train.steps` updates of [`Td3Bc`] with α = `td3bc.alpha`, an evaluation of `train.eval_episodes`
//! deterministic episodes on nominal dynamics every `train.eval_every` steps and at the last.
//! Checkpoints (`run.end_step`) hold the networks, Adam moments, counters and the pick stream; the
//! dataset is reloaded on resume, so a resumed run continues exactly.

use serde::{Deserialize, Serialize};

use super::{Td3Bc, Td3BcConfig, Td3BcState};
use crate::algo::Dims;
use crate::algo::combo::offline::{DatasetSection, dataset_transitions};
use crate::algo::evaluation::{check_env, run_episodes};
use crate::algo::online::{eval_seed, log_evaluation};
use crate::algo::replay::ReplayBuffer;
use crate::compute::Device;
use crate::data::Dataset;
use crate::env::{EnvConfig, Task};
use crate::error::Result;
use crate::run::names::{BC_MSE, LOSS_ACTOR, LOSS_CRITIC, Q_MEAN};
use crate::run::signal;
use crate::run::{
    Checkpoint, Checkpointable, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, SystemInfo, Validate,
    Validator,
};

/// The TD3+BC job's config: `[run]`, `[dataset]`, `[td3bc]`, `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Td3BcRunConfig {
    /// The common run section; `run.task` names the dataset, e.g. `hopper-medium-replay`.
    pub run: RunSection,
    pub dataset: DatasetSection,
    #[serde(default)]
    pub td3bc: Td3BcConfig,
    #[serde(default)]
    pub train: TrainSection,
}

/// `[train]`: the pre-training schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSection {
    /// Updates in all (steps, ≥ 1; 1 000 000).
    pub steps: u64,
    /// Updates between evaluations (steps, ≥ 1; 5000).
    pub eval_every: u64,
    /// Deterministic episodes per evaluation, nominal dynamics (count, 1..=100; 10).
    pub eval_episodes: usize,
}

impl Default for TrainSection {
    fn default() -> Self {
        TrainSection { steps: 1_000_000, eval_every: 5000, eval_episodes: 10 }
    }
}

impl Validate for TrainSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("steps", self.steps >= 1, "expected ≥ 1 step");
        v.rule("eval_every", self.eval_every >= 1, "expected ≥ 1 step");
        v.in_range("eval_episodes", self.eval_episodes, 1, 100);
    }
}

impl RunConfig for Td3BcRunConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        self.dataset.validate(v);
        v.section("td3bc", &self.td3bc);
        v.section("train", &self.train);
    }
}

impl Td3BcRunConfig {
    pub fn task(&self) -> Task {
        self.dataset.task()
    }

    /// The dataset file: the first of `dataset.files` under `run.data_dir` that exists.
    pub fn dataset_path(&self) -> Result<std::path::PathBuf> {
        self.dataset.path(&self.run.data_dir)
    }

    /// `[td3bc]` with the task's dimensions.
    pub fn agent_config(&self) -> Td3BcConfig {
        self.td3bc.clone().with_dims(Dims::of(self.task()))
    }
}

struct Offline {
    device: Device,
    agent: Td3Bc,
}

impl Checkpointable for Offline {
    fn snapshot(&mut self, _with_buffers: bool) -> Result<Snapshot> {
        let mut s = Snapshot::new(&self.agent.state(&mut self.device)?)?;
        self.agent.save(&mut self.device, &mut s)?;
        Ok(s)
    }
}

/// Runs the TD3+BC job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    let metrics =
        [LOSS_CRITIC, LOSS_ACTOR, BC_MSE, Q_MEAN, crate::run::names::EVAL_RETURN, crate::run::names::NORMALIZED_RETURN];
    let (mut run, ckpt) = Run::<Td3BcRunConfig>::open(args, SystemInfo::default(), &metrics)?;
    let (total, mut job) = body(&mut run, ckpt).map_err(|e| run.stopped(e))?;
    run.finish(total, &mut job)?;
    Ok(())
}

fn body(run: &mut Run<Td3BcRunConfig>, ckpt: Option<Checkpoint>) -> Result<(u64, Offline)> {
    let config = run.config().clone();
    let task = config.task();
    let mut device = crate::algo::open_device(run)?;
    let seed = config.run.seed;
    check_env(task, &EnvConfig::default())?;
    let path = config.dataset_path()?;
    let dataset = Dataset::load(&path, Some(task))?;
    signal::check(|| format!("loading the dataset `{}`", path.display()))?;
    run.println(&format!("dataset {}: {} transitions", path.display(), dataset.len()));
    let mut buffer = ReplayBuffer::new(&mut device, "dataset", dataset.len(), task.obs_dim(), task.act_dim())?;
    buffer.push(&mut device, &dataset_transitions(&dataset))?;
    drop(dataset);
    let mut agent = Td3Bc::new(&mut device, config.agent_config(), &buffer, seed)?;
    if let Some(c) = &ckpt {
        let state: Td3BcState = c.state()?;
        agent.restore(&mut device, c, &state)?;
    }
    let mut job = Offline { device, agent };
    let t = &config.train;
    run.begin(t.steps);
    let eval_seed = eval_seed(seed);
    for step in run.start_step() + 1..=t.steps {
        job.agent.update(&mut job.device)?;
        let mut values = Vec::new();
        if run.is_log_step(step) {
            let m = job.agent.metrics(&mut job.device)?;
            values.extend([
                (LOSS_CRITIC, f64::from(m.critic_loss)),
                (LOSS_ACTOR, f64::from(m.actor_loss)),
                (BC_MSE, f64::from(m.bc_mse)),
                (Q_MEAN, f64::from(m.q)),
            ]);
        }
        if step.is_multiple_of(t.eval_every) || step == t.steps {
            let agent = &mut job.agent;
            let episodes = run_episodes(
                &mut job.device,
                task,
                &EnvConfig::default(),
                eval_seed,
                t.eval_episodes,
                |d, o, _, _| agent.act(d, o),
            )?;
            values.extend(log_evaluation(run, step, &episodes, eval_seed)?);
        }
        if !values.is_empty() {
            run.log(step, &values)?;
        }
        run.end_step(step, &mut job)?;
    }
    Ok((t.steps, job))
}
