//! PEARL (Rakelly et al. 2019; SPEC §8.3): a probabilistic context encoder q(z | c) whose
//! per-transition Gaussian factors combine by product of Gaussians, and a SAC with a V network
//! conditioned on the sampled z. This module owns the `[pearl]` section, the networks, the
//! posterior (forward and backward), the update program and the acting programs; `buffers` keeps
//! the per-MDP transitions; `online` is the job (`relce-gpu pearl`), trained from scratch online.
//!
//! The mapping onto this project's protocol (decided for issue 25; SPEC leaves it open):
//! - PEARL's training tasks are the task's training MDPs, the grid `online.perturbation = "random"`
//!   draws from (hopper, walker2d, halfcheetah: 25 (mass, damping) pairs; the pendulum: 8 mass
//!   ratios). Every training episode draws its MDP through the shared `Stepper`; its transitions go
//!   to that MDP's buffer (task id = the index of the drawn ratios in the grid). With `nominal` or
//!   fixed ratios there is one task.
//! - Acting: the context is the current episode's transitions so far. Before any transition z comes
//!   from the prior N(0, I); after each step the posterior is updated incrementally on the device
//!   (running Σ 1/σ_i² and Σ μ_i/σ_i², one encoder row per step). Training episodes sample z from it,
//!   a fresh draw every step; evaluations use its mean.
//! - Schedule: `pearl.initial_steps` environment steps with prior-z actions of the untrained policy,
//!   then updates at episode ends, `pearl.updates_per_step` per environment step since the initial
//!   ones (the fraction carried over). All steps count toward `online.total_steps`.
//! - One update (one device program, nothing read back): `meta_batch` tasks drawn on the host, with
//!   replacement (`np.random.choice`), among the MDPs holding ≥ `context_batch` transitions; per task
//!   `batch` RL rows and `context_batch` context rows drawn uniformly from its transitions (index
//!   tables uploaded, rows gathered on the device). Context c = (s, a, r, s').
//!
//! The update follows `rlkit/torch/sac/sac.py` `_take_step`: target V(s', z) and the Q loss
//! (reward_scale·r + γ(1 − d)·V'(s', z)), KL = kl_lambda·Σ_tasks KL(q(z|c) ‖ N(0, I)), Q and encoder
//! steps; then min Q(s, ã, z) of the updated critics at the policy's actions, the V step towards
//! min Q − log π, Polyak on V; then the policy step on mean(log π − min Q) + 1e-3·mean(μ²) +
//! 1e-3·mean(log σ²). The encoder gets gradients from the Q loss and the KL only: the policy and V
//! read z through their own input tensors, copies whose gradients go nowhere.

pub mod buffers;
pub mod online;

use serde::{Deserialize, Serialize};

use crate::Result;
use crate::algo::replay::{Minibatch, ReplayBuffer};
use crate::algo::sac::{Actor, CriticEval, PolicySample};
use crate::compute::rng::HostStream;
use crate::compute::{
    Accumulate, Activation, AdamConfig, BinaryOp, Device, Distribution, Program, ProgramBuilder, ReduceOp, Tensor,
    UnaryOp,
};
use crate::nn::{Activations, Adam, Linear, Mlp, Param, ParamGrads, record_polyak};
use crate::run::{Section, Validate};

/// Lower clamp of every factor's variance (`rlkit` `product_of_gaussians`).
pub const MIN_VARIANCE: f32 = 1e-7;
/// Bounds of the policy's log-std (`rlkit` `LOG_SIG_MIN`, `LOG_SIG_MAX`).
pub const LOG_STD_BOUNDS: (f32, f32) = (-20.0, 2.0);

/// `[pearl]`: networks, update and schedule (SPEC §8.3, the rand-params configs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PearlSection {
    /// Latent width (dimensions, 1..=64; 5).
    pub latent: usize,
    /// Hidden widths of the context encoder (units, each 1..=8192; [200, 200, 200]).
    pub encoder_hidden: Vec<usize>,
    /// Hidden widths of policy, Q1, Q2, V (units, each 1..=8192; [300, 300, 300]).
    pub hidden: Vec<usize>,
    /// Tasks per update (count, 1..=256; 10).
    pub meta_batch: usize,
    /// RL rows per task and update (rows, 1..=4096; 256).
    pub batch: usize,
    /// Context transitions per task and update (rows, 1..=4096; 100); a task joins updates once
    /// its buffer holds this many.
    pub context_batch: usize,
    /// Weight of the KL term (≥ 0; 0.1).
    pub kl_lambda: f32,
    /// Scale of the rewards in the Q target (> 0; 5).
    pub reward_scale: f32,
    /// Discount (in (0, 1]; 0.99).
    pub gamma: f32,
    /// Polyak rate of the target V (in (0, 1]; 0.005).
    pub tau: f32,
    /// Adam learning rate of every network (in (0, 1]; 3e-4).
    pub lr: f32,
    /// Weight of mean(μ²) in the policy loss (≥ 0; 1e-3).
    pub policy_mean_reg: f32,
    /// Weight of mean((log σ)²) in the policy loss (≥ 0; 1e-3).
    pub policy_std_reg: f32,
    /// Environment steps with prior-z actions before updates start (steps, ≥ 0; 10 000 ≈ PEARL's
    /// 2000 initial steps × 5 tasks).
    pub initial_steps: u64,
    /// Gradient updates per environment step after the initial ones, done at episode ends (in
    /// (0, 100]; 0.8 = PEARL rand-params' 4000 updates per 5 tasks × 1000 steps).
    pub updates_per_step: f64,
}

impl Default for PearlSection {
    fn default() -> Self {
        PearlSection {
            latent: 5,
            encoder_hidden: vec![200, 200, 200],
            hidden: vec![300, 300, 300],
            meta_batch: 10,
            batch: 256,
            context_batch: 100,
            kl_lambda: 0.1,
            reward_scale: 5.0,
            gamma: 0.99,
            tau: 0.005,
            lr: 3e-4,
            policy_mean_reg: 1e-3,
            policy_std_reg: 1e-3,
            initial_steps: 10_000,
            updates_per_step: 0.8,
        }
    }
}

