//! The Adaptive BC online job (`relce-gpu adaptive-bc --config …`, SPEC §8.1): a TD3+BC run's agent
//! fine-tuned in the shared online protocol (`algo::online`) with α set by the PD rule per episode.
//!
//! 1. From the offline run's newest checkpoint: actor, critics, both targets, their Adam moments and
//!    steps, the update counter and pick stream (the official code keeps training the same agent
//!    object, optimisers included). A frozen copy of the actor is the `Policy::Offline` of evaluations.
//! 2. The online ring buffer (`adaptive_bc.buffer_capacity`) starts with max(`seed_fraction` of the
//!    dataset, `seed_min`) transitions drawn uniformly with replacement from the offline dataset.
//! 3. Step 0: `eval_episodes` deterministic episodes of the pre-trained policy in the perturbed
//!    evaluation environments; its first episode's normalised score / 100 initialises R̄ of the PD
//!    rule, α starts at `adaptive_bc.initial_alpha`.
//! 4. Every environment step: a = clip(π(s) + N(0, σ²), ±1) (host stream `adaptive_bc.explore`), the
//!    transition pushed into the ring (terminated only where the task ended), then `utd` updates of
//!    the agent (actor every `policy_freq`-th as offline). After each training episode the PD rule
//!    sets α (logged as `values/bc_alpha`).
//! 5. Evaluations every `eval_every` steps and at the last; `best/` kept; checkpoints at episode ends
//!    (networks, moments, counters, streams, the PD state, the ring); a resume continues exactly.

use serde::{Deserialize, Serialize};

use super::offline::Td3BcRunConfig;
use super::{PdAlpha, PolicyActing, Td3Bc, Td3BcState};
use crate::algo::combo::offline::dataset_transitions;
use crate::algo::evaluation::run_episodes;
use crate::algo::online::{
    Evaluable, OfflineRun, OfflineSection, OnlineJob, Policy, Protocol, Stepper, episode_values, evaluate_start,
    run_job, train,
};
use crate::algo::replay::{ReplayBuffer, Transitions};
use crate::compute::Device;
use crate::compute::rng::HostStream;
use crate::data::Dataset;
use crate::env::{Env, EnvConfig, EnvRngState, EpisodeSummary, StepInfo, Task};
use crate::error::Result;
use crate::nn::Mlp;
use crate::run::names::{BC_ALPHA, BC_MSE, LOSS_ACTOR, LOSS_CRITIC, Q_MEAN};
use crate::run::{
    Checkpoint, Checkpointable, Metric, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, Validate, Validator,
};

/// The job's config: `[run]`, `[offline]`, `[online]`, `[adaptive_bc]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptiveBcConfig {
    pub run: RunSection,
    /// The TD3+BC run (`relce-gpu td3bc`) whose agent is fine-tuned.
    pub offline: OfflineSection,
    #[serde(default)]
    pub online: Protocol,
    #[serde(default)]
    pub adaptive_bc: AdaptiveBcSection,
}

/// `[adaptive_bc]`: the method's own keys (SPEC §8.1; Zhao et al. 2022's code).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptiveBcSection {
    /// Agent updates per environment step (count, 1..=100; 10).
    pub utd: usize,
    /// σ of the Gaussian exploration noise on π(s) (in [0, 10]; 0.1).
    pub exploration_noise: f32,
    /// Transitions the online ring holds (transitions, ≥ 1; 250 000).
    pub buffer_capacity: usize,
    /// Share of the dataset seeding the ring (in [0, 1]; 0.05).
    pub seed_fraction: f64,
    /// Fewest seeding transitions (transitions, ≥ 0; 50 000).
    pub seed_min: usize,
    /// PD gains Kp, Kd (in [0, 1]; 3e-5, 1e-4) and the target normalised return R* (a fraction in
    /// [−10, 10]; 1.05).
    pub kp: f64,
    pub kd: f64,
    pub target_return: f64,
    /// α at the start (in [0, alpha_max]; 0.4) and its upper clip (in [0, 1000]; 0.4).
    pub initial_alpha: f64,
    pub alpha_max: f64,
}

