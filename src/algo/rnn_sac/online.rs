//! The two recurrent SAC jobs (SPEC §8.4 with the shared protocol of `algo::online`):
//! `relce-gpu rnn-sac` trains the recurrent agent from scratch; `relce-gpu residual-rnn-sac` trains
//! it as the residual on a finished COMBO run's frozen actor, a = w·a_off + (1 − w)·a_res
//! (`[residual] offline_weight` w = 0.75, as ReLCE), its observation then [o, a_off(o)]
//! everywhere (stored in the buffer, not recomputed), its training action reconstructed from the
//! executed one (`relce::residual::record_residual_action`).
//!
//! 1. Step 0: the starting policy (RNN SAC: the untrained agent; residual: COMBO alone),
//!    `online.eval_episodes` deterministic episodes in the perturbed evaluation environments.
//! 2. Episodes: the first `rnn_sac.initial_episodes` act uniformly at random in [−1, 1] (the
//!    residual agent: a random residual mixed with a_off); later ones sample the recurrent policy,
//!    its GRU state restarting at each episode. A finished episode joins the sequence buffer whole;
//!    from the last random episode on, each is followed by round(UTD × env steps) − updates done
//!    updates (`RnnSacConfig::updates_owed`), one device program each.
//! 3. Every `online.eval_every` steps and at the last: deterministic episodes of the online
//!    policy (GRU state and previous action restarting at each evaluation episode); `best/` keeps
//!    the state at the best evaluation.
//!
//! Checkpoints at episode ends hold the networks (values and Adam moments), the counters, the host
//! streams (sub-sequence draws, random actions), the environment's streams before its next reset and
//! the sequence buffer; the residual job also the COMBO actor. A resumed run continues exactly.

use serde::{Deserialize, Serialize};

use super::sequence::Episode;
use super::{RecurrentActing, RnnSac, RnnSacConfig, push_input};
use crate::algo::Dims;
use crate::algo::combo::offline::OfflineConfig;
use crate::algo::evaluation::run_episodes;
use crate::algo::online::{
    Evaluable, OfflineRun, OfflineSection, OnlineJob, Policy, Protocol, Stepper, episode_values, evaluate_start,
    run_job, train,
};
use crate::algo::relce::residual::{ResidualAgent, mix_actions};
use crate::algo::sac::{Acting, Actor};
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::rng::HostStream;
use crate::compute::{Device, Tensor};
use crate::env::{Env, EnvConfig, EnvRngState, EpisodeSummary, StepInfo, Task};
use crate::error::{Error, Result};
use crate::nn::Param;
use crate::run::names::{ALPHA, LOSS_ACTOR, LOSS_CRITIC, Q_MEAN};
use crate::run::{
    Checkpoint, Checkpointable, Metric, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, Validate, Validator,
};

/// The RNN SAC job's config: `[run]` (`run.task` the environment, e.g. `hopper`, or a dataset task
/// name such as `hopper-medium-replay`), `[online]`, `[rnn_sac]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RnnSacJobConfig {
    pub run: RunSection,
    #[serde(default)]
    pub online: Protocol,
    #[serde(default)]
    pub rnn_sac: RnnSacConfig,
}

/// The Residual RNN SAC job's config: `[run]`, `[offline]` (a finished COMBO run), `[online]`,
/// `[rnn_sac]`, `[residual]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResidualRnnSacConfig {
    pub run: RunSection,
    pub offline: OfflineSection,
    #[serde(default)]
    pub online: Protocol,
    #[serde(default)]
    pub rnn_sac: RnnSacConfig,
    #[serde(default)]
    pub residual: ResidualSection,
}

/// `[residual]`: how the residual action mixes with the offline one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResidualSection {
    /// w: the executed action is w·a_off + (1 − w)·a_res (in [0, 1); 0.75, ReLCE's mixing).
    pub offline_weight: f32,
}

impl Default for ResidualSection {
    fn default() -> Self {
        ResidualSection { offline_weight: 0.75 }
    }
}