impl Validate for PearlSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        let widths = |w: &[usize]| !w.is_empty() && w.iter().all(|&w| (1..=8192).contains(&w));
        let widths_msg = "expected a non-empty list of widths in 1..=8192";
        v.in_range("latent", self.latent, 1, 64);
        v.rule("encoder_hidden", widths(&self.encoder_hidden), widths_msg);
        v.rule("hidden", widths(&self.hidden), widths_msg);
        v.in_range("meta_batch", self.meta_batch, 1, 256);
        v.in_range("batch", self.batch, 1, 4096);
        v.in_range("context_batch", self.context_batch, 1, 4096);
        for (key, w) in [
            ("kl_lambda", self.kl_lambda),
            ("policy_mean_reg", self.policy_mean_reg),
            ("policy_std_reg", self.policy_std_reg),
        ] {
            let w = f64::from(w);
            v.rule(key, w.is_finite() && (0.0..=1e3).contains(&w), "expected a value in [0, 1000]");
        }
        let rs = f64::from(self.reward_scale);
        v.rule("reward_scale", rs > 0.0 && rs <= 1e4, "expected a value in (0, 10000]");
        v.in_range_open_low("gamma", f64::from(self.gamma), 0.0, 1.0);
        v.in_range_open_low("tau", f64::from(self.tau), 0.0, 1.0);
        v.in_range_open_low("lr", f64::from(self.lr), 0.0, 1.0);
        let u = self.updates_per_step;
        v.rule("updates_per_step", u > 0.0 && u <= 100.0, "expected a value in (0, 100]");
    }
}

impl PearlSection {
    /// Width of one context row (s, a, r, s').
    pub fn context_dim(obs_dim: usize, act_dim: usize) -> usize {
        2 * obs_dim + act_dim + 1
    }
}

// -------------------------------------------------------------------------------------------------
// Networks
// -------------------------------------------------------------------------------------------------

/// An MLP initialised as rlkit's `FlattenMlp`/`Mlp`: hidden weights U(±1/√size[0]) of the torch
/// weight (out, in), i.e. its fan-out (`fanin_init`), hidden biases 0.1, the last layer's weights and
/// biases U(±`last_bound`). ReLU between layers, identity out.
pub fn flatten_mlp(
    device: &mut Device,
    name: &str,
    members: usize,
    sizes: &[usize],
    last_bound: f32,
    init: &mut HostStream,
) -> Result<Mlp> {
    let last = sizes.len() - 2;
    let mut layers = Vec::with_capacity(sizes.len() - 1);
    for (k, pair) in sizes.windows(2).enumerate() {
        let (d_in, d_out) = (pair[0], pair[1]);
        let layer = format!("{name}.l{k}");
        let (w, b, act) = if k == last {
            let mut draw = |n: usize| (0..n).map(|_| init.uniform(-last_bound, last_bound)).collect::<Vec<f32>>();
            (draw(members * d_in * d_out), draw(members * d_out), Activation::Identity)
        } else {
            let bound = 1.0 / (d_out as f32).sqrt();
            let w = (0..members * d_in * d_out).map(|_| init.uniform(-bound, bound)).collect();
            (w, vec![0.1; members * d_out], Activation::Relu)
        };
        layers.push(Linear {
            weight: Param::new(device, &format!("{layer}.weight"), &[members, d_in, d_out], &w)?,
            bias: Some(Param::new(device, &format!("{layer}.bias"), &[members, d_out], &b)?),
            members,
            d_in,
            d_out,
            act,
        });
    }
    Ok(Mlp { name: name.to_string(), layers })
}

/// What a PEARL update trains: encoder, policy, Q1/Q2 (one E = 2 MLP), V and its Polyak target,
/// with one Adam each (PEARL's context, policy, qf and vf optimisers).
pub struct PearlNets {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub latent: usize,
    /// c → [μ | pre-softplus σ²] of one factor, (2·latent).
    pub encoder: Mlp,
    /// [s, z] → tanh-Gaussian head.
    pub actor: Actor,
    /// [s, a, z] → Q1, Q2.
    pub q: Mlp,
    /// [s, z] → V.
    pub v: Mlp,
    pub v_target: Mlp,
    pub encoder_adam: Adam,
    pub actor_adam: Adam,
    pub q_adam: Adam,
    pub v_adam: Adam,
    /// u32 draw counter of the update's device streams (z noise, policy noise).
    pub update_counter: Tensor,
}

