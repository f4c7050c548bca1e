//! The ReLCE online job (SPEC §7.6 with the Decisions): a trained COMBO policy, frozen, corrected by
//! a residual SAC agent that sees a context encoder's latent, in environments whose dynamics are
//! drawn anew at every episode.
//!
//! 1. Step 0: the offline policy alone, 10 deterministic episodes in the perturbed evaluation
//!    environments (`eval.csv` rows at step 0: the baseline ReLCE must beat).
//! 2. Warm-up: `warmup_episodes` episodes of the stochastic offline policy, stored as trajectories,
//!    counted in the step budget; no updates.
//! 3. Then every episode: the offline action alone for its first H steps, afterwards
//!    a = w·a_off + (1 − w)·a_res with a_res sampled at [s, a_off, z(last H states and actions)];
//!    after every environment step one encoder update and one residual update on the same 64 items
//!    (one device program). Finished episodes enter the trajectory buffer. Items come only from
//!    episodes of at least H steps, whose windows have a real context (see `trajectory`): until one
//!    is stored, steps run without updates (the job says so once).
//! 4. Every `eval_every` steps (and at the last): 10 deterministic episodes, perturbed. The state at
//!    the best of these evaluations so far is kept in `best/` (networks, no buffers), since they fall
//!    mid-episode, between checkpoints.
//!
//! The job's state is restorable at episode ends, so checkpoints happen there: the networks, Adam
//! moments and counters, the random streams, the environment's streams before its next reset, and the
//! trajectory buffer. A resumed run continues exactly (the final checkpoint, taken wherever the budget
//! ran out, only ends the run). A stop signal at an episode end checkpoints; one mid-episode or in an
//! evaluation stops at the next environment step without one (`Error::Stopped`, naming the last).
//! `progress.csv` has one row per logged step: the losses, evaluation and finished episode of a step.

pub mod encoder;
pub mod residual;
pub mod trajectory;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::algo::Dims;
use crate::algo::combo::ComboConfig;
use crate::algo::combo::offline::OfflineConfig;
use crate::algo::evaluation::run_episodes;
use crate::algo::online::{
    Evaluable, OfflineRun, OfflineSection, OnlineJob, Policy, Protocol, episode_values, evaluate_start, run_job, train,
};
use crate::algo::relce::encoder::EncoderConfig;
use crate::algo::relce::residual::{ResidualAgent, ResidualConfig};
use crate::algo::relce::trajectory::{Episode, TrajectoryBuffer};
use crate::algo::sac::Acting;
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::Device;
use crate::compute::rng::HostStream;
use crate::data::Dataset;
use crate::env::{Env, EnvConfig, EnvRngState, EpisodeSummary, StepInfo, Task};
use crate::error::Result;
use crate::run::names::{
    ALPHA, LOSS_ACTOR, LOSS_CONSISTENCY, LOSS_CRITIC, LOSS_ENCODER, LOSS_ENCODER_ONE_STEP, LOSS_ENCODER_ROLLOUT, Q_MEAN,
};
use crate::run::{
    Checkpoint, Checkpointable, Metric, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, Validate, Validator,
};

/// The ReLCE job's config: `[run]`, `[offline]`, `[encoder]`, `[residual]`, `[online]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RelceConfig {
    /// The common run section; `run.task` names the dataset the offline agent learnt from.
    pub run: RunSection,
    /// `[offline]`: the COMBO run whose policy is corrected (the dataset's Δs statistics normalise
    /// the decoder).
    pub offline: OfflineSection,
    /// `[encoder]`: the context encoder, decoder and their loss (SPEC §7.1–§7.3, §7.7); its `batch`
    /// is also the residual agent's.
    #[serde(default)]
    pub encoder: EncoderConfig,
    /// `[residual]`: the residual SAC agent (SPEC §7.5, §7.7).
    #[serde(default)]
    pub residual: ResidualConfig,
    #[serde(default)]
    pub online: OnlineSection,
}

