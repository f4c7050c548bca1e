//! PEX — Policy Expansion (Zhang, Xu, Yu, ICLR 2023; SPEC §8.2): IQL offline, then online a policy
//! set {π0 frozen offline policy, π1 new policy} whose members propose actions and a critic-based
//! softmax picks one. This module owns the networks and the update programs; `offline` is the IQL
//! job (`relce-gpu iql`), `online` the PEX job (`relce-gpu pex`).
//!
//! What is here:
//! - [`GaussianPolicy`]: MLP s → hidden (ReLU) → tanh mean, a state-independent log-std parameter
//!   clamped to [−5, 2], unsquashed samples (PEX `GaussianPolicy`, `scale_distribution=False`).
//! - [`IqlNets`]: policy, twin critics with a Polyak target (`sac::TwinCritic`), value MLP, optimisers.
//! - [`ValueAndCritic`]: the V step (expectile of min Q'(s, a) − V(s)) and the Q step (MSE to
//!   r + γ(1 − terminated)·V(s')), shared by both phases; [`Awr`]: the advantage-weighted policy
//!   step; [`IqlStep`] = V, Q, Polyak, AWR on the batch's actions with the V before its step.
//! - [`Compose`]: the policy set's action choice, training (sample of π1, categorical draw) or
//!   evaluation (ε-greedy on both), recorded on the device; [`PexStep`] = V, Q, Polyak, then AWR on
//!   π1 at composed actions with the updated V, as `pex/algorithms/pex.py` does.
//!
//! Order of operations (`pex/algorithms/iql.py` `update`): min Q'(s, a) and V(s') first, then the
//! V step, the Q step on the old V(s'), Polyak, and the policy step with the advantage computed by
//! the V step (IQL) or recomputed with the updated V and the updated critics' choice (PEX).

pub mod offline;
pub mod online;

use serde::{Deserialize, Serialize};

use crate::Result;
use crate::algo::Dims;
use crate::algo::replay::Minibatch;
use crate::algo::sac::{CriticEval, TwinCritic};
use crate::compute::rng::HostStream;
use crate::compute::{
    Accumulate, Activation, AdamConfig, BinaryOp, Device, Distribution, Program, ProgramBuilder, ReduceOp, Tensor,
    UnaryOp,
};
use crate::nn::{Activations, Adam, Init, Mlp, Param, ParamGrads, record_polyak};
use crate::run::{Section, Validate};

/// Bounds of the policies' log-std (PEX `LOG_STD_MIN`, `LOG_STD_MAX`).
pub const LOG_STD_BOUNDS: (f32, f32) = (-5.0, 2.0);
/// Upper clamp of the advantage weights exp(β·adv) (PEX `EXP_ADV_MAX`).
pub const EXP_ADV_MAX: f32 = 100.0;

/// `[iql]`: IQL's networks and update (SPEC §8.2), shared by the offline job and PEX online.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IqlConfig {
    #[serde(skip)]
    pub obs_dim: usize,
    #[serde(skip)]
    pub act_dim: usize,
    /// Hidden widths of policy, critics and value (units, each 1..=8192; [256, 256]).
    pub hidden: Vec<usize>,
    /// Minibatch rows per update (rows, 2..=65536; 256; online half from each buffer).
    pub batch: usize,
    /// Discount (in (0, 1]; 0.99).
    pub gamma: f32,
    /// Polyak rate of the target critics (in (0, 1]; 0.005).
    pub target_update_rate: f32,
    /// Adam learning rate of policy, critics and value (in (0, 1]; 3e-4).
    pub lr: f32,
    /// Expectile τ of the V loss (in (0, 1); 0.9, PEX README for locomotion).
    pub expectile: f32,
    /// Inverse temperature β of the advantage weights (> 0; 10).
    pub beta: f32,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            obs_dim: 0,
            act_dim: 0,
            hidden: vec![256, 256],
            batch: 256,
            gamma: 0.99,
            target_update_rate: 0.005,
            lr: 3e-4,
            expectile: 0.9,
            beta: 10.0,
        }
    }
}

impl IqlConfig {
    /// This config for a task of `dims`.
    pub fn with_dims(self, dims: Dims) -> Self {
        IqlConfig { obs_dim: dims.obs_dim, act_dim: dims.act_dim, ..self }
    }
}

