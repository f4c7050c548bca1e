//! Recurrent SAC (SPEC §8.4, after Ni et al. 2022's pomdp-baselines): a recurrent actor and a
//! recurrent critic, separate, each its own GRU over the per-step history
//! [emb(a_{t−1}), emb(r_{t−1}) when enabled, emb(o_t)] from a zero state with a_{−1} = r_{−1} = 0,
//! trained on sub-sequences from the sequence replay (`sequence`). `online` holds the two jobs:
//! RNN SAC from scratch and Residual RNN SAC, the same agent as the residual on a frozen COMBO
//! actor (its observation is then [o, a_off(o)]).
//!
//! Networks: actor head concat(GRU out, ReLU-Linear(o_t)) → MLP → tanh-Gaussian (log-std in
//! [−20, 2], `algo::sac::Actor`); critic head concat(GRU out, ReLU-Linear([o_t, a_t])) → two Q MLPs
//! (one E = 2 `Mlp`, `algo::sac::TwinCritic`); the target critic is a full copy (GRU, embedders,
//! heads) moved by Polyak averaging.
//!
//! One update is one device program ([`RnnSacStep`]) over B sequences of T + 1 GRU steps: the actor
//! once over all steps (a', log π' at t + 1 for the targets, a^π, log π at t for the actor loss:
//! the actor is not changed by the critic step, so one forward and one noise draw serve both), the
//! target critic at (o_{t+1}, a'), y_t = r_t + γ(1 − d_t)(min Q' − α log π')_{t+1}, the critic step
//! on Σ_t w_t Σ_i (Q_i − y_t)² (w = mask / Σ mask: losses average over valid steps only), then the
//! actor step on Σ_t w_t (α log π − min Q) through the updated critic (its parameters get no
//! gradient), the α step on −(Σ_t w_t log π + target), Polyak. Nothing is read back; the only uploads
//! are the batch's index tables and weights.

pub mod online;
pub mod sequence;

use serde::{Deserialize, Serialize};

use self::sequence::{SequenceBatch, SequenceBuffer};
use crate::Result;
use crate::algo::Dims;
use crate::algo::relce::residual::record_residual_action;
use crate::algo::sac::{Actor, CriticEval, PolicySample, SacConfig, Temperature, TwinCritic, UpdateMetrics};
use crate::compute::rng::HostStream;
use crate::compute::{Accumulate, Activation, AdamConfig, BinaryOp, Device, Program, ProgramBuilder, ReduceOp, Tensor};
use crate::nn::{Activations, Adam, Gru, GruActivations, Init, Mlp, Param, ParamGrads, record_polyak};
use crate::run::{Section, Validate};

/// `[rnn_sac]`: the recurrent agent and its schedule (SPEC §8.4 defaults, pomdp-baselines' rmdp
/// hopper config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RnnSacConfig {
    /// Width of the previous-action embedding (units, 1..=1024; 16).
    pub action_embed: usize,
    /// Width of the previous-reward embedding (units, 0..=1024; 0 = the reward is not an input).
    pub reward_embed: usize,
    /// Width of the observation embedding (units, 1..=1024; 32).
    pub obs_embed: usize,
    /// GRU hidden width (units, 1..=512, the GRU kernels' limit; 128).
    pub gru_hidden: usize,
    /// Width of the actor head's current-observation embedding (units, 1..=1024; 32).
    pub actor_obs_embed: usize,
    /// Width of the critic head's (o_t, a_t) embedding (units, 1..=1024; 48).
    pub critic_embed: usize,
    /// Hidden widths of the actor and Q heads (units, each 1..=8192; [256, 256]).
    pub hidden: Vec<usize>,
    /// Adam learning rates (in (0, 1]; 3e-4 each).
    pub actor_lr: f32,
    pub critic_lr: f32,
    pub alpha_lr: f32,
    /// Discount (in (0, 1]; 0.99).
    pub gamma: f32,
    /// Polyak rate of the target critic (in (0, 1]; 0.005).
    pub tau: f32,
    /// Transitions per sampled sub-sequence, T (steps, 1..=1000; 64).
    pub seq_len: usize,
    /// Sub-sequences per update, B (count, 1..=1024; 64).
    pub batch: usize,
    /// Transitions the sequence buffer holds, whole episodes forgotten oldest first (transitions,
    /// ≥ 1000 so that a full episode fits; 1 000 000).
    pub buffer_capacity: usize,
    /// Episodes of uniform random actions in [−1, 1] before updates start (count, 1..=10 000; 10).
    pub initial_episodes: usize,
    /// Updates per environment step, done after each episode (ratio, in (0, 100]; 0.2).
    pub updates_per_step: f32,
}

impl Default for RnnSacConfig {
    fn default() -> Self {
        RnnSacConfig {
            action_embed: 16,
            reward_embed: 0,
            obs_embed: 32,
            gru_hidden: 128,
            actor_obs_embed: 32,
            critic_embed: 48,
            hidden: vec![256, 256],
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            seq_len: 64,
            batch: 64,
            buffer_capacity: 1_000_000,
            initial_episodes: 10,
            updates_per_step: 0.2,
        }
    }
}

