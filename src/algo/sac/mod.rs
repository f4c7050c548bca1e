//! Soft actor-critic (Haarnoja et al. 2018, "SAC: algorithms and applications": twin critics with
//! Polyak targets, tanh-Gaussian actor, automatic entropy tuning), recorded as one device program
//! per update: sample a minibatch from the device replay buffer, critic step, actor step, α step,
//! Polyak — one submission, nothing read back. Acting reads back only the action.
//!
//! The pieces (`Actor`, `TwinCritic`, `Temperature`) are public so COMBO and the residual agent can
//! build their own update programs with other inputs and losses; the replay buffer is `algo::replay`.
//! `online` trains an agent on a nominal task (what `relce-gpu sac` and `collect` run).
//! Reference implementation for the order of operations: CleanRL `sac_continuous_action.py`
//! (critic, then actor and α from the same minibatch, then targets).

pub mod online;

use serde::{Deserialize, Serialize};

use crate::Result;
use crate::algo::Dims;
use crate::algo::replay::{Minibatch, ReplayBuffer};
use crate::compute::rng::HostStream;
use crate::compute::{
    Accumulate, Activation, AdamConfig, BinaryOp, Device, Distribution, Program, ProgramBuilder, ReduceOp, Tensor,
    UnaryOp,
};
use crate::nn::{Activations, Adam, Init, Mlp, Param, ParamGrads, record_polyak};
use crate::run::{Section, Validate};

/// Hyper-parameters of one SAC agent (SPEC: γ 0.99, τ 0.005, target entropy −|A|, log-std in [−5, 2]);
/// also the `[sac]` section of a collection config, where the task's dimensions are filled in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    #[serde(skip)]
    pub obs_dim: usize,
    #[serde(skip)]
    pub act_dim: usize,
    /// Hidden widths of actor and critics (units, each 1..=8192; [256, 256]).
    pub hidden: Vec<usize>,
    /// Minibatch rows per update (rows, 1..=65536; 256).
    pub batch: usize,
    /// Discount (in (0, 1]; 0.99).
    pub gamma: f32,
    /// Polyak rate of the target critics (in (0, 1]; 0.005).
    pub tau: f32,
    /// Adam learning rates (> 0; 3e-4).
    pub actor_lr: f32,
    pub critic_lr: f32,
    pub alpha_lr: f32,
    /// Gradient updates per environment step of online training (count, 1..=100; 1).
    pub updates_per_step: usize,
    /// Transitions the replay buffer holds, FIFO beyond (transitions, ≥ batch; 1 000 000).
    pub buffer_capacity: usize,
    /// Initial ln α (0).
    #[serde(skip)]
    pub init_log_alpha: f32,
    /// Upper clamp on α (the residual agent uses 1), or none.
    #[serde(skip)]
    pub alpha_max: Option<f32>,
    /// Bounds of the actor's log-std (−5 and 2).
    #[serde(skip)]
    pub log_std_min: f32,
    #[serde(skip)]
    pub log_std_max: f32,
}

impl Default for SacConfig {
    /// SPEC defaults with no task dimensions yet.
    fn default() -> Self {
        SacConfig {
            obs_dim: 0,
            act_dim: 0,
            hidden: vec![256, 256],
            batch: 256,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            updates_per_step: 1,
            buffer_capacity: 1_000_000,
            init_log_alpha: 0.0,
            alpha_max: None,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }
}

impl SacConfig {
    /// SPEC defaults for a task of these dimensions.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        SacConfig::default().with_dims(Dims { obs_dim, act_dim })
    }

    /// This config for a task of `dims`.
    pub fn with_dims(self, dims: Dims) -> Self {
        SacConfig { obs_dim: dims.obs_dim, act_dim: dims.act_dim, ..self }
    }

    /// The entropy target, −act_dim.
    pub fn target_entropy(&self) -> f32 {
        -(self.act_dim as f32)
    }
}

impl Validate for SacConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        let widths_ok = !self.hidden.is_empty() && self.hidden.iter().all(|&w| (1..=8192).contains(&w));
        v.rule("hidden", widths_ok, "expected a non-empty list of widths in 1..=8192");
        v.in_range("batch", self.batch, 1, 65536);
        v.in_range_open_low("gamma", f64::from(self.gamma), 0.0, 1.0);
        v.in_range_open_low("tau", f64::from(self.tau), 0.0, 1.0);
        for (key, lr) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr), ("alpha_lr", self.alpha_lr)] {
            v.in_range_open_low(key, f64::from(lr), 0.0, 1.0);
        }
        v.in_range("updates_per_step", self.updates_per_step, 1, 100);
        v.rule("buffer_capacity", self.buffer_capacity >= self.batch, "expected ≥ sac.batch transitions");
    }
}