impl Validate for IqlConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        let widths_ok = !self.hidden.is_empty() && self.hidden.iter().all(|&w| (1..=8192).contains(&w));
        v.rule("hidden", widths_ok, "expected a non-empty list of widths in 1..=8192");
        v.in_range("batch", self.batch, 2, 65536);
        v.in_range_open_low("gamma", f64::from(self.gamma), 0.0, 1.0);
        v.in_range_open_low("target_update_rate", f64::from(self.target_update_rate), 0.0, 1.0);
        v.in_range_open_low("lr", f64::from(self.lr), 0.0, 1.0);
        let e = f64::from(self.expectile);
        v.rule("expectile", e > 0.0 && e < 1.0, "expected a value in (0, 1)");
        let b = f64::from(self.beta);
        v.rule("beta", b > 0.0 && b <= 1e3, "expected a value in (0, 1000]");
    }
}

fn rows_of(b: &ProgramBuilder<'_>, t: Tensor) -> usize {
    b.shape_of(t).iter().rev().skip(1).product()
}

// -------------------------------------------------------------------------------------------------
// The Gaussian policy with a state-independent log-std
// -------------------------------------------------------------------------------------------------

/// MLP obs → hidden (ReLU) → act with tanh (the mean, in [−1, 1]), and log-std (act) shared by all
/// states.
#[derive(Clone, Debug)]
pub struct GaussianPolicy {
    pub mlp: Mlp,
    pub log_std: Param,
    pub act_dim: usize,
}

/// The tensors of a sample mean + e^clamp(log-std)·ε at `rows` states.
#[derive(Clone, Debug)]
pub struct SampleTensors {
    pub noise: Tensor,
    clamped: Tensor,
    std: Tensor,
    /// e^clamp(log-std)·ε, (rows, act).
    pub scaled: Tensor,
}

impl GaussianPolicy {
    /// Xavier-uniform weights and zero biases from `init`, log-std 0 (PEX `weights_init_`).
    pub fn new(device: &mut Device, name: &str, config: &IqlConfig, init: &mut HostStream) -> Result<Self> {
        let sizes = Self::sizes(config);
        let mlp =
            Mlp::new(device, name, 1, &sizes, Activation::Relu, Activation::Tanh, true, Init::XavierUniform, init)?;
        let log_std = Param::new(device, &format!("{name}.log_std"), &[config.act_dim], &vec![0.0; config.act_dim])?;
        Ok(GaussianPolicy { mlp, log_std, act_dim: config.act_dim })
    }

    /// A policy of frozen parameters (zeros until loaded): PEX's π0.
    pub fn frozen(device: &mut Device, name: &str, config: &IqlConfig) -> Result<Self> {
        let sizes = Self::sizes(config);
        let mlp = Mlp::frozen(device, name, 1, &sizes, Activation::Relu, Activation::Tanh, true)?;
        let log_std = Param::frozen(device, &format!("{name}.log_std"), &[config.act_dim])?;
        Ok(GaussianPolicy { mlp, log_std, act_dim: config.act_dim })
    }

    fn sizes(config: &IqlConfig) -> Vec<usize> {
        std::iter::once(config.obs_dim).chain(config.hidden.iter().copied()).chain([config.act_dim]).collect()
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.mlp.params().chain([&self.log_std])
    }

    /// Tensors for samples at `rows` states.
    pub fn sample_tensors(&self, device: &mut Device, label: &str, rows: usize) -> Result<SampleTensors> {
        let a = self.act_dim;
        Ok(SampleTensors {
            noise: device.tensor(&format!("{label}.noise"), &[rows, a])?,
            clamped: device.tensor(&format!("{label}.log_std_clamped"), &[a])?,
            std: device.tensor(&format!("{label}.std"), &[a])?,
            scaled: device.tensor(&format!("{label}.scaled_noise"), &[rows, a])?,
        })
    }

    /// Records ε ~ N(0, 1) from `stream` at the device counter and `s.scaled` = e^clamp(log-std)·ε.
    pub fn record_noise(
        &self,
        b: &mut ProgramBuilder<'_>,
        s: &SampleTensors,
        counter: Tensor,
        (seed, stream): (u64, &str),
    ) -> Result<()> {
        let (lo, hi) = LOG_STD_BOUNDS;
        b.random(s.noise, counter, seed, stream, Distribution::Normal { mean: 0.0, std: 1.0 })?;
        b.unary(self.log_std.value, s.clamped, UnaryOp::Clamp, lo, hi, Accumulate::Overwrite)?;
        b.unary(s.clamped, s.std, UnaryOp::Exp, 0.0, 0.0, Accumulate::Overwrite)?;
        b.binary(s.noise, s.std, s.scaled, BinaryOp::Mul, 1.0, Accumulate::Overwrite)
    }
}

/// Deterministic acting (the mean) of a [`GaussianPolicy`], one program per row count, built on
/// first use: one upload, one program, one readback per call.
#[derive(Debug, Default)]
pub struct MeanActing {
    by_rows: Vec<(usize, Tensor, Activations, Program)>,
}