impl Validate for RnnSacConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        for (key, width) in [
            ("action_embed", self.action_embed),
            ("obs_embed", self.obs_embed),
            ("actor_obs_embed", self.actor_obs_embed),
            ("critic_embed", self.critic_embed),
        ] {
            v.in_range(key, width, 1, 1024);
        }
        v.in_range("reward_embed", self.reward_embed, 0, 1024);
        v.in_range("gru_hidden", self.gru_hidden, 1, crate::compute::kernel::GRU_MAX_HIDDEN);
        v.widths("hidden", &self.hidden);
        for (key, lr) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr), ("alpha_lr", self.alpha_lr)] {
            v.in_range_open_low(key, f64::from(lr), 0.0, 1.0);
        }
        v.in_range_open_low("gamma", f64::from(self.gamma), 0.0, 1.0);
        v.in_range_open_low("tau", f64::from(self.tau), 0.0, 1.0);
        v.in_range("seq_len", self.seq_len, 1, 1000);
        v.in_range("batch", self.batch, 1, 1024);
        v.rule("buffer_capacity", self.buffer_capacity >= 1000, "expected ≥ 1000 transitions (one full episode)");
        v.in_range("initial_episodes", self.initial_episodes, 1, 10_000);
        v.in_range_open_low("updates_per_step", f64::from(self.updates_per_step), 0.0, 100.0);
    }
}

impl RnnSacConfig {
    /// Updates owed after an episode that brings the environment steps to `steps`, `done` updates
    /// having run: round(updates_per_step × steps) − done, so the fractions carry over and the total
    /// stays updates_per_step × environment steps.
    pub fn updates_owed(&self, steps: u64, done: u64) -> u64 {
        ((f64::from(self.updates_per_step) * steps as f64).round() as u64).saturating_sub(done)
    }

    /// The tanh-Gaussian head's settings, as `algo::sac` takes them (log-std in [−20, 2]).
    fn head(&self, act_dim: usize) -> SacConfig {
        SacConfig { hidden: self.hidden.clone(), log_std_min: -20.0, log_std_max: 2.0, ..SacConfig::new(0, act_dim) }
    }
}

fn embedder(device: &mut Device, name: &str, d_in: usize, width: usize, init: &mut HostStream) -> Result<Mlp> {
    let sizes = [d_in, width];
    Mlp::new(device, name, 1, &sizes, Activation::Relu, Activation::Relu, true, Init::UniformFanIn, init)
}

/// Copies the values of `src` into the frozen `dst` (a target's starting point).
fn copy_values<'a>(
    device: &mut Device,
    dst: impl IntoIterator<Item = &'a Param>,
    src: impl IntoIterator<Item = &'a Param>,
) -> Result<()> {
    for (d, s) in dst.into_iter().zip(src) {
        let values = device.read(s.value)?;
        device.write(d.value, &values)?;
    }
    Ok(())
}

// -------------------------------------------------------------------------------------------------
// The history encoder: embedders and GRU
// -------------------------------------------------------------------------------------------------

/// Embedders of a_{t−1}, r_{t−1} (when enabled) and o_t, and the GRU over their concatenation.
#[derive(Clone, Debug)]
pub struct History {
    pub action: Mlp,
    pub reward: Option<Mlp>,
    pub obs: Mlp,
    pub gru: Gru,
}

/// One pass of a [`History`] over a batch of sequences: the embedders' tensors, the GRU input and
/// the GRU's tensors (`gru.output` the per-step history features, `gru.d_output` their gradient).
#[derive(Clone, Debug)]
pub struct HistoryEval {
    action: Activations,
    reward: Option<Activations>,
    obs: Activations,
    gru_input: Tensor,
    pub gru: GruActivations,
}

/// Where a history pass reads its inputs, and how it runs.
#[derive(Clone, Copy, Debug)]
pub struct HistoryInputs {
    pub prev_action: Tensor,
    pub prev_reward: Tensor,
    pub obs: Tensor,
    pub rows: usize,
    pub steps: usize,
    /// 1 where the GRU runs (None: every step).
    pub mask: Option<Tensor>,
    /// Initial state (None: zeros).
    pub h0: Option<Tensor>,
}

impl History {
    fn new(device: &mut Device, name: &str, dims: Dims, c: &RnnSacConfig, init: &mut HostStream) -> Result<Self> {
        let action = embedder(device, &format!("{name}.embed_action"), dims.act_dim, c.action_embed, init)?;
        let reward = match c.reward_embed {
            0 => None,
            w => Some(embedder(device, &format!("{name}.embed_reward"), 1, w, init)?),
        };
        let obs = embedder(device, &format!("{name}.embed_obs"), dims.obs_dim, c.obs_embed, init)?;
        let d_in = c.action_embed + c.reward_embed + c.obs_embed;
        let gru = Gru::new(device, &format!("{name}.gru"), d_in, c.gru_hidden, init)?;
        Ok(History { action, reward, obs, gru })
    }

    /// A frozen copy named `name` (the target critic's).
    fn frozen_copy(&self, device: &mut Device, name: &str) -> Result<Self> {
        let copy = History {
            action: self.action.frozen_copy(device, &format!("{name}.embed_action"))?,
            reward: match &self.reward {
                Some(r) => Some(r.frozen_copy(device, &format!("{name}.embed_reward"))?),
                None => None,
            },
            obs: self.obs.frozen_copy(device, &format!("{name}.embed_obs"))?,
            gru: Gru::frozen(device, &format!("{name}.gru"), self.gru.d_in, self.gru.hidden)?,
        };
        copy_values(device, copy.gru.params(), self.gru.params())?;
        Ok(copy)
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        let embedders = self.action.params().chain(self.reward.iter().flat_map(Mlp::params)).chain(self.obs.params());
        embedders.chain(self.gru.params())
    }