// -------------------------------------------------------------------------------------------------
// Actor: tanh-Gaussian policy
// -------------------------------------------------------------------------------------------------

/// MLP obs → hidden → [mean | log-std] with ReLU; actions tanh(mean + σ·ε).
#[derive(Clone, Debug)]
pub struct Actor {
    pub mlp: Mlp,
    pub act_dim: usize,
    pub log_std_min: f32,
    pub log_std_max: f32,
}

/// The tensors of one policy evaluation at a fixed batch size, with its gradients.
#[derive(Clone, Debug)]
pub struct PolicySample {
    pub acts: Activations,
    pub noise: Tensor,
    pub action: Tensor,
    pub log_prob: Tensor,
    pub d_action: Tensor,
    pub d_log_prob: Tensor,
}

impl Actor {
    pub fn new(
        device: &mut Device,
        name: &str,
        obs_dim: usize,
        config: &SacConfig,
        init: &mut HostStream,
    ) -> Result<Self> {
        let sizes = Actor::sizes(obs_dim, config);
        let mlp =
            Mlp::new(device, name, 1, &sizes, Activation::Relu, Activation::Identity, true, Init::UniformFanIn, init)?;
        Ok(Actor::around(mlp, config))
    }

    /// An actor of frozen parameters (zeros), for a loaded policy that is never trained.
    pub fn frozen(device: &mut Device, name: &str, obs_dim: usize, config: &SacConfig) -> Result<Self> {
        let sizes = Actor::sizes(obs_dim, config);
        let mlp = Mlp::frozen(device, name, 1, &sizes, Activation::Relu, Activation::Identity, true)?;
        Ok(Actor::around(mlp, config))
    }

    /// [obs, hidden…, 2·act]: the network outputs each action dimension's mean and log-std.
    fn sizes(obs_dim: usize, config: &SacConfig) -> Vec<usize> {
        std::iter::once(obs_dim).chain(config.hidden.iter().copied()).chain([2 * config.act_dim]).collect()
    }

    fn around(mlp: Mlp, config: &SacConfig) -> Self {
        Actor { mlp, act_dim: config.act_dim, log_std_min: config.log_std_min, log_std_max: config.log_std_max }
    }

    /// Tensors for sampling actions at the `rows` observations in `obs`.
    pub fn sample_tensors(&self, device: &mut Device, label: &str, obs: Tensor, rows: usize) -> Result<PolicySample> {
        self.sample_tensors_with(device, label, obs, rows, false)
    }

    /// [`Actor::sample_tensors`], with the gradient w.r.t. the input when `input_grad` (for a
    /// network that feeds the actor, such as a recurrent history encoder).
    pub fn sample_tensors_with(
        &self,
        device: &mut Device,
        label: &str,
        obs: Tensor,
        rows: usize,
        input_grad: bool,
    ) -> Result<PolicySample> {
        let a = self.act_dim;
        Ok(PolicySample {
            acts: self.mlp.activations(device, label, obs, rows, input_grad)?,
            noise: device.tensor(&format!("{label}.noise"), &[rows, a])?,
            action: device.tensor(&format!("{label}.action"), &[rows, a])?,
            log_prob: device.tensor(&format!("{label}.log_prob"), &[rows, 1])?,
            d_action: device.tensor(&format!("{label}.d_action"), &[rows, a])?,
            d_log_prob: device.tensor(&format!("{label}.d_log_prob"), &[rows, 1])?,
        })
    }

    /// Records forward, noise draw (stream `stream` at the device counter) and the tanh-Gaussian sample.
    pub fn record_sample(
        &self,
        b: &mut ProgramBuilder<'_>,
        s: &PolicySample,
        counter: Tensor,
        seed: u64,
        stream: &str,
    ) -> Result<()> {
        self.mlp.forward(b, &s.acts)?;
        self.record_tanh_gaussian(b, s.acts.output(), (s.noise, s.action, s.log_prob), counter, (seed, stream))
    }