/// `[online]`: the interaction schedule (SPEC §7.6, Decisions 2–4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineSection {
    /// Environment steps in all, warm-up included (steps, ≥ 1).
    pub total_steps: u64,
    /// Episodes of the stochastic offline policy before learning (count, ≥ 1: updates sample from
    /// the stored episodes).
    pub warmup_episodes: u64,
    /// Episodes the trajectory buffer keeps (count, ≥ 1).
    pub buffer_episodes: usize,
    /// Steps between evaluations (steps, ≥ 1).
    pub eval_every: u64,
    /// Deterministic episodes per evaluation (count, 1..=100).
    pub eval_episodes: usize,
    /// Dynamics of training and evaluation episodes: `random` (the task's training distribution),
    /// `nominal`, or fixed ratios such as `mass=1.5,damping=0.8`.
    pub perturbation: String,
    /// Deterministic episodes of the final evaluation over the training MDPs (count, 0..=1000, 0:
    /// none; see [`Protocol::final_episodes`]).
    pub final_episodes: usize,
}

impl Default for OnlineSection {
    /// The shared protocol's schedule ([`Protocol`]), 20 warm-up episodes, 1000 stored episodes.
    fn default() -> Self {
        let Protocol { total_steps, eval_every, eval_episodes, perturbation, final_episodes } = Protocol::default();
        OnlineSection {
            total_steps,
            warmup_episodes: 20,
            buffer_episodes: TrajectoryBuffer::DEFAULT_CAPACITY,
            eval_every,
            eval_episodes,
            perturbation,
            final_episodes,
        }
    }
}

impl OnlineSection {
    /// The shared protocol's keys of this section (the schedule the episode loop runs).
    pub fn protocol(&self) -> Protocol {
        Protocol {
            total_steps: self.total_steps,
            eval_every: self.eval_every,
            eval_episodes: self.eval_episodes,
            perturbation: self.perturbation.clone(),
            final_episodes: self.final_episodes,
        }
    }
}

impl RunConfig for RelceConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        v.rule("offline.run_dir", !self.offline.run_dir.as_os_str().is_empty(), "expected the COMBO run's directory");
        v.section("encoder", &self.encoder);
        v.section("residual", &self.residual);
        v.section("online", &self.online);
    }
}

impl Validate for OnlineSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("total_steps", self.total_steps >= 1, "expected ≥ 1 step");
        v.rule("warmup_episodes", self.warmup_episodes >= 1, "expected ≥ 1 episode");
        v.rule("buffer_episodes", self.buffer_episodes >= 1, "expected ≥ 1 episode");
        v.rule("eval_every", self.eval_every >= 1, "expected ≥ 1 step");
        v.in_range("eval_episodes", self.eval_episodes, 1, 100);
        v.in_range("final_episodes", self.final_episodes, 0, 1000);
    }
}

// -------------------------------------------------------------------------------------------------
// The offline run this job starts from
// -------------------------------------------------------------------------------------------------

/// What the job takes from the offline run: its task, its actor's layout and checkpoint, and the
/// dataset's Δs statistics.
pub struct OfflineSource {
    pub task: Task,
    pub combo: ComboConfig,
    pub checkpoint: PathBuf,
    pub delta_mean: Vec<f32>,
    pub delta_std: Vec<f32>,
}

impl OfflineSource {
    /// Reads `<dir>/config.toml`, finds the newest checkpoint and computes the dataset's Δs statistics.
    pub fn open(dir: &Path) -> Result<OfflineSource> {
        let OfflineRun { config: offline, checkpoint } = OfflineRun::<OfflineConfig>::open(dir, "offline")?;
        let task = offline.task();
        let dataset = Dataset::load(&offline.dataset_path()?, Some(task))?;
        let deltas: Vec<f32> =
            dataset.next_observations.data.iter().zip(&dataset.observations.data).map(|(n, s)| n - s).collect();
        let stats = crate::algo::combo::dynamics::Scaler::fit_unbiased(&deltas, task.obs_dim());
        Ok(OfflineSource {
            task,
            combo: offline.combo.clone().with_dims(Dims::of(task)),
            checkpoint,
            delta_mean: stats.mean,
            delta_std: stats.std,
        })
    }
}

impl RelceConfig {
    /// The environments' dynamics: training and evaluation episodes draw from the same spec.
    pub fn env_config(&self, task: Task) -> Result<EnvConfig> {
        crate::algo::online::env_config(&self.online.perturbation, task)
    }
}

// -------------------------------------------------------------------------------------------------
// Contexts: the last H states and actions of an episode
// -------------------------------------------------------------------------------------------------

/// The last H (state, action) pairs of one episode, oldest first; zeros stand in before H steps
/// (when the offline action is executed and the latent is not used).
#[derive(Clone, Debug)]
pub struct Context {
    h: usize,
    /// Pairs held (≤ H), and their states and actions back to back, oldest first: ring buffers
    /// that stop growing once H pairs were pushed.
    len: usize,
    states: VecDeque<f32>,
    actions: VecDeque<f32>,
}

