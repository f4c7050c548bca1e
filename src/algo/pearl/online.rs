//! The PEARL job (`relce-gpu pearl --config configs/pearl/<task>.toml`, SPEC §8.3 mapped onto the
//! shared protocol of `algo::online` as the module doc of `algo::pearl` says), trained from scratch
//! online: no offline run.
//!
//! 1. Step 0: the untrained policy, `online.eval_episodes` deterministic episodes in the perturbed
//!    evaluation environments (`eval.csv` rows at step 0), each adapting its posterior from the
//!    prior as the episode goes.
//! 2. Every step: the action at z drawn from the episode's posterior (from the prior at its first
//!    step, and for the whole of the first `pearl.initial_steps` steps). At each episode's end its
//!    transitions join its MDP's rows, then the updates due: `pearl.updates_per_step` per step since
//!    the initial ones, each one device program on index tables drawn on the host.
//! 3. Every `online.eval_every` steps and at the last: an evaluation with posterior means; `best/`
//!    keeps the state at the best evaluation so far.
//!
//! Checkpoints at episode ends hold the networks (values and Adam moments), the counters, the host
//! stream of the task and row draws, the environment's streams before its next reset and, when
//! `run.checkpoint_buffers`, the transitions with their tasks. A resumed run continues exactly.

use serde::{Deserialize, Serialize};

use super::buffers::TaskBuffers;
use super::{PearlActing, PearlNets, PearlSection, PearlStep, UpdateBatch};
use crate::algo::evaluation::run_episodes;
use crate::algo::online::{
    Evaluable, OnlineJob, Policy, Protocol, Stepper, episode_values, evaluate_start, run_job, train,
};
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::rng::HostStream;
use crate::compute::{Device, Program, Tensor};
use crate::env::{Env, EnvConfig, EnvRngState, EpisodeSummary, StepInfo, Task};
use crate::error::{Error, Result};
use crate::nn::Param;
use crate::run::names::{LOSS_ACTOR, LOSS_CRITIC, LOSS_KL, LOSS_VALUE, Q_MEAN};
use crate::run::{Checkpoint, Checkpointable, Metric, Run, RunConfig, RunRequest, RunSection, Snapshot, Validator};

/// The PEARL job's config: `[run]`, `[online]`, `[pearl]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PearlConfig {
    /// The common run section; `run.task` names the environment (`hopper`) or a dataset task of it
    /// (`hopper-medium-replay`: the part before the first `-`).
    pub run: RunSection,
    #[serde(default)]
    pub online: Protocol,
    #[serde(default)]
    pub pearl: PearlSection,
}

impl PearlConfig {
    /// The environment `run.task` names.
    pub fn task(&self) -> Result<Task> {
        parse_task(&self.run.task)
    }
}

/// `hopper`, or the environment of a dataset task name such as `hopper-medium-replay`.
fn parse_task(text: &str) -> Result<Task> {
    text.parse().or_else(|_| {
        text.split('-').next().unwrap_or_default().parse().map_err(|_| {
            Error::Input(format!(
                "run.task `{text}`: expected hopper, walker2d, halfcheetah or invertedpendulum (or a dataset task such as hopper-medium)"
            ))
        })
    })
}

impl RunConfig for PearlConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        let task = parse_task(&self.run.task);
        v.rule(
            "run.task",
            task.is_ok(),
            "expected hopper, walker2d, halfcheetah or invertedpendulum (or a dataset task such as hopper-medium)",
        );
        v.section("online", &self.online);
        let fits = self.online.total_steps <= MAX_STEPS;
        v.rule("online.total_steps", fits, "PEARL keeps every transition on the device: expected ≤ 10 000 000 steps");
        v.section("pearl", &self.pearl);
        if let Ok(task) = task {
            let ok = self.online.env_config(task).is_ok();
            v.rule("online.perturbation", ok, "expected nominal, random or ratios such as mass=1.5,damping=0.8");
        }
    }
}