impl Validate for ResidualSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("offline_weight", (0.0..1.0).contains(&self.offline_weight), "expected a weight in [0, 1)");
    }
}

/// The environment task of `run.task`: a task name, or a dataset task name's first word
/// (`hopper-medium-replay` → hopper).
pub fn env_task(name: &str) -> Option<Task> {
    name.parse().ok().or_else(|| name.split('-').next()?.parse().ok())
}

impl RunConfig for RnnSacJobConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        let task_ok = env_task(&self.run.task).is_some();
        v.rule("run.task", task_ok, "expected hopper, walker2d, halfcheetah or invertedpendulum, or a dataset task name such as hopper-medium-replay");
        v.section("online", &self.online);
        v.section("rnn_sac", &self.rnn_sac);
    }
}

impl RunConfig for ResidualRnnSacConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        v.rule("offline.run_dir", !self.offline.run_dir.as_os_str().is_empty(), "expected the COMBO run's directory");
        v.section("online", &self.online);
        v.section("rnn_sac", &self.rnn_sac);
        v.section("residual", &self.residual);
    }
}

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RnnSacState {
    /// `RnnSac::counters`.
    counters: Vec<u32>,
    sequences: HostStream,
    random: HostStream,
    env_rng: EnvRngState,
    episodes: u64,
    updates: u64,
    /// The sequence buffer's episodes, oldest first (empty without buffers).
    lengths: Vec<usize>,
}

const SEQUENCES: &str = "sequences";

/// The frozen COMBO actor the residual corrects, and its deterministic acting.
struct Offline {
    actor: Actor,
    acting: Acting,
    weight: f32,
}

impl Offline {
    /// a_off = tanh(mean) of the COMBO actor at each row of `obs`.
    fn actions(&mut self, device: &mut Device, obs: &[f32]) -> Result<Vec<f32>> {
        self.acting.act(device, &self.actor, obs, true)
    }
}

/// [o, a_off] row by row.
fn with_offline(obs: &[f32], a_off: &[f32], (o, a): (usize, usize)) -> Vec<f32> {
    obs.chunks(o).zip(a_off.chunks(a)).flat_map(|(s, off)| s.iter().chain(off).copied()).collect()
}

/// The agent, the training environment and the schedule's state; `offline` is set for the residual job.
pub struct RnnSacJob {
    pub device: Device,
    pub task: Task,
    pub agent: RnnSac,
    offline: Option<Offline>,
    pub stepper: Stepper,
    /// Uniform random actions of the initial episodes.
    random: HostStream,
    eval_acting: RecurrentActing,
    /// a_off at each observation of the episode in progress (residual job).
    a_off: Vec<f32>,
    episodes: u64,
    updates: u64,
}

impl Checkpointable for RnnSacJob {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let counters = read_counters(&mut self.device, &self.agent.counters())?;
        let state = RnnSacState {
            counters,
            sequences: self.agent.sequences.clone(),
            random: self.random.clone(),
            env_rng: self.stepper.env_rng.clone(),
            episodes: self.episodes,
            updates: self.updates,
            lengths: if with_buffers { self.agent.buffer.lengths() } else { Vec::new() },
        };
        let mut s = Snapshot::new(&state)?;
        let params = self.params();
        save_params(&mut self.device, &mut s, &params)?;
        if with_buffers {
            self.agent.buffer.save(&mut self.device, &mut s, SEQUENCES)?;
        }
        Ok(s)
    }
}

impl RnnSacJob {
    /// The RNN SAC job: a fresh agent (from `seed`), or as `ckpt` left it.
    pub fn new(config: &RnnSacJobConfig, device: Device, ckpt: Option<&Checkpoint>) -> Result<RnnSacJob> {
        let task = env_task(&config.run.task)
            .ok_or_else(|| Error::Input(format!("run.task `{}`: not a task or dataset task name", config.run.task)))?;
        RnnSacJob::build(device, task, (&config.run, &config.online, &config.rnn_sac), None, ckpt)
    }