impl Context {
    pub fn new(h: usize) -> Self {
        Context { h, len: 0, states: VecDeque::new(), actions: VecDeque::new() }
    }

    pub fn clear(&mut self) {
        self.len = 0;
        self.states.clear();
        self.actions.clear();
    }

    /// Steps seen, capped at H.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, state: &[f32], action: &[f32]) {
        if self.len == self.h {
            self.states.drain(..state.len());
            self.actions.drain(..action.len());
        } else {
            self.len += 1;
        }
        self.states.extend(state);
        self.actions.extend(action);
    }

    /// Appends the window to `states` (H × obs) and `actions` (H × act), zero-filled before H steps.
    pub fn extend_into(&self, (obs_dim, act_dim): (usize, usize), states: &mut Vec<f32>, actions: &mut Vec<f32>) {
        let missing = self.h - self.len;
        states.extend(std::iter::repeat_n(0.0, missing * obs_dim).chain(self.states.iter().copied()));
        actions.extend(std::iter::repeat_n(0.0, missing * act_dim).chain(self.actions.iter().copied()));
    }
}

/// The executed actions of `rows` environments from the agent's [a_off | a] rows: the offline
/// action while an environment's episode has fewer than H steps, the mixed one afterwards.
pub fn chosen_actions(out: &[f32], act_dim: usize, contexts: &[&Context], h: usize) -> Vec<f32> {
    out.chunks(2 * act_dim)
        .zip(contexts)
        .flat_map(|(row, c)| if c.len() < h { &row[..act_dim] } else { &row[act_dim..] }.iter().copied())
        .collect()
}

/// The training environment and the episode in progress: what one environment step of ReLCE does
/// between two updates (shared with `bench relce-step`).
pub struct Interaction {
    pub env: Env,
    /// The environment's streams before the next reset (checkpointed at episode ends).
    pub env_rng: EnvRngState,
    episode: Episode,
    context: Context,
    obs64: Vec<f64>,
    action64: Vec<f64>,
    ctx_states: Vec<f32>,
    ctx_actions: Vec<f32>,
}

impl Interaction {
    /// `env` before its first reset, with an H-step context.
    pub fn new(env: Env, h: usize) -> Self {
        let (o, a) = (env.task().obs_dim(), env.task().act_dim());
        Interaction {
            env_rng: env.rng_state().clone(),
            env,
            episode: Episode { states: Vec::new(), actions: Vec::new(), rewards: Vec::new(), terminated: false },
            context: Context::new(h),
            obs64: vec![0.0; o],
            action64: Vec::with_capacity(a),
            ctx_states: Vec::with_capacity(h * o),
            ctx_actions: Vec::with_capacity(h * a),
        }
    }

    /// Starts an episode from the saved streams (a new perturbation and initial state).
    pub fn reset(&mut self) {
        self.env.set_rng_state(self.env_rng.clone());
        let first = self.env.reset();
        let e = &mut self.episode;
        e.states.clear();
        e.actions.clear();
        e.rewards.clear();
        e.states.extend(first.iter().map(|&v| v as f32));
        e.terminated = false;
        self.context.clear();
    }

    /// One environment step: during the warm-up the offline policy's sample, afterwards the offline
    /// action for the first H steps and the mixed ReLCE action (residual sampled) from then on.
    pub fn step(
        &mut self,
        device: &mut Device,
        agent: &mut ResidualAgent,
        offline_acting: &mut Acting,
        warmup: bool,
    ) -> Result<crate::env::StepInfo> {
        let (o, a) = (self.obs64.len(), agent.offline.act_dim);
        let h = agent.encoder.config.context;
        let obs = &self.episode.states[self.episode.states.len() - o..];
        let action = if warmup {
            offline_acting.act(device, &agent.offline, obs, false)?
        } else {
            self.ctx_states.clear();
            self.ctx_actions.clear();
            self.context.extend_into((o, a), &mut self.ctx_states, &mut self.ctx_actions);
            let out = agent.act(device, obs, (&self.ctx_states, &self.ctx_actions), false)?;
            chosen_actions(&out, a, &[&self.context], h)
        };
        self.context.push(obs, &action);
        self.action64.clear();
        self.action64.extend(action.iter().map(|&v| f64::from(v)));
        let info = self.env.step_into(&self.action64, &mut self.obs64)?;
        let e = &mut self.episode;
        e.actions.extend_from_slice(&action);
        e.rewards.push(info.reward as f32);
        e.states.extend(self.obs64.iter().map(|&v| v as f32));
        e.terminated = info.terminated;
        Ok(info)
    }

