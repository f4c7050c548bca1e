//! TD3+BC with a REDQ critic ensemble (Fujimoto & Gu 2021; Zhao et al. 2022, "Adaptive Behavior
//! Cloning Regularization for Stable Offline-to-Online Policy Learning"; SPEC §8.1): the networks,
//! the update programs, deterministic acting and the PD rule of Adaptive BC's α. `offline` is the
//! TD3+BC pre-training job (`relce-gpu td3bc`), `online` the Adaptive BC fine-tuning job
//! (`relce-gpu adaptive-bc`); both train the same [`Td3Bc`] agent, whose update samples from the
//! replay buffer it was built on (the dataset offline, the online ring buffer online).
//!
//! One update is one device program, nothing read back: a minibatch; the target pair (two members
//! of the target ensemble, picked on the host per update from the stream `td3bc.redq_pick` and
//! gathered on the device from index tensors written before the run); the smoothed target action
//! a' = clip(π'(s') + clip(σ·ε, ±c), ±1); y = r + γ(1 − terminated)·min(Q'_a, Q'_b); the critic step
//! on the mean over the E members and the batch of (Q_e(s, a) − y)² (the official code's
//! `F.mse_loss` over the stacked (E, B, 1)). Every `policy_freq`-th update (the 2nd, 4th, …) the
//! program also takes the actor step on −mean Q̄(s, π(s)) / mean|Q̄|.detach() + α·mean (π(s) − a)²
//! (Q̄ the mean over the members, through the just-updated critics) and moves both targets by
//! Polyak (τ only on these steps). The two programs are built once and alternate.

pub mod offline;
pub mod online;

use serde::{Deserialize, Serialize};

use crate::Result;
use crate::algo::Dims;
use crate::algo::replay::{Minibatch, ReplayBuffer};
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::rng::HostStream;
use crate::compute::{
    Accumulate, Activation, AdamConfig, BinaryOp, Device, Distribution, Program, ProgramBuilder, ReduceOp, Tensor,
    UnaryOp,
};
use crate::nn::{Activations, Adam, Init, Mlp, Param, ParamGrads, record_polyak};
use crate::run::{Checkpoint, Section, Snapshot, Validate};

/// `[td3bc]`: the agent's hyper-parameters (SPEC §8.1; the official TD3+BC and Adaptive BC code).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Td3BcConfig {
    #[serde(skip)]
    pub obs_dim: usize,
    #[serde(skip)]
    pub act_dim: usize,
    /// Hidden widths of actor and critics (units, each 1..=8192; [256, 256]).
    pub hidden: Vec<usize>,
    /// Critic ensemble members E (count, 2..=64; 10).
    pub ensemble: usize,
    /// Minibatch rows per update (rows, 1..=65536; 256).
    pub batch: usize,
    /// Discount (in (0, 1]; 0.99).
    pub gamma: f32,
    /// Polyak rate of both targets, applied on actor steps only (in (0, 1]; 0.005).
    pub tau: f32,
    /// Adam learning rates (in (0, 1]; 3e-4).
    pub actor_lr: f32,
    pub critic_lr: f32,
    /// σ of the target policy smoothing noise (in [0, 10]; 0.2).
    pub policy_noise: f32,
    /// The noise's clip c (in [0, 10]; 0.5).
    pub noise_clip: f32,
    /// Updates per actor step (count, 1..=100; 2).
    pub policy_freq: u64,
    /// The behaviour-cloning weight α of pre-training (in [0, 1000]; 0.4, Adaptive BC's offline value).
    pub alpha: f32,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            obs_dim: 0,
            act_dim: 0,
            hidden: vec![256, 256],
            ensemble: 10,
            batch: 256,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            alpha: 0.4,
        }
    }
}

impl Td3BcConfig {
    /// This config for a task of `dims`.
    pub fn with_dims(self, dims: Dims) -> Self {
        Td3BcConfig { obs_dim: dims.obs_dim, act_dim: dims.act_dim, ..self }
    }
}