    /// The Residual RNN SAC job on the COMBO run `config.offline.run_dir`, or as `ckpt` left it.
    pub fn new_residual(
        config: &ResidualRnnSacConfig,
        mut device: Device,
        ckpt: Option<&Checkpoint>,
    ) -> Result<RnnSacJob> {
        let OfflineRun { config: combo, checkpoint } =
            OfflineRun::<OfflineConfig>::open(&config.offline.run_dir, "combo")?;
        let task = combo.task();
        let actor =
            ResidualAgent::offline_actor(&mut device, &combo.combo.clone().with_dims(Dims::of(task)).sac_config())?;
        if ckpt.is_none() {
            load_params(&mut device, &Checkpoint::load(&checkpoint)?, actor.mlp.params())?;
        }
        let acting = Acting::new(&mut device, "rnn_sac.offline.act", config.run.seed, "rnn_sac.noise.offline")?;
        let offline = Offline { actor, acting, weight: config.residual.offline_weight };
        RnnSacJob::build(device, task, (&config.run, &config.online, &config.rnn_sac), Some(offline), ckpt)
    }

    fn build(
        mut device: Device,
        task: Task,
        (run, online, rnn): (&RunSection, &Protocol, &RnnSacConfig),
        offline: Option<Offline>,
        ckpt: Option<&Checkpoint>,
    ) -> Result<RnnSacJob> {
        let seed = run.seed;
        let env_config = online.env_config(task)?;
        crate::algo::evaluation::check_env(task, &env_config)?;
        let (o, a) = (task.obs_dim(), task.act_dim());
        let agent_obs = if offline.is_some() { o + a } else { o };
        let weight = offline.as_ref().map(|off| off.weight);
        let dims = Dims { obs_dim: agent_obs, act_dim: a };
        let agent = RnnSac::new(&mut device, rnn.clone(), dims, weight, seed)?;
        let eval_acting = RecurrentActing::new(&mut device, "rnn_sac.eval_act", seed)?;
        let mut job = RnnSacJob {
            stepper: Stepper::new(Env::new(task, &env_config, seed, 0)?),
            device,
            task,
            agent,
            offline,
            random: HostStream::new(seed, "rnn_sac.random_actions"),
            eval_acting,
            a_off: Vec::new(),
            episodes: 0,
            updates: 0,
        };
        if let Some(c) = ckpt {
            job.restore(c)?;
        }
        Ok(job)
    }

    /// Every parameter a checkpoint holds: the agent's, then the COMBO actor's (residual job).
    fn params(&self) -> Vec<Param> {
        let offline = self.offline.iter().flat_map(|off| off.actor.mlp.params());
        self.agent.nets.params().chain(offline).cloned().collect()
    }

    fn restore(&mut self, ckpt: &Checkpoint) -> Result<()> {
        let state: RnnSacState = ckpt.state()?;
        let (params, counters): (Vec<Param>, [Tensor; 5]) = (self.params(), self.agent.counters());
        load_params(&mut self.device, ckpt, &params)?;
        write_counters(&mut self.device, &counters, &state.counters)?;
        self.agent.sequences = state.sequences;
        self.random = state.random;
        self.stepper.env_rng = state.env_rng;
        (self.episodes, self.updates) = (state.episodes, state.updates);
        if ckpt.has_buffers() {
            self.agent.buffer.restore(&mut self.device, ckpt, SEQUENCES, &state.lengths)?;
        }
        Ok(())
    }

    /// Whether the episode in progress acts at random (one of the initial episodes).
    fn random_episode(&self) -> bool {
        self.episodes < self.agent.config.initial_episodes as u64
    }