    /// The episode that just ended (the environment's streams are kept for the next reset).
    pub fn finish(&mut self) -> Episode {
        self.env_rng = self.env.rng_state().clone();
        let empty = Episode { states: Vec::new(), actions: Vec::new(), rewards: Vec::new(), terminated: false };
        std::mem::replace(&mut self.episode, empty)
    }
}

// -------------------------------------------------------------------------------------------------
// The job
// -------------------------------------------------------------------------------------------------

/// The agent with its trajectory buffer, training environment and streams.
pub struct Relce {
    pub device: Device,
    pub task: Task,
    pub agent: ResidualAgent,
    /// The offline actor's acting programs: stochastic for the warm-up, deterministic for step 0.
    pub offline_acting: Acting,
    pub trajectories: TrajectoryBuffer,
    /// Draws the items of every update.
    pub items: HostStream,
    pub interaction: Interaction,
    episodes: u64,
    /// Episodes of the offline policy before learning (`online.warmup_episodes`).
    warmup_episodes: u64,
    /// Whether the episode in progress is a warm-up episode.
    warmup: bool,
    /// Whether the run was told that updates wait for a long enough episode (and the line to tell it).
    said_updates_wait: bool,
    note: Option<String>,
}

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RelceState {
    /// `ResidualAgent::counters`, then the offline acting counter.
    counters: Vec<u32>,
    window_stream: HostStream,
    items: HostStream,
    env_rng: EnvRngState,
    episodes: u64,
    /// Steps of each stored episode and whether the task ended it (oldest first).
    lengths: Vec<usize>,
    terminated: Vec<bool>,
}

const TRAJECTORIES: &str = "trajectories";

impl Checkpointable for Relce {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let mut counters = read_counters(&mut self.device, &self.agent.counters())?;
        counters.extend(read_counters(&mut self.device, &[self.offline_acting.counter])?);
        let stored: Vec<&Episode> = if with_buffers { self.trajectories.episodes().collect() } else { Vec::new() };
        let state = RelceState {
            counters,
            window_stream: self.agent.encoder.window_stream.clone(),
            items: self.items.clone(),
            env_rng: self.interaction.env_rng.clone(),
            episodes: self.episodes,
            lengths: stored.iter().map(|e| e.len()).collect(),
            terminated: stored.iter().map(|e| e.terminated).collect(),
        };
        let mut s = Snapshot::new(&state)?;
        let params: Vec<_> = self.agent.params().cloned().collect();
        save_params(&mut self.device, &mut s, &params)?;
        if with_buffers {
            let (o, a) = (self.task.obs_dim(), self.task.act_dim());
            let steps: usize = state.lengths.iter().sum();
            let cat = |f: fn(&Episode) -> &[f32]| stored.iter().flat_map(|e| f(e).iter().copied()).collect::<Vec<_>>();
            s.buffer(format!("{TRAJECTORIES}.states"), &[steps + stored.len(), o], &cat(|e| &e.states));
            s.buffer(format!("{TRAJECTORIES}.actions"), &[steps, a], &cat(|e| &e.actions));
            s.buffer(format!("{TRAJECTORIES}.rewards"), &[steps], &cat(|e| &e.rewards));
        }
        Ok(s)
    }
}