impl Validate for Td3BcConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        let widths_ok = !self.hidden.is_empty() && self.hidden.iter().all(|&w| (1..=8192).contains(&w));
        v.rule("hidden", widths_ok, "expected a non-empty list of widths in 1..=8192");
        v.in_range("ensemble", self.ensemble, 2, 64);
        v.in_range("batch", self.batch, 1, 65536);
        v.in_range_open_low("gamma", f64::from(self.gamma), 0.0, 1.0);
        v.in_range_open_low("tau", f64::from(self.tau), 0.0, 1.0);
        v.in_range_open_low("actor_lr", f64::from(self.actor_lr), 0.0, 1.0);
        v.in_range_open_low("critic_lr", f64::from(self.critic_lr), 0.0, 1.0);
        // Bounded so that no accepted value overflows f32 in the losses or Adam's moments.
        v.in_range("policy_noise", self.policy_noise, 0.0, 10.0);
        v.in_range("noise_clip", self.noise_clip, 0.0, 10.0);
        v.in_range("alpha", self.alpha, 0.0, 1000.0);
        v.in_range("policy_freq", self.policy_freq, 1, 100);
    }
}

/// Two distinct members of an ensemble of `members`, uniformly (REDQ's in-target subset of 2).
pub fn pick_pair(stream: &mut HostStream, members: usize) -> [usize; 2] {
    let a = stream.choose_index(members);
    let b = stream.choose_index(members - 1);
    [a, if b >= a { b + 1 } else { b }]
}

/// Actor, target actor, critic ensemble, target ensemble, the gathered target pair, optimisers.
pub struct Td3BcNets {
    /// s → hidden → act, ReLU, tanh output.
    pub actor: Mlp,
    pub actor_target: Mlp,
    /// E members of (s ++ a) → hidden → 1.
    pub critic: Mlp,
    pub critic_target: Mlp,
    /// The two target members of this update, gathered from `critic_target`.
    pub pair: Mlp,
    /// u32 row indices per parameter of `critic_target` that `pair` gathers (written per update).
    pub pair_rows: Vec<Tensor>,
    pub actor_adam: Adam,
    pub critic_adam: Adam,
    /// u32 draw counter of the update's streams (minibatch, smoothing noise).
    pub counter: Tensor,
    /// α of the BC term, (1); the host writes it when it changes.
    pub alpha: Tensor,
}

impl Td3BcNets {
    /// Networks from `seed`'s `td3bc.init` stream (actor PyTorch default, critics truncated normal).
    pub fn new(device: &mut Device, config: &Td3BcConfig, seed: u64) -> Result<Td3BcNets> {
        let mut init = HostStream::new(seed, "td3bc.init");
        let (o, a) = (config.obs_dim, config.act_dim);
        let sizes = |d_in: usize, d_out: usize| -> Vec<usize> {
            std::iter::once(d_in).chain(config.hidden.iter().copied()).chain([d_out]).collect()
        };
        let (relu, id) = (Activation::Relu, Activation::Identity);
        let actor = Mlp::new(
            device,
            "td3bc.actor",
            1,
            &sizes(o, a),
            relu,
            Activation::Tanh,
            true,
            Init::UniformFanIn,
            &mut init,
        )?;
        let critic_sizes = sizes(o + a, 1);
        let e = config.ensemble;
        let critic =
            Mlp::new(device, "td3bc.critic", e, &critic_sizes, relu, id, true, Init::TruncatedNormalFanIn, &mut init)?;
        let actor_target = actor.frozen_copy(device, "td3bc.actor_target")?;
        let critic_target = critic.frozen_copy(device, "td3bc.critic_target")?;
        let pair = critic_target.members_like(device, "td3bc.pair", 2)?;
        let pair_rows = (critic_target.member_rows(&[0, 1]).iter().enumerate())
            .map(|(k, rows)| device.tensor_u32(&format!("td3bc.pair.rows{k}"), &[rows.len()]))
            .collect::<Result<_>>()?;
        let mut actor_adam = Adam::new(device, "td3bc.actor.adam")?;
        actor_adam.add(actor.params(), AdamConfig::new(config.actor_lr));
        let mut critic_adam = Adam::new(device, "td3bc.critic.adam")?;
        critic_adam.add(critic.params(), AdamConfig::new(config.critic_lr));
        let counter = device.tensor_u32("td3bc.update.counter", &[1])?;
        let alpha = device.tensor_from("td3bc.alpha", &[1], &[config.alpha])?;
        Ok(Td3BcNets {
            actor,
            actor_target,
            critic,
            critic_target,
            pair,
            pair_rows,
            actor_adam,
            critic_adam,
            counter,
            alpha,
        })
    }

    /// Every checkpointed parameter: actor, target actor, critics, target critics.
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        let actors = self.actor.params().chain(self.actor_target.params());
        actors.chain(self.critic.params()).chain(self.critic_target.params())
    }

    /// The u32 counters: stream draws and the two Adam steps.
    pub fn counters(&self) -> [Tensor; 3] {
        [self.counter, self.actor_adam.step, self.critic_adam.step]
    }
}