    /// Tensors of one pass; `train` keeps what the backward pass needs (and the GRU's input gradient).
    fn eval_tensors(&self, device: &mut Device, label: &str, x: HistoryInputs, train: bool) -> Result<HistoryEval> {
        let action = self.action.activations(device, &format!("{label}.embed_action"), x.prev_action, x.rows, false)?;
        let reward = match &self.reward {
            Some(r) => Some(r.activations(device, &format!("{label}.embed_reward"), x.prev_reward, x.rows, false)?),
            None => None,
        };
        let obs = self.obs.activations(device, &format!("{label}.embed_obs"), x.obs, x.rows, false)?;
        let gru_input = device.tensor(&format!("{label}.gru_input"), &[x.rows, self.gru.d_in])?;
        let gru =
            self.gru.activations(device, &format!("{label}.gru"), gru_input, x.steps, x.mask, x.h0, train, train)?;
        Ok(HistoryEval { action, reward, obs, gru_input, gru })
    }

    fn embedders<'a>(&'a self, e: &'a HistoryEval) -> impl Iterator<Item = (&'a Mlp, &'a Activations)> {
        [
            (Some(&self.action), Some(&e.action)),
            (self.reward.as_ref(), e.reward.as_ref()),
            (Some(&self.obs), Some(&e.obs)),
        ]
        .into_iter()
        .filter_map(|(m, a)| Some((m?, a?)))
    }

    fn record_forward(&self, b: &mut ProgramBuilder<'_>, e: &HistoryEval) -> Result<()> {
        let mut col = 0;
        for (mlp, acts) in self.embedders(e) {
            mlp.forward(b, acts)?;
            b.copy_columns(acts.output(), 0, e.gru_input, col, mlp.d_out(), Accumulate::Overwrite)?;
            col += mlp.d_out();
        }
        self.gru.forward(b, &e.gru)
    }

    /// Records the backward pass from `e.gru.d_output` into every parameter's gradient (overwritten).
    fn record_backward(&self, b: &mut ProgramBuilder<'_>, e: &HistoryEval) -> Result<()> {
        self.gru.backward(b, &e.gru, ParamGrads::Overwrite)?;
        let d_input = e.gru.d_input.expect("a training pass has the GRU's input gradient");
        let mut col = 0;
        for (mlp, acts) in self.embedders(e) {
            b.copy_columns(d_input, col, acts.d_output(), 0, mlp.d_out(), Accumulate::Overwrite)?;
            mlp.backward(b, acts, ParamGrads::Overwrite)?;
            col += mlp.d_out();
        }
        Ok(())
    }
}

// -------------------------------------------------------------------------------------------------
// Recurrent actor and critic
// -------------------------------------------------------------------------------------------------

/// History → concat(GRU out, ReLU-Linear(o_t)) → tanh-Gaussian head.
#[derive(Clone, Debug)]
pub struct RecurrentActor {
    pub history: History,
    pub obs_embed: Mlp,
    pub head: Actor,
}

/// One actor pass: history, current-observation embedding, head input and the policy sample.
#[derive(Clone, Debug)]
pub struct ActorPass {
    pub history: HistoryEval,
    obs_embed: Activations,
    head_input: Tensor,
    pub pi: PolicySample,
}

impl RecurrentActor {
    fn new(device: &mut Device, dims: Dims, c: &RnnSacConfig, init: &mut HostStream) -> Result<Self> {
        let history = History::new(device, "rnn_sac.actor", dims, c, init)?;
        let obs_embed = embedder(device, "rnn_sac.actor.embed_current", dims.obs_dim, c.actor_obs_embed, init)?;
        let head_in = c.gru_hidden + c.actor_obs_embed;
        let head = Actor::new(device, "rnn_sac.actor.head", head_in, &c.head(dims.act_dim), init)?;
        Ok(RecurrentActor { history, obs_embed, head })
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.history.params().chain(self.obs_embed.params()).chain(self.head.mlp.params())
    }

    /// Tensors of one pass; `train` for the update (gradients), not for acting.
    pub fn pass_tensors(&self, device: &mut Device, label: &str, x: HistoryInputs, train: bool) -> Result<ActorPass> {
        let history = self.history.eval_tensors(device, &format!("{label}.history"), x, train)?;
        let obs_embed = self.obs_embed.activations(device, &format!("{label}.embed_current"), x.obs, x.rows, false)?;
        let head_input = device.tensor(&format!("{label}.head_input"), &[x.rows, self.head.mlp.d_in()])?;
        let pi = self.head.sample_tensors_with(device, &format!("{label}.pi"), head_input, x.rows, train)?;
        Ok(ActorPass { history, obs_embed, head_input, pi })
    }

    /// Records the history and the head's input (everything before the tanh-Gaussian head).
    fn record_features(&self, b: &mut ProgramBuilder<'_>, p: &ActorPass) -> Result<()> {
        let h = self.history.gru.hidden;
        self.history.record_forward(b, &p.history)?;
        self.obs_embed.forward(b, &p.obs_embed)?;
        b.copy_columns(p.history.gru.output, 0, p.head_input, 0, h, Accumulate::Overwrite)?;
        b.copy_columns(p.obs_embed.output(), 0, p.head_input, h, self.obs_embed.d_out(), Accumulate::Overwrite)
    }

