//! COMBO's conservative policy optimisation step (Yu et al. 2021; SPEC §5.4), recorded as one
//! device program per gradient step: a minibatch of real rows (the dataset buffer) and model rows
//! (the rollout buffer), then (1) the actor step and (2) the α step on the mixed rows, (3) the TD
//! target from the updated actor without an entropy term, (4) the critic step on TD + the CQL
//! conservative term over the model rows, (5) Polyak targets. Nothing is read back unless asked.
//!
//! The conservative term takes the logsumexp over all 3R values of each state (R policy actions at
//! s, R policy actions at s′, R uniform actions; SPEC "Decisions": the released code's per-row-of-3
//! version is a bug). The dynamics model and the rollouts that fill the model buffer live elsewhere.
//! Reference implementation: OfflineRL-Kit `offlinerlkit/policy/model_based/combo.py`.

pub mod dynamics;
pub mod offline;
pub mod rollout;
pub mod termination;

use serde::{Deserialize, Serialize};

use crate::Result;
use crate::algo::Dims;
use crate::algo::replay::{Minibatch, ReplayBuffer};
use crate::algo::sac::{Acting, Actor, CriticEval, PolicySample, PolicyStep, SacConfig, SacNets, TwinCritic};
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::{Accumulate, BinaryOp, Device, Distribution, Program, ProgramBuilder, ReduceOp, Tensor};
use crate::nn::{Activations, Param, ParamGrads, record_polyak};
use crate::run::{Checkpoint, Section, Snapshot, Validate};

/// Hyper-parameters of the COMBO policy optimisation (SPEC §5.4, §5.6); also the offline config's
/// `[combo]` section, where the task's dimensions are filled in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ComboConfig {
    #[serde(skip)]
    pub obs_dim: usize,
    #[serde(skip)]
    pub act_dim: usize,
    /// Hidden widths of actor and critics (units; [256, 256, 256]).
    pub hidden: Vec<usize>,
    /// Rows per gradient step, real and model together (rows, 2..=65536; 256).
    pub batch: usize,
    /// Share of the batch drawn from the dataset, the rest from model rollouts (in (0, 1); 0.5).
    pub real_ratio: f32,
    /// Adam learning rates (> 0; 1e-4, 3e-4, 1e-4).
    pub actor_lr: f32,
    pub critic_lr: f32,
    pub alpha_lr: f32,
    /// Discount (in (0, 1]; 0.99).
    pub gamma: f32,
    /// Polyak rate of the target critics (in (0, 1]; 0.005).
    pub tau: f32,
    /// β, the weight of the conservative term (≥ 0; 5).
    pub cql_weight: f32,
    /// T of the temperature-scaled logsumexp, T·ln Σ exp(Q/T) (> 0; 1).
    pub cql_temperature: f32,
    /// R: actions drawn per state from each of π(s), π(s′) and U(−1, 1) (count, 1..=100; 10).
    pub num_repeat_actions: usize,
    /// Initial ln α (0).
    #[serde(skip)]
    pub init_log_alpha: f32,
    /// Bounds of the actor's log-std (−5 and 2).
    #[serde(skip)]
    pub log_std_min: f32,
    #[serde(skip)]
    pub log_std_max: f32,
}

impl Default for ComboConfig {
    /// SPEC §5.6 with no task dimensions yet.
    fn default() -> Self {
        ComboConfig {
            obs_dim: 0,
            act_dim: 0,
            hidden: vec![256, 256, 256],
            batch: 256,
            real_ratio: 0.5,
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            alpha_lr: 1e-4,
            gamma: 0.99,
            tau: 0.005,
            cql_weight: 5.0,
            cql_temperature: 1.0,
            num_repeat_actions: 10,
            init_log_alpha: 0.0,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }
}

impl Validate for ComboConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.widths("hidden", &self.hidden);
        v.in_range("batch", self.batch, 2, 65536);
        let real_ok = self.real_ratio > 0.0 && self.real_ratio < 1.0 && self.real_rows() >= 1;
        v.rule("real_ratio", real_ok, "expected a share in (0, 1) leaving real and model rows");
        for (key, lr) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr), ("alpha_lr", self.alpha_lr)] {
            v.in_range_open_low(key, f64::from(lr), 0.0, 1.0);
        }
        v.in_range_open_low("gamma", f64::from(self.gamma), 0.0, 1.0);
        v.in_range_open_low("tau", f64::from(self.tau), 0.0, 1.0);
        v.in_range("cql_weight", f64::from(self.cql_weight), 0.0, 1e4);
        v.rule("cql_temperature", self.cql_temperature > 0.0, "expected > 0");
        v.in_range("num_repeat_actions", self.num_repeat_actions, 1, 100);
    }
}