impl MeanActing {
    /// The means at `obs` (rows × obs_dim).
    pub fn act(&mut self, device: &mut Device, policy: &GaussianPolicy, obs: &[f32]) -> Result<Vec<f32>> {
        let rows = obs.len() / policy.mlp.d_in();
        if !self.by_rows.iter().any(|(r, ..)| *r == rows) {
            let label = format!("{}.mean_act{rows}", policy.mlp.name);
            let input = device.tensor(&format!("{label}.obs"), &[rows, policy.mlp.d_in()])?;
            let acts = policy.mlp.inference_activations(device, &label, input, rows)?;
            let program = device.program(&label, |b| policy.mlp.forward(b, &acts))?;
            self.by_rows.push((rows, input, acts, program));
        }
        let (_, input, acts, program) = self.by_rows.iter().find(|(r, ..)| *r == rows).expect("built above");
        device.write(*input, obs)?;
        device.run(program)?;
        device.read(acts.output())
    }
}

// -------------------------------------------------------------------------------------------------
// Networks
// -------------------------------------------------------------------------------------------------

/// What an IQL update trains: policy, twin critics (and target), value, their optimisers.
pub struct IqlNets {
    pub policy: GaussianPolicy,
    pub critic: TwinCritic,
    pub value: Mlp,
    pub policy_adam: Adam,
    pub critic_adam: Adam,
    pub value_adam: Adam,
    /// u32 draw counter of the update's random streams.
    pub update_counter: Tensor,
}

impl IqlNets {
    /// Critics and value named `iql.*` from `seed`'s `iql.init` stream (PyTorch default init), the
    /// policy named `policy` from its own `<policy>.init` stream; the policy's rate cosine-annealed
    /// over `cosine_steps` when given.
    pub fn new(
        device: &mut Device,
        config: &IqlConfig,
        seed: u64,
        policy: &str,
        cosine_steps: Option<u32>,
    ) -> Result<IqlNets> {
        let (o, a) = (config.obs_dim, config.act_dim);
        let mut policy_init = HostStream::new(seed, &format!("{policy}.init"));
        let policy = GaussianPolicy::new(device, policy, config, &mut policy_init)?;
        let mut init = HostStream::new(seed, "iql.init");
        let critic = TwinCritic::new(device, "iql.critic", o + a, &config.hidden, &mut init)?;
        let sizes: Vec<usize> = std::iter::once(o).chain(config.hidden.iter().copied()).chain([1]).collect();
        let value = Mlp::new(
            device,
            "iql.value",
            1,
            &sizes,
            Activation::Relu,
            Activation::Identity,
            true,
            Init::UniformFanIn,
            &mut init,
        )?;
        let mut policy_adam = Adam::new(device, &format!("{}.adam", policy.mlp.name))?;
        let policy_config = AdamConfig::new(config.lr);
        let policy_config = cosine_steps.map_or(policy_config, |t| policy_config.cosine(t));
        policy_adam.add(policy.params(), policy_config);
        let mut critic_adam = Adam::new(device, "iql.critic.adam")?;
        critic_adam.add(critic.online.params(), AdamConfig::new(config.lr));
        let mut value_adam = Adam::new(device, "iql.value.adam")?;
        value_adam.add(value.params(), AdamConfig::new(config.lr));
        let update_counter = device.tensor_u32("iql.update.counter", &[1])?;
        Ok(IqlNets { policy, critic, value, policy_adam, critic_adam, value_adam, update_counter })
    }

    /// Critics, target critics and value: what PEX loads from the offline run.
    pub fn critic_params(&self) -> impl Iterator<Item = &Param> {
        self.critic.online.params().chain(self.critic.target.params()).chain(self.value.params())
    }

    /// Every parameter: policy, critics, target critics, value (for checkpoints).
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.policy.params().chain(self.critic_params())
    }

    /// The update's u32 counters: random-stream draws and the three Adam steps.
    pub fn counters(&self) -> [Tensor; 4] {
        [self.update_counter, self.policy_adam.step, self.critic_adam.step, self.value_adam.step]
    }
}

// -------------------------------------------------------------------------------------------------
// V and Q steps
// -------------------------------------------------------------------------------------------------