    /// Records the forward pass and the sampled (action, log π), noise from `stream` at `counter`.
    pub fn record_sample(
        &self,
        b: &mut ProgramBuilder<'_>,
        p: &ActorPass,
        counter: Tensor,
        (seed, stream): (u64, &str),
    ) -> Result<()> {
        self.record_features(b, p)?;
        self.head.record_sample(b, &p.pi, counter, seed, stream)
    }

    /// Records the forward pass and the deterministic action tanh(mean) into `action`.
    pub fn record_mean_action(
        &self,
        b: &mut ProgramBuilder<'_>,
        p: &ActorPass,
        mean: Tensor,
        action: Tensor,
    ) -> Result<()> {
        self.record_features(b, p)?;
        self.head.record_mean_action(b, &p.pi, mean, action)
    }

    /// Records the backward pass from `p.pi.d_action` and `p.pi.d_log_prob` into every gradient.
    fn record_backward(&self, b: &mut ProgramBuilder<'_>, p: &ActorPass) -> Result<()> {
        self.head.record_backward(b, &p.pi)?;
        let d_head = p.pi.acts.d_input.expect("a training pass has the head's input gradient");
        let (h, e) = (self.history.gru.hidden, self.obs_embed.d_out());
        b.copy_columns(d_head, h, p.obs_embed.d_output(), 0, e, Accumulate::Overwrite)?;
        self.obs_embed.backward(b, &p.obs_embed, ParamGrads::Overwrite)?;
        b.copy_columns(d_head, 0, p.history.gru.d_output, 0, h, Accumulate::Overwrite)?;
        self.history.record_backward(b, &p.history)
    }
}

/// The online critic (history, (o, a) embedding, twin Q heads) and its target, a full copy.
#[derive(Clone, Debug)]
pub struct RecurrentCritic {
    pub history: History,
    pub embed: Mlp,
    pub target_history: History,
    pub target_embed: Mlp,
    /// Both Q heads in one E = 2 MLP, online and target.
    pub heads: TwinCritic,
}

/// Which of the critic's networks a pass uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Net {
    Online,
    Target,
}

/// One critic pass at given actions: history, [o, a] and its embedding, the twin heads.
#[derive(Clone, Debug)]
struct CriticPass {
    history: HistoryEval,
    embed_input: Tensor,
    embed: Activations,
    q: CriticEval,
    net: Net,
}

impl RecurrentCritic {
    fn new(device: &mut Device, dims: Dims, c: &RnnSacConfig, init: &mut HostStream) -> Result<Self> {
        let history = History::new(device, "rnn_sac.critic", dims, c, init)?;
        let embed =
            embedder(device, "rnn_sac.critic.embed_current", dims.obs_dim + dims.act_dim, c.critic_embed, init)?;
        let heads = TwinCritic::new(device, "rnn_sac.critic.head", c.gru_hidden + c.critic_embed, &c.hidden, init)?;
        let target_history = history.frozen_copy(device, "rnn_sac.critic_target")?;
        let target_embed = embed.frozen_copy(device, "rnn_sac.critic_target.embed_current")?;
        Ok(RecurrentCritic { history, embed, target_history, target_embed, heads })
    }

    pub fn online_params(&self) -> impl Iterator<Item = &Param> {
        self.history.params().chain(self.embed.params()).chain(self.heads.online.params())
    }

    pub fn target_params(&self) -> impl Iterator<Item = &Param> {
        self.target_history.params().chain(self.target_embed.params()).chain(self.heads.target.params())
    }

    fn parts(&self, net: Net) -> (&History, &Mlp, &Mlp) {
        match net {
            Net::Online => (&self.history, &self.embed, &self.heads.online),
            Net::Target => (&self.target_history, &self.target_embed, &self.heads.target),
        }
    }

    /// Tensors of a pass of `net`; `train`: parameter gradients (the critic step), `action_grad`:
    /// the gradient w.r.t. the action (the actor loss).
    fn pass_tensors(
        &self,
        device: &mut Device,
        label: &str,
        net: Net,
        x: HistoryInputs,
        (train, action_grad): (bool, bool),
    ) -> Result<CriticPass> {
        let (history, embed, head) = self.parts(net);
        let history = history.eval_tensors(device, &format!("{label}.history"), x, train)?;
        let embed_input = device.tensor(&format!("{label}.embed_input"), &[x.rows, embed.d_in()])?;
        let embed = embed.activations(device, &format!("{label}.embed_current"), embed_input, x.rows, action_grad)?;
        let q = self.heads.eval_tensors(device, &format!("{label}.q"), head, x.rows, train || action_grad)?;
        Ok(CriticPass { history, embed_input, embed, q, net })
    }

    /// Records the pass at `obs` and `action`: both Q heads and their min.
    fn record_forward(&self, b: &mut ProgramBuilder<'_>, p: &CriticPass, obs: Tensor, action: Tensor) -> Result<()> {
        let (history, embed, head) = self.parts(p.net);
        let (o, a) = (b_cols(b, obs), b_cols(b, action));
        history.record_forward(b, &p.history)?;
        b.copy_columns(obs, 0, p.embed_input, 0, o, Accumulate::Overwrite)?;
        b.copy_columns(action, 0, p.embed_input, o, a, Accumulate::Overwrite)?;
        embed.forward(b, &p.embed)?;
        self.heads.record_eval(b, head, &p.q, p.history.gru.output, p.embed.output())
    }
}