    /// Records the noise draw and the tanh-Gaussian (action, log π) from an already computed head
    /// [mean | log-std], e.g. one head per state gathered for several samples of it.
    pub fn record_tanh_gaussian(
        &self,
        b: &mut ProgramBuilder<'_>,
        head: Tensor,
        (noise, action, log_prob): (Tensor, Tensor, Tensor),
        counter: Tensor,
        (seed, stream): (u64, &str),
    ) -> Result<()> {
        b.random(noise, counter, seed, stream, Distribution::Normal { mean: 0.0, std: 1.0 })?;
        b.tanh_gaussian(head, noise, action, log_prob, self.log_std_min, self.log_std_max)
    }

    /// Records the backward pass from `s.d_action` and `s.d_log_prob` into the actor's gradients.
    pub fn record_backward(&self, b: &mut ProgramBuilder<'_>, s: &PolicySample) -> Result<()> {
        let (head, d_head) = (s.acts.output(), s.acts.d_output());
        let (min, max) = (self.log_std_min, self.log_std_max);
        b.tanh_gaussian_backward(
            head,
            s.noise,
            s.action,
            s.log_prob,
            Some(s.d_action),
            Some(s.d_log_prob),
            d_head,
            min,
            max,
            Accumulate::Overwrite,
        )?;
        self.mlp.backward(b, &s.acts, ParamGrads::Overwrite)
    }

    /// Records the deterministic action tanh(mean) of `s` into `action`.
    pub fn record_mean_action(
        &self,
        b: &mut ProgramBuilder<'_>,
        s: &PolicySample,
        mean: Tensor,
        action: Tensor,
    ) -> Result<()> {
        self.mlp.forward(b, &s.acts)?;
        b.copy_columns(s.acts.output(), 0, mean, 0, self.act_dim, Accumulate::Overwrite)?;
        b.unary(mean, action, UnaryOp::Tanh, 0.0, 0.0, Accumulate::Overwrite)
    }
}

// -------------------------------------------------------------------------------------------------
// Twin critics: one ensemble MLP with E = 2, and its Polyak target
// -------------------------------------------------------------------------------------------------

#[derive(Clone, Debug)]
pub struct TwinCritic {
    pub online: Mlp,
    pub target: Mlp,
}

/// One critic evaluation at a fixed batch: the [obs | action] input and the stack's tensors.
#[derive(Clone, Debug)]
pub struct CriticEval {
    pub input: Tensor,
    pub acts: Activations,
    /// min over the two critics, (rows, 1).
    pub q_min: Tensor,
}

impl TwinCritic {
    pub fn new(
        device: &mut Device,
        name: &str,
        in_dim: usize,
        hidden: &[usize],
        init: &mut HostStream,
    ) -> Result<Self> {
        let sizes: Vec<usize> = std::iter::once(in_dim).chain(hidden.iter().copied()).chain([1]).collect();
        let online =
            Mlp::new(device, name, 2, &sizes, Activation::Relu, Activation::Identity, true, Init::UniformFanIn, init)?;
        let target = online.frozen_copy(device, &format!("{name}_target"))?;
        Ok(TwinCritic { online, target })
    }

    /// Tensors to evaluate `net` (online or target) on `rows` rows; `input_grad` for the actor loss.
    pub fn eval_tensors(
        &self,
        device: &mut Device,
        label: &str,
        net: &Mlp,
        rows: usize,
        input_grad: bool,
    ) -> Result<CriticEval> {
        let input = device.tensor(&format!("{label}.input"), &[1, rows, net.d_in()])?;
        let acts = net.activations(device, label, input, rows, input_grad)?;
        let q_min = device.tensor(&format!("{label}.q_min"), &[rows, 1])?;
        Ok(CriticEval { input, acts, q_min })
    }

    /// Records [state | action] → both critics of `net` → min.
    pub fn record_eval(
        &self,
        b: &mut ProgramBuilder<'_>,
        net: &Mlp,
        eval: &CriticEval,
        state: Tensor,
        action: Tensor,
    ) -> Result<()> {
        let (s_dim, a_dim) = (b_cols(b, state), b_cols(b, action));
        b.copy_columns(state, 0, eval.input, 0, s_dim, Accumulate::Overwrite)?;
        b.copy_columns(action, 0, eval.input, s_dim, a_dim, Accumulate::Overwrite)?;
        net.forward(b, &eval.acts)?;
        b.reduce(eval.acts.output(), 0, eval.q_min, ReduceOp::Min, Accumulate::Overwrite)
    }
}