    /// One training step: the action (random or sampled from the recurrent policy, mixed with a_off
    /// for the residual job) and the environment step.
    pub fn env_step(&mut self) -> Result<StepInfo> {
        let a = self.task.act_dim();
        let obs = self.stepper.obs().to_vec();
        let (agent_obs, a_off) = match &mut self.offline {
            Some(off) => {
                let a_off = off.actions(&mut self.device, &obs)?;
                self.a_off.extend_from_slice(&a_off);
                (with_offline(&obs, &a_off, (obs.len(), a)), Some(a_off))
            }
            None => (obs, None),
        };
        let action = if self.random_episode() {
            (0..a).map(|_| self.random.uniform(-1.0, 1.0)).collect()
        } else {
            let e = &self.stepper.episode;
            let restart = e.is_empty();
            let mut input = Vec::new();
            match restart {
                true => push_input(&mut input, &vec![0.0; a], 0.0, &agent_obs),
                false => push_input(&mut input, &e.action[e.action.len() - a..], e.reward[e.len() - 1], &agent_obs),
            }
            self.agent.act(&mut self.device, &input, &[restart], false)?
        };
        let executed = match (&self.offline, a_off) {
            (Some(off), Some(a_off)) => mix_actions(&a_off, &action, off.weight),
            _ => action,
        };
        self.stepper.step(&executed)
    }

    /// Ends the episode that just finished: it joins the buffer, then the updates it brings are
    /// queued (`step` = environment steps so far).
    pub fn end_episode(&mut self, step: u64) -> Result<()> {
        let (_, t) = self.stepper.finish();
        let (o, a) = (self.task.obs_dim(), self.task.act_dim());
        let episode = match &mut self.offline {
            Some(off) => {
                let last = off.actions(&mut self.device, &t.next_obs[t.next_obs.len() - o..])?;
                self.a_off.extend_from_slice(&last);
                let a_off = std::mem::take(&mut self.a_off);
                Episode {
                    obs: with_offline(&t.obs, &a_off[..t.len() * a], (o, a)),
                    next_obs: with_offline(&t.next_obs, &a_off[a..], (o, a)),
                    action: t.action,
                    reward: t.reward,
                    terminated: t.terminated,
                }
            }
            None => Episode {
                obs: t.obs,
                action: t.action,
                reward: t.reward,
                next_obs: t.next_obs,
                terminated: t.terminated,
            },
        };
        self.agent.buffer.push(&mut self.device, &episode)?;
        self.episodes += 1;
        if !self.random_episode() {
            let owed = self.agent.config.updates_owed(step, self.updates);
            for _ in 0..owed {
                self.agent.update(&mut self.device)?;
            }
            self.updates += owed;
        }
        Ok(())
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The policy step 0 evaluates: the untrained agent (RNN SAC) or COMBO alone (residual).
    fn starting_policy(&self) -> Policy {
        if self.offline.is_some() { Policy::Offline } else { Policy::Online }
    }
}

impl Evaluable for RnnSacJob {
    fn task(&self) -> Task {
        self.task
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn has_offline_policy(&self) -> bool {
        self.offline.is_some()
    }

    /// `Policy::Offline`: COMBO alone (residual job; RNN SAC has none). `Policy::Online`: the
    /// recurrent policy's tanh(mean), mixed with a_off for the residual job.
    fn evaluate_in(
        &mut self,
        policy: Policy,
        env_config: &EnvConfig,
        seed: u64,
        episodes: usize,
    ) -> Result<Vec<EpisodeSummary>> {
        let (device, task) = (&mut self.device, self.task);
        let (o, a) = (task.obs_dim(), task.act_dim());
        if policy == Policy::Offline {
            let off = self.offline.as_mut().ok_or_else(|| {
                Error::Input(
                    "rnn-sac trains from scratch: its runs have no offline policy; evaluate the online policy".into(),
                )
            })?;
            return run_episodes(device, task, env_config, seed, episodes, |d, obs, _, _| off.actions(d, obs));
        }
        let (acting, actor, offline) = (&mut self.eval_acting, &self.agent.nets.actor, &mut self.offline);
        let mut prev_actions = vec![0.0_f32; episodes * a];
        let mut input = Vec::new();
        run_episodes(device, task, env_config, seed, episodes, |d, obs, steps, rewards| {
            let a_off = match offline.as_mut() {
                Some(off) => Some(off.actions(d, obs)?),
                None => None,
            };
            let agent_obs = match &a_off {
                Some(a_off) => with_offline(obs, a_off, (o, a)),
                None => obs.to_vec(),
            };
            let restart: Vec<bool> = steps.iter().map(|&s| s == 0).collect();
            let width = agent_obs.len() / steps.len();
            input.clear();
            for (i, &r) in restart.iter().enumerate() {
                let prev = &mut prev_actions[i * a..(i + 1) * a];
                if r {
                    prev.fill(0.0);
                }
                push_input(&mut input, prev, rewards[i], &agent_obs[i * width..(i + 1) * width]);
            }
            let action = acting.act(d, actor, &input, &restart, true)?;
            let executed = match (&*offline, &a_off) {
                (Some(off), Some(a_off)) => mix_actions(a_off, &action, off.weight),
                _ => action,
            };
            prev_actions.copy_from_slice(&executed);
            Ok(executed)
        })
    }
}

/// Runs the RNN SAC job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    run_job(args, &METRICS, |run: &mut Run<RnnSacJobConfig>, ckpt| {
        let device = crate::algo::open_device(run)?;
        let config = run.config().clone();
        let job = RnnSacJob::new(&config, device, ckpt)?;
        body(run, job, &config.online)
    })
}