fn b_cols(b: &ProgramBuilder<'_>, t: Tensor) -> usize {
    *b.shape_of(t).last().expect("tensors have rank ≥ 1")
}

// -------------------------------------------------------------------------------------------------
// The networks, their optimisers, and the update program
// -------------------------------------------------------------------------------------------------

/// Actor, critic (with target), temperature, their optimisers and the update's draw counter.
pub struct RnnSacNets {
    pub actor: RecurrentActor,
    pub critic: RecurrentCritic,
    pub temperature: Temperature,
    pub actor_adam: Adam,
    pub critic_adam: Adam,
    pub alpha_adam: Adam,
    pub update_counter: Tensor,
}

impl RnnSacNets {
    /// Networks for agent observations and actions of `dims`, initialised from `seed`'s
    /// `rnn_sac.init` stream; ln α starts at 0.
    pub fn new(device: &mut Device, config: &RnnSacConfig, dims: Dims, seed: u64) -> Result<Self> {
        let mut init = HostStream::new(seed, "rnn_sac.init");
        let actor = RecurrentActor::new(device, dims, config, &mut init)?;
        let critic = RecurrentCritic::new(device, dims, config, &mut init)?;
        let temperature = Temperature::new(device, "rnn_sac", 0.0, None)?;
        let mut actor_adam = Adam::new(device, "rnn_sac.actor.adam")?;
        actor_adam.add(actor.params(), AdamConfig::new(config.actor_lr));
        let mut critic_adam = Adam::new(device, "rnn_sac.critic.adam")?;
        critic_adam.add(critic.online_params(), AdamConfig::new(config.critic_lr));
        let mut alpha_adam = Adam::new(device, "rnn_sac.alpha.adam")?;
        alpha_adam.add([&temperature.log_alpha], AdamConfig::new(config.alpha_lr));
        let update_counter = device.tensor_u32("rnn_sac.update.counter", &[1])?;
        Ok(RnnSacNets { actor, critic, temperature, actor_adam, critic_adam, alpha_adam, update_counter })
    }

    /// Every parameter: actor, online critic, target critic, log α (for checkpoints).
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        let critic = self.critic.online_params().chain(self.critic.target_params());
        self.actor.params().chain(critic).chain([&self.temperature.log_alpha])
    }

    /// The update's u32 counters: draws and the three Adam steps.
    pub fn counters(&self) -> [Tensor; 4] {
        [self.update_counter, self.actor_adam.step, self.critic_adam.step, self.alpha_adam.step]
    }
}

/// The residual agent's training action a_res = (a − w·a_off)/(1 − w), with a_off read from the
/// observation's last columns ([o, a_off]).
struct ResidualAction {
    weight: f32,
    a_off: Tensor,
    scaled: Tensor,
    a_res: Tensor,
}

/// The tensors of one update on a [`SequenceBatch`] (see the module doc for the losses).
pub struct RnnSacStep {
    pub batch: SequenceBatch,
    residual: Option<ResidualAction>,
    actor: ActorPass,
    target: CriticPass,
    online: CriticPass,
    through: CriticPass,
    /// (rows, 1) each: α log π, soft value, its shift to t, 1 − d, γ(1 − d)·V, y, −w, w·log π,
    /// α log π − min Q, its weighted version, w·min Q.
    terms: [Tensor; 11],
    /// (2, rows, 1): Q − y and w·(Q − y)².
    diff: Tensor,
    weighted_sq: Tensor,
    /// Σ over both critics of the masked mean (Q − y)², (1).
    critic_loss: Tensor,
    actor_loss: Tensor,
    mean_log_prob: Tensor,
    mean_q: Tensor,
    gamma: f32,
    tau: f32,
    target_entropy: f32,
    seed: u64,
}