impl PearlNets {
    /// Networks named `pearl.*` from `seed`'s `pearl.init` stream (FlattenMlp init; the policy's
    /// last layer U(±1e-3), the others U(±3e-3)); the target V starts as a copy of V.
    pub fn new(device: &mut Device, config: &PearlSection, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Self> {
        let (o, a, l) = (obs_dim, act_dim, config.latent);
        let mut init = HostStream::new(seed, "pearl.init");
        let sizes = |d_in: usize, hidden: &[usize], d_out: usize| -> Vec<usize> {
            std::iter::once(d_in).chain(hidden.iter().copied()).chain([d_out]).collect()
        };
        let c = PearlSection::context_dim(o, a);
        let encoder =
            flatten_mlp(device, "pearl.encoder", 1, &sizes(c, &config.encoder_hidden, 2 * l), 3e-3, &mut init)?;
        let policy = flatten_mlp(device, "pearl.policy", 1, &sizes(o + l, &config.hidden, 2 * a), 1e-3, &mut init)?;
        let (log_std_min, log_std_max) = LOG_STD_BOUNDS;
        let actor = Actor { mlp: policy, act_dim: a, log_std_min, log_std_max };
        let q = flatten_mlp(device, "pearl.q", 2, &sizes(o + a + l, &config.hidden, 1), 3e-3, &mut init)?;
        let v = flatten_mlp(device, "pearl.v", 1, &sizes(o + l, &config.hidden, 1), 3e-3, &mut init)?;
        let v_target = v.frozen_copy(device, "pearl.v_target")?;
        let adam = |device: &mut Device, name: &str, mlp: &Mlp| -> Result<Adam> {
            let mut adam = Adam::new(device, &format!("{name}.adam"))?;
            adam.add(mlp.params(), AdamConfig::new(config.lr));
            Ok(adam)
        };
        let encoder_adam = adam(device, "pearl.encoder", &encoder)?;
        let actor_adam = adam(device, "pearl.policy", &actor.mlp)?;
        let q_adam = adam(device, "pearl.q", &q)?;
        let v_adam = adam(device, "pearl.v", &v)?;
        let update_counter = device.tensor_u32("pearl.update.counter", &[1])?;
        Ok(PearlNets {
            obs_dim: o,
            act_dim: a,
            latent: l,
            encoder,
            actor,
            q,
            v,
            v_target,
            encoder_adam,
            actor_adam,
            q_adam,
            v_adam,
            update_counter,
        })
    }

    /// Every parameter (for checkpoints): encoder, policy, Q, V, target V.
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        let critics = self.q.params().chain(self.v.params()).chain(self.v_target.params());
        self.encoder.params().chain(self.actor.mlp.params()).chain(critics)
    }

    /// The update's u32 counters: device draws and the four Adam steps.
    pub fn counters(&self) -> [Tensor; 5] {
        [self.update_counter, self.encoder_adam.step, self.actor_adam.step, self.q_adam.step, self.v_adam.step]
    }
}

// -------------------------------------------------------------------------------------------------
// The posterior: factors of the encoder's rows and their product
// -------------------------------------------------------------------------------------------------

/// One Gaussian factor per encoder row: μ_i, σ_i² = max(softplus(s_i), 1e-7), 1/σ_i², μ_i/σ_i²,
/// with the shape (groups, rows, latent) the caller chooses.
#[derive(Clone, Debug)]
pub struct Factors {
    pub mu: Tensor,
    pub pre_var: Tensor,
    softplus: Tensor,
    pub var: Tensor,
    pub precision: Tensor,
    pub weighted_mean: Tensor,
}

impl Factors {
    pub fn new(device: &mut Device, label: &str, shape: &[usize]) -> Result<Self> {
        let mut t = |name: &str| device.tensor(&format!("{label}.{name}"), shape);
        Ok(Factors {
            mu: t("mu_i")?,
            pre_var: t("pre_var_i")?,
            softplus: t("softplus_i")?,
            var: t("var_i")?,
            precision: t("precision_i")?,
            weighted_mean: t("weighted_mean_i")?,
        })
    }

    /// Records the factors of the encoder output `head` ([μ | s] per row); `one` holds 1.
    fn record(&self, b: &mut ProgramBuilder<'_>, head: Tensor, one: Tensor) -> Result<()> {
        let l = *b.shape_of(self.mu).last().expect("rank ≥ 1");
        b.copy_columns(head, 0, self.mu, 0, l, Accumulate::Overwrite)?;
        b.copy_columns(head, l, self.pre_var, 0, l, Accumulate::Overwrite)?;
        b.unary(self.pre_var, self.softplus, UnaryOp::Softplus, 0.0, 0.0, Accumulate::Overwrite)?;
        b.unary(self.softplus, self.var, UnaryOp::Clamp, MIN_VARIANCE, f32::MAX, Accumulate::Overwrite)?;
        b.binary(one, self.var, self.precision, BinaryOp::Div, 1.0, Accumulate::Overwrite)?;
        b.binary(self.mu, self.precision, self.weighted_mean, BinaryOp::Mul, 1.0, Accumulate::Overwrite)
    }
}

/// The product of the `rows` factors of each of `groups` contexts (σ² = 1/Σ 1/σ_i², μ = σ²·Σ μ_i/σ_i²),
/// z = μ + σ·ε, the KL term kl_lambda·Σ KL(N(μ, σ²) ‖ N(0, I)), and the backward pass from dL/dz
/// (plus the KL's own gradient) to the encoder output.
#[derive(Clone, Debug)]
pub struct Posterior {
    pub factors: Factors,
    /// (groups, latent) each.
    pub precision: Tensor,
    weighted_sum: Tensor,
    pub var: Tensor,
    pub mu: Tensor,
    std: Tensor,
    pub noise: Tensor,
    pub z: Tensor,
    log_var: Tensor,
    kl_terms: Tensor,
    kl_sum: Tensor,
    /// kl_lambda·Σ_groups KL, (1).
    pub kl: Tensor,
    /// dL/dz, (groups, latent): the caller writes it before the backward pass.
    pub d_z: Tensor,
    /// Backward intermediates: (groups, latent) × 6, (groups, rows, latent) × 5.
    d_group: [Tensor; 6],
    d_rows: [Tensor; 5],
    one: Tensor,
    min_var: Tensor,
    kl_lambda: f32,
}