fn b_cols(b: &ProgramBuilder<'_>, t: Tensor) -> usize {
    *b.shape_of(t).last().expect("tensors have rank ≥ 1")
}

/// log α as a trained parameter, and α = exp(log α), clamped to α_max when configured.
#[derive(Clone, Debug)]
pub struct Temperature {
    pub log_alpha: Param,
    pub alpha: Tensor,
    exp_log_alpha: Tensor,
    alpha_max: f32,
}

impl Temperature {
    pub fn new(device: &mut Device, name: &str, init_log_alpha: f32, alpha_max: Option<f32>) -> Result<Self> {
        Ok(Temperature {
            log_alpha: Param::new(device, &format!("{name}.log_alpha"), &[1], &[init_log_alpha])?,
            alpha: device.tensor(&format!("{name}.alpha"), &[1])?,
            exp_log_alpha: device.tensor(&format!("{name}.exp_log_alpha"), &[1])?,
            alpha_max: alpha_max.unwrap_or(f32::MAX),
        })
    }

    /// Records α = min(exp(log α), α_max).
    pub fn record_alpha(&self, b: &mut ProgramBuilder<'_>) -> Result<()> {
        b.unary(self.log_alpha.value, self.exp_log_alpha, UnaryOp::Exp, 0.0, 0.0, Accumulate::Overwrite)?;
        b.unary(self.exp_log_alpha, self.alpha, UnaryOp::Clamp, 0.0, self.alpha_max, Accumulate::Overwrite)
    }

    /// Records the gradient of −mean(log α · (log π + target)) w.r.t. log α, given mean log π
    /// (which carries no gradient): −(mean log π + target).
    pub fn record_grad(&self, b: &mut ProgramBuilder<'_>, mean_log_prob: Tensor, target_entropy: f32) -> Result<()> {
        b.affine(mean_log_prob, -1.0, -target_entropy, self.log_alpha.grad()?, Accumulate::Overwrite)
    }
}

// -------------------------------------------------------------------------------------------------
// Policy step: actor and temperature updates from one policy sample (shared with COMBO)
// -------------------------------------------------------------------------------------------------

/// The tensors of one actor-and-α step at `rows` states: a ~ π(s), the actor loss
/// mean(α log π(a|s) − min Q(s, a)) through the online critics (which get no gradient), then log α
/// on −mean(log α · (log π + target entropy)) with log π detached.
#[derive(Clone, Debug)]
pub struct PolicyStep {
    pub pi: PolicySample,
    pub q_pi: CriticEval,
    /// mean(α log π − min Q), (1).
    pub actor_loss: Tensor,
    /// mean log π of the sample, (1).
    pub mean_log_prob: Tensor,
    /// mean min Q of the sample, (1).
    pub mean_q: Tensor,
    alpha_log_prob: Tensor,
    actor_terms: Tensor,
    ones: Tensor,
    d_q_min: Tensor,
    target_entropy: f32,
    seed: u64,
    stream: &'static str,
}

impl PolicyStep {
    /// Tensors for a step at the `rows` states in `obs`; the noise comes from `stream` of `seed`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        device: &mut Device,
        label: &str,
        actor: &Actor,
        critic: &TwinCritic,
        obs: Tensor,
        rows: usize,
        target_entropy: f32,
        (seed, stream): (u64, &'static str),
    ) -> Result<Self> {
        let t = |device: &mut Device, name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let step = PolicyStep {
            pi: actor.sample_tensors(device, &format!("{label}.pi"), obs, rows)?,
            q_pi: critic.eval_tensors(device, &format!("{label}.q_pi"), &critic.online, rows, true)?,
            actor_loss: t(device, "actor_loss", &[1])?,
            mean_log_prob: t(device, "mean_log_prob", &[1])?,
            mean_q: t(device, "mean_q", &[1])?,
            alpha_log_prob: t(device, "alpha_log_prob", &[rows, 1])?,
            actor_terms: t(device, "actor_terms", &[rows, 1])?,
            ones: t(device, "ones", &[rows, 1])?,
            d_q_min: t(device, "d_q_min", &[rows, 1])?,
            target_entropy,
            seed,
            stream,
        };
        device.write(step.ones, &vec![1.0; rows])?;
        Ok(step)
    }