/// The tensors of one update at a fixed batch size (public for the tests' references).
pub struct Td3BcStep {
    pub batch: Minibatch,
    /// π'(s') (forward only).
    pub next_pi: Activations,
    /// σ·ε, its clip, π'(s') + clip, and a' = clip(…, ±1), each (B, A).
    pub noise: Tensor,
    pub clipped_noise: Tensor,
    pub noisy_action: Tensor,
    pub next_action: Tensor,
    /// [s' | a'] → the pair → min, and y.
    pub target_input: Tensor,
    pub target_acts: Activations,
    pub target_min: Tensor,
    pub not_done: Tensor,
    pub discounted: Tensor,
    pub y: Tensor,
    /// [s | a] → E critics; squared errors (E, B, 1) and their mean.
    pub q_input: Tensor,
    pub q_acts: Activations,
    pub squared_error: Tensor,
    pub critic_loss: Tensor,
    /// π(s), [s | π(s)] → E critics (input gradient), Q̄ (B, 1), |Q̄|, λ = mean|Q̄|, mean Q̄.
    pub pi: Activations,
    pub q_pi_input: Tensor,
    pub q_pi: Activations,
    pub q_bar: Tensor,
    pub abs_q_bar: Tensor,
    pub lambda: Tensor,
    pub mean_q: Tensor,
    /// −mean Q̄/λ, (π − a)², its mean, α·mean, the actor loss.
    pub q_term: Tensor,
    pub bc_squared: Tensor,
    pub bc_mse: Tensor,
    pub bc_term: Tensor,
    pub actor_loss: Tensor,
    /// dL/dQ̄ and π − a scaled (the BC gradient before α), (B, 1) and (B, A); ones (B, 1).
    pub d_q_bar: Tensor,
    pub bc_diff: Tensor,
    ones: Tensor,
}