impl Posterior {
    pub fn new(
        device: &mut Device,
        label: &str,
        (groups, rows, latent): (usize, usize, usize),
        kl_lambda: f32,
    ) -> Result<Self> {
        let factors = Factors::new(device, &format!("{label}.factor"), &[groups, rows, latent])?;
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let g = [groups, latent];
        let r = [groups, rows, latent];
        let posterior = Posterior {
            factors,
            precision: t("precision", &g)?,
            weighted_sum: t("weighted_sum", &g)?,
            var: t("var", &g)?,
            mu: t("mu", &g)?,
            std: t("std", &g)?,
            noise: t("noise", &g)?,
            z: t("z", &g)?,
            log_var: t("log_var", &g)?,
            kl_terms: t("kl_terms", &g)?,
            kl_sum: t("kl_sum", &[1])?,
            kl: t("kl", &[1])?,
            d_z: t("d_z", &g)?,
            d_group: [
                t("d_mu", &g)?,
                t("noise_over_std", &g)?,
                t("d_var", &g)?,
                t("d_weighted_sum", &g)?,
                t("d_precision_terms", &g)?,
                t("d_precision", &g)?,
            ],
            d_rows: [
                t("d_weighted_mean_i", &r)?,
                t("d_precision_i", &r)?,
                t("scratch_i", &r)?,
                t("clamp_mask_i", &r)?,
                t("sigmoid_i", &r)?,
            ],
            one: t("one", &[1])?,
            min_var: t("min_var", &[1])?,
            kl_lambda,
        };
        device.write(posterior.one, &[1.0])?;
        device.write(posterior.min_var, &[MIN_VARIANCE])?;
        Ok(posterior)
    }