impl Default for AdaptiveBcSection {
    fn default() -> Self {
        AdaptiveBcSection {
            utd: 10,
            exploration_noise: 0.1,
            buffer_capacity: 250_000,
            seed_fraction: 0.05,
            seed_min: 50_000,
            kp: 3e-5,
            kd: 1e-4,
            target_return: 1.05,
            initial_alpha: 0.4,
            alpha_max: 0.4,
        }
    }
}

impl Validate for AdaptiveBcSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.in_range("utd", self.utd, 1, 100);
        v.in_range("exploration_noise", self.exploration_noise, 0.0, 10.0);
        v.rule("buffer_capacity", self.buffer_capacity >= 1, "expected ≥ 1 transition");
        v.in_range("seed_fraction", self.seed_fraction, 0.0, 1.0);
        // Bounded so that α stays a sane weight whatever the episode lengths.
        v.in_range("kp", self.kp, 0.0, 1.0);
        v.in_range("kd", self.kd, 0.0, 1.0);
        v.in_range("alpha_max", self.alpha_max, 0.0, 1000.0);
        v.in_range("target_return", self.target_return, -10.0, 10.0);
        let alpha_ok = (0.0..=self.alpha_max).contains(&self.initial_alpha);
        v.rule("initial_alpha", alpha_ok, "expected a value in [0, adaptive_bc.alpha_max]");
    }
}

impl AdaptiveBcSection {
    /// Seeding transitions for a dataset of `len`: max(⌈fraction·len⌉, seed_min).
    pub fn seed_count(&self, len: usize) -> usize {
        ((self.seed_fraction * len as f64).ceil() as usize).max(self.seed_min)
    }
}

impl RunConfig for AdaptiveBcConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        v.rule("offline.run_dir", !self.offline.run_dir.as_os_str().is_empty(), "expected the TD3+BC run's directory");
        v.section("online", &self.online);
        v.section("adaptive_bc", &self.adaptive_bc);
    }
}

/// `count` transitions drawn uniformly with replacement from `data` (stream `stream`).
pub fn draw_with_replacement(data: &Transitions, count: usize, stream: &mut HostStream) -> Transitions {
    let (o, a) = (data.obs.len() / data.len(), data.action.len() / data.len());
    let mut out = Transitions::default();
    for _ in 0..count {
        let i = stream.choose_index(data.len());
        out.obs.extend_from_slice(&data.obs[i * o..(i + 1) * o]);
        out.action.extend_from_slice(&data.action[i * a..(i + 1) * a]);
        out.reward.push(data.reward[i]);
        out.next_obs.extend_from_slice(&data.next_obs[i * o..(i + 1) * o]);
        out.terminated.push(data.terminated[i]);
    }
    out
}

/// The job: agent, ring buffer, PD state, training environment and streams.
pub struct AdaptiveBc {
    pub device: Device,
    pub task: Task,
    pub agent: Td3Bc,
    pub buffer: ReplayBuffer,
    /// The pre-trained actor, frozen (evaluations of `Policy::Offline`).
    pub offline_actor: Mlp,
    offline_acting: PolicyActing,
    pub pd: PdAlpha,
    pub explore: HostStream,
    pub stepper: Stepper,
    episodes: u64,
    noise: f32,
    /// Updates per environment step.
    utd: usize,
}

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct AdaptiveBcState {
    agent: Td3BcState,
    pd: PdAlpha,
    explore: HostStream,
    env_rng: EnvRngState,
    episodes: u64,
    ring: (usize, usize),
}

const RING: &str = "online_buffer";

impl Checkpointable for AdaptiveBc {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let state = AdaptiveBcState {
            agent: self.agent.state(&mut self.device)?,
            pd: self.pd.clone(),
            explore: self.explore.clone(),
            env_rng: self.stepper.env_rng.clone(),
            episodes: self.episodes,
            ring: self.buffer.ring(),
        };
        let mut s = Snapshot::new(&state)?;
        self.agent.save(&mut self.device, &mut s)?;
        if with_buffers {
            self.buffer.save(&mut self.device, &mut s, RING)?;
        }
        Ok(s)
    }
}