/// The most environment steps a run may take: its buffer holds them all.
const MAX_STEPS: u64 = 10_000_000;

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PearlState {
    /// `PearlNets::counters`, then the acting counter.
    counters: Vec<u32>,
    env_rng: EnvRngState,
    episodes: u64,
    updates: u64,
    draws: HostStream,
    /// Transitions stored (0 when the checkpoint holds no buffers).
    transitions: usize,
}

/// The agent, its transitions, the training environment.
pub struct Pearl {
    pub device: Device,
    pub task: Task,
    pub config: PearlSection,
    pub nets: PearlNets,
    pub step: PearlStep,
    pub batch: UpdateBatch,
    pub buffers: TaskBuffers,
    pub acting: PearlActing,
    pub stepper: Stepper,
    /// The host stream of each update's tasks and rows.
    pub draws: HostStream,
    update: Program,
    /// The current episode's task id.
    episode_task: usize,
    episodes: u64,
    /// Updates done so far.
    updates: u64,
}

impl Checkpointable for Pearl {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let counters = self.counters();
        let counters = read_counters(&mut self.device, &counters)?;
        let state = PearlState {
            counters,
            env_rng: self.stepper.env_rng.clone(),
            episodes: self.episodes,
            updates: self.updates,
            draws: self.draws.clone(),
            transitions: if with_buffers { self.buffers.len() } else { 0 },
        };
        let mut s = Snapshot::new(&state)?;
        let params = self.params();
        save_params(&mut self.device, &mut s, &params)?;
        if with_buffers {
            self.buffers.save(&mut self.device, &mut s)?;
        }
        Ok(s)
    }
}

impl Pearl {
    /// A new agent from `config.run.seed`, or as `ckpt` left it.
    pub fn new(config: &PearlConfig, mut device: Device, ckpt: Option<&Checkpoint>) -> Result<Pearl> {
        let seed = config.run.seed;
        let task = config.task()?;
        let env_config = config.online.env_config(task)?;
        crate::algo::evaluation::check_env(task, &env_config)?;
        let p = &config.pearl;
        let (o, a) = (task.obs_dim(), task.act_dim());
        let nets = PearlNets::new(&mut device, p, o, a, seed)?;
        let buffers =
            TaskBuffers::new(&mut device, &env_config.perturbation, config.online.total_steps as usize, o, a)?;
        let batch = UpdateBatch::new(&mut device, "pearl.update", &nets, p)?;
        let step = PearlStep::new(&mut device, "pearl.update", &nets, p, &batch, seed)?;
        let update = device.program("pearl.update", |b| {
            batch.record(b, &buffers.buffer)?;
            step.record(b, &nets, &batch)
        })?;
        let acting = PearlActing::new(&mut device, seed)?;
        let stepper = Stepper::new(Env::new(task, &env_config, seed, 0)?);
        let mut job = Pearl {
            device,
            task,
            config: p.clone(),
            nets,
            step,
            batch,
            buffers,
            acting,
            stepper,
            draws: HostStream::new(seed, "pearl.draws"),
            update,
            episode_task: 0,
            episodes: 0,
            updates: 0,
        };
        if let Some(c) = ckpt {
            job.restore(c)?;
        }
        Ok(job)
    }

    fn params(&self) -> Vec<Param> {
        self.nets.params().cloned().collect()
    }

    fn counters(&self) -> Vec<Tensor> {
        let mut c = self.nets.counters().to_vec();
        c.push(self.acting.counter);
        c
    }

    fn restore(&mut self, ckpt: &Checkpoint) -> Result<()> {
        let state: PearlState = ckpt.state()?;
        let (params, counters) = (self.params(), self.counters());
        load_params(&mut self.device, ckpt, &params)?;
        write_counters(&mut self.device, &counters, &state.counters)?;
        self.stepper.env_rng = state.env_rng;
        (self.episodes, self.updates, self.draws) = (state.episodes, state.updates, state.draws);
        if ckpt.has_buffers() {
            self.buffers.restore(&mut self.device, ckpt, state.transitions)?;
        }
        Ok(())
    }