impl Td3BcStep {
    fn new(device: &mut Device, nets: &Td3BcNets, config: &Td3BcConfig) -> Result<Td3BcStep> {
        let (rows, o, a, e) = (config.batch, config.obs_dim, config.act_dim, config.ensemble);
        let batch = Minibatch::new(device, "td3bc.batch", rows, o, a)?;
        let next_pi = nets.actor_target.inference_activations(device, "td3bc.next_pi", batch.next_obs, rows)?;
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("td3bc.{name}"), shape);
        let (noise, clipped_noise, noisy_action, next_action) = (
            t("noise", &[rows, a])?,
            t("clipped_noise", &[rows, a])?,
            t("noisy", &[rows, a])?,
            t("next_a", &[rows, a])?,
        );
        let target_input = t("target.input", &[1, rows, o + a])?;
        let (target_min, not_done, discounted, y) = (
            t("target_min", &[rows, 1])?,
            t("not_done", &[rows, 1])?,
            t("discounted", &[rows, 1])?,
            t("y", &[rows, 1])?,
        );
        let q_input = t("q.input", &[1, rows, o + a])?;
        let (squared_error, critic_loss) = (t("squared_error", &[e, rows, 1])?, t("critic_loss", &[1])?);
        let q_pi_input = t("q_pi.input", &[1, rows, o + a])?;
        let (q_bar, abs_q_bar, lambda, mean_q) =
            (t("q_bar", &[rows, 1])?, t("abs_q_bar", &[rows, 1])?, t("lambda", &[1])?, t("mean_q", &[1])?);
        let (q_term, bc_squared, bc_mse, bc_term, actor_loss) = (
            t("q_term", &[1])?,
            t("bc_sq", &[rows, a])?,
            t("bc_mse", &[1])?,
            t("bc_term", &[1])?,
            t("actor_loss", &[1])?,
        );
        let (d_q_bar, bc_diff, ones) = (t("d_q_bar", &[rows, 1])?, t("bc_diff", &[rows, a])?, t("ones", &[rows, 1])?);
        device.write(ones, &vec![1.0; rows])?;
        let target_acts = nets.pair.inference_activations(device, "td3bc.target", target_input, rows)?;
        let q_acts = nets.critic.activations(device, "td3bc.q", q_input, rows, false)?;
        let pi = nets.actor.activations(device, "td3bc.pi", batch.obs, rows, false)?;
        let q_pi = nets.critic.activations(device, "td3bc.q_pi", q_pi_input, rows, true)?;
        Ok(Td3BcStep {
            batch,
            next_pi,
            noise,
            clipped_noise,
            noisy_action,
            next_action,
            target_input,
            target_acts,
            target_min,
            not_done,
            discounted,
            y,
            q_input,
            q_acts,
            squared_error,
            critic_loss,
            pi,
            q_pi_input,
            q_pi,
            q_bar,
            abs_q_bar,
            lambda,
            mean_q,
            q_term,
            bc_squared,
            bc_mse,
            bc_term,
            actor_loss,
            d_q_bar,
            bc_diff,
            ones,
        })
    }

    /// Records one update from `buffer`: the critic step, and with `actor` the actor step and Polyak.
    fn record(
        &self,
        b: &mut ProgramBuilder<'_>,
        nets: &Td3BcNets,
        config: &Td3BcConfig,
        buffer: &ReplayBuffer,
        (seed, actor): (u64, bool),
    ) -> Result<()> {
        let (rows, o, a, e) = (config.batch, config.obs_dim, config.act_dim, config.ensemble);
        let s = self;
        let bt = &s.batch;
        let over = Accumulate::Overwrite;
        bt.record_sample(b, buffer, nets.counter, seed, "td3bc.minibatch")?;

        // ---- target: the smoothed target action through the picked pair of target critics
        nets.critic_target.record_copy_members(b, &nets.pair_rows, &nets.pair)?;
        nets.actor_target.forward(b, &s.next_pi)?;
        let normal = Distribution::Normal { mean: 0.0, std: config.policy_noise };
        b.random(s.noise, nets.counter, seed, "td3bc.noise.target", normal)?;
        b.unary(s.noise, s.clipped_noise, UnaryOp::Clamp, -config.noise_clip, config.noise_clip, over)?;
        b.binary(s.next_pi.output(), s.clipped_noise, s.noisy_action, BinaryOp::Add, 1.0, over)?;
        b.unary(s.noisy_action, s.next_action, UnaryOp::Clamp, -1.0, 1.0, over)?;
        b.copy_columns(bt.next_obs, 0, s.target_input, 0, o, over)?;
        b.copy_columns(s.next_action, 0, s.target_input, o, a, over)?;
        nets.pair.forward(b, &s.target_acts)?;
        b.reduce(s.target_acts.output(), 0, s.target_min, ReduceOp::Min, over)?;
        b.affine(bt.terminated, -1.0, 1.0, s.not_done, over)?;
        b.binary(s.not_done, s.target_min, s.discounted, BinaryOp::Mul, config.gamma, over)?;
        b.binary(bt.reward, s.discounted, s.y, BinaryOp::Add, 1.0, over)?;

        // ---- critic step on the mean over members and rows of (Q_e − y)²
        b.copy_columns(bt.obs, 0, s.q_input, 0, o, over)?;
        b.copy_columns(bt.action, 0, s.q_input, o, a, over)?;
        nets.critic.forward(b, &s.q_acts)?;
        let q = s.q_acts.output();
        b.binary(q, s.y, s.q_acts.d_output(), BinaryOp::Sub, 2.0 / (e * rows) as f32, over)?;
        b.binary(q, s.y, s.squared_error, BinaryOp::SquaredDiff, 1.0, over)?;
        b.reduce_all(s.squared_error, s.critic_loss, ReduceOp::Mean, over)?;
        nets.critic.backward(b, &s.q_acts, ParamGrads::Overwrite)?;
        nets.critic_adam.record_step(b)?;

        if actor {
            // ---- actor step through the updated critics: −mean Q̄ / λ + α·mean (π − a)², λ detached
            nets.actor.forward(b, &s.pi)?;
            b.copy_columns(bt.obs, 0, s.q_pi_input, 0, o, over)?;
            b.copy_columns(s.pi.output(), 0, s.q_pi_input, o, a, over)?;
            nets.critic.forward(b, &s.q_pi)?;
            b.reduce(s.q_pi.output(), 0, s.q_bar, ReduceOp::Mean, over)?;
            b.unary(s.q_bar, s.abs_q_bar, UnaryOp::Abs, 0.0, 0.0, over)?;
            b.reduce_all(s.abs_q_bar, s.lambda, ReduceOp::Mean, over)?;
            b.reduce_all(s.q_bar, s.mean_q, ReduceOp::Mean, over)?;
            b.binary(s.mean_q, s.lambda, s.q_term, BinaryOp::Div, -1.0, over)?;
            b.binary(s.pi.output(), bt.action, s.bc_squared, BinaryOp::SquaredDiff, 1.0, over)?;
            b.reduce_all(s.bc_squared, s.bc_mse, ReduceOp::Mean, over)?;
            b.binary(s.bc_mse, nets.alpha, s.bc_term, BinaryOp::Mul, 1.0, over)?;
            b.binary(s.q_term, s.bc_term, s.actor_loss, BinaryOp::Add, 1.0, over)?;
            // dL/dQ̄ = −1/(B·λ); the mean over members spreads it as 1/E to each.
            b.binary(s.ones, s.lambda, s.d_q_bar, BinaryOp::Div, -1.0 / rows as f32, over)?;
            b.reduce_backward(s.q_pi.output(), 0, s.q_bar, s.d_q_bar, s.q_pi.d_output(), ReduceOp::Mean, over)?;
            nets.critic.backward(b, &s.q_pi, ParamGrads::Skip)?;
            let d_input = s.q_pi.d_input.expect("allocated with an input gradient");
            b.copy_columns(d_input, o, s.pi.d_output(), 0, a, over)?;
            b.binary(s.pi.output(), bt.action, s.bc_diff, BinaryOp::Sub, 2.0 / (rows * a) as f32, over)?;
            b.binary(s.bc_diff, nets.alpha, s.pi.d_output(), BinaryOp::Mul, 1.0, Accumulate::Add)?;
            nets.actor.backward(b, &s.pi, ParamGrads::Overwrite)?;
            nets.actor_adam.record_step(b)?;
            record_polyak(b, nets.critic_target.params(), nets.critic.params(), config.tau)?;
            record_polyak(b, nets.actor_target.params(), nets.actor.params(), config.tau)?;
        }
        b.increment(nets.counter)
    }
}