/// The V step and the Q step on one minibatch (`iql.py` `update` up to Polyak): min Q'(s, a) and
/// V(s') with the networks before the update; V on Σ expectile_τ(min Q'(s, a) − V(s)) / rows; the
/// critics on the mean over both of mean (Q_i(s, a) − y)², y = r + γ(1 − terminated)·V(s'); Polyak.
pub struct ValueAndCritic {
    target_eval: CriticEval,
    next_v: Activations,
    v: Activations,
    /// min Q'(s, a) − V(s) with V before its step, (rows, 1).
    pub adv: Tensor,
    /// [relu(adv), weight·adv, weight·adv²], each (rows, 1).
    v_terms: [Tensor; 3],
    pub v_loss: Tensor,
    /// [1 − terminated, discounted V(s'), y], each (rows, 1).
    y_terms: [Tensor; 3],
    q_eval: CriticEval,
    squared_error: Tensor,
    pub q_loss: Tensor,
    /// mean min Q'(s, a) of the batch, (1).
    pub q_mean: Tensor,
    config: IqlConfig,
}

impl ValueAndCritic {
    pub fn new(
        device: &mut Device,
        label: &str,
        nets: &IqlNets,
        config: &IqlConfig,
        batch: &Minibatch,
    ) -> Result<Self> {
        let rows = config.batch;
        let critic = &nets.critic;
        let target_eval = critic.eval_tensors(device, &format!("{label}.q_target"), &critic.target, rows, false)?;
        let q_eval = critic.eval_tensors(device, &format!("{label}.q"), &critic.online, rows, false)?;
        let next_v = nets.value.inference_activations(device, &format!("{label}.next_v"), batch.next_obs, rows)?;
        let v = nets.value.activations(device, &format!("{label}.v"), batch.obs, rows, false)?;
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        Ok(ValueAndCritic {
            target_eval,
            next_v,
            v,
            adv: t("adv", &[rows, 1])?,
            v_terms: [t("adv_relu", &[rows, 1])?, t("weighted_adv", &[rows, 1])?, t("v_terms", &[rows, 1])?],
            v_loss: t("v_loss", &[1])?,
            y_terms: [t("not_done", &[rows, 1])?, t("discounted", &[rows, 1])?, t("y", &[rows, 1])?],
            q_eval,
            squared_error: t("squared_error", &[2, rows, 1])?,
            q_loss: t("q_loss", &[1])?,
            q_mean: t("q_mean", &[1])?,
            config: config.clone(),
        })
    }