impl ComboConfig {
    /// SPEC §5.6 for a task of these dimensions: hidden [256, 256, 256], batch 256 at real ratio
    /// 0.5, actor lr 1e-4, critic lr 3e-4, α lr 1e-4, β 5, T 1, R 10.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        ComboConfig::default().with_dims(Dims { obs_dim, act_dim })
    }

    /// This config for a task of `dims`.
    pub fn with_dims(self, dims: Dims) -> Self {
        ComboConfig { obs_dim: dims.obs_dim, act_dim: dims.act_dim, ..self }
    }

    /// The agent for a task of `dims` on the `real` and `model` buffers (see [`Combo::new`]).
    pub fn init(
        &self,
        device: &mut Device,
        dims: Dims,
        real: &ReplayBuffer,
        model: &ReplayBuffer,
        seed: u64,
    ) -> Result<Combo> {
        Combo::new(device, "combo", self.clone().with_dims(dims), real, model, seed)
    }

    /// The entropy target, −act_dim.
    pub fn target_entropy(&self) -> f32 {
        -(self.act_dim as f32)
    }

    /// Real rows per batch, int(batch · real_ratio) as the reference computes it.
    pub fn real_rows(&self) -> usize {
        (self.batch as f32 * self.real_ratio) as usize
    }

    /// Model rows per batch: the states of the conservative term.
    pub fn model_rows(&self) -> usize {
        self.batch - self.real_rows()
    }

    /// The networks and optimisers as a SAC configuration (what `SacNets::new` and `Actor::new` read;
    /// α is not clamped).
    pub fn sac_config(&self) -> SacConfig {
        SacConfig {
            hidden: self.hidden.clone(),
            log_std_min: self.log_std_min,
            log_std_max: self.log_std_max,
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
            alpha_lr: self.alpha_lr,
            init_log_alpha: self.init_log_alpha,
            alpha_max: None,
            ..SacConfig::new(self.obs_dim, self.act_dim)
        }
    }
}

/// Scalars of the last gradient step, read back only when logged. Critic quantities are summed
/// over the two critics (as SAC's critic loss is).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ComboMetrics {
    /// Σ_i mean over the batch of (Q_i(s, a) − y)².
    pub td_loss: f32,
    /// Σ_i β·(mean over model states of T·logsumexp(values/T) − mean over real rows of Q_i).
    pub conservative: f32,
    /// mean(α log π − min Q) of the actor step.
    pub actor_loss: f32,
    /// α used by this step's actor loss.
    pub alpha: f32,
    /// mean log π of the actor step's sample.
    pub log_prob: f32,
    /// mean over both critics and the real rows of Q_i(s, a).
    pub q_real: f32,
    /// mean over both critics and the model states of T·logsumexp(values/T).
    pub logsumexp: f32,
}

/// The device counters an exact resume needs besides the tensors (Adam steps, RNG draws).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ComboCounters {
    pub update: u32,
    pub act: u32,
    pub actor_adam: u32,
    pub critic_adam: u32,
    pub alpha_adam: u32,
}

/// The tensors of the conservative term at M model states with G = 3R actions each. Rows of the
/// critic input are state-major, row s·G + j, with j < R the actions from π(s), R ≤ j < 2R those
/// from π(s′) and 2R ≤ j the uniform ones, so the critic output viewed as (2, M, G) has each
/// state's 3R values contiguous: the row the logsumexp kernel reduces over.
#[derive(Clone, Debug)]
pub struct CqlTensors {
    /// [model s ; model s′], (2M, obs).
    pub states: Tensor,
    /// The actor at `states`: one head per state, shared by its R samples.
    pub policy_acts: Activations,
    /// The heads repeated R times, row s·2R + b·R + k (b = 0: s, 1: s′), (2M·R, 2·act).
    pub heads: Tensor,
    /// Noise, actions and log π of the samples, rows as `heads`.
    pub noise: Tensor,
    pub policy_action: Tensor,
    pub log_prob: Tensor,
    /// Uniform actions, row s·R + k, (M·R, act).
    pub uniform: Tensor,
    /// s repeated G times, (M·G, obs).
    pub rep_obs: Tensor,
    /// The G actions of each state in the critic-input order, (M·G, act).
    pub actions: Tensor,
    /// Both critics at [rep_obs | actions].
    pub eval: CriticEval,
    /// −log π of the policy actions, act_dim·ln 2 (the uniform density's −log) of the others, (M, G).
    pub offsets: Tensor,
    /// Q_i + offsets, (2, M, G).
    pub values: Tensor,
    /// T·logsumexp over each state's G values, (2, M).
    pub logsumexp: Tensor,
    policy_index: Tensor,
    rep_index: Tensor,
    neg_log_prob: Tensor,
    d_logsumexp: Tensor,
    temperature: f32,
    weight: f32,
}