/// The host part of an agent's state (its checkpoint JSON): device counters, the pick stream, updates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Td3BcState {
    /// [`Td3BcNets::counters`].
    pub counters: Vec<u32>,
    pub pick: HostStream,
    pub updates: u64,
}

/// Scalars of the latest updates, read back only when logged (the actor's from the last actor step).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Td3BcMetrics {
    /// mean over members and rows of (Q − y)².
    pub critic_loss: f32,
    /// −mean Q̄/λ + α·BC.
    pub actor_loss: f32,
    /// mean (π(s) − a)².
    pub bc_mse: f32,
    /// mean Q̄(s, π(s)).
    pub q: f32,
}

/// The agent: networks, the two update programs on one replay buffer, acting programs.
pub struct Td3Bc {
    pub config: Td3BcConfig,
    pub nets: Td3BcNets,
    pub step: Td3BcStep,
    /// Picks the target pair of each update.
    pub pick: HostStream,
    /// Updates taken; the `policy_freq`-th, 2·`policy_freq`-th, … include the actor step.
    pub updates: u64,
    critic_only: Program,
    with_actor: Program,
    acting: PolicyActing,
}

impl Td3Bc {
    /// Networks from `seed`, the update programs sampling from `buffer` (streams of `seed`).
    pub fn new(device: &mut Device, config: Td3BcConfig, buffer: &ReplayBuffer, seed: u64) -> Result<Td3Bc> {
        let nets = Td3BcNets::new(device, &config, seed)?;
        let step = Td3BcStep::new(device, &nets, &config)?;
        let critic_only = device.program("td3bc.update", |b| step.record(b, &nets, &config, buffer, (seed, false)))?;
        let with_actor =
            device.program("td3bc.update_actor", |b| step.record(b, &nets, &config, buffer, (seed, true)))?;
        Ok(Td3Bc {
            config,
            nets,
            step,
            pick: HostStream::new(seed, "td3bc.redq_pick"),
            updates: 0,
            critic_only,
            with_actor,
            acting: PolicyActing::default(),
        })
    }

    /// Whether the next update takes the actor step.
    pub fn next_is_actor_step(&self) -> bool {
        (self.updates + 1).is_multiple_of(self.config.policy_freq)
    }

    /// One update: picks the target pair (a few indices written), then one program run, no readback.
    pub fn update(&mut self, device: &mut Device) -> Result<()> {
        let pair = pick_pair(&mut self.pick, self.config.ensemble);
        for (rows, &t) in self.nets.critic_target.member_rows(&pair).iter().zip(&self.nets.pair_rows) {
            device.write_u32(t, rows)?;
        }
        let program = if self.next_is_actor_step() { &self.with_actor } else { &self.critic_only };
        device.run(program)?;
        self.updates += 1;
        Ok(())
    }

