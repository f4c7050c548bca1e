//! The PEX online job (`relce-gpu pex --config configs/pex/<task>.toml`, SPEC §8.2 with the shared
//! protocol of `algo::online`): a trained IQL run's policy π0, frozen, and a new policy π1 whose
//! proposals a critic-based softmax chooses between, in environments whose dynamics are drawn anew at
//! every episode.
//!
//! 1. Step 0: π0 alone (its mean), `online.eval_episodes` episodes in the perturbed evaluation
//!    environments (`eval.csv` rows at step 0).
//! 2. Every step: the composed action (training mode: π1 sampled, the member drawn from
//!    softmax(inv_temperature·[Q(s, a1), Q(s, a2)])); once the online buffer holds more than
//!    `pex.initial_steps` transitions, one update per step before the environment step (as
//!    `main_online.py` orders them): 128 rows from the dataset and 128 from the online buffer in one
//!    256-row batch, one device program. The transition joins the online buffer (terminated only for
//!    a real termination).
//! 3. Every `online.eval_every` steps and at the last: the ε-greedy composition. Its draws come from
//!    a device counter set to 0 before each evaluation, so every evaluation is deterministic given the
//!    seed. `best/` keeps the state at the best evaluation so far.
//!
//! Checkpoints at episode ends hold π1, critics, targets, V (values and Adam moments), π0's values,
//! the counters, the environment's streams before its next reset and the online buffer; the dataset
//! is reloaded from its file. A resumed run continues exactly.

use serde::{Deserialize, Serialize};

use super::offline::{IqlOfflineConfig, load_dataset};
use super::{GaussianPolicy, IqlConfig, IqlNets, MeanActing, PexActing, PexNets, PexStep};
use crate::algo::combo::offline::dataset_transitions;
use crate::algo::evaluation::run_episodes;
use crate::algo::online::{
    Evaluable, OfflineRun, OfflineSection, OnlineJob, Policy, Protocol, Stepper, episode_values, evaluate_start,
    run_job, train,
};
use crate::algo::replay::{Minibatch, ReplayBuffer, Transitions};
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::{Accumulate, Device, Program, ProgramBuilder};
use crate::env::{Env, EnvConfig, EnvRngState, EpisodeSummary, StepInfo, Task};
use crate::error::Result;
use crate::nn::Param;
use crate::run::names::{LOSS_ACTOR, LOSS_CRITIC, LOSS_VALUE, Q_MEAN};
use crate::run::{
    Checkpoint, Checkpointable, Metric, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, Validate, Validator,
};

/// The PEX job's config: `[run]`, `[offline]`, `[online]`, `[pex]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PexConfig {
    /// The common run section; `run.task` names the dataset the IQL run learnt from.
    pub run: RunSection,
    pub offline: OfflineSection,
    #[serde(default)]
    pub online: Protocol,
    #[serde(default)]
    pub pex: PexSection,
}

/// `[pex]`: the policy set and the online schedule (SPEC §8.2, `main_online.py` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PexSection {
    /// Inverse temperature of the choice softmax (> 0; 10).
    pub inv_temperature: f32,
    /// Evaluation's ε of both ε-greedy choices (in [0, 1]; 0.1).
    pub epsilon: f32,
    /// Online transitions stored before updates start (steps, ≥ 0; 5000).
    pub initial_steps: usize,
    /// Transitions the online buffer holds, FIFO beyond (transitions, ≥ 1; 1 000 000).
    pub buffer_capacity: usize,
}

impl Default for PexSection {
    fn default() -> Self {
        PexSection { inv_temperature: 10.0, epsilon: 0.1, initial_steps: 5000, buffer_capacity: 1_000_000 }
    }
}

impl Validate for PexSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        let t = f64::from(self.inv_temperature);
        v.rule("inv_temperature", t > 0.0 && t <= 1e4, "expected a value in (0, 10000]");
        let e = f64::from(self.epsilon);
        v.rule("epsilon", (0.0..=1.0).contains(&e), "expected a value in [0, 1]");
        v.rule("buffer_capacity", self.buffer_capacity >= 1, "expected ≥ 1 transition");
    }
}