impl RnnSacStep {
    /// Tensors for updates on batches from `buffer`; `residual_weight` w makes the training action
    /// a_res = (a − w·a_off)/(1 − w) (the residual agent, whose observations end with a_off).
    pub fn new(
        device: &mut Device,
        nets: &RnnSacNets,
        config: &RnnSacConfig,
        buffer: &SequenceBuffer,
        residual_weight: Option<f32>,
        seed: u64,
    ) -> Result<Self> {
        let label = "rnn_sac.update";
        let batch = SequenceBatch::new(device, &format!("{label}.batch"), buffer, config.batch, config.seq_len)?;
        let (rows, act_dim) = (batch.rows, nets.actor.head.act_dim);
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let residual = match residual_weight {
            Some(weight) => Some(ResidualAction {
                weight,
                a_off: t("a_off", &[rows, act_dim])?,
                scaled: t("scaled_off", &[rows, act_dim])?,
                a_res: t("a_res", &[rows, act_dim])?,
            }),
            None => None,
        };
        let mut terms = Vec::with_capacity(11);
        for name in [
            "alpha_log_prob",
            "soft_value",
            "next_soft_value",
            "not_done",
            "discounted",
            "y",
            "d_q_min",
            "weighted_log_prob",
            "actor_terms",
            "weighted_actor_terms",
            "weighted_q",
        ] {
            terms.push(t(name, &[rows, 1])?);
        }
        let terms: [Tensor; 11] = terms.try_into().expect("eleven names");
        let (diff, weighted_sq) = (t("diff", &[2, rows, 1])?, t("weighted_sq", &[2, rows, 1])?);
        let (critic_loss, actor_loss) = (t("critic_loss", &[1])?, t("actor_loss", &[1])?);
        let (mean_log_prob, mean_q) = (t("mean_log_prob", &[1])?, t("mean_q", &[1])?);
        let x = HistoryInputs {
            prev_action: batch.prev_action,
            prev_reward: batch.prev_reward,
            obs: batch.obs,
            rows,
            steps: batch.steps,
            mask: Some(batch.gru_mask),
            h0: None,
        };
        let critic = &nets.critic;
        let actor = nets.actor.pass_tensors(device, &format!("{label}.actor"), x, true)?;
        let target = critic.pass_tensors(device, &format!("{label}.target"), Net::Target, x, (false, false))?;
        let online = critic.pass_tensors(device, &format!("{label}.critic"), Net::Online, x, (true, false))?;
        let through = critic.pass_tensors(device, &format!("{label}.through"), Net::Online, x, (false, true))?;
        Ok(RnnSacStep {
            batch,
            residual,
            actor,
            target,
            online,
            through,
            terms,
            diff,
            weighted_sq,
            critic_loss,
            actor_loss,
            mean_log_prob,
            mean_q,
            gamma: config.gamma,
            tau: config.tau,
            target_entropy: -(act_dim as f32),
            seed,
        })
    }

    /// Records the update on the batch as uploaded when the program runs, and advances the counter.
    pub fn record(&self, b: &mut ProgramBuilder<'_>, nets: &RnnSacNets, buffer: &SequenceBuffer) -> Result<()> {
        use Accumulate::Overwrite;
        let (actor, critic, temperature) = (&nets.actor, &nets.critic, &nets.temperature);
        let (batch, pi) = (&self.batch, &self.actor.pi);
        let [
            alpha_log_prob,
            soft_value,
            next_soft_value,
            not_done,
            discounted,
            y,
            d_q_min,
            w_log_prob,
            actor_terms,
            w_actor,
            w_q,
        ] = self.terms;
        let (h, rows) = (critic.history.gru.hidden, batch.rows);
        batch.record_gather(b, buffer)?;
        let action = match &self.residual {
            Some(r) => {
                let (o, a) = (b_cols(b, batch.obs), b_cols(b, r.a_off));
                b.copy_columns(batch.obs, o - a, r.a_off, 0, a, Overwrite)?;
                record_residual_action(b, (batch.action, r.a_off), r.weight, r.scaled, r.a_res)?;
                r.a_res
            }
            None => batch.action,
        };
        temperature.record_alpha(b)?;
        // The actor once over every step: a' at t + 1 for the targets, a^π at t for the actor loss.
        actor.record_sample(b, &self.actor, nets.update_counter, (self.seed, "rnn_sac.noise"))?;
        // Targets y_t = r_t + γ(1 − d_t)·(min Q' − α log π')_{t+1}: the soft value shifted one row up
        // (rows crossing into the next sequence land on t = T, which no loss weights).
        critic.record_forward(b, &self.target, batch.obs, pi.action)?;
        b.binary(pi.log_prob, temperature.alpha, alpha_log_prob, BinaryOp::Mul, 1.0, Overwrite)?;
        b.binary(self.target.q.q_min, alpha_log_prob, soft_value, BinaryOp::Sub, 1.0, Overwrite)?;
        b.fill(next_soft_value, 0.0)?;
        if rows > 1 {
            b.copy_strided(soft_value, (1, rows - 1), next_soft_value, (0, rows - 1), 1, rows - 1, Overwrite)?;
        }
        b.affine(batch.terminated, -1.0, 1.0, not_done, Overwrite)?;
        b.binary(not_done, next_soft_value, discounted, BinaryOp::Mul, self.gamma, Overwrite)?;
        b.binary(batch.reward, discounted, y, BinaryOp::Add, 1.0, Overwrite)?;
        // Critic step on Σ_t w_t Σ_i (Q_i − y_t)².
        let q = &self.online.q;
        critic.record_forward(b, &self.online, batch.obs, action)?;
        b.binary(q.acts.output(), y, self.diff, BinaryOp::Sub, 1.0, Overwrite)?;
        b.binary(self.diff, batch.weight, q.acts.d_output(), BinaryOp::Mul, 2.0, Overwrite)?;
        b.binary(self.diff, q.acts.d_output(), self.weighted_sq, BinaryOp::Mul, 0.5, Overwrite)?;
        b.reduce_all(self.weighted_sq, self.critic_loss, ReduceOp::Sum, Overwrite)?;
        critic.heads.online.backward(b, &q.acts, ParamGrads::Overwrite)?;
        let d_head = q.acts.d_input.expect("allocated for the critic step");
        let e = critic.embed.d_out();
        b.copy_columns(d_head, 0, self.online.history.gru.d_output, 0, h, Overwrite)?;
        b.copy_columns(d_head, h, self.online.embed.d_output(), 0, e, Overwrite)?;
        critic.embed.backward(b, &self.online.embed, ParamGrads::Overwrite)?;
        critic.history.record_backward(b, &self.online.history)?;
        nets.critic_adam.record_step(b)?;
        // Actor step on Σ_t w_t (α log π − min Q(a^π)) through the updated critic.
        let q = &self.through.q;
        critic.record_forward(b, &self.through, batch.obs, pi.action)?;
        b.binary(alpha_log_prob, q.q_min, actor_terms, BinaryOp::Sub, 1.0, Overwrite)?;
        b.binary(actor_terms, batch.weight, w_actor, BinaryOp::Mul, 1.0, Overwrite)?;
        b.reduce_all(w_actor, self.actor_loss, ReduceOp::Sum, Overwrite)?;
        b.binary(q.q_min, batch.weight, w_q, BinaryOp::Mul, 1.0, Overwrite)?;
        b.reduce_all(w_q, self.mean_q, ReduceOp::Sum, Overwrite)?;
        b.affine(batch.weight, -1.0, 0.0, d_q_min, Overwrite)?;
        b.reduce_backward(q.acts.output(), 0, q.q_min, d_q_min, q.acts.d_output(), ReduceOp::Min, Overwrite)?;
        critic.heads.online.backward(b, &q.acts, ParamGrads::Skip)?;
        let d_head = q.acts.d_input.expect("allocated for the actor loss");
        b.copy_columns(d_head, h, self.through.embed.d_output(), 0, e, Overwrite)?;
        critic.embed.backward(b, &self.through.embed, ParamGrads::Skip)?;
        let d_embed_input = self.through.embed.d_input.expect("allocated for the actor loss");
        let (o, a) = (b_cols(b, batch.obs), actor.head.act_dim);
        b.copy_columns(d_embed_input, o, pi.d_action, 0, a, Overwrite)?;
        b.binary(batch.weight, temperature.alpha, pi.d_log_prob, BinaryOp::Mul, 1.0, Overwrite)?;
        actor.record_backward(b, &self.actor)?;
        nets.actor_adam.record_step(b)?;
        // α step on −(Σ_t w_t log π + target entropy), log π detached.
        b.binary(pi.log_prob, batch.weight, w_log_prob, BinaryOp::Mul, 1.0, Overwrite)?;
        b.reduce_all(w_log_prob, self.mean_log_prob, ReduceOp::Sum, Overwrite)?;
        temperature.record_grad(b, self.mean_log_prob, self.target_entropy)?;
        nets.alpha_adam.record_step(b)?;
        record_polyak(b, critic.target_params(), critic.online_params(), self.tau)?;
        b.increment(nets.update_counter)
    }