    /// Sets the BC weight α (one scalar written).
    pub fn set_alpha(&mut self, device: &mut Device, alpha: f32) -> Result<()> {
        device.write(self.nets.alpha, &[alpha])
    }

    /// The deterministic actions π(s) for `obs` (rows × obs_dim): one upload, one program, one readback.
    pub fn act(&mut self, device: &mut Device, obs: &[f32]) -> Result<Vec<f32>> {
        self.acting.act(device, &self.nets.actor, obs)
    }

    /// Reads the latest updates' scalars (a readback: call it only when logging).
    pub fn metrics(&self, device: &mut Device) -> Result<Td3BcMetrics> {
        let mut one = |t: Tensor| device.read(t).map(|v| v[0]);
        Ok(Td3BcMetrics {
            critic_loss: one(self.step.critic_loss)?,
            actor_loss: one(self.step.actor_loss)?,
            bc_mse: one(self.step.bc_mse)?,
            q: one(self.step.mean_q)?,
        })
    }

    /// The host state for a checkpoint (a readback of the counters).
    pub fn state(&self, device: &mut Device) -> Result<Td3BcState> {
        Ok(Td3BcState {
            counters: read_counters(device, &self.nets.counters())?,
            pick: self.pick.clone(),
            updates: self.updates,
        })
    }

    /// Adds the networks (values and Adam moments) to a checkpoint.
    pub fn save(&self, device: &mut Device, snapshot: &mut Snapshot) -> Result<()> {
        save_params(device, snapshot, self.nets.params())
    }

    /// Restores networks, moments, counters and streams from a checkpoint of this agent's layout.
    pub fn restore(&mut self, device: &mut Device, ckpt: &Checkpoint, state: &Td3BcState) -> Result<()> {
        load_params(device, ckpt, self.nets.params())?;
        write_counters(device, &self.nets.counters(), &state.counters)?;
        self.pick = state.pick.clone();
        self.updates = state.updates;
        Ok(())
    }
}

/// Deterministic acting π(s) with an actor at any row count: one program per row count, built on
/// first use; one upload, one run, one readback per call.
#[derive(Default)]
pub struct PolicyActing {
    by_rows: Vec<(usize, Tensor, Activations, Program)>,
}

impl PolicyActing {
    /// π(s) of `actor` for `obs` (rows × obs_dim).
    pub fn act(&mut self, device: &mut Device, actor: &Mlp, obs: &[f32]) -> Result<Vec<f32>> {
        let rows = obs.len() / actor.d_in();
        if !self.by_rows.iter().any(|p| p.0 == rows) {
            let label = format!("{}.act{rows}", actor.name);
            let input = device.tensor(&format!("{label}.obs"), &[rows, actor.d_in()])?;
            let acts = actor.inference_activations(device, &label, input, rows)?;
            let program = device.program(&label, |b| actor.forward(b, &acts))?;
            self.by_rows.push((rows, input, acts, program));
        }
        let (_, input, acts, program) = self.by_rows.iter().find(|p| p.0 == rows).expect("built above");
        device.write(*input, obs)?;
        device.run(program)?;
        device.read(acts.output())
    }
}

/// Adaptive BC's PD rule for α (Zhao et al. 2022, Algorithm 1), applied once per finished training
/// episode; returns are normalised scores as fractions (score / 100).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PdAlpha {
    pub alpha: f64,
    /// The smoothed return R̄ (0.05 new + 0.95 old).
    pub last_return: f64,
    pub kp: f64,
    pub kd: f64,
    pub target_return: f64,
    pub alpha_max: f64,
}

impl PdAlpha {
    /// After an episode of `length` steps and normalised return `current`:
    /// α ← clip(α + T·(−Kp·(R* − R̄) + Kd·max(0, R̄ − R)), 0, α_max), then R̄ ← 0.05·R + 0.95·R̄.
    /// Returns the new α.
    pub fn episode(&mut self, length: u64, current: f64) -> f64 {
        let t = length as f64;
        let change =
            t * (-self.kp * (self.target_return - self.last_return) + self.kd * (self.last_return - current).max(0.0));
        self.alpha = (self.alpha + change).clamp(0.0, self.alpha_max);
        self.last_return = 0.05 * current + 0.95 * self.last_return;
        self.alpha
    }
}