/// Runs the Residual RNN SAC job to completion (or until a signal or divergence stops it).
pub fn run_residual(args: &RunRequest) -> Result<()> {
    run_job(args, &METRICS, |run: &mut Run<ResidualRnnSacConfig>, ckpt| {
        let device = crate::algo::open_device(run)?;
        let config = run.config().clone();
        let job = RnnSacJob::new_residual(&config, device, ckpt)?;
        body(run, job, &config.online)
    })
}

/// The update metrics both jobs log (before the protocol's).
const METRICS: [Metric; 4] = [LOSS_CRITIC, LOSS_ACTOR, ALPHA, Q_MEAN];

impl OnlineJob for RnnSacJob {
    fn episodes(&self) -> u64 {
        self.episodes
    }

    fn begin_episode(&mut self) -> Result<()> {
        self.stepper.reset();
        Ok(())
    }

    fn train_step(&mut self, _step: u64, log: bool, values: &mut Vec<(Metric, f64)>) -> Result<StepInfo> {
        let info = self.env_step()?;
        if self.updates > 0 && log {
            let m = self.agent.metrics(&mut self.device)?;
            values.extend([
                (LOSS_CRITIC, f64::from(m.critic_loss)),
                (LOSS_ACTOR, f64::from(m.actor_loss)),
                (ALPHA, f64::from(m.alpha)),
                (Q_MEAN, f64::from(m.q)),
            ]);
        }
        Ok(info)
    }

    fn end_episode_values(&mut self, values: &mut Vec<(Metric, f64)>) -> Result<()> {
        values.extend(episode_values(&self.stepper.env.episode_summary()));
        Ok(())
    }

    fn store_episode(&mut self, step: u64, _values: &mut Vec<(Metric, f64)>) -> Result<()> {
        self.end_episode(step)
    }
}

/// The job in an open run; checkpoints at episode ends, a signal mid-episode or in an evaluation
/// stops at the next environment step (`Error::Stopped`).
fn body<C: RunConfig>(run: &mut Run<C>, mut job: RnnSacJob, o: &Protocol) -> Result<(u64, RnnSacJob)> {
    run.begin(o.total_steps);
    let seed = run.config().run().seed;
    if run.start_step() == 0 {
        let policy = job.starting_policy();
        let (_, values) = evaluate_start(run, &mut job, policy, o, seed)?;
        run.log(0, &values)?;
        run.println(&format!("starting policy under `{}`: normalised score {:.1}", o.perturbation, values[1].1));
    }
    let step = train(run, &mut job, o, seed)?;
    Ok((step, job))
}