impl Relce {
    /// The agent around the offline run's actor, with a fresh encoder and residual networks
    /// (from `seed`), or as `ckpt` left them.
    pub fn new(config: &RelceConfig, mut device: Device, ckpt: Option<&Checkpoint>) -> Result<Relce> {
        let seed = config.run.seed;
        let source = OfflineSource::open(&config.offline.run_dir)?;
        let task = source.task;
        let offline = ResidualAgent::offline_actor(&mut device, &source.combo.sac_config())?;
        let offline_ckpt = Checkpoint::load(&source.checkpoint)?;
        load_params(&mut device, &offline_ckpt, offline.mlp.params())?;
        let encoder = config.encoder.init(&mut device, Dims::of(task), source.delta_mean, source.delta_std, seed)?;
        let agent = ResidualAgent::new(&mut device, config.residual.clone(), offline, encoder, seed)?;
        let offline_acting = Acting::new(&mut device, "offline.act", seed, "relce.noise.warmup")?;
        let env_config = config.env_config(task)?;
        let h = config.encoder.context;
        let interaction = Interaction::new(Env::new(task, &env_config, seed, 0)?, h);
        let mut job = Relce {
            device,
            task,
            agent,
            offline_acting,
            trajectories: TrajectoryBuffer::new(task.obs_dim(), task.act_dim(), config.online.buffer_episodes),
            items: HostStream::new(seed, "relce.items"),
            interaction,
            episodes: 0,
            warmup_episodes: config.online.warmup_episodes,
            warmup: false,
            said_updates_wait: false,
            note: None,
        };
        if let Some(c) = ckpt {
            job.restore(c)?;
        }
        Ok(job)
    }

    fn restore(&mut self, ckpt: &Checkpoint) -> Result<()> {
        let state: RelceState = ckpt.state()?;
        let params: Vec<_> = self.agent.params().cloned().collect();
        load_params(&mut self.device, ckpt, &params)?;
        let mut tensors = self.agent.counters().to_vec();
        tensors.push(self.offline_acting.counter);
        write_counters(&mut self.device, &tensors, &state.counters)?;
        self.agent.encoder.window_stream = state.window_stream;
        self.items = state.items;
        self.interaction.env_rng = state.env_rng;
        self.episodes = state.episodes;
        if ckpt.has_buffers() && !state.lengths.is_empty() {
            let (o, a) = (self.task.obs_dim(), self.task.act_dim());
            let steps: usize = state.lengths.iter().sum();
            let n = state.lengths.len();
            let states = ckpt.buffer(&format!("{TRAJECTORIES}.states"), &[steps + n, o])?;
            let actions = ckpt.buffer(&format!("{TRAJECTORIES}.actions"), &[steps, a])?;
            let rewards = ckpt.buffer(&format!("{TRAJECTORIES}.rewards"), &[steps])?;
            let (mut s0, mut t0) = (0, 0);
            for (&t, &terminated) in state.lengths.iter().zip(&state.terminated) {
                self.trajectories.push(Episode {
                    states: states[s0 * o..(s0 + t + 1) * o].to_vec(),
                    actions: actions[t0 * a..(t0 + t) * a].to_vec(),
                    rewards: rewards[t0..t0 + t].to_vec(),
                    terminated,
                })?;
                s0 += t + 1;
                t0 += t;
            }
        }
        Ok(())
    }
}

impl Evaluable for Relce {
    fn task(&self) -> Task {
        self.task
    }

    fn device(&self) -> &Device {
        &self.device
    }

    /// `Policy::Online` is ReLCE: the offline action for H steps, then the mix with the residual's
    /// deterministic action.
    fn evaluate_in(
        &mut self,
        policy: Policy,
        env_config: &EnvConfig,
        seed: u64,
        episodes: usize,
    ) -> Result<Vec<EpisodeSummary>> {
        if policy == Policy::Offline {
            let (acting, actor) = (&mut self.offline_acting, &self.agent.offline);
            return run_episodes(&mut self.device, self.task, env_config, seed, episodes, |d, obs, _, _| {
                acting.act(d, actor, obs, true)
            });
        }
        let (o, a, h) = (self.task.obs_dim(), self.task.act_dim(), self.agent.encoder.config.context);
        let mut contexts = vec![Context::new(h); episodes];
        let agent = &mut self.agent;
        let (mut states, mut actions) = (Vec::new(), Vec::new());
        run_episodes(&mut self.device, self.task, env_config, seed, episodes, |d, obs, steps, _| {
            states.clear();
            actions.clear();
            for (c, &t) in contexts.iter_mut().zip(steps) {
                if t == 0 {
                    c.clear();
                }
                c.extend_into((o, a), &mut states, &mut actions);
            }
            let out = agent.act(d, obs, (&states, &actions), true)?;
            let refs: Vec<&Context> = contexts.iter().collect();
            let chosen = chosen_actions(&out, a, &refs, h);
            for ((c, s), act) in contexts.iter_mut().zip(obs.chunks(o)).zip(chosen.chunks(a)) {
                c.push(s, act);
            }
            Ok(chosen)
        })
    }
}