    /// Records the factors of `head` (groups·rows, 2·latent), their product, z = μ + σ·ε with ε
    /// drawn from `stream` at `counter`, and the KL term.
    pub fn record_forward(
        &self,
        b: &mut ProgramBuilder<'_>,
        head: Tensor,
        counter: Tensor,
        (seed, stream): (u64, &str),
    ) -> Result<()> {
        let f = &self.factors;
        f.record(b, head, self.one)?;
        b.reduce(f.precision, 1, self.precision, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.reduce(f.weighted_mean, 1, self.weighted_sum, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.binary(self.one, self.precision, self.var, BinaryOp::Div, 1.0, Accumulate::Overwrite)?;
        b.binary(self.weighted_sum, self.var, self.mu, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.unary(self.var, self.std, UnaryOp::Sqrt, 0.0, 0.0, Accumulate::Overwrite)?;
        b.random(self.noise, counter, seed, stream, Distribution::Normal { mean: 0.0, std: 1.0 })?;
        b.binary(self.std, self.noise, self.z, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.add_scaled(self.mu, 1.0, self.z)?;
        // KL(N(μ, σ²) ‖ N(0, 1)) = ½(σ² + μ² − 1 − ln σ²) per dimension.
        b.unary(self.var, self.log_var, UnaryOp::Log, 0.0, 0.0, Accumulate::Overwrite)?;
        b.unary(self.mu, self.kl_terms, UnaryOp::Square, 0.0, 0.0, Accumulate::Overwrite)?;
        b.add_scaled(self.var, 1.0, self.kl_terms)?;
        b.add_scaled(self.log_var, -1.0, self.kl_terms)?;
        b.reduce_all(self.kl_terms, self.kl_sum, ReduceOp::Sum, Accumulate::Overwrite)?;
        let (half, count) = (0.5 * self.kl_lambda, b.shape_of(self.kl_terms).iter().product::<usize>() as f32);
        b.affine(self.kl_sum, half, -half * count, self.kl, Accumulate::Overwrite)
    }

    /// Records dL/d(head) into `d_head` (groups·rows, 2·latent) from `d_z` and the KL term:
    /// dμ = dz + λμ, dσ² = dz·ε/(2σ) + ½λ(1 − 1/σ²), then through the product (dΣw = dμ·σ²,
    /// dΣp = −σ²(dμ·μ + dσ²·σ²)), the reciprocal, the clamp (no gradient where softplus(s) < 1e-7)
    /// and the softplus (σ(s)).
    pub fn record_backward(&self, b: &mut ProgramBuilder<'_>, d_head: Tensor) -> Result<()> {
        let f = &self.factors;
        let [d_mu, noise_over_std, d_var, d_wsum, d_terms, d_prec] = self.d_group;
        let [d_wm_i, d_prec_i, scratch, mask, sigmoid] = self.d_rows;
        let (lambda, l) = (self.kl_lambda, *b.shape_of(self.mu).last().expect("rank 2"));
        b.copy(self.d_z, d_mu)?;
        b.add_scaled(self.mu, lambda, d_mu)?;
        b.binary(self.noise, self.std, noise_over_std, BinaryOp::Div, 0.5, Accumulate::Overwrite)?;
        b.binary(noise_over_std, self.d_z, d_var, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.affine(self.precision, -0.5 * lambda, 0.5 * lambda, d_var, Accumulate::Add)?;
        b.binary(d_mu, self.var, d_wsum, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.binary(d_mu, self.mu, d_terms, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.binary(d_var, self.var, d_terms, BinaryOp::Mul, 1.0, Accumulate::Add)?;
        b.binary(d_terms, self.var, d_prec, BinaryOp::Mul, -1.0, Accumulate::Overwrite)?;
        // Back through the sums over each group's rows.
        b.reduce_backward(f.weighted_mean, 1, self.weighted_sum, d_wsum, d_wm_i, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.reduce_backward(f.precision, 1, self.precision, d_prec, d_prec_i, ReduceOp::Sum, Accumulate::Overwrite)?;
        // dμ_i = dw_i·p_i; dp_i += dw_i·μ_i; dσ_i² = −dp_i·p_i²; ds_i = dσ_i²·[softplus > 1e-7]·σ(s_i).
        b.binary(d_wm_i, f.precision, scratch, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.copy_columns(scratch, 0, d_head, 0, l, Accumulate::Overwrite)?;
        b.binary(d_wm_i, f.mu, d_prec_i, BinaryOp::Mul, 1.0, Accumulate::Add)?;
        b.binary(d_prec_i, f.precision, scratch, BinaryOp::Mul, -1.0, Accumulate::Overwrite)?;
        b.binary(scratch, f.precision, d_wm_i, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.binary(f.softplus, self.min_var, mask, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?;
        b.unary(f.pre_var, sigmoid, UnaryOp::Sigmoid, 0.0, 0.0, Accumulate::Overwrite)?;
        b.binary(d_wm_i, mask, scratch, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.binary(scratch, sigmoid, d_prec_i, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.copy_columns(d_prec_i, 0, d_head, l, l, Accumulate::Overwrite)
    }
}

// -------------------------------------------------------------------------------------------------
// The update
// -------------------------------------------------------------------------------------------------

/// Device tensors of one update's rows: RL rows (meta_batch·batch) and context rows
/// (meta_batch·context_batch), each gathered from the transition buffer by an uploaded index table.
pub struct UpdateBatch {
    pub rl: Minibatch,
    pub context: Minibatch,
    /// Row r of the RL rows belongs to task r / batch (constant), for broadcasting z.
    task_of_row: Tensor,
    /// (meta_batch·context_batch, 2·obs + act + 1): [s, a, r, s'].
    pub context_input: Tensor,
}

impl UpdateBatch {
    pub fn new(device: &mut Device, label: &str, nets: &PearlNets, config: &PearlSection) -> Result<Self> {
        let (o, a, t) = (nets.obs_dim, nets.act_dim, config.meta_batch);
        let rl = Minibatch::new(device, &format!("{label}.rl"), t * config.batch, o, a)?;
        let context = Minibatch::new(device, &format!("{label}.context"), t * config.context_batch, o, a)?;
        let task_of_row = device.tensor_u32(&format!("{label}.task_of_row"), &[t * config.batch])?;
        let rows: Vec<u32> = (0..t * config.batch).map(|r| (r / config.batch) as u32).collect();
        device.write_u32(task_of_row, &rows)?;
        let width = PearlSection::context_dim(o, a);
        let context_input = device.tensor(&format!("{label}.context_input"), &[t * config.context_batch, width])?;
        Ok(UpdateBatch { rl, context, task_of_row, context_input })
    }

    /// Records the gathers of both index tables from `buffer` and the context rows' assembly.
    pub fn record(&self, b: &mut ProgramBuilder<'_>, buffer: &ReplayBuffer) -> Result<()> {
        for m in [&self.rl, &self.context] {
            b.gather_rows(buffer.obs, m.index, m.obs)?;
            b.gather_rows(buffer.action, m.index, m.action)?;
            b.gather_rows(buffer.reward, m.index, m.reward)?;
            b.gather_rows(buffer.next_obs, m.index, m.next_obs)?;
        }
        // Only the RL rows bootstrap: the context has no use for `terminated`.
        b.gather_rows(buffer.terminated, self.rl.index, self.rl.terminated)?;
        let c = &self.context;
        concat(b, &[c.obs, c.action, c.reward, c.next_obs], self.context_input)
    }
}

fn cols(b: &ProgramBuilder<'_>, t: Tensor) -> usize {
    *b.shape_of(t).last().expect("rank ≥ 1")
}

/// Records `out` = [parts…] along the last axis.
fn concat(b: &mut ProgramBuilder<'_>, parts: &[Tensor], out: Tensor) -> Result<()> {
    let mut offset = 0;
    for &p in parts {
        let width = cols(b, p);
        b.copy_columns(p, 0, out, offset, width, Accumulate::Overwrite)?;
        offset += width;
    }
    Ok(())
}

/// One PEARL update on an [`UpdateBatch`] (see the module doc for the order of operations).
pub struct PearlStep {
    encoder_acts: Activations,
    pub posterior: Posterior,
    /// z of each RL row (gathered), and dL/d of it as (tasks, batch, latent).
    z_rows: Tensor,
    d_z_rows: Tensor,
    q_eval: CriticEval,
    v_next: Activations,
    /// [s', z] for the target V, [s, z] for the policy and V (copies: no gradient reaches z).
    next_input: Tensor,
    state_input: Tensor,
    /// scaled reward, 1 − d, y, squared error (2, N, 1).
    target_terms: [Tensor; 3],
    squared_error: Tensor,
    /// Σ over both critics of mean (Q − y)², (1).
    pub q_loss: Tensor,
    pi: PolicySample,
    q_pi: CriticEval,
    v_acts: Activations,
    /// min Q(s, ã) − log π(ã), (N, 1); V's squared error, (1, N, 1).
    v_target: Tensor,
    v_error: Tensor,
    /// mean (V − target)², (1).
    pub v_loss: Tensor,
    policy_terms: Tensor,
    /// mean(log π − min Q), (1), without the regularisers.
    pub policy_loss: Tensor,
    /// mean min Q(s, ã), (1).
    pub q_pi_mean: Tensor,
    d_q_min: Tensor,
    /// The regularisers' pieces of the head and masks of the log-std clamp, (N, act) each.
    reg: [Tensor; 6],
    bounds: [Tensor; 2],
    config: PearlSection,
    seed: u64,
}

impl PearlStep {
    pub fn new(
        device: &mut Device,
        label: &str,
        nets: &PearlNets,
        config: &PearlSection,
        batch: &UpdateBatch,
        seed: u64,
    ) -> Result<Self> {
        let (o, a, l, t) = (nets.obs_dim, nets.act_dim, nets.latent, config.meta_batch);
        let (n, c) = (t * config.batch, t * config.context_batch);
        let encoder_acts =
            nets.encoder.activations(device, &format!("{label}.encoder"), batch.context_input, c, false)?;
        let posterior =
            Posterior::new(device, &format!("{label}.posterior"), (t, config.context_batch, l), config.kl_lambda)?;
        let mut tensor = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let z_rows = tensor("z_rows", &[n, l])?;
        let d_z_rows = tensor("d_z_rows", &[t, config.batch, l])?;
        let next_input = tensor("next_input", &[n, o + l])?;
        let state_input = tensor("state_input", &[n, o + l])?;
        let target_terms = [tensor("scaled_reward", &[n, 1])?, tensor("not_done", &[n, 1])?, tensor("y", &[n, 1])?];
        let squared_error = tensor("squared_error", &[2, n, 1])?;
        let q_loss = tensor("q_loss", &[1])?;
        let v_target = tensor("v_target", &[n, 1])?;
        let v_error = tensor("v_error", &[1, n, 1])?;
        let v_loss = tensor("v_loss", &[1])?;
        let policy_terms = tensor("policy_terms", &[n, 1])?;
        let policy_loss = tensor("policy_loss", &[1])?;
        let q_pi_mean = tensor("q_pi_mean", &[1])?;
        let d_q_min = tensor("d_q_min", &[n, 1])?;
        let reg = [
            tensor("reg_part", &[n, a])?,
            tensor("reg_scaled", &[n, a])?,
            tensor("reg_log_std", &[n, a])?,
            tensor("reg_clamped", &[n, a])?,
            tensor("reg_above_min", &[n, a])?,
            tensor("reg_below_max", &[n, a])?,
        ];
        let bounds = [tensor("log_std_min", &[1])?, tensor("log_std_max", &[1])?];
        device.write(bounds[0], &[LOG_STD_BOUNDS.0])?;
        device.write(bounds[1], &[LOG_STD_BOUNDS.1])?;
        let critic_eval = |device: &mut Device, name: &str| -> Result<CriticEval> {
            let input = device.tensor(&format!("{label}.{name}.input"), &[1, n, o + a + l])?;
            let acts = nets.q.activations(device, &format!("{label}.{name}"), input, n, true)?;
            let q_min = device.tensor(&format!("{label}.{name}.q_min"), &[n, 1])?;
            Ok(CriticEval { input, acts, q_min })
        };
        let q_eval = critic_eval(device, "q")?;
        let q_pi = critic_eval(device, "q_pi")?;
        let v_next = nets.v_target.inference_activations(device, &format!("{label}.v_next"), next_input, n)?;
        let v_acts = nets.v.activations(device, &format!("{label}.v"), state_input, n, false)?;
        let pi = nets.actor.sample_tensors(device, &format!("{label}.pi"), state_input, n)?;
        Ok(PearlStep {
            encoder_acts,
            posterior,
            z_rows,
            d_z_rows,
            q_eval,
            v_next,
            next_input,
            state_input,
            target_terms,
            squared_error,
            q_loss,
            pi,
            q_pi,
            v_acts,
            v_target,
            v_error,
            v_loss,
            policy_terms,
            policy_loss,
            q_pi_mean,
            d_q_min,
            reg,
            bounds,
            config: config.clone(),
            seed,
        })
    }

    /// The encoder's share: forward, posterior, z per row, target V, the Q loss, and the backward
    /// pass of Q loss + KL into the encoder's and Q's gradients (no optimiser step).
    pub fn record_q_and_encoder(
        &self,
        b: &mut ProgramBuilder<'_>,
        nets: &PearlNets,
        batch: &UpdateBatch,
    ) -> Result<()> {
        let rl = &batch.rl;
        let [scaled_reward, not_done, y] = self.target_terms;
        let (o, a, l) = (nets.obs_dim, nets.act_dim, nets.latent);
        let inv_rows = 1.0 / b.shape_of(y)[0] as f32;
        nets.encoder.forward(b, &self.encoder_acts)?;
        self.posterior.record_forward(
            b,
            self.encoder_acts.output(),
            nets.update_counter,
            (self.seed, "pearl.noise.z"),
        )?;
        b.gather_rows(self.posterior.z, batch.task_of_row, self.z_rows)?;
        concat(b, &[rl.next_obs, self.z_rows], self.next_input)?;
        concat(b, &[rl.obs, self.z_rows], self.state_input)?;
        nets.v_target.forward(b, &self.v_next)?;
        b.affine(rl.reward, self.config.reward_scale, 0.0, scaled_reward, Accumulate::Overwrite)?;
        b.affine(rl.terminated, -1.0, 1.0, not_done, Accumulate::Overwrite)?;
        b.binary(not_done, self.v_next.output(), y, BinaryOp::Mul, self.config.gamma, Accumulate::Overwrite)?;
        b.add_scaled(scaled_reward, 1.0, y)?;
        let q = &self.q_eval;
        concat(b, &[rl.obs, rl.action, self.z_rows], q.input)?;
        nets.q.forward(b, &q.acts)?;
        let out = q.acts.output();
        b.binary(out, y, q.acts.d_output(), BinaryOp::Sub, 2.0 * inv_rows, Accumulate::Overwrite)?;
        b.binary(out, y, self.squared_error, BinaryOp::SquaredDiff, 2.0, Accumulate::Overwrite)?;
        b.reduce_all(self.squared_error, self.q_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        nets.q.backward(b, &q.acts, ParamGrads::Overwrite)?;
        let d_input = q.acts.d_input.expect("allocated with input_grad");
        b.copy_columns(d_input, o + a, self.d_z_rows, 0, l, Accumulate::Overwrite)?;
        b.reduce(self.d_z_rows, 1, self.posterior.d_z, ReduceOp::Sum, Accumulate::Overwrite)?;
        self.posterior.record_backward(b, self.encoder_acts.d_output())?;
        nets.encoder.backward(b, &self.encoder_acts, ParamGrads::Overwrite)
    }

    /// Records the whole update and advances the draw counter.
    pub fn record(&self, b: &mut ProgramBuilder<'_>, nets: &PearlNets, batch: &UpdateBatch) -> Result<()> {
        self.record_q_and_encoder(b, nets, batch)?;
        nets.q_adam.record_step(b)?;
        nets.encoder_adam.record_step(b)?;
        self.record_v_and_policy(b, nets, batch)?;
        b.increment(nets.update_counter)
    }

    /// V step, Polyak, policy step, all on the copied z (no gradient reaches the encoder).
    fn record_v_and_policy(&self, b: &mut ProgramBuilder<'_>, nets: &PearlNets, batch: &UpdateBatch) -> Result<()> {
        let (o, a) = (nets.obs_dim, nets.act_dim);
        let (pi, q_pi) = (&self.pi, &self.q_pi);
        let n = b.shape_of(self.v_target)[0];
        let inv_rows = 1.0 / n as f32;
        nets.actor.record_sample(b, pi, nets.update_counter, self.seed, "pearl.noise.pi")?;
        concat(b, &[batch.rl.obs, pi.action, self.z_rows], q_pi.input)?;
        nets.q.forward(b, &q_pi.acts)?;
        b.reduce(q_pi.acts.output(), 0, q_pi.q_min, ReduceOp::Min, Accumulate::Overwrite)?;
        // V towards min Q(s, ã) − log π(ã), then its target.
        b.binary(q_pi.q_min, pi.log_prob, self.v_target, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
        nets.v.forward(b, &self.v_acts)?;
        let v = self.v_acts.output();
        b.binary(v, self.v_target, self.v_acts.d_output(), BinaryOp::Sub, 2.0 * inv_rows, Accumulate::Overwrite)?;
        b.binary(v, self.v_target, self.v_error, BinaryOp::SquaredDiff, 1.0, Accumulate::Overwrite)?;
        b.reduce_all(self.v_error, self.v_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        nets.v.backward(b, &self.v_acts, ParamGrads::Overwrite)?;
        nets.v_adam.record_step(b)?;
        record_polyak(b, nets.v_target.params(), nets.v.params(), self.config.tau)?;
        // The policy: mean(log π − min Q) through the updated critics (which get no gradient).
        b.binary(pi.log_prob, q_pi.q_min, self.policy_terms, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
        b.reduce_all(self.policy_terms, self.policy_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.reduce_all(q_pi.q_min, self.q_pi_mean, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.fill(self.d_q_min, -inv_rows)?;
        let d_out = q_pi.acts.d_output();
        b.reduce_backward(
            q_pi.acts.output(),
            0,
            q_pi.q_min,
            self.d_q_min,
            d_out,
            ReduceOp::Min,
            Accumulate::Overwrite,
        )?;
        nets.q.backward(b, &q_pi.acts, ParamGrads::Skip)?;
        let d_input = q_pi.acts.d_input.expect("allocated with input_grad");
        b.copy_columns(d_input, o, pi.d_action, 0, a, Accumulate::Overwrite)?;
        b.fill(pi.d_log_prob, inv_rows)?;
        let actor = &nets.actor;
        let (head, d_head) = (pi.acts.output(), pi.acts.d_output());
        let (lo, hi) = (actor.log_std_min, actor.log_std_max);
        b.tanh_gaussian_backward(
            head,
            pi.noise,
            pi.action,
            pi.log_prob,
            Some(pi.d_action),
            Some(pi.d_log_prob),
            d_head,
            lo,
            hi,
            Accumulate::Overwrite,
        )?;
        self.record_regularisers(b, head, d_head, a)?;
        actor.mlp.backward(b, &pi.acts, ParamGrads::Overwrite)?;
        nets.actor_adam.record_step(b)
    }

    /// Adds the gradients of mean_reg·mean(μ²) and std_reg·mean(clamp(log σ)²) to `d_head` (the
    /// clamp passes gradient only inside its bounds, as torch.clamp does).
    fn record_regularisers(&self, b: &mut ProgramBuilder<'_>, head: Tensor, d_head: Tensor, a: usize) -> Result<()> {
        let [part, scaled, log_std, clamped, above_min, below_max] = self.reg;
        let [lo_t, hi_t] = self.bounds;
        let (lo, hi) = LOG_STD_BOUNDS;
        let elements = b.shape_of(part).iter().product::<usize>() as f32;
        b.copy_columns(head, 0, part, 0, a, Accumulate::Overwrite)?;
        b.scale(part, 2.0 * self.config.policy_mean_reg / elements, scaled)?;
        b.copy_columns(scaled, 0, d_head, 0, a, Accumulate::Add)?;
        b.copy_columns(head, a, log_std, 0, a, Accumulate::Overwrite)?;
        b.unary(log_std, clamped, UnaryOp::Clamp, lo, hi, Accumulate::Overwrite)?;
        b.binary(log_std, lo_t, above_min, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?;
        b.binary(hi_t, log_std, below_max, BinaryOp::Greater, 1.0, Accumulate::Overwrite)?;
        b.binary(clamped, above_min, part, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        let c = 2.0 * self.config.policy_std_reg / elements;
        b.binary(part, below_max, scaled, BinaryOp::Mul, c, Accumulate::Overwrite)?;
        b.copy_columns(scaled, 0, d_head, a, a, Accumulate::Add)
    }

    /// Reads the last update's scalars (a readback: call it only when logging).
    pub fn metrics(&self, device: &mut Device) -> Result<UpdateMetrics> {
        let mut one = |t: Tensor| device.read(t).map(|v| v[0]);
        Ok(UpdateMetrics {
            q_loss: one(self.q_loss)?,
            v_loss: one(self.v_loss)?,
            policy_loss: one(self.policy_loss)?,
            kl: one(self.posterior.kl)?,
            q: one(self.q_pi_mean)?,
        })
    }
}

/// Scalars of the last update, read back only when logged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateMetrics {
    /// Σ over both critics of mean (Q − y)².
    pub q_loss: f32,
    /// mean (V − (min Q − log π))².
    pub v_loss: f32,
    /// mean(log π − min Q), regularisers left out.
    pub policy_loss: f32,
    /// kl_lambda·Σ_tasks KL.
    pub kl: f32,
    /// mean min Q at the policy's actions.
    pub q: f32,
}

// -------------------------------------------------------------------------------------------------
// Acting
// -------------------------------------------------------------------------------------------------

/// PEARL acting at `rows` environments, each with its own running posterior: one program per row
/// count and mode (training: z sampled, tanh-Gaussian action sampled; evaluation: both means),
/// built on first use. Each call uploads the observations, the last transition of each episode
/// and a 0/1 `context` flag per row (0 at an episode's first step, or when acting from the prior),
/// runs one program and reads back the actions.
pub struct PearlActing {
    /// u32 draw counter of training acting noise (z and action).
    pub counter: Tensor,
    seed: u64,
    by_rows: Vec<ActingRows>,
}

struct ActingRows {
    rows: usize,
    evaluate: bool,
    obs: Tensor,
    context: Tensor,
    flag: Tensor,
    /// The posterior's mean and variance, (rows, latent).
    mu: Tensor,
    var: Tensor,
    /// The action read back.
    action: Tensor,
    program: Program,
}

impl PearlActing {
    pub fn new(device: &mut Device, seed: u64) -> Result<Self> {
        Ok(PearlActing { counter: device.tensor_u32("pearl.act.counter", &[1])?, seed, by_rows: Vec::new() })
    }

    /// Actions at `obs` (rows × obs_dim), each row's posterior first updated with its `context` row
    /// ((s, a, r, s') of its last transition) where `flag` is 1, reset to the prior where it is 0.
    pub fn act(
        &mut self,
        device: &mut Device,
        nets: &PearlNets,
        (obs, context, flag): (&[f32], &[f32], &[f32]),
        evaluate: bool,
    ) -> Result<Vec<f32>> {
        let rows = flag.len();
        let a = self.rows(device, nets, rows, evaluate)?;
        device.write(a.obs, obs)?;
        device.write(a.context, context)?;
        device.write(a.flag, flag)?;
        device.run(&a.program)?;
        device.read(a.action)
    }

    /// The posterior mean and variance of the `rows`-row programs of `evaluate`'s mode, (rows,
    /// latent) each, as the last call left them (for tests).
    pub fn posterior(&self, rows: usize, evaluate: bool) -> Option<(Tensor, Tensor)> {
        let a = self.by_rows.iter().find(|a| a.rows == rows && a.evaluate == evaluate)?;
        Some((a.mu, a.var))
    }

    fn rows(&mut self, device: &mut Device, nets: &PearlNets, rows: usize, evaluate: bool) -> Result<&ActingRows> {
        let position = match self.by_rows.iter().position(|a| a.rows == rows && a.evaluate == evaluate) {
            Some(p) => p,
            None => {
                let built = self.build(device, nets, rows, evaluate)?;
                self.by_rows.push(built);
                self.by_rows.len() - 1
            }
        };
        Ok(&self.by_rows[position])
    }

    fn build(&self, device: &mut Device, nets: &PearlNets, rows: usize, evaluate: bool) -> Result<ActingRows> {
        let (o, a, l) = (nets.obs_dim, nets.act_dim, nets.latent);
        let label = format!("pearl.{}{rows}", if evaluate { "eval" } else { "act" });
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let g = [rows, l];
        let obs = t("obs", &[rows, o])?;
        let context = t("context", &[rows, PearlSection::context_dim(o, a)])?;
        let flag = t("flag", &[rows, 1])?;
        let not_flag = t("not_flag", &[rows, 1])?;
        let one = t("one", &[1])?;
        // Running Σ 1/σ_i², Σ μ_i/σ_i², and each plus the new factor.
        let [prec_sum, w_sum, prec_next, w_next] =
            [t("precision_sum", &g)?, t("weighted_sum", &g)?, t("precision_next", &g)?, t("weighted_next", &g)?];
        let [precision, var, mu, std, noise, z] =
            [t("precision", &g)?, t("var", &g)?, t("mu", &g)?, t("std", &g)?, t("noise", &g)?, t("z", &g)?];
        let input = t("input", &[rows, o + l])?;
        let mean = t("mean", &[rows, a])?;
        let mean_action = t("mean_action", &[rows, a])?;
        device.write(one, &[1.0])?;
        let factors = Factors::new(device, &format!("{label}.factor"), &g)?;
        let encoder_acts = nets.encoder.inference_activations(device, &format!("{label}.encoder"), context, rows)?;
        let sample = nets.actor.sample_tensors(device, &format!("{label}.pi"), input, rows)?;
        let program = device.program(&label, |b| {
            nets.encoder.forward(b, &encoder_acts)?;
            factors.record(b, encoder_acts.output(), one)?;
            // sums = flag·(sums + factor): a 0 flag restarts the episode's posterior.
            b.binary(prec_sum, factors.precision, prec_next, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            b.binary(prec_next, flag, prec_sum, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            b.binary(w_sum, factors.weighted_mean, w_next, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            b.binary(w_next, flag, w_sum, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            // Without context the sums are 0: precision 1 and mean 0 give the prior N(0, I).
            b.affine(flag, -1.0, 1.0, not_flag, Accumulate::Overwrite)?;
            b.binary(prec_sum, not_flag, precision, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            b.binary(one, precision, var, BinaryOp::Div, 1.0, Accumulate::Overwrite)?;
            b.binary(w_sum, var, mu, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            if evaluate {
                concat(b, &[obs, mu], input)?;
                nets.actor.record_mean_action(b, &sample, mean, mean_action)
            } else {
                b.unary(var, std, UnaryOp::Sqrt, 0.0, 0.0, Accumulate::Overwrite)?;
                let normal = Distribution::Normal { mean: 0.0, std: 1.0 };
                b.random(noise, self.counter, self.seed, "pearl.noise.act_z", normal)?;
                b.binary(std, noise, z, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
                b.add_scaled(mu, 1.0, z)?;
                concat(b, &[obs, z], input)?;
                nets.actor.record_sample(b, &sample, self.counter, self.seed, "pearl.noise.act")?;
                b.increment(self.counter)
            }
        })?;
        let action = if evaluate { mean_action } else { sample.action };
        Ok(ActingRows { rows, evaluate, obs, context, flag, mu, var, action, program })
    }
}