    /// Records the actor step (α as `temperature.alpha` holds it) and then the α step; α itself is
    /// recomputed by the caller's next `record_alpha`.
    pub fn record(
        &self,
        b: &mut ProgramBuilder<'_>,
        actor: &Actor,
        critic: &TwinCritic,
        temperature: &Temperature,
        (actor_adam, alpha_adam): (&Adam, &Adam),
        counter: Tensor,
    ) -> Result<()> {
        let (pi, q_pi) = (&self.pi, &self.q_pi);
        let inv_rows = 1.0 / b_rows(b, pi.log_prob) as f32;
        actor.record_sample(b, pi, counter, self.seed, self.stream)?;
        critic.record_eval(b, &critic.online, q_pi, pi.acts.input, pi.action)?;
        b.binary(pi.log_prob, temperature.alpha, self.actor_terms, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.binary(self.actor_terms, q_pi.q_min, self.alpha_log_prob, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
        b.reduce_all(self.alpha_log_prob, self.actor_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.reduce_all(q_pi.q_min, self.mean_q, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.fill(self.d_q_min, -inv_rows)?;
        b.reduce_backward(
            q_pi.acts.output(),
            0,
            q_pi.q_min,
            self.d_q_min,
            q_pi.acts.d_output(),
            ReduceOp::Min,
            Accumulate::Overwrite,
        )?;
        critic.online.backward(b, &q_pi.acts, ParamGrads::Skip)?;
        let d_input = q_pi.acts.d_input.expect("allocated with input_grad");
        let (o, a) = (b_cols(b, pi.acts.input), actor.act_dim);
        b.copy_columns(d_input, o, pi.d_action, 0, a, Accumulate::Overwrite)?;
        b.binary(self.ones, temperature.alpha, pi.d_log_prob, BinaryOp::Mul, inv_rows, Accumulate::Overwrite)?;
        actor.record_backward(b, pi)?;
        actor_adam.record_step(b)?;
        b.reduce_all(pi.log_prob, self.mean_log_prob, ReduceOp::Mean, Accumulate::Overwrite)?;
        temperature.record_grad(b, self.mean_log_prob, self.target_entropy)?;
        alpha_adam.record_step(b)
    }
}

fn b_rows(b: &ProgramBuilder<'_>, t: Tensor) -> usize {
    b.shape_of(t).iter().product::<usize>() / b_cols(b, t)
}

// -------------------------------------------------------------------------------------------------
// Acting: programs by batch size (shared with COMBO)
// -------------------------------------------------------------------------------------------------

/// Acting programs for an actor, one set per number of rows (training envs, evaluation envs),
/// built on first use: one upload, one program, one readback per call.
#[derive(Debug)]
pub struct Acting {
    name: String,
    /// u32 draw counter of acting noise.
    pub counter: Tensor,
    seed: u64,
    stream: &'static str,
    by_rows: Vec<ActingRows>,
}

#[derive(Debug)]
struct ActingRows {
    rows: usize,
    obs: Tensor,
    sample: PolicySample,
    mean_action: Tensor,
    stochastic: Program,
    deterministic: Program,
}

impl Acting {
    /// Acting noise from `stream` of `seed`.
    pub fn new(device: &mut Device, name: &str, seed: u64, stream: &'static str) -> Result<Self> {
        let counter = device.tensor_u32(&format!("{name}.counter"), &[1])?;
        Ok(Acting { name: name.to_string(), counter, seed, stream, by_rows: Vec::new() })
    }

    /// Actions for `obs` (rows × obs_dim): sampled from `actor`, or tanh(mean) when `deterministic`.
    pub fn act(&mut self, device: &mut Device, actor: &Actor, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        let rows = obs.len() / actor.mlp.d_in();
        if !self.by_rows.iter().any(|a| a.rows == rows) {
            let built = self.build(device, actor, rows)?;
            self.by_rows.push(built);
        }
        let acting = self.by_rows.iter().find(|a| a.rows == rows).expect("built above");
        device.write(acting.obs, obs)?;
        if deterministic {
            device.run(&acting.deterministic)?;
            device.read(acting.mean_action)
        } else {
            device.run(&acting.stochastic)?;
            device.read(acting.sample.action)
        }
    }

    /// Actions for any number of rows, acted `piece` rows per program run (the last piece padded
    /// with zero rows whose actions are dropped): one program set however the row count varies, as
    /// model rollouts need (their rows shrink as rollouts terminate).
    pub fn act_in_pieces(
        &mut self,
        device: &mut Device,
        actor: &Actor,
        obs: &[f32],
        deterministic: bool,
        piece: usize,
    ) -> Result<Vec<f32>> {
        let o = actor.mlp.d_in();
        let mut padded = vec![0.0; piece * o];
        let mut actions = Vec::with_capacity(obs.len() / o * actor.act_dim);
        for part in obs.chunks(piece * o) {
            padded[..part.len()].copy_from_slice(part);
            padded[part.len()..].fill(0.0);
            let acted = self.act(device, actor, &padded, deterministic)?;
            actions.extend_from_slice(&acted[..part.len() / o * actor.act_dim]);
        }
        Ok(actions)
    }

    /// The row counts acting programs have been built for, in build order.
    pub fn built_row_counts(&self) -> Vec<usize> {
        self.by_rows.iter().map(|a| a.rows).collect()
    }

    fn build(&self, device: &mut Device, actor: &Actor, rows: usize) -> Result<ActingRows> {
        let label = format!("{}{rows}", self.name);
        let obs = device.tensor(&format!("{label}.obs"), &[rows, actor.mlp.d_in()])?;
        let sample = actor.sample_tensors(device, &label, obs, rows)?;
        let mean = device.tensor(&format!("{label}.mean"), &[rows, actor.act_dim])?;
        let mean_action = device.tensor(&format!("{label}.mean_action"), &[rows, actor.act_dim])?;
        let stochastic = device.program(&format!("{label}.stochastic"), |b| {
            actor.record_sample(b, &sample, self.counter, self.seed, self.stream)?;
            b.increment(self.counter)
        })?;
        let deterministic = device
            .program(&format!("{label}.deterministic"), |b| actor.record_mean_action(b, &sample, mean, mean_action))?;
        Ok(ActingRows { rows, obs, sample, mean_action, stochastic, deterministic })
    }
}

// -------------------------------------------------------------------------------------------------
// The SAC update on a minibatch (shared with the residual agent)
// -------------------------------------------------------------------------------------------------

/// Actor, twin critics, temperature and their optimisers: what a SAC update trains.
pub struct SacNets {
    pub actor: Actor,
    pub critic: TwinCritic,
    pub temperature: Temperature,
    pub actor_adam: Adam,
    pub critic_adam: Adam,
    pub alpha_adam: Adam,
    /// u32 draw counter of the update's random streams (minibatch, policy noise).
    pub update_counter: Tensor,
}

impl SacNets {
    /// Networks initialised from `seed`'s `<name>.init` stream, optimisers at the config's rates.
    pub fn new(device: &mut Device, name: &str, config: &SacConfig, seed: u64) -> Result<SacNets> {
        let mut init = HostStream::new(seed, &format!("{name}.init"));
        let (o, a) = (config.obs_dim, config.act_dim);
        let actor = Actor::new(device, &format!("{name}.actor"), o, config, &mut init)?;
        let critic = TwinCritic::new(device, &format!("{name}.critic"), o + a, &config.hidden, &mut init)?;
        let temperature = Temperature::new(device, name, config.init_log_alpha, config.alpha_max)?;
        let mut actor_adam = Adam::new(device, &format!("{name}.actor.adam"))?;
        actor_adam.add(actor.mlp.params(), AdamConfig::new(config.actor_lr));
        let mut critic_adam = Adam::new(device, &format!("{name}.critic.adam"))?;
        critic_adam.add(critic.online.params(), AdamConfig::new(config.critic_lr));
        let mut alpha_adam = Adam::new(device, &format!("{name}.alpha.adam"))?;
        alpha_adam.add([&temperature.log_alpha], AdamConfig::new(config.alpha_lr));
        let update_counter = device.tensor_u32(&format!("{name}.update.counter"), &[1])?;
        Ok(SacNets { actor, critic, temperature, actor_adam, critic_adam, alpha_adam, update_counter })
    }

    /// Every parameter: actor, online critics, target critics, log α (for checkpoints).
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        let critics = self.critic.online.params().chain(self.critic.target.params());
        self.actor.mlp.params().chain(critics).chain([&self.temperature.log_alpha])
    }

    /// The update's u32 counters: random-stream draws and the three Adam steps.
    pub fn counters(&self) -> [Tensor; 4] {
        [self.update_counter, self.actor_adam.step, self.critic_adam.step, self.alpha_adam.step]
    }
}

/// One SAC update on the minibatch tensors it was built for, whoever fills them: α, the critic
/// step on Σ_i mean (Q_i(s, a) − y)² with the per-sample target y = r + γ(1 − terminated)·(min
/// Q'(s', a') − α log π(a'|s')), a' ~ π(s'), then the actor and α steps through the updated
/// critics, then Polyak targets.
pub struct SacStep {
    next: PolicySample,
    target_eval: CriticEval,
    q_eval: CriticEval,
    policy_step: PolicyStep,
    /// (next α log π, soft value, 1 − terminated, discounted, y), each (rows, 1).
    target_terms: [Tensor; 5],
    squared_error: Tensor,
    /// Σ over both critics of mean (Q − y)², (1).
    critic_loss: Tensor,
    gamma: f32,
    tau: f32,
    seed: u64,
    next_stream: &'static str,
}

impl SacStep {
    /// Tensors for updates on `batch` (`config.batch` rows); policy noise from streams
    /// `<prefix>.noise.next` and `<prefix>.noise.pi` of `seed`.
    pub fn new(
        device: &mut Device,
        label: &str,
        nets: &SacNets,
        config: &SacConfig,
        batch: &Minibatch,
        (seed, streams): (u64, [&'static str; 2]),
    ) -> Result<SacStep> {
        let rows = config.batch;
        let (actor, critic) = (&nets.actor, &nets.critic);
        let next = actor.sample_tensors(device, &format!("{label}.next_pi"), batch.next_obs, rows)?;
        let target_eval = critic.eval_tensors(device, &format!("{label}.q_target"), &critic.target, rows, false)?;
        let q_eval = critic.eval_tensors(device, &format!("{label}.q"), &critic.online, rows, false)?;
        let policy_step = PolicyStep::new(
            device,
            label,
            actor,
            critic,
            batch.obs,
            rows,
            config.target_entropy(),
            (seed, streams[1]),
        )?;
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let target_terms = [
            t("next_alpha_log_prob", &[rows, 1])?,
            t("soft_value", &[rows, 1])?,
            t("not_done", &[rows, 1])?,
            t("discounted", &[rows, 1])?,
            t("y", &[rows, 1])?,
        ];
        Ok(SacStep {
            next,
            target_eval,
            q_eval,
            policy_step,
            target_terms,
            squared_error: t("squared_error", &[2, rows, 1])?,
            critic_loss: t("critic_loss", &[1])?,
            gamma: config.gamma,
            tau: config.tau,
            seed,
            next_stream: streams[0],
        })
    }

    /// Records the update on `batch` as it is when the program runs, and advances the draw counter.
    pub fn record(&self, b: &mut ProgramBuilder<'_>, nets: &SacNets, batch: &Minibatch) -> Result<()> {
        let (actor, critic, temperature) = (&nets.actor, &nets.critic, &nets.temperature);
        let (next, target_eval, q_eval) = (&self.next, &self.target_eval, &self.q_eval);
        let [alpha_log_prob, soft_value, not_done, discounted, y] = self.target_terms;
        let inv_rows = 1.0 / b_rows(b, y) as f32;
        temperature.record_alpha(b)?;
        actor.record_sample(b, next, nets.update_counter, self.seed, self.next_stream)?;
        critic.record_eval(b, &critic.target, target_eval, batch.next_obs, next.action)?;
        b.binary(next.log_prob, temperature.alpha, alpha_log_prob, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.binary(target_eval.q_min, alpha_log_prob, soft_value, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
        b.affine(batch.terminated, -1.0, 1.0, not_done, Accumulate::Overwrite)?;
        b.binary(not_done, soft_value, discounted, BinaryOp::Mul, self.gamma, Accumulate::Overwrite)?;
        b.binary(batch.reward, discounted, y, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
        critic.record_eval(b, &critic.online, q_eval, batch.obs, batch.action)?;
        let q = q_eval.acts.output();
        b.binary(q, y, q_eval.acts.d_output(), BinaryOp::Sub, 2.0 * inv_rows, Accumulate::Overwrite)?;
        b.binary(q, y, self.squared_error, BinaryOp::SquaredDiff, 2.0, Accumulate::Overwrite)?;
        b.reduce_all(self.squared_error, self.critic_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        critic.online.backward(b, &q_eval.acts, ParamGrads::Overwrite)?;
        nets.critic_adam.record_step(b)?;
        let adams = (&nets.actor_adam, &nets.alpha_adam);
        self.policy_step.record(b, actor, critic, temperature, adams, nets.update_counter)?;
        record_polyak(b, critic.target.params(), critic.online.params(), self.tau)?;
        b.increment(nets.update_counter)
    }

    /// Reads the last update's scalars (a readback: call it only when logging).
    pub fn metrics(&self, device: &mut Device, nets: &SacNets) -> Result<UpdateMetrics> {
        let mut one = |t: Tensor| device.read(t).map(|v| v[0]);
        Ok(UpdateMetrics {
            critic_loss: one(self.critic_loss)?,
            actor_loss: one(self.policy_step.actor_loss)?,
            alpha: one(nets.temperature.alpha)?,
            log_prob: one(self.policy_step.mean_log_prob)?,
            q: one(self.policy_step.mean_q)?,
        })
    }
}

/// Scalars of the last update, read back only when logged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateMetrics {
    /// Σ over both critics of mean (Q − y)².
    pub critic_loss: f32,
    /// mean(α log π − min Q).
    pub actor_loss: f32,
    pub alpha: f32,
    /// mean log π of the policy sample.
    pub log_prob: f32,
    /// mean of min(Q1, Q2) at the replayed actions' states under the policy.
    pub q: f32,
}

// -------------------------------------------------------------------------------------------------
// The SAC agent: replay buffer, networks, one update program, acting programs
// -------------------------------------------------------------------------------------------------

pub struct Sac {
    pub config: SacConfig,
    pub nets: SacNets,
    pub buffer: ReplayBuffer,
    /// Acting programs and their noise counter.
    pub acting: Acting,
    update: Program,
    step: SacStep,
}

impl Sac {
    /// Builds the networks (initialised from `seed`'s `<name>.init` stream), the replay buffer and
    /// the update program: sample a minibatch from the buffer, then one [`SacStep`].
    pub fn new(device: &mut Device, name: &str, config: SacConfig, seed: u64) -> Result<Sac> {
        let (o, a) = (config.obs_dim, config.act_dim);
        let nets = SacNets::new(device, name, &config, seed)?;
        let buffer = ReplayBuffer::new(device, &format!("{name}.replay"), config.buffer_capacity, o, a)?;
        let acting = Acting::new(device, &format!("{name}.act"), seed, "sac.noise.act")?;
        let u = format!("{name}.update");
        let batch = Minibatch::new(device, &format!("{u}.batch"), config.batch, o, a)?;
        let step = SacStep::new(device, &u, &nets, &config, &batch, (seed, ["sac.noise.next", "sac.noise.pi"]))?;
        let update = device.program(&u, |b| {
            batch.record_sample(b, &buffer, nets.update_counter, seed, "sac.minibatch")?;
            step.record(b, &nets, &batch)
        })?;
        Ok(Sac { config, nets, buffer, acting, update, step })
    }

    /// Every parameter: actor, online critics, target critics, log α (for checkpoints).
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.nets.params()
    }

    /// The u32 counters a resumed run needs: random-stream draws (update, acting) and Adam steps.
    pub fn counters(&self) -> [Tensor; 5] {
        let [update, actor, critic, alpha] = self.nets.counters();
        [update, self.acting.counter, actor, critic, alpha]
    }

    /// Queues one update (one submission on wgpu; nothing read back). The buffer must not be empty.
    pub fn update(&self, device: &mut Device) -> Result<()> {
        debug_assert!(!self.buffer.is_empty(), "sampling from an empty replay buffer");
        device.run(&self.update)
    }

    /// Reads the last update's scalars (a readback: call it only when logging).
    pub fn metrics(&self, device: &mut Device) -> Result<UpdateMetrics> {
        self.step.metrics(device, &self.nets)
    }

    /// Actions for `obs` (rows × obs_dim): sampled from the policy, or tanh(mean) when
    /// `deterministic`. One upload, one program, one readback.
    pub fn act(&mut self, device: &mut Device, obs: &[f32], deterministic: bool) -> Result<Vec<f32>> {
        self.acting.act(device, &self.nets.actor, obs, deterministic)
    }
}