impl OnlineJob for Relce {
    fn episodes(&self) -> u64 {
        self.episodes
    }

    fn begin_episode(&mut self) -> Result<()> {
        self.interaction.reset();
        self.warmup = self.episodes < self.warmup_episodes;
        Ok(())
    }

    /// The step (the stochastic offline policy during the warm-up, ReLCE after it), then the
    /// encoder and residual update on items of the stored episodes, once one is long enough.
    fn train_step(&mut self, _step: u64, log: bool, values: &mut Vec<(Metric, f64)>) -> Result<StepInfo> {
        let c = &self.agent.encoder.config;
        let (batch, windows, window) = (c.batch, c.windows, (c.context, c.horizon));
        let info = self.interaction.step(&mut self.device, &mut self.agent, &mut self.offline_acting, self.warmup)?;
        let items = if self.warmup { None } else { self.trajectories.sample(&mut self.items, batch, windows, window) };
        if !self.warmup && items.is_none() && !self.said_updates_wait {
            self.note = Some(format!(
                "updates wait for an episode of at least H = {} steps (encoder.context): none is stored yet",
                window.0
            ));
            self.said_updates_wait = true;
        }
        if let Some(items) = items {
            self.agent.update(&mut self.device, &items)?;
            if log {
                let e = self.agent.encoder.metrics(&mut self.device)?;
                let m = self.agent.metrics(&mut self.device)?;
                values.extend([
                    (LOSS_ENCODER, f64::from(e.total)),
                    (LOSS_ENCODER_ONE_STEP, f64::from(e.one_step)),
                    (LOSS_ENCODER_ROLLOUT, f64::from(e.rollout)),
                    (LOSS_CONSISTENCY, f64::from(e.consistency)),
                    (LOSS_CRITIC, f64::from(m.critic_loss)),
                    (LOSS_ACTOR, f64::from(m.actor_loss)),
                    (ALPHA, f64::from(m.alpha)),
                    (Q_MEAN, f64::from(m.q)),
                ]);
            }
        }
        Ok(info)
    }

    fn take_note(&mut self) -> Option<String> {
        self.note.take()
    }

    fn end_episode_values(&mut self, values: &mut Vec<(Metric, f64)>) -> Result<()> {
        values.extend(episode_values(&self.interaction.env.episode_summary()));
        Ok(())
    }

    fn store_episode(&mut self, _step: u64, _values: &mut Vec<(Metric, f64)>) -> Result<()> {
        self.trajectories.push(self.interaction.finish())?;
        self.episodes += 1;
        Ok(())
    }
}

/// Runs the ReLCE job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    let metrics = [
        LOSS_ENCODER,
        LOSS_ENCODER_ONE_STEP,
        LOSS_ENCODER_ROLLOUT,
        LOSS_CONSISTENCY,
        LOSS_CRITIC,
        LOSS_ACTOR,
        ALPHA,
        Q_MEAN,
    ];
    run_job(args, &metrics, body)
}

/// The job in an open run, from the checkpoint `ckpt` if there is one; returns the last step and the
/// job, for the final checkpoint. Device, offline run (config, checkpoint, dataset) and the MuJoCo
/// model are all opened by [`Relce::new`], before the first step. Checkpoints happen at episode ends
/// ([`Run::end_step`]); a signal in a phase between them (the step-0 evaluation, an episode's steps,
/// an evaluation) stops at the next environment step with `Error::Stopped`, and a resume continues
/// from the last checkpoint. Every step's values (losses, evaluation, episode) share one log row.
fn body(run: &mut Run<RelceConfig>, ckpt: Option<&Checkpoint>) -> Result<(u64, Relce)> {
    let config = run.config().clone();
    let device = crate::algo::open_device(run)?;
    let mut job = Relce::new(&config, device, ckpt)?;
    let task = job.task;
    let (o, protocol, seed) = (&config.online, config.online.protocol(), config.run.seed);
    run.begin(o.total_steps);
    if run.start_step() == 0 {
        let (episodes, values) = evaluate_start(run, &mut job, Policy::Offline, &protocol, seed)?;
        run.log(0, &values)?;
        let score =
            task.normalized_score(episodes.iter().map(|e| e.episode_return).sum::<f64>() / episodes.len() as f64);
        run.println(&format!("offline policy alone under `{}`: normalised score {score:.1}", o.perturbation));
    }
    let step = train(run, &mut job, &protocol, seed)?;
    Ok((step, job))
}