    /// Starts a training episode: a new MDP from the shared stepper, and its task id.
    pub fn begin_episode(&mut self) -> Result<()> {
        self.stepper.reset();
        self.episode_task = self.buffers.task_of(&self.stepper.env.perturbation())?;
        Ok(())
    }

    /// One training step: the action at a z drawn from the episode's posterior (the prior before
    /// `initial_steps` steps, `steps_before` counting those already taken), then the environment step.
    pub fn env_step(&mut self, steps_before: u64) -> Result<crate::env::StepInfo> {
        let (o, a) = (self.task.obs_dim(), self.task.act_dim());
        let mut context = vec![0.0; PearlSection::context_dim(o, a)];
        let with_context = steps_before >= self.config.initial_steps && !self.stepper.episode.is_empty();
        if with_context {
            last_context(&self.stepper.episode, &mut context);
        }
        let flag = [f32::from(u8::from(with_context))];
        let obs = self.stepper.obs().to_vec();
        let action = self.acting.act(&mut self.device, &self.nets, (&obs, &context, &flag), false)?;
        self.stepper.step(&action)
    }

    /// Ends the training episode: its transitions join its task, then the updates due after `step`
    /// environment steps. Returns whether any update ran.
    pub fn end_episode(&mut self, step: u64) -> Result<bool> {
        let (_, episode) = self.stepper.finish();
        self.buffers.push_episode(&mut self.device, self.episode_task, &episode)?;
        self.episodes += 1;
        let eligible = self.buffers.eligible(self.config.context_batch);
        if step < self.config.initial_steps || eligible.is_empty() {
            return Ok(false);
        }
        let due = ((step - self.config.initial_steps) as f64 * self.config.updates_per_step) as u64;
        let ran = due > self.updates;
        while self.updates < due {
            self.update(&eligible)?;
        }
        Ok(ran)
    }

    /// Queues one update on tasks drawn among `eligible` (uploads of its index tables, one
    /// submission, nothing read back).
    pub fn update(&mut self, eligible: &[usize]) -> Result<()> {
        let c = &self.config;
        let draw = self.buffers.draw(&mut self.draws, eligible, (c.meta_batch, c.batch, c.context_batch));
        self.device.write_u32(self.batch.rl.index, &draw.rl)?;
        self.device.write_u32(self.batch.context.index, &draw.context)?;
        self.device.run(&self.update)?;
        self.updates += 1;
        Ok(())
    }
}

/// Writes (s, a, r, s') of the last transition of `episode` into `context`.
fn last_context(episode: &crate::algo::replay::Transitions, context: &mut [f32]) {
    let n = episode.len();
    let (o, a) = (episode.obs.len() / n, episode.action.len() / n);
    context[..o].copy_from_slice(&episode.obs[(n - 1) * o..]);
    context[o..o + a].copy_from_slice(&episode.action[(n - 1) * a..]);
    context[o + a] = episode.reward[n - 1];
    context[o + a + 1..].copy_from_slice(&episode.next_obs[(n - 1) * o..]);
}