impl RunConfig for PexConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        v.rule("offline.run_dir", !self.offline.run_dir.as_os_str().is_empty(), "expected the IQL run's directory");
        v.section("online", &self.online);
        v.section("pex", &self.pex);
    }
}

/// The JSON part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PexState {
    /// `IqlNets::counters`, then the acting counter.
    counters: Vec<u32>,
    env_rng: EnvRngState,
    episodes: u64,
    online_ring: (usize, usize),
}

const ONLINE_BUFFER: &str = "online";

/// The agent, its buffers, the training environment.
pub struct Pex {
    pub device: Device,
    pub task: Task,
    pub nets: PexNets,
    pub step: PexStep,
    pub online: ReplayBuffer,
    pub dataset: ReplayBuffer,
    pub acting: PexActing,
    pub stepper: Stepper,
    offline_acting: MeanActing,
    update: Program,
    episodes: u64,
    initial_steps: usize,
}

impl Checkpointable for Pex {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let mut counters = read_counters(&mut self.device, &self.nets.iql.counters())?;
        counters.extend(read_counters(&mut self.device, &[self.acting.counter])?);
        let state = PexState {
            counters,
            env_rng: self.stepper.env_rng.clone(),
            episodes: self.episodes,
            online_ring: if with_buffers { self.online.ring() } else { (0, 0) },
        };
        let mut s = Snapshot::new(&state)?;
        let params = self.params();
        save_params(&mut self.device, &mut s, &params)?;
        if with_buffers {
            self.online.save(&mut self.device, &mut s, ONLINE_BUFFER)?;
        }
        Ok(s)
    }
}

/// Writes the values (not Adam moments) of `params` from `ckpt`: the offline run's networks, which
/// PEX trains with new optimisers.
fn load_values(device: &mut Device, ckpt: &Checkpoint, params: &[Param]) -> Result<()> {
    for p in params {
        device.write(p.value, ckpt.tensor(&p.name, &p.shape)?)?;
    }
    Ok(())
}

/// The update program's pieces (shared with `bench pex-step`): the two half minibatches, the
/// whole batch they fill and the PEX step on it.
pub struct PexUpdate {
    offline_half: Minibatch,
    online_half: Minibatch,
    pub batch: Minibatch,
    pub step: PexStep,
    seed: u64,
}

impl PexUpdate {
    /// Online rows: half the batch (PEX `half_batch_size`), the dataset the rest.
    pub fn new(
        device: &mut Device,
        nets: &PexNets,
        iql: &IqlConfig,
        (seed, inv_temperature): (u64, f32),
    ) -> Result<Self> {
        let (o, a) = (iql.obs_dim, iql.act_dim);
        let online_rows = iql.batch / 2;
        let offline_half = Minibatch::new(device, "pex.batch.offline", iql.batch - online_rows, o, a)?;
        let online_half = Minibatch::new(device, "pex.batch.online", online_rows, o, a)?;
        let batch = Minibatch::new(device, "pex.batch", iql.batch, o, a)?;
        let step = PexStep::new(device, "pex.update", nets, iql, &batch, (seed, inv_temperature))?;
        Ok(PexUpdate { offline_half, online_half, batch, step, seed })
    }

    /// Records the batch, the dataset's rows first and the online buffer's after them (PEX's
    /// `get_batch_from_dataset_and_buffer` order), each half with its own index stream, then the step.
    pub fn record(
        &self,
        b: &mut ProgramBuilder<'_>,
        nets: &PexNets,
        (dataset, online): (&ReplayBuffer, &ReplayBuffer),
    ) -> Result<()> {
        let (counter, seed) = (nets.iql.update_counter, self.seed);
        self.offline_half.record_sample(b, dataset, counter, seed, "pex.minibatch.offline")?;
        self.online_half.record_sample(b, online, counter, seed, "pex.minibatch.online")?;
        let fields = |m: &Minibatch| [m.obs, m.action, m.reward, m.next_obs, m.terminated];
        let whole = fields(&self.batch);
        let mut offset = 0;
        for half in [&self.offline_half, &self.online_half] {
            let rows = b.shape_of(half.reward)[0];
            for (src, dst) in fields(half).into_iter().zip(whole) {
                let cols = *b.shape_of(src).last().expect("rank 2");
                let len = rows * cols;
                b.copy_strided(src, (0, len), dst, (offset * cols, len), 1, len, Accumulate::Overwrite)?;
            }
            offset += rows;
        }
        self.step.record(b, nets, &self.batch)
    }
}