    /// Reads the last update's scalars (a readback: only when logging). `critic_loss` is Σ over
    /// both critics of the masked mean squared error, the others masked means.
    pub fn metrics(&self, device: &mut Device, nets: &RnnSacNets) -> Result<UpdateMetrics> {
        let mut one = |t: Tensor| device.read(t).map(|v| v[0]);
        Ok(UpdateMetrics {
            critic_loss: one(self.critic_loss)?,
            actor_loss: one(self.actor_loss)?,
            alpha: one(nets.temperature.alpha)?,
            log_prob: one(self.mean_log_prob)?,
            q: one(self.mean_q)?,
        })
    }
}

// -------------------------------------------------------------------------------------------------
// Acting: the GRU state carried across calls, one program set per row count
// -------------------------------------------------------------------------------------------------

/// Acting programs of the recurrent actor, one set per number of environments, each with its GRU
/// state. A call uploads each environment's [a_{t−1}, r_{t−1}, o_t] and a keep flag (0 at an
/// episode's first step: its state restarts from zeros), runs one GRU step and reads the actions back.
#[derive(Debug)]
pub struct RecurrentActing {
    name: String,
    /// u32 draw counter of acting noise.
    pub counter: Tensor,
    seed: u64,
    by_rows: Vec<ActingRows>,
}

#[derive(Debug)]
struct ActingRows {
    rows: usize,
    /// (rows, A + 1 + O) and (rows, 1): the call's uploads.
    input: Tensor,
    keep: Tensor,
    action: Tensor,
    mean_action: Tensor,
    stochastic: Program,
    deterministic: Program,
}

impl RecurrentActing {
    /// Programs named `name<rows>`, acting noise from stream `rnn_sac.noise.act` of `seed`.
    pub fn new(device: &mut Device, name: &str, seed: u64) -> Result<Self> {
        let counter = device.tensor_u32(&format!("{name}.counter"), &[1])?;
        Ok(RecurrentActing { name: name.to_string(), counter, seed, by_rows: Vec::new() })
    }

    /// Actions for the environments whose GRU inputs `input` holds (rows × (A + 1 + O)); `restart`
    /// marks those at their episode's first step. Sampled, or tanh(mean) when `deterministic`.
    pub fn act(
        &mut self,
        device: &mut Device,
        actor: &RecurrentActor,
        input: &[f32],
        restart: &[bool],
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        let rows = restart.len();
        if !self.by_rows.iter().any(|a| a.rows == rows) {
            let built = self.build(device, actor, rows)?;
            self.by_rows.push(built);
        }
        let acting = self.by_rows.iter().find(|a| a.rows == rows).expect("built above");
        let keep: Vec<f32> = restart.iter().map(|&r| f32::from(u8::from(!r))).collect();
        device.write(acting.input, input)?;
        device.write(acting.keep, &keep)?;
        if deterministic {
            device.run(&acting.deterministic)?;
            device.read(acting.mean_action)
        } else {
            device.run(&acting.stochastic)?;
            device.read(acting.action)
        }
    }