impl Evaluable for Pearl {
    fn task(&self) -> Task {
        self.task
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn has_offline_policy(&self) -> bool {
        false
    }

    /// `episodes` deterministic episodes (posterior means, each environment's posterior restarted
    /// at its episode's first step) under `env_config`, seeded with `seed`. PEARL has no offline
    /// policy: `Policy::Offline` is an error.
    fn evaluate_in(
        &mut self,
        policy: Policy,
        env_config: &EnvConfig,
        seed: u64,
        episodes: usize,
    ) -> Result<Vec<EpisodeSummary>> {
        if policy == Policy::Offline {
            return Err(Error::Input(
                "PEARL trains from scratch online: its runs have no offline policy to evaluate; evaluate the online policy".into(),
            ));
        }
        let (o, a) = (self.task.obs_dim(), self.task.act_dim());
        let width = PearlSection::context_dim(o, a);
        let (device, task, acting, nets) = (&mut self.device, self.task, &mut self.acting, &self.nets);
        // Each environment's previous observation and action: with its last reward and the current
        // observation they make the transition its posterior takes in.
        let mut previous: Vec<(Vec<f32>, Vec<f32>)> = vec![(vec![0.0; o], vec![0.0; a]); episodes];
        let (mut context, mut flag) = (vec![0.0; episodes * width], vec![0.0; episodes]);
        run_episodes(device, task, env_config, seed, episodes, |d, obs, steps, rewards| {
            for (e, (prev_obs, prev_action)) in previous.iter().enumerate() {
                let row = &mut context[e * width..(e + 1) * width];
                row[..o].copy_from_slice(prev_obs);
                row[o..o + a].copy_from_slice(prev_action);
                row[o + a] = rewards[e];
                row[o + a + 1..].copy_from_slice(&obs[e * o..(e + 1) * o]);
                flag[e] = f32::from(u8::from(steps[e] > 0));
            }
            let actions = acting.act(d, nets, (obs, &context, &flag), true)?;
            for (e, (prev_obs, prev_action)) in previous.iter_mut().enumerate() {
                prev_obs.copy_from_slice(&obs[e * o..(e + 1) * o]);
                prev_action.copy_from_slice(&actions[e * a..(e + 1) * a]);
            }
            Ok(actions)
        })
    }
}

impl OnlineJob for Pearl {
    fn episodes(&self) -> u64 {
        self.episodes
    }

    fn begin_episode(&mut self) -> Result<()> {
        Pearl::begin_episode(self)
    }

    fn train_step(&mut self, step: u64, _log: bool, _values: &mut Vec<(Metric, f64)>) -> Result<StepInfo> {
        self.env_step(step)
    }

    fn end_episode_values(&mut self, values: &mut Vec<(Metric, f64)>) -> Result<()> {
        values.extend(episode_values(&self.stepper.env.episode_summary()));
        Ok(())
    }

    /// The episode's transitions join their MDP's rows, then the updates due (their losses: a
    /// second log row at the episode's last step).
    fn store_episode(&mut self, step: u64, values: &mut Vec<(Metric, f64)>) -> Result<()> {
        if self.end_episode(step)? {
            let m = self.step.metrics(&mut self.device)?;
            values.extend([
                (LOSS_CRITIC, f64::from(m.q_loss)),
                (LOSS_VALUE, f64::from(m.v_loss)),
                (LOSS_ACTOR, f64::from(m.policy_loss)),
                (LOSS_KL, f64::from(m.kl)),
                (Q_MEAN, f64::from(m.q)),
            ]);
        }
        Ok(())
    }
}

/// Runs the PEARL job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    run_job(args, &[LOSS_CRITIC, LOSS_VALUE, LOSS_ACTOR, LOSS_KL, Q_MEAN], body)
}

/// The job in an open run, from `ckpt` if there is one; checkpoints at episode ends, a signal
/// mid-episode or in an evaluation stops at the next environment step (`Error::Stopped`).
fn body(run: &mut Run<PearlConfig>, ckpt: Option<&Checkpoint>) -> Result<(u64, Pearl)> {
    let config = run.config().clone();
    let device = crate::algo::open_device(run)?;
    let mut job = Pearl::new(&config, device, ckpt)?;
    let o = &config.online;
    run.begin(o.total_steps);
    let seed = config.run.seed;
    if run.start_step() == 0 {
        let (_, values) = evaluate_start(run, &mut job, Policy::Online, o, seed)?;
        run.log(0, &values)?;
        run.println(&format!("untrained policy under `{}`: normalised score {:.1}", o.perturbation, values[1].1));
    }
    let step = train(run, &mut job, o, seed)?;
    Ok((step, job))
}