impl Pex {
    /// The agent around the IQL run's networks with a new π1 (from `seed`), or as `ckpt` left it.
    pub fn new(config: &PexConfig, mut device: Device, ckpt: Option<&Checkpoint>) -> Result<Pex> {
        let seed = config.run.seed;
        let OfflineRun { config: offline, checkpoint } =
            OfflineRun::<IqlOfflineConfig>::open(&config.offline.run_dir, "iql")?;
        let (task, iql): (Task, IqlConfig) = (offline.task(), offline.iql_config());
        let env_config = config.online.env_config(task)?;
        crate::algo::evaluation::check_env(task, &env_config)?;
        let dataset = load_dataset(&offline, &offline.run.data_dir)?;
        let (o, a) = (task.obs_dim(), task.act_dim());
        let mut dataset_buffer = ReplayBuffer::new(&mut device, "pex.dataset", dataset.len(), o, a)?;
        dataset_buffer.push(&mut device, &dataset_transitions(&dataset))?;
        drop(dataset);
        let p = &config.pex;
        let online = ReplayBuffer::new(&mut device, "pex.online", p.buffer_capacity, o, a)?;
        let nets = PexNets {
            iql: IqlNets::new(&mut device, &iql, seed, "pex.policy", None)?,
            offline: GaussianPolicy::frozen(&mut device, "iql.policy", &iql)?,
        };
        let parts = PexUpdate::new(&mut device, &nets, &iql, (seed, p.inv_temperature))?;
        let update = device.program("pex.update", |b| parts.record(b, &nets, (&dataset_buffer, &online)))?;
        let step = parts.step;
        let acting = PexActing::new(&mut device, seed, p.inv_temperature, p.epsilon)?;
        let stepper = Stepper::new(Env::new(task, &env_config, seed, 0)?);
        let mut job = Pex {
            device,
            task,
            nets,
            step,
            online,
            dataset: dataset_buffer,
            acting,
            stepper,
            offline_acting: MeanActing::default(),
            update,
            episodes: 0,
            initial_steps: p.initial_steps,
        };
        match ckpt {
            Some(c) => job.restore(c)?,
            None => {
                let offline_ckpt = Checkpoint::load(&checkpoint)?;
                let loaded: Vec<Param> =
                    job.nets.offline.params().chain(job.nets.iql.critic_params()).cloned().collect();
                load_values(&mut job.device, &offline_ckpt, &loaded)?;
            }
        }
        Ok(job)
    }

    /// Every parameter a checkpoint holds: π1, critics, targets, V, then π0.
    fn params(&self) -> Vec<Param> {
        self.nets.iql.params().chain(self.nets.offline.params()).cloned().collect()
    }

    fn counters(&self) -> Vec<crate::compute::Tensor> {
        let mut c = self.nets.iql.counters().to_vec();
        c.push(self.acting.counter);
        c
    }

    fn restore(&mut self, ckpt: &Checkpoint) -> Result<()> {
        let state: PexState = ckpt.state()?;
        let (params, counters) = (self.params(), self.counters());
        load_params(&mut self.device, ckpt, &params)?;
        write_counters(&mut self.device, &counters, &state.counters)?;
        self.stepper.env_rng = state.env_rng;
        self.episodes = state.episodes;
        if ckpt.has_buffers() {
            self.online.restore(&mut self.device, ckpt, ONLINE_BUFFER, state.online_ring)?;
        }
        Ok(())
    }

    /// Whether the online buffer holds enough transitions for updates.
    pub fn updates(&self) -> bool {
        self.online.len() > self.initial_steps
    }

    /// Queues one update (one submission; nothing read back).
    pub fn update(&mut self) -> Result<()> {
        self.device.run(&self.update)
    }

    /// One training step: the composed action, an update when the buffer is full enough, the
    /// environment step; the transition joins the online buffer.
    pub fn env_step(&mut self) -> Result<crate::env::StepInfo> {
        let action = self.acting.act(&mut self.device, &self.nets, self.stepper.obs(), false)?;
        if self.updates() {
            self.update()?;
        }
        let info = self.stepper.step(&action)?;
        self.online.push(&mut self.device, &last_transition(&self.stepper.episode))?;
        Ok(info)
    }
}