    /// Records the V step, the Q step and Polyak on `batch`.
    pub fn record(&self, b: &mut ProgramBuilder<'_>, nets: &IqlNets, batch: &Minibatch) -> Result<()> {
        let (critic, value, c) = (&nets.critic, &nets.value, &self.config);
        let inv_rows = 1.0 / c.batch as f32;
        critic.record_eval(b, &critic.target, &self.target_eval, batch.obs, batch.action)?;
        let q_target = self.target_eval.q_min;
        b.reduce_all(q_target, self.q_mean, ReduceOp::Mean, Accumulate::Overwrite)?;
        value.forward(b, &self.next_v)?;
        // V: weight·adv = (1 − τ)·adv + (2τ − 1)·relu(adv) (τ above 0, 1 − τ at or below);
        // loss = mean(weight·adv²); dL/dV = −2·weight·adv / rows.
        value.forward(b, &self.v)?;
        b.binary(q_target, self.v.output(), self.adv, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
        let [relu, weighted, v_terms] = self.v_terms;
        let tau = c.expectile;
        b.unary(self.adv, relu, UnaryOp::Relu, 0.0, 0.0, Accumulate::Overwrite)?;
        b.affine(self.adv, 1.0 - tau, 0.0, weighted, Accumulate::Overwrite)?;
        b.add_scaled(relu, 2.0 * tau - 1.0, weighted)?;
        b.binary(weighted, self.adv, v_terms, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.reduce_all(v_terms, self.v_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.scale(weighted, -2.0 * inv_rows, self.v.d_output())?;
        value.backward(b, &self.v, ParamGrads::Overwrite)?;
        nets.value_adam.record_step(b)?;
        // Q: y = r + γ(1 − terminated)·V(s') with V before its step; the loss averages both critics'
        // MSE, so dL/dQ_i = (Q_i − y)/rows.
        let [not_done, discounted, y] = self.y_terms;
        b.affine(batch.terminated, -1.0, 1.0, not_done, Accumulate::Overwrite)?;
        b.binary(not_done, self.next_v.output(), discounted, BinaryOp::Mul, c.gamma, Accumulate::Overwrite)?;
        b.binary(batch.reward, discounted, y, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
        critic.record_eval(b, &critic.online, &self.q_eval, batch.obs, batch.action)?;
        let q = self.q_eval.acts.output();
        b.binary(q, y, self.q_eval.acts.d_output(), BinaryOp::Sub, inv_rows, Accumulate::Overwrite)?;
        b.binary(q, y, self.squared_error, BinaryOp::SquaredDiff, 1.0, Accumulate::Overwrite)?;
        b.reduce_all(self.squared_error, self.q_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        critic.online.backward(b, &self.q_eval.acts, ParamGrads::Overwrite)?;
        nets.critic_adam.record_step(b)?;
        record_polyak(b, critic.target.params(), critic.online.params(), c.target_update_rate)
    }
}

// -------------------------------------------------------------------------------------------------
// Advantage-weighted policy step
// -------------------------------------------------------------------------------------------------

/// The policy step on mean(min(exp(β·adv), 100)·(−log π(a|s))), the weights carrying no gradient.
/// The policy's forward at the batch states is `acts` (the caller records it before [`Awr::record`]).
pub struct Awr {
    pub acts: Activations,
    /// [β·adv, exp(β·adv), weight], each (rows, 1).
    weight_terms: [Tensor; 3],
    log_prob: Tensor,
    d_log_prob: Tensor,
    loss_terms: Tensor,
    pub loss: Tensor,
    beta: f32,
}

impl Awr {
    pub fn new(
        device: &mut Device,
        label: &str,
        policy: &GaussianPolicy,
        obs: Tensor,
        rows: usize,
        beta: f32,
    ) -> Result<Self> {
        let acts = policy.mlp.activations(device, &format!("{label}.pi"), obs, rows, false)?;
        let mut t = |name: &str| device.tensor(&format!("{label}.{name}"), &[rows, 1]);
        Ok(Awr {
            acts,
            weight_terms: [t("beta_adv")?, t("exp_adv")?, t("awr_weight")?],
            log_prob: t("log_prob")?,
            d_log_prob: t("d_log_prob")?,
            loss_terms: t("awr_terms")?,
            loss: device.tensor(&format!("{label}.policy_loss"), &[1])?,
            beta,
        })
    }

    /// Records the step of `policy` towards `action` with the weights of `adv`.
    pub fn record(
        &self,
        b: &mut ProgramBuilder<'_>,
        policy: &GaussianPolicy,
        adam: &Adam,
        adv: Tensor,
        action: Tensor,
    ) -> Result<()> {
        let [beta_adv, exp_adv, weight] = self.weight_terms;
        let inv_rows = 1.0 / rows_of(b, adv) as f32;
        b.scale(adv, self.beta, beta_adv)?;
        b.unary(beta_adv, exp_adv, UnaryOp::Exp, 0.0, 0.0, Accumulate::Overwrite)?;
        b.unary(exp_adv, weight, UnaryOp::Clamp, 0.0, EXP_ADV_MAX, Accumulate::Overwrite)?;
        let (mean, log_std) = (self.acts.output(), policy.log_std.value);
        b.gaussian_log_prob(mean, log_std, action, self.log_prob, LOG_STD_BOUNDS)?;
        b.binary(weight, self.log_prob, self.loss_terms, BinaryOp::Mul, -1.0, Accumulate::Overwrite)?;
        b.reduce_all(self.loss_terms, self.loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.scale(weight, -inv_rows, self.d_log_prob)?;
        let (d_mean, d_log_std) = (self.acts.d_output(), policy.log_std.grad()?);
        let bounds = LOG_STD_BOUNDS;
        b.gaussian_log_prob_backward(
            mean,
            log_std,
            action,
            self.d_log_prob,
            d_mean,
            d_log_std,
            bounds,
            Accumulate::Overwrite,
        )?;
        policy.mlp.backward(b, &self.acts, ParamGrads::Overwrite)?;
        adam.record_step(b)
    }
}

/// Scalars of the last update, read back only when logged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateMetrics {
    /// mean expectile loss of V.
    pub value_loss: f32,
    /// mean over both critics of mean (Q − y)².
    pub critic_loss: f32,
    /// mean(weight·(−log π)).
    pub policy_loss: f32,
    /// mean min Q'(s, a) at the batch's actions.
    pub q: f32,
}

fn read_metrics(device: &mut Device, vq: &ValueAndCritic, awr: &Awr) -> Result<UpdateMetrics> {
    let mut one = |t: Tensor| device.read(t).map(|v| v[0]);
    Ok(UpdateMetrics {
        value_loss: one(vq.v_loss)?,
        critic_loss: one(vq.q_loss)?,
        policy_loss: one(awr.loss)?,
        q: one(vq.q_mean)?,
    })
}

/// One IQL update on the minibatch tensors it was built for: V, Q, Polyak, then the policy on the
/// batch's actions with the advantage of the V step (V before its update, as `iql.py` passes it).
pub struct IqlStep {
    pub vq: ValueAndCritic,
    pub awr: Awr,
}

impl IqlStep {
    pub fn new(
        device: &mut Device,
        label: &str,
        nets: &IqlNets,
        config: &IqlConfig,
        batch: &Minibatch,
    ) -> Result<Self> {
        let vq = ValueAndCritic::new(device, label, nets, config, batch)?;
        let awr = Awr::new(device, label, &nets.policy, batch.obs, config.batch, config.beta)?;
        Ok(IqlStep { vq, awr })
    }

    pub fn record(&self, b: &mut ProgramBuilder<'_>, nets: &IqlNets, batch: &Minibatch) -> Result<()> {
        self.vq.record(b, nets, batch)?;
        nets.policy.mlp.forward(b, &self.awr.acts)?;
        self.awr.record(b, &nets.policy, &nets.policy_adam, self.vq.adv, batch.action)?;
        b.increment(nets.update_counter)
    }

    pub fn metrics(&self, device: &mut Device) -> Result<UpdateMetrics> {
        read_metrics(device, &self.vq, &self.awr)
    }
}

// -------------------------------------------------------------------------------------------------
// PEX: the policy set's choice
// -------------------------------------------------------------------------------------------------

/// Training (π1 sampled, the member drawn from the softmax) or evaluation (ε-greedy on both).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ComposeMode {
    Train,
    /// With probability ε π1's sample instead of its mean, and a draw from the softmax instead
    /// of its argmax (PEX `epsilon_greedy_sample`, independently per row).
    Eval {
        epsilon: f32,
    },
}

/// The composed action at `rows` states (`pex.py` `select_action`): a1 = π0's mean, a2 = π1's
/// sample (or its ε-greedy choice), logits = inv_temperature·[min Q(s, a1), min Q(s, a2)] through
/// the online critics; a2 is taken with probability softmax(logits)[1] = σ(inv_t·(Q2 − Q1)) (training),
/// or where Q2 > Q1, with probability ε a draw instead (evaluation). The π1 forward is the caller's.
pub struct Compose {
    offline_acts: Activations,
    sample: SampleTensors,
    q1: CriticEval,
    q2: CriticEval,
    /// π1's proposal, (rows, act).
    pub a2: Tensor,
    /// (rows, 1): inv_t·(Q2 − Q1), σ of it, the uniform draw, the choice (1 = a2).
    logit: Tensor,
    pub p2: Tensor,
    uniform: Tensor,
    pub choice: Tensor,
    /// Evaluation only: the ε constant and [gate u, gate, argmax, draw, draw − argmax, explore u,
    /// explore] (rows, 1), gated noise (rows, act).
    eval: Option<(Tensor, [Tensor; 7], Tensor)>,
    delta: Tensor,
    /// The composed action, (rows, act).
    pub action: Tensor,
    inv_temperature: f32,
    prefix: String,
}

impl Compose {
    /// Tensors at the `rows` states in `obs`; random streams named `<prefix>.*` (a prefix per program).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        device: &mut Device,
        prefix: &str,
        offline: &GaussianPolicy,
        pi1: &GaussianPolicy,
        critic: &TwinCritic,
        obs: Tensor,
        rows: usize,
        (mode, inv_temperature): (ComposeMode, f32),
    ) -> Result<Compose> {
        let a = pi1.act_dim;
        let offline_acts = offline.mlp.inference_activations(device, &format!("{prefix}.pi0"), obs, rows)?;
        let sample = pi1.sample_tensors(device, &format!("{prefix}.pi1"), rows)?;
        let q1 = critic.eval_tensors(device, &format!("{prefix}.q1"), &critic.online, rows, false)?;
        let q2 = critic.eval_tensors(device, &format!("{prefix}.q2"), &critic.online, rows, false)?;
        let mut col = |name: &str| device.tensor(&format!("{prefix}.{name}"), &[rows, 1]);
        let (logit, p2, uniform, choice) = (col("logit")?, col("p2")?, col("u_choice")?, col("choice")?);
        let eval = match mode {
            ComposeMode::Train => None,
            ComposeMode::Eval { epsilon } => {
                let eps = device.tensor(&format!("{prefix}.epsilon"), &[1])?;
                device.write(eps, &[epsilon])?;
                let gated = device.tensor(&format!("{prefix}.gated_noise"), &[rows, a])?;
                let names = ["u_gate", "gate", "argmax", "draw", "draw_minus_argmax", "u_explore", "explore"];
                let cols: Vec<Tensor> =
                    names.iter().map(|n| device.tensor(&format!("{prefix}.{n}"), &[rows, 1])).collect::<Result<_>>()?;
                Some((eps, cols.try_into().expect("seven names"), gated))
            }
        };
        Ok(Compose {
            offline_acts,
            sample,
            q1,
            q2,
            a2: device.tensor(&format!("{prefix}.a2"), &[rows, a])?,
            logit,
            p2,
            uniform,
            choice,
            eval,
            delta: device.tensor(&format!("{prefix}.delta"), &[rows, a])?,
            action: device.tensor(&format!("{prefix}.action"), &[rows, a])?,
            inv_temperature,
            prefix: prefix.to_string(),
        })
    }

    /// π0's mean a1, (rows, act).
    pub fn a1(&self) -> Tensor {
        self.offline_acts.output()
    }

    /// Records the choice at `obs` given π1's mean `pi1_mean` (its forward already recorded), with
    /// draws at `counter` of `seed`.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        b: &mut ProgramBuilder<'_>,
        (offline, pi1): (&GaussianPolicy, &GaussianPolicy),
        critic: &TwinCritic,
        obs: Tensor,
        pi1_mean: Tensor,
        counter: Tensor,
        seed: u64,
    ) -> Result<()> {
        let stream = |name: &str| format!("{}.{name}", self.prefix);
        let uniform = Distribution::Uniform { lo: 0.0, hi: 1.0 };
        offline.mlp.forward(b, &self.offline_acts)?;
        pi1.record_noise(b, &self.sample, counter, (seed, &stream("noise")))?;
        match self.eval {
            None => b.binary(pi1_mean, self.sample.scaled, self.a2, BinaryOp::Add, 1.0, Accumulate::Overwrite)?,
            Some((eps, [u_gate, gate, ..], gated)) => {
                b.random(u_gate, counter, seed, &stream("gate"), uniform)?;
                b.binary(eps, u_gate, gate, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?;
                b.binary(self.sample.scaled, gate, gated, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
                b.binary(pi1_mean, gated, self.a2, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            }
        }
        critic.record_eval(b, &critic.online, &self.q1, obs, self.a1())?;
        critic.record_eval(b, &critic.online, &self.q2, obs, self.a2)?;
        b.binary(self.q2.q_min, self.q1.q_min, self.logit, BinaryOp::Sub, self.inv_temperature, Accumulate::Overwrite)?;
        b.unary(self.logit, self.p2, UnaryOp::Sigmoid, 0.0, 0.0, Accumulate::Overwrite)?;
        b.random(self.uniform, counter, seed, &stream("choice"), uniform)?;
        match self.eval {
            // A draw from Categorical([1 − p2, p2]): a2 where u < p2.
            None => b.binary(self.p2, self.uniform, self.choice, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?,
            Some((eps, [_, _, argmax, draw, draw_minus, u_explore, explore], _)) => {
                // argmax (ties to a1, as torch.argmax), replaced by the draw where u' < ε.
                b.binary(self.q2.q_min, self.q1.q_min, argmax, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?;
                b.binary(self.p2, self.uniform, draw, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?;
                b.binary(draw, argmax, draw_minus, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
                b.random(u_explore, counter, seed, &stream("explore"), uniform)?;
                b.binary(eps, u_explore, explore, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?;
                b.binary(draw_minus, explore, self.choice, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
                b.add_scaled(argmax, 1.0, self.choice)?;
            }
        }
        // action = a1 + choice·(a2 − a1)
        b.binary(self.a2, self.a1(), self.delta, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
        b.binary(self.delta, self.choice, self.action, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.add_scaled(self.a1(), 1.0, self.action)
    }
}

/// PEX's networks: IQL's (the policy is π1, new) and the frozen offline policy π0.
pub struct PexNets {
    pub iql: IqlNets,
    pub offline: GaussianPolicy,
}

/// One PEX update on a 256-row batch (`pex.py` `update`): V, Q and Polyak as IQL on the batch's
/// actions; then composed actions a_c at the batch states (training mode, the updated critics),
/// adv = min Q'(s, a_c) − V(s) with the updated V, and the AWR step of π1 towards a_c.
pub struct PexStep {
    pub vq: ValueAndCritic,
    pub awr: Awr,
    compose: Compose,
    target_c: CriticEval,
    v_c: Activations,
    adv_c: Tensor,
    seed: u64,
}

impl PexStep {
    pub fn new(
        device: &mut Device,
        label: &str,
        nets: &PexNets,
        config: &IqlConfig,
        batch: &Minibatch,
        (seed, inv_temperature): (u64, f32),
    ) -> Result<Self> {
        let rows = config.batch;
        let iql = &nets.iql;
        let vq = ValueAndCritic::new(device, label, iql, config, batch)?;
        let awr = Awr::new(device, label, &iql.policy, batch.obs, rows, config.beta)?;
        let mode = (ComposeMode::Train, inv_temperature);
        let compose = Compose::new(
            device,
            &format!("{label}.compose"),
            &nets.offline,
            &iql.policy,
            &iql.critic,
            batch.obs,
            rows,
            mode,
        )?;
        let critic = &iql.critic;
        let target_c = critic.eval_tensors(device, &format!("{label}.q_target_c"), &critic.target, rows, false)?;
        let v_c = iql.value.inference_activations(device, &format!("{label}.v_c"), batch.obs, rows)?;
        let adv_c = device.tensor(&format!("{label}.adv_c"), &[rows, 1])?;
        Ok(PexStep { vq, awr, compose, target_c, v_c, adv_c, seed })
    }

    pub fn record(&self, b: &mut ProgramBuilder<'_>, nets: &PexNets, batch: &Minibatch) -> Result<()> {
        let iql = &nets.iql;
        self.vq.record(b, iql, batch)?;
        iql.policy.mlp.forward(b, &self.awr.acts)?;
        let (policies, critic) = ((&nets.offline, &iql.policy), &iql.critic);
        self.compose.record(b, policies, critic, batch.obs, self.awr.acts.output(), iql.update_counter, self.seed)?;
        let a_c = self.compose.action;
        critic.record_eval(b, &critic.target, &self.target_c, batch.obs, a_c)?;
        iql.value.forward(b, &self.v_c)?;
        b.binary(self.target_c.q_min, self.v_c.output(), self.adv_c, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
        self.awr.record(b, &iql.policy, &iql.policy_adam, self.adv_c, a_c)?;
        b.increment(iql.update_counter)
    }

    /// The composed actions of the last update (a readback, for tests).
    pub fn composed(&self) -> &Compose {
        &self.compose
    }

    /// The advantage of the composed actions (for tests).
    pub fn composed_adv(&self) -> Tensor {
        self.adv_c
    }

    pub fn metrics(&self, device: &mut Device) -> Result<UpdateMetrics> {
        read_metrics(device, &self.vq, &self.awr)
    }
}

/// PEX acting: the composed action of the policy set at `rows` states, in training mode (its own
/// counter) or evaluation mode (a counter the caller resets before each evaluation, so that every
/// evaluation draws the same numbers for a given seed); one program per row count and mode.
pub struct PexActing {
    pub counter: Tensor,
    pub eval_counter: Tensor,
    seed: u64,
    inv_temperature: f32,
    epsilon: f32,
    by_rows: Vec<PexActingRows>,
}

struct PexActingRows {
    rows: usize,
    evaluate: bool,
    obs: Tensor,
    compose: Compose,
    program: Program,
}

impl PexActing {
    pub fn new(device: &mut Device, seed: u64, inv_temperature: f32, epsilon: f32) -> Result<Self> {
        Ok(PexActing {
            counter: device.tensor_u32("pex.act.counter", &[1])?,
            eval_counter: device.tensor_u32("pex.eval.counter", &[1])?,
            seed,
            inv_temperature,
            epsilon,
            by_rows: Vec::new(),
        })
    }

    /// The composed actions at `obs` (rows × obs_dim).
    pub fn act(&mut self, device: &mut Device, nets: &PexNets, obs: &[f32], evaluate: bool) -> Result<Vec<f32>> {
        let rows = obs.len() / nets.offline.mlp.d_in();
        if !self.by_rows.iter().any(|a| a.rows == rows && a.evaluate == evaluate) {
            let built = self.build(device, nets, rows, evaluate)?;
            self.by_rows.push(built);
        }
        let a = self.by_rows.iter().find(|a| a.rows == rows && a.evaluate == evaluate).expect("built above");
        device.write(a.obs, obs)?;
        device.run(&a.program)?;
        device.read(a.compose.action)
    }

    fn build(&self, device: &mut Device, nets: &PexNets, rows: usize, evaluate: bool) -> Result<PexActingRows> {
        let label = format!("pex.{}{rows}", if evaluate { "eval" } else { "act" });
        let pi1 = &nets.iql.policy;
        let obs = device.tensor(&format!("{label}.obs"), &[rows, pi1.mlp.d_in()])?;
        let pi1_acts = pi1.mlp.inference_activations(device, &format!("{label}.pi1_mean"), obs, rows)?;
        let mode = if evaluate { ComposeMode::Eval { epsilon: self.epsilon } } else { ComposeMode::Train };
        let critic = &nets.iql.critic;
        let compose =
            Compose::new(device, &label, &nets.offline, pi1, critic, obs, rows, (mode, self.inv_temperature))?;
        let counter = if evaluate { self.eval_counter } else { self.counter };
        let program = device.program(&label, |b| {
            pi1.mlp.forward(b, &pi1_acts)?;
            compose.record(b, (&nets.offline, pi1), critic, obs, pi1_acts.output(), counter, self.seed)?;
            b.increment(counter)
        })?;
        Ok(PexActingRows { rows, evaluate, obs, compose, program })
    }
}