    fn build(&self, device: &mut Device, actor: &RecurrentActor, rows: usize) -> Result<ActingRows> {
        use Accumulate::Overwrite;
        let label = format!("{}{rows}", self.name);
        let (a, o, h) = (actor.head.act_dim, actor.obs_embed.d_in(), actor.history.gru.hidden);
        let mut t = |name: &str, cols: usize| device.tensor(&format!("{label}.{name}"), &[rows, cols]);
        let (input, keep, state, h0) = (t("input", a + 1 + o)?, t("keep", 1)?, t("state", h)?, t("h0", h)?);
        let (prev_action, prev_reward, obs) = (t("prev_action", a)?, t("prev_reward", 1)?, t("obs", o)?);
        let (mean, mean_action) = (t("mean", a)?, t("mean_action", a)?);
        let x = HistoryInputs { prev_action, prev_reward, obs, rows, steps: 1, mask: None, h0: Some(h0) };
        let pass = actor.pass_tensors(device, &label, x, false)?;
        let record = |b: &mut ProgramBuilder<'_>, deterministic: bool| -> Result<()> {
            b.copy_columns(input, 0, prev_action, 0, a, Overwrite)?;
            b.copy_columns(input, a, prev_reward, 0, 1, Overwrite)?;
            b.copy_columns(input, a + 1, obs, 0, o, Overwrite)?;
            b.binary(state, keep, h0, BinaryOp::Mul, 1.0, Overwrite)?;
            if deterministic {
                actor.record_mean_action(b, &pass, mean, mean_action)?;
            } else {
                actor.record_sample(b, &pass, self.counter, (self.seed, "rnn_sac.noise.act"))?;
                b.increment(self.counter)?;
            }
            b.copy(pass.history.gru.output, state)
        };
        let stochastic = device.program(&format!("{label}.stochastic"), |b| record(b, false))?;
        let deterministic = device.program(&format!("{label}.deterministic"), |b| record(b, true))?;
        Ok(ActingRows { rows, input, keep, action: pass.pi.action, mean_action, stochastic, deterministic })
    }
}

/// One environment's GRU input row [a_{t−1}, r_{t−1}, o_t] appended to `out`.
pub fn push_input(out: &mut Vec<f32>, prev_action: &[f32], prev_reward: f32, obs: &[f32]) {
    out.extend_from_slice(prev_action);
    out.push(prev_reward);
    out.extend_from_slice(obs);
}

// -------------------------------------------------------------------------------------------------
// The agent: networks, sequence replay, update program, acting
// -------------------------------------------------------------------------------------------------

/// The recurrent SAC agent for agent observations and actions of `dims`.
pub struct RnnSac {
    pub config: RnnSacConfig,
    pub nets: RnnSacNets,
    pub buffer: SequenceBuffer,
    pub step: RnnSacStep,
    pub acting: RecurrentActing,
    /// Host stream of the sub-sequence draws (checkpointed).
    pub sequences: HostStream,
    update: Program,
}

impl RnnSac {
    /// Networks from `seed`, an empty buffer, the update program (with the residual's training
    /// action when `residual_weight` is set).
    pub fn new(
        device: &mut Device,
        config: RnnSacConfig,
        dims: Dims,
        residual_weight: Option<f32>,
        seed: u64,
    ) -> Result<Self> {
        let nets = RnnSacNets::new(device, &config, dims, seed)?;
        let buffer = SequenceBuffer::new(device, "rnn_sac.replay", config.buffer_capacity, dims.obs_dim, dims.act_dim)?;
        let step = RnnSacStep::new(device, &nets, &config, &buffer, residual_weight, seed)?;
        let update = device.program("rnn_sac.update", |b| step.record(b, &nets, &buffer))?;
        let acting = RecurrentActing::new(device, "rnn_sac.act", seed)?;
        Ok(RnnSac { config, nets, buffer, step, acting, sequences: HostStream::new(seed, "rnn_sac.sequences"), update })
    }

    /// Draws a batch, uploads its tables and queues one update (nothing read back). The buffer
    /// must not be empty.
    pub fn update(&mut self, device: &mut Device) -> Result<()> {
        let drawn = self.buffer.sample(&mut self.sequences, self.config.batch, self.config.seq_len);
        self.step.batch.upload(device, &drawn)?;
        device.run(&self.update)
    }

    /// The last update's scalars (a readback: only when logging).
    pub fn metrics(&self, device: &mut Device) -> Result<UpdateMetrics> {
        self.step.metrics(device, &self.nets)
    }

    /// The u32 counters a resumed run needs: update draws, Adam steps, acting draws.
    pub fn counters(&self) -> [Tensor; 5] {
        let [update, actor, critic, alpha] = self.nets.counters();
        [update, actor, critic, alpha, self.acting.counter]
    }

    /// Actions for GRU inputs `input` (see [`RecurrentActing::act`]).
    pub fn act(
        &mut self,
        device: &mut Device,
        input: &[f32],
        restart: &[bool],
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        self.acting.act(device, &self.nets.actor, input, restart, deterministic)
    }
}