impl Evaluable for Pex {
    fn task(&self) -> Task {
        self.task
    }

    fn device(&self) -> &Device {
        &self.device
    }

    /// `episodes` deterministic episodes of `policy` (π0's mean, or the ε-greedy composition with
    /// its draws from 0) under `env_config`, seeded with `seed`.
    fn evaluate_in(
        &mut self,
        policy: Policy,
        env_config: &EnvConfig,
        seed: u64,
        episodes: usize,
    ) -> Result<Vec<EpisodeSummary>> {
        let (device, task) = (&mut self.device, self.task);
        match policy {
            Policy::Offline => {
                let (acting, pi0) = (&mut self.offline_acting, &self.nets.offline);
                run_episodes(device, task, env_config, seed, episodes, |d, obs, _, _| acting.act(d, pi0, obs))
            }
            Policy::Online => {
                device.write_u32(self.acting.eval_counter, &[0])?;
                let (acting, nets) = (&mut self.acting, &self.nets);
                run_episodes(device, task, env_config, seed, episodes, |d, obs, _, _| acting.act(d, nets, obs, true))
            }
        }
    }
}

/// The last transition of `episode`, as a one-row chunk.
fn last_transition(e: &Transitions) -> Transitions {
    let n = e.len();
    let (o, a) = (e.obs.len() / n, e.action.len() / n);
    Transitions {
        obs: e.obs[(n - 1) * o..].to_vec(),
        action: e.action[(n - 1) * a..].to_vec(),
        reward: vec![e.reward[n - 1]],
        next_obs: e.next_obs[(n - 1) * o..].to_vec(),
        terminated: vec![e.terminated[n - 1]],
    }
}

impl OnlineJob for Pex {
    fn episodes(&self) -> u64 {
        self.episodes
    }

    fn begin_episode(&mut self) -> Result<()> {
        self.stepper.reset();
        Ok(())
    }

    fn train_step(&mut self, _step: u64, log: bool, values: &mut Vec<(Metric, f64)>) -> Result<StepInfo> {
        let updated = self.updates();
        let info = self.env_step()?;
        if updated && log {
            let m = self.step.metrics(&mut self.device)?;
            values.extend([
                (LOSS_VALUE, f64::from(m.value_loss)),
                (LOSS_CRITIC, f64::from(m.critic_loss)),
                (LOSS_ACTOR, f64::from(m.policy_loss)),
                (Q_MEAN, f64::from(m.q)),
            ]);
        }
        Ok(info)
    }

    fn end_episode_values(&mut self, values: &mut Vec<(Metric, f64)>) -> Result<()> {
        values.extend(episode_values(&self.stepper.env.episode_summary()));
        Ok(())
    }

    fn store_episode(&mut self, _step: u64, _values: &mut Vec<(Metric, f64)>) -> Result<()> {
        self.stepper.finish();
        self.episodes += 1;
        Ok(())
    }
}

/// Runs the PEX job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    run_job(args, &[LOSS_VALUE, LOSS_CRITIC, LOSS_ACTOR, Q_MEAN], body)
}

/// The job in an open run, from `ckpt` if there is one; checkpoints at episode ends, a signal
/// mid-episode or in an evaluation stops at the next environment step (`Error::Stopped`).
fn body(run: &mut Run<PexConfig>, ckpt: Option<&Checkpoint>) -> Result<(u64, Pex)> {
    let config = run.config().clone();
    let device = crate::algo::open_device(run)?;
    let mut job = Pex::new(&config, device, ckpt)?;
    let o = &config.online;
    run.begin(o.total_steps);
    let seed = config.run.seed;
    if run.start_step() == 0 {
        let (_, values) = evaluate_start(run, &mut job, Policy::Offline, o, seed)?;
        run.log(0, &values)?;
        run.println(&format!("offline policy alone under `{}`: normalised score {:.1}", o.perturbation, values[1].1));
    }
    let step = train(run, &mut job, o, seed)?;
    Ok((step, job))
}