impl AdaptiveBc {
    /// The agent as the offline run left it with a freshly seeded ring, or as `ckpt` left them.
    pub fn new(config: &AdaptiveBcConfig, mut device: Device, ckpt: Option<&Checkpoint>) -> Result<AdaptiveBc> {
        let seed = config.run.seed;
        let ab = &config.adaptive_bc;
        let OfflineRun { config: offline, checkpoint } =
            OfflineRun::<Td3BcRunConfig>::open(&config.offline.run_dir, "td3bc")?;
        let task = offline.task();
        let env_config = config.online.env_config(task)?;
        let stepper = Stepper::new(Env::new(task, &env_config, seed, 0)?);
        let mut buffer = ReplayBuffer::new(&mut device, RING, ab.buffer_capacity, task.obs_dim(), task.act_dim())?;
        let mut agent = Td3Bc::new(&mut device, offline.agent_config(), &buffer, seed)?;
        let offline_ckpt = Checkpoint::load(&checkpoint)?;
        agent.restore(&mut device, &offline_ckpt, &offline_ckpt.state()?)?;
        let offline_actor = agent.nets.actor.frozen_copy(&mut device, "offline_actor")?;
        let pd = PdAlpha {
            alpha: ab.initial_alpha,
            last_return: 0.0,
            kp: ab.kp,
            kd: ab.kd,
            target_return: ab.target_return,
            alpha_max: ab.alpha_max,
        };
        let (mut explore, mut env_rng, mut episodes, mut pd) =
            (HostStream::new(seed, "adaptive_bc.explore"), stepper.env_rng.clone(), 0, pd);
        match ckpt {
            Some(c) => {
                let state: AdaptiveBcState = c.state()?;
                agent.restore(&mut device, c, &state.agent)?;
                if c.has_buffers() {
                    buffer.restore(&mut device, c, RING, state.ring)?;
                }
                (pd, explore, env_rng, episodes) = (state.pd, state.explore, state.env_rng, state.episodes);
            }
            None => {
                let dataset = Dataset::load(&offline.dataset_path()?, Some(task))?;
                let data = dataset_transitions(&dataset);
                let mut draws = HostStream::new(seed, "adaptive_bc.seed_rows");
                buffer.push(&mut device, &draw_with_replacement(&data, ab.seed_count(data.len()), &mut draws))?;
            }
        }
        agent.set_alpha(&mut device, pd.alpha as f32)?;
        let mut stepper = stepper;
        stepper.env_rng = env_rng;
        Ok(AdaptiveBc {
            device,
            task,
            agent,
            buffer,
            offline_actor,
            offline_acting: PolicyActing::default(),
            pd,
            explore,
            stepper,
            episodes,
            noise: ab.exploration_noise,
            utd: ab.utd,
        })
    }

    /// One training step: explore, store the transition, `utd` updates.
    fn step(&mut self) -> Result<StepInfo> {
        let exploration = (&mut self.explore, self.noise);
        explore_step(&mut self.device, &mut self.agent, &mut self.buffer, &mut self.stepper, exploration, self.utd)
    }
}

impl Evaluable for AdaptiveBc {
    fn task(&self) -> Task {
        self.task
    }

    fn device(&self) -> &Device {
        &self.device
    }

    /// `episodes` deterministic episodes of `policy`, one per environment of `env_config` seeded `seed`.
    fn evaluate_in(
        &mut self,
        policy: Policy,
        env_config: &EnvConfig,
        seed: u64,
        episodes: usize,
    ) -> Result<Vec<EpisodeSummary>> {
        let task = self.task;
        match policy {
            Policy::Offline => {
                let (actor, acting) = (&self.offline_actor, &mut self.offline_acting);
                run_episodes(&mut self.device, task, env_config, seed, episodes, |d, o, _, _| acting.act(d, actor, o))
            }
            Policy::Online => {
                let agent = &mut self.agent;
                run_episodes(&mut self.device, task, env_config, seed, episodes, |d, o, _, _| agent.act(d, o))
            }
        }
    }
}