struct MetricTensors {
    td_loss: Tensor,
    conservative: Tensor,
    q_real: Tensor,
    logsumexp: Tensor,
}

pub struct Combo {
    pub config: ComboConfig,
    /// Actor, twin critics, temperature, their optimisers and the update's draw counter
    /// (minibatches, policy noise, uniform actions).
    pub nets: SacNets,
    /// Acting programs (evaluation uses the deterministic tanh(mean) action).
    pub acting: Acting,
    /// The real and model halves of the last batch, and the mixed batch (real rows first; stacked
    /// from the halves, so its `index` stays unused).
    pub real_batch: Minibatch,
    pub model_batch: Minibatch,
    pub mix: Minibatch,
    /// The policy sample a' ~ π(s') of the TD target.
    pub next: PolicySample,
    /// The online critics on the mixed batch.
    pub q_eval: CriticEval,
    pub cql: CqlTensors,
    update: Program,
    policy_step: PolicyStep,
    metrics: MetricTensors,
}

impl Combo {
    /// Builds the networks (initialised from `seed`'s `<name>.init` stream) and the update program,
    /// which samples `real` and `model` as they are filled when it runs (neither may be empty then).
    pub fn new(
        device: &mut Device,
        name: &str,
        config: ComboConfig,
        real: &ReplayBuffer,
        model: &ReplayBuffer,
        seed: u64,
    ) -> Result<Combo> {
        let (o, a, n) = (config.obs_dim, config.act_dim, config.batch);
        let (n_real, m, r) = (config.real_rows(), config.model_rows(), config.num_repeat_actions);
        assert!(n_real > 0 && m > 0 && r > 0, "COMBO needs real rows, model rows and repeated actions");
        // One Adam over both critics (SacNets): Adam is elementwise, so this is the reference's two optimisers.
        let nets = SacNets::new(device, name, &config.sac_config(), seed)?;
        let SacNets { actor, critic, temperature, actor_adam, critic_adam, alpha_adam, update_counter } = &nets;
        let update_counter = *update_counter;
        let acting = Acting::new(device, &format!("{name}.act"), seed, "combo.noise.act")?;

        // Per-step tensors, allocated once.
        let u = format!("{name}.update");
        let real_batch = Minibatch::new(device, &format!("{u}.real"), n_real, o, a)?;
        let model_batch = Minibatch::new(device, &format!("{u}.model"), m, o, a)?;
        let mix = Minibatch::new(device, &format!("{u}.mix"), n, o, a)?;
        let policy_step =
            PolicyStep::new(device, &u, actor, critic, mix.obs, n, config.target_entropy(), (seed, "combo.noise.pi"))?;
        let next = actor.sample_tensors(device, &format!("{u}.next_pi"), mix.next_obs, n)?;
        let target_eval = critic.eval_tensors(device, &format!("{u}.q_target"), &critic.target, n, false)?;
        let q_eval = critic.eval_tensors(device, &format!("{u}.q"), &critic.online, n, false)?;
        let cql = CqlTensors::new(device, &format!("{u}.cql"), actor, critic, &config)?;
        let t = |device: &mut Device, label: &str, shape: &[usize]| device.tensor(&format!("{u}.{label}"), shape);
        let (not_done, discounted, y, real_shift, y_shifted, squared_error, q_real) = (
            t(device, "not_done", &[n, 1])?,
            t(device, "discounted", &[n, 1])?,
            t(device, "y", &[n, 1])?,
            t(device, "real_shift", &[n, 1])?,
            t(device, "y_shifted", &[n, 1])?,
            t(device, "squared_error", &[2, n, 1])?,
            t(device, "q_real", &[2, n_real])?,
        );
        let metrics = MetricTensors {
            td_loss: t(device, "td_loss", &[1])?,
            conservative: t(device, "conservative", &[1])?,
            q_real: t(device, "mean_q_real", &[1])?,
            logsumexp: t(device, "mean_logsumexp", &[1])?,
        };
        // d/dQ_i of mean (Q_i − y)² − β·mean_real Q_i is (2/n)·(Q_i − y − c·[row is real]) with
        // c = n·β/(2·n_real): folding the conservative term's real-row part into a shifted target
        // makes the whole gradient one elementwise op.
        let shift = n as f32 * config.cql_weight / (2.0 * n_real as f32);
        let shifts: Vec<f32> = (0..n).map(|row| if row < n_real { shift } else { 0.0 }).collect();
        device.write(real_shift, &shifts)?;
        let inv_n = 1.0 / n as f32;

        let update = device.program(&u, |b| {
            temperature.record_alpha(b)?;
            real_batch.record_sample(b, real, update_counter, seed, "combo.minibatch.real")?;
            model_batch.record_sample(b, model, update_counter, seed, "combo.minibatch.model")?;
            for (top, bottom, out) in [
                (real_batch.obs, model_batch.obs, mix.obs),
                (real_batch.action, model_batch.action, mix.action),
                (real_batch.reward, model_batch.reward, mix.reward),
                (real_batch.next_obs, model_batch.next_obs, mix.next_obs),
                (real_batch.terminated, model_batch.terminated, mix.terminated),
            ] {
                stack_rows(b, top, bottom, out)?;
            }
            // (1), (2): actor step on mean(α log π(a|s) − min Q(s, a)) over the mixed rows, then α.
            policy_step.record(b, actor, critic, temperature, (actor_adam, alpha_adam), update_counter)?;
            // (3) TD target from the updated actor, deterministic backup:
            // y = r + γ(1 − terminated)·min Q'(s', a'), a' ~ π(s').
            actor.record_sample(b, &next, update_counter, seed, "combo.noise.next")?;
            critic.record_eval(b, &critic.target, &target_eval, mix.next_obs, next.action)?;
            b.affine(mix.terminated, -1.0, 1.0, not_done, Accumulate::Overwrite)?;
            b.binary(not_done, target_eval.q_min, discounted, BinaryOp::Mul, config.gamma, Accumulate::Overwrite)?;
            b.binary(mix.reward, discounted, y, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            // TD loss and the real-row part of the conservative term, on the mixed rows.
            critic.record_eval(b, &critic.online, &q_eval, mix.obs, mix.action)?;
            let q = q_eval.acts.output();
            b.binary(q, y, squared_error, BinaryOp::SquaredDiff, 2.0, Accumulate::Overwrite)?;
            b.reduce_all(squared_error, metrics.td_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
            b.binary(y, real_shift, y_shifted, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            b.binary(q, y_shifted, q_eval.acts.d_output(), BinaryOp::Sub, 2.0 * inv_n, Accumulate::Overwrite)?;
            b.copy_strided(q, (0, n), q_real, (0, n_real), 2, n_real, Accumulate::Overwrite)?;
            b.reduce_all(q_real, metrics.q_real, ReduceOp::Mean, Accumulate::Overwrite)?;
            critic.online.backward(b, &q_eval.acts, ParamGrads::Overwrite)?;
            // (4) the logsumexp part of the conservative term at the model states, gradients into
            // the critics only (the sampled actions and log π are constants here).
            cql.record(b, actor, critic, &model_batch, update_counter, seed)?;
            critic.online.backward(b, &cql.eval.acts, ParamGrads::Add)?;
            critic_adam.record_step(b)?;
            // Σ_i β(mean_s lse_i − mean_real Q_i) = 2β(mean over both critics of each).
            b.reduce_all(cql.logsumexp, metrics.logsumexp, ReduceOp::Mean, Accumulate::Overwrite)?;
            b.binary(
                metrics.logsumexp,
                metrics.q_real,
                metrics.conservative,
                BinaryOp::Sub,
                2.0 * config.cql_weight,
                Accumulate::Overwrite,
            )?;
            // (5) targets.
            record_polyak(b, critic.target.params(), critic.online.params(), config.tau)?;
            b.increment(update_counter)
        })?;

        Ok(Combo {
            config,
            nets,
            acting,
            real_batch,
            model_batch,
            mix,
            next,
            q_eval,
            cql,
            update,
            policy_step,
            metrics,
        })
    }

    /// Queues one gradient step (one submission on wgpu; nothing read back).
    pub fn update(&self, device: &mut Device) -> Result<()> {
        device.run(&self.update)
    }

    /// Reads the last step's scalars (a readback: call it only when logging).
    pub fn metrics(&self, device: &mut Device) -> Result<ComboMetrics> {
        let mut one = |t: Tensor| device.read(t).map(|v| v[0]);
        Ok(ComboMetrics {
            td_loss: one(self.metrics.td_loss)?,
            conservative: one(self.metrics.conservative)?,
            actor_loss: one(self.policy_step.actor_loss)?,
            alpha: one(self.nets.temperature.alpha)?,
            log_prob: one(self.policy_step.mean_log_prob)?,
            q_real: one(self.metrics.q_real)?,
            logsumexp: one(self.metrics.logsumexp)?,
        })
    }

    /// Actions for `obs` (rows × obs_dim): sampled, or tanh(mean) when `deterministic` (evaluation).
    pub fn act(&mut self, device: &mut Device, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        self.acting.act(device, &self.nets.actor, obs, deterministic)
    }

    // ---------------------------------------------------------------------------------------------
    // Checkpoint state
    // ---------------------------------------------------------------------------------------------

    /// Every trained parameter: actor, online critics, target critics, log α.
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.nets.params()
    }

    /// The u32 counter tensors, in `ComboCounters` order.
    fn counter_tensors(&self) -> [Tensor; 5] {
        let [update, actor, critic, alpha] = self.nets.counters();
        [update, self.acting.counter, actor, critic, alpha]
    }

    /// Adds every parameter (by its dotted name) with its Adam moments (`<name>.adam_m|v`) to `snapshot`.
    pub fn snapshot_tensors(&self, device: &mut Device, snapshot: &mut Snapshot) -> Result<()> {
        save_params(device, snapshot, self.params())
    }

    /// The device counters, for the job's checkpoint state.
    pub fn counters(&self, device: &mut Device) -> Result<ComboCounters> {
        let v = read_counters(device, &self.counter_tensors())?;
        Ok(ComboCounters { update: v[0], act: v[1], actor_adam: v[2], critic_adam: v[3], alpha_adam: v[4] })
    }

    /// Restores what `snapshot_tensors` and `counters` saved into an agent built with the same name,
    /// config and seed (the seed keys the random streams of the recorded programs).
    pub fn restore(&self, device: &mut Device, checkpoint: &Checkpoint, counters: &ComboCounters) -> Result<()> {
        load_params(device, checkpoint, self.params())?;
        let c = counters;
        write_counters(device, &self.counter_tensors(), &[c.update, c.act, c.actor_adam, c.critic_adam, c.alpha_adam])
    }
}

/// Records `out = [top ; bottom]` stacked by rows.
fn stack_rows(b: &mut ProgramBuilder<'_>, top: Tensor, bottom: Tensor, out: Tensor) -> Result<()> {
    let len = |t: Tensor| b.shape_of(t).iter().product::<usize>();
    let (top_len, bottom_len) = (len(top), len(bottom));
    b.copy_strided(top, (0, top_len), out, (0, top_len), 1, top_len, Accumulate::Overwrite)?;
    b.copy_strided(bottom, (0, bottom_len), out, (top_len, bottom_len), 1, bottom_len, Accumulate::Overwrite)
}

impl CqlTensors {
    fn new(device: &mut Device, label: &str, actor: &Actor, critic: &TwinCritic, config: &ComboConfig) -> Result<Self> {
        let (o, a, m, r) = (config.obs_dim, config.act_dim, config.model_rows(), config.num_repeat_actions);
        let g = 3 * r;
        let t = |device: &mut Device, name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let states = t(device, "states", &[2 * m, o])?;
        let cql = CqlTensors {
            states,
            policy_acts: actor.mlp.activations(device, &format!("{label}.pi"), states, 2 * m, false)?,
            heads: t(device, "heads", &[2 * m * r, 2 * a])?,
            noise: t(device, "noise", &[2 * m * r, a])?,
            policy_action: t(device, "policy_action", &[2 * m * r, a])?,
            log_prob: t(device, "log_prob", &[2 * m * r, 1])?,
            uniform: t(device, "uniform", &[m * r, a])?,
            rep_obs: t(device, "rep_obs", &[m * g, o])?,
            actions: t(device, "actions", &[m * g, a])?,
            eval: critic.eval_tensors(device, &format!("{label}.q"), &critic.online, m * g, false)?,
            offsets: t(device, "offsets", &[m, g])?,
            values: t(device, "values", &[2, m, g])?,
            logsumexp: t(device, "logsumexp", &[2, m])?,
            policy_index: device.tensor_u32(&format!("{label}.policy_index"), &[2 * m * r])?,
            rep_index: device.tensor_u32(&format!("{label}.rep_index"), &[m * g])?,
            neg_log_prob: t(device, "neg_log_prob", &[2 * m * r, 1])?,
            d_logsumexp: t(device, "d_logsumexp", &[2, m])?,
            temperature: config.cql_temperature,
            weight: config.cql_weight,
        };
        // Sample row s·2R + b·R + k takes the head of state row b·M + s of [s ; s′]; critic row
        // s·G + j takes s.
        let policy_index: Vec<u32> = (0..m).flat_map(|s| (0..2 * r).map(move |j| ((j / r) * m + s) as u32)).collect();
        let rep_index: Vec<u32> = (0..m * g).map(|row| (row / g) as u32).collect();
        device.write_u32(cql.policy_index, &policy_index)?;
        device.write_u32(cql.rep_index, &rep_index)?;
        Ok(cql)
    }

    /// Records the values, their per-state logsumexp, and its gradient β/M·softmax into the critic
    /// outputs' gradient (the caller runs the critics' backward).
    fn record(
        &self,
        b: &mut ProgramBuilder<'_>,
        actor: &Actor,
        critic: &TwinCritic,
        model: &Minibatch,
        counter: Tensor,
        seed: u64,
    ) -> Result<()> {
        let (a, m) = (actor.act_dim, b.shape_of(self.logsumexp)[1]);
        let (two_r, g) = (b.shape_of(self.log_prob)[0] / m, b.shape_of(self.offsets)[1]);
        stack_rows(b, model.obs, model.next_obs, self.states)?;
        // The head depends on the state only: evaluate it once per state, not once per sample.
        actor.mlp.forward(b, &self.policy_acts)?;
        b.gather_rows(self.policy_acts.output(), self.policy_index, self.heads)?;
        let sample = (self.noise, self.policy_action, self.log_prob);
        actor.record_tanh_gaussian(b, self.heads, sample, counter, (seed, "combo.noise.cql"))?;
        b.random(self.uniform, counter, seed, "combo.uniform", Distribution::Uniform { lo: -1.0, hi: 1.0 })?;
        // Each state's G actions side by side: 2R policy actions, then R uniform ones.
        b.copy_strided(
            self.policy_action,
            (0, two_r * a),
            self.actions,
            (0, g * a),
            m,
            two_r * a,
            Accumulate::Overwrite,
        )?;
        b.copy_strided(
            self.uniform,
            (0, (g - two_r) * a),
            self.actions,
            (two_r * a, g * a),
            m,
            (g - two_r) * a,
            Accumulate::Overwrite,
        )?;
        b.gather_rows(model.obs, self.rep_index, self.rep_obs)?;
        critic.record_eval(b, &critic.online, &self.eval, self.rep_obs, self.actions)?;
        // values = Q − log π for policy actions, Q − ln(0.5^A) for uniform ones.
        b.fill(self.offsets, a as f32 * std::f32::consts::LN_2)?;
        b.scale(self.log_prob, -1.0, self.neg_log_prob)?;
        b.copy_strided(self.neg_log_prob, (0, two_r), self.offsets, (0, g), m, two_r, Accumulate::Overwrite)?;
        b.binary(self.eval.acts.output(), self.offsets, self.values, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
        // conservative_i = β·mean_s T·logsumexp(values_i[s]/T) − …: its gradient per state is β/M.
        b.logsumexp(self.values, self.logsumexp, self.temperature)?;
        b.fill(self.d_logsumexp, self.weight / m as f32)?;
        b.logsumexp_backward(
            self.values,
            self.logsumexp,
            self.d_logsumexp,
            self.eval.acts.d_output(),
            self.temperature,
            Accumulate::Overwrite,
        )
    }
}