/// One environment step of Adaptive BC (shared with `bench adaptive-bc-step`): a = clip(π(s) + σ·ε,
/// ±1) with ε from `explore`, the transition pushed into `buffer`, then `utd` updates of `agent`.
pub fn explore_step(
    device: &mut Device,
    agent: &mut Td3Bc,
    buffer: &mut ReplayBuffer,
    stepper: &mut Stepper,
    (explore, sigma): (&mut HostStream, f32),
    utd: usize,
) -> Result<crate::env::StepInfo> {
    let mut action = agent.act(device, stepper.obs())?;
    for a in &mut action {
        *a = (*a + sigma * explore.normal()).clamp(-1.0, 1.0);
    }
    let info = stepper.step(&action)?;
    let e = &stepper.episode;
    let (o, a, last) = (e.obs.len() / e.len(), action.len(), e.len() - 1);
    let transition = Transitions {
        obs: e.obs[last * o..].to_vec(),
        action: e.action[last * a..].to_vec(),
        reward: vec![e.reward[last]],
        next_obs: e.next_obs[last * o..].to_vec(),
        terminated: vec![e.terminated[last]],
    };
    buffer.push(device, &transition)?;
    for _ in 0..utd {
        agent.update(device)?;
    }
    Ok(info)
}

impl OnlineJob for AdaptiveBc {
    fn episodes(&self) -> u64 {
        self.episodes
    }

    fn begin_episode(&mut self) -> Result<()> {
        self.stepper.reset();
        Ok(())
    }

    fn train_step(&mut self, _step: u64, log: bool, values: &mut Vec<(Metric, f64)>) -> Result<StepInfo> {
        let info = self.step()?;
        if log {
            let m = self.agent.metrics(&mut self.device)?;
            values.extend([
                (LOSS_CRITIC, f64::from(m.critic_loss)),
                (LOSS_ACTOR, f64::from(m.actor_loss)),
                (BC_MSE, f64::from(m.bc_mse)),
                (Q_MEAN, f64::from(m.q)),
            ]);
        }
        Ok(info)
    }

    /// The episode's values and the PD rule's new α, which the actor uses from the next update on.
    fn end_episode_values(&mut self, values: &mut Vec<(Metric, f64)>) -> Result<()> {
        let summary = self.stepper.env.episode_summary();
        let score = self.task.normalized_score(summary.episode_return) / 100.0;
        let alpha = self.pd.episode(u64::from(summary.length), score);
        self.agent.set_alpha(&mut self.device, alpha as f32)?;
        values.extend(episode_values(&summary));
        values.push((BC_ALPHA, alpha));
        Ok(())
    }

    fn store_episode(&mut self, _step: u64, _values: &mut Vec<(Metric, f64)>) -> Result<()> {
        self.stepper.finish();
        self.episodes += 1;
        Ok(())
    }
}

/// Runs the Adaptive BC job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    run_job(args, &[LOSS_CRITIC, LOSS_ACTOR, BC_MSE, Q_MEAN, BC_ALPHA], body)
}

/// The job in an open run (as `relce::body`): checkpoints at episode ends, a signal mid-episode or in
/// an evaluation stops at the next environment step with `Error::Stopped`.
fn body(run: &mut Run<AdaptiveBcConfig>, ckpt: Option<&Checkpoint>) -> Result<(u64, AdaptiveBc)> {
    let config = run.config().clone();
    let device = crate::algo::open_device(run)?;
    let mut job = AdaptiveBc::new(&config, device, ckpt)?;
    let o = &config.online;
    let seed = config.run.seed;
    run.begin(o.total_steps);
    if run.start_step() == 0 {
        let (episodes, values) = evaluate_start(run, &mut job, Policy::Offline, o, seed)?;
        job.pd.last_return = episodes[0].normalized_score / 100.0;
        run.log(0, &[values[0], values[1], (BC_ALPHA, job.pd.alpha)])?;
        run.println(&format!(
            "pre-trained policy under `{}`: normalised score {:.1}; R̄ starts at {:.3}",
            o.perturbation, values[1].1, job.pd.last_return
        ));
    }
    let step = train(run, &mut job, o, seed)?;
    Ok((step, job))
}
