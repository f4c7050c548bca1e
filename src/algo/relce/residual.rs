//! The ReLCE agent (SPEC §7.5 with the Decisions): a frozen offline actor, the context encoder, and a
//! residual SAC agent on the state [s, a_off(s), z] whose action corrects the offline one,
//! a = w·a_off + (1 − w)·a_res with w = 0.75 (a_off = tanh of the offline actor's mean).
//!
//! One device program per environment step: the encoder update on a batch of trajectory items,
//! then the residual SAC update on the same items. The SAC state uses each item's mean latent over
//! its N windows as the encoder computed it before its Adam step (the released code's no-grad
//! latents: no RL gradient reaches the encoder), and the training action is reconstructed from the
//! executed one, a_res = (a − w·a_off)/(1 − w). Acting is one program per row count: the context
//! window's latent, the offline action, the residual action and their mix, with one readback of
//! [a_off | a] per call.

use serde::{Deserialize, Serialize};

use crate::algo::relce::encoder::{ContextEncoder, EncoderConfig};
use crate::algo::replay::{Minibatch, Transitions};
use crate::algo::sac::{Actor, PolicySample, SacConfig, SacNets, SacStep, UpdateMetrics};
use crate::compute::{Accumulate, BinaryOp, Device, Program, ProgramBuilder, ReduceOp, Tensor};
use crate::nn::{Activations, Param};
use crate::run::{Section, Validate};
use crate::{Error, Result};

/// The residual agent's hyper-parameters (SPEC §7.5, §7.7); also the ReLCE config's `[residual]`
/// section. Its SAC's state (obs + act + latent), action and batch come from the encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResidualConfig {
    /// Hidden widths of actor and critics (units; [256, 256]).
    pub hidden: Vec<usize>,
    /// Adam learning rates (> 0; 1e-4, 3e-4, 1e-4).
    pub actor_lr: f32,
    pub critic_lr: f32,
    pub alpha_lr: f32,
    /// Discount (in (0, 1]; 0.99).
    pub gamma: f32,
    /// Polyak rate of the target critics (in (0, 1]; 0.005).
    pub tau: f32,
    /// Upper clamp on α (> 0; 1).
    pub alpha_max: f32,
    /// w: the executed action is w·a_off + (1 − w)·a_res (in [0, 1); 0.75).
    pub offline_weight: f32,
}

impl Default for ResidualConfig {
    fn default() -> Self {
        ResidualConfig {
            hidden: vec![256, 256],
            actor_lr: 1e-4,
            critic_lr: 3e-4,
            alpha_lr: 1e-4,
            gamma: 0.99,
            tau: 0.005,
            alpha_max: 1.0,
            offline_weight: 0.75,
        }
    }
}

impl Validate for ResidualConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.widths("hidden", &self.hidden);
        for (key, lr) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr), ("alpha_lr", self.alpha_lr)] {
            v.in_range_open_low(key, f64::from(lr), 0.0, 1.0);
        }
        v.in_range_open_low("gamma", f64::from(self.gamma), 0.0, 1.0);
        v.in_range_open_low("tau", f64::from(self.tau), 0.0, 1.0);
        v.rule("alpha_max", self.alpha_max > 0.0, "expected > 0");
        v.rule("offline_weight", (0.0..1.0).contains(&self.offline_weight), "expected a weight in [0, 1)");
    }
}

impl ResidualConfig {
    /// The residual SAC beside `encoder`: state [s, a_off, z], action a, and the encoder's batch B
    /// (both updates run on the same items).
    pub fn sac(&self, encoder: &EncoderConfig) -> SacConfig {
        let (o, a, l) = (encoder.obs_dim, encoder.act_dim, encoder.latent_dim);
        SacConfig {
            hidden: self.hidden.clone(),
            batch: encoder.batch,
            gamma: self.gamma,
            tau: self.tau,
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
            alpha_lr: self.alpha_lr,
            alpha_max: Some(self.alpha_max),
            ..SacConfig::new(o + a + l, a)
        }
    }
}

/// Offline actor, encoder, residual SAC, their joint update program and the acting programs.
pub struct ResidualAgent {
    pub config: ResidualConfig,
    /// The frozen offline policy (never updated).
    pub offline: Actor,
    pub encoder: ContextEncoder,
    pub nets: SacNets,
    /// u32 draw counter of the residual actor's acting noise.
    pub act_counter: Tensor,
    obs_dim: usize,
    act_dim: usize,
    /// The items' transitions as uploaded: s, a, s′ (reward and terminated go into `batch`).
    raw: [Tensor; 3],
    /// The SAC minibatch the program assembles: [s, a_off, z̄], a_res, r, [s′, a_off′, z̄], terminated.
    batch: Minibatch,
    step: SacStep,
    update: Program,
    acting: Vec<ActingRows>,
    seed: u64,
}

/// Acting tensors and programs for one number of rows.
struct ActingRows {
    rows: usize,
    tokens: Tensor,
    obs: Tensor,
    /// [a_off | a], (rows, 2·act).
    out: Tensor,
    stochastic: Program,
    deterministic: Program,
}

/// The offline actor's deterministic action tanh(mean) at some states, with its scratch tensors.
struct OfflineAction {
    sample: PolicySample,
    mean: Tensor,
    action: Tensor,
}

impl OfflineAction {
    fn new(device: &mut Device, label: &str, actor: &Actor, obs: Tensor, rows: usize) -> Result<Self> {
        Ok(OfflineAction {
            sample: actor.sample_tensors(device, label, obs, rows)?,
            mean: device.tensor(&format!("{label}.mean"), &[rows, actor.act_dim])?,
            action: device.tensor(&format!("{label}.action"), &[rows, actor.act_dim])?,
        })
    }

    fn record(&self, b: &mut ProgramBuilder<'_>, actor: &Actor) -> Result<()> {
        actor.record_mean_action(b, &self.sample, self.mean, self.action)
    }
}

/// Records state = [obs | a_off | z] column by column.
fn record_state(b: &mut ProgramBuilder<'_>, (obs, a_off, z): (Tensor, Tensor, Tensor), state: Tensor) -> Result<()> {
    let cols = |b: &ProgramBuilder<'_>, t: Tensor| *b.shape_of(t).last().expect("rank ≥ 1");
    let (o, a, l) = (cols(b, obs), cols(b, a_off), cols(b, z));
    b.copy_columns(obs, 0, state, 0, o, Accumulate::Overwrite)?;
    b.copy_columns(a_off, 0, state, o, a, Accumulate::Overwrite)?;
    b.copy_columns(z, 0, state, o + a, l, Accumulate::Overwrite)
}

/// Records the residual action a_res = (a − w·a_off)/(1 − w) that mixed with a_off into the
/// executed a = w·a_off + (1 − w)·a_res (`scaled` holds w·a_off): how a residual agent recovers its
/// training action from the executed one (ReLCE, Residual RNN SAC).
pub fn record_residual_action(
    b: &mut ProgramBuilder<'_>,
    (executed, a_off): (Tensor, Tensor),
    w: f32,
    scaled: Tensor,
    a_res: Tensor,
) -> Result<()> {
    b.scale(a_off, w, scaled)?;
    b.binary(executed, scaled, a_res, BinaryOp::Sub, 1.0 / (1.0 - w), Accumulate::Overwrite)
}

/// The executed action w·a_off + (1 − w)·a_res on the host (what [`record_residual_action`] inverts).
pub fn mix_actions(a_off: &[f32], a_res: &[f32], w: f32) -> Vec<f32> {
    a_off.iter().zip(a_res).map(|(&off, &res)| w * off + (1.0 - w) * res).collect()
}

impl ResidualAgent {
    /// The agent around a trained offline actor and a fresh encoder; the residual networks are
    /// initialised from `seed`'s `residual.init` stream.
    pub fn new(
        device: &mut Device,
        config: ResidualConfig,
        offline: Actor,
        encoder: ContextEncoder,
        seed: u64,
    ) -> Result<ResidualAgent> {
        let (o, a, l) = (encoder.config.obs_dim, encoder.config.act_dim, encoder.config.latent_dim);
        let rows = encoder.config.batch;
        let w = config.offline_weight;
        let sac = config.sac(&encoder.config);
        if offline.mlp.d_in() != o || offline.act_dim != a {
            return Err(Error::Input(format!(
                "residual agent: the offline actor maps {} → {} but the task has obs {o}, act {a}",
                offline.mlp.d_in(),
                offline.act_dim
            )));
        }
        if !(0.0..1.0).contains(&w) {
            return Err(Error::Input(format!("residual agent: offline weight {w} is not in [0, 1)")));
        }
        let nets = SacNets::new(device, "residual", &sac, seed)?;
        let u = "residual.update";
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{u}.{name}"), shape);
        let raw = [t("s", &[rows, o])?, t("a", &[rows, a])?, t("next_s", &[rows, o])?];
        let (z_mean, scaled_off) = (t("z_mean", &[rows, l])?, t("scaled_off", &[rows, a])?);
        let batch = Minibatch::new(device, &format!("{u}.batch"), rows, o + a + l, a)?;
        let off_now = OfflineAction::new(device, &format!("{u}.off"), &offline, raw[0], rows)?;
        let off_next = OfflineAction::new(device, &format!("{u}.off_next"), &offline, raw[2], rows)?;
        let step = SacStep::new(device, u, &nets, &sac, &batch, (seed, ["residual.noise.next", "residual.noise.pi"]))?;
        let update = device.program(u, |b| {
            encoder.record_update(b)?;
            b.reduce(encoder.batch_latents(), 1, z_mean, ReduceOp::Mean, Accumulate::Overwrite)?;
            off_now.record(b, &offline)?;
            off_next.record(b, &offline)?;
            record_state(b, (raw[0], off_now.action, z_mean), batch.obs)?;
            record_state(b, (raw[2], off_next.action, z_mean), batch.next_obs)?;
            record_residual_action(b, (raw[1], off_now.action), w, scaled_off, batch.action)?;
            step.record(b, &nets, &batch)
        })?;
        let act_counter = device.tensor_u32("residual.act.counter", &[1])?;
        Ok(ResidualAgent {
            config,
            offline,
            encoder,
            nets,
            act_counter,
            obs_dim: o,
            act_dim: a,
            raw,
            batch,
            step,
            update,
            acting: Vec::new(),
            seed,
        })
    }

    /// The frozen offline actor of a COMBO agent, with the layout `Combo` gives it (`combo.actor`).
    pub fn offline_actor(device: &mut Device, config: &SacConfig) -> Result<Actor> {
        Actor::frozen(device, "combo.actor", config.obs_dim, config)
    }

    /// Queues one step's updates on `items` (sampled from the trajectory buffer with the encoder's
    /// B, N and H + K): the encoder update, then the residual update, in one submission.
    pub fn update(&mut self, device: &mut Device, items: &super::trajectory::TrajectoryBatch) -> Result<()> {
        self.encoder.prepare(device, items)?;
        let tr: &Transitions = &items.transitions;
        device.write(self.raw[0], &tr.obs)?;
        device.write(self.raw[1], &tr.action)?;
        device.write(self.raw[2], &tr.next_obs)?;
        device.write(self.batch.reward, &tr.reward)?;
        device.write(self.batch.terminated, &tr.terminated)?;
        device.run(&self.update)
    }

    /// The SAC minibatch tensors the last update assembled: [s, a_off, z̄], a_res, r, [s′, a_off′, z̄], terminated.
    pub fn minibatch(&self) -> &Minibatch {
        &self.batch
    }

    /// The residual SAC's last losses (a readback: only when logging).
    pub fn metrics(&self, device: &mut Device) -> Result<UpdateMetrics> {
        self.step.metrics(device, &self.nets)
    }

    /// Every parameter of the run: offline actor (frozen, kept so a checkpoint is self-contained),
    /// encoder and decoder, residual actor, critics, targets and log α.
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.offline.mlp.params().chain(self.encoder.params()).chain(self.nets.params())
    }

    /// The u32 counters a resumed run needs: residual update draws and Adam steps, acting draws,
    /// the encoder's Adam step.
    pub fn counters(&self) -> [Tensor; 6] {
        let [update, actor, critic, alpha] = self.nets.counters();
        [update, actor, critic, alpha, self.act_counter, self.encoder.adam.step]
    }

    /// Actions for `rows` = `obs.len() / obs_dim` environments: `contexts` holds each one's last H
    /// states (rows × H × obs) and actions (rows × H × act). Returns [a_off | a] per row (rows × 2·act):
    /// the offline action and the mixed one, the residual part sampled or, when `deterministic`,
    /// tanh of its mean. One upload of tokens and states, one program, one readback.
    pub fn act(
        &mut self,
        device: &mut Device,
        obs: &[f32],
        (states, actions): (&[f32], &[f32]),
        deterministic: bool,
    ) -> Result<Vec<f32>> {
        let rows = obs.len() / self.obs_dim;
        let h = self.encoder.config.context;
        if rows == 0
            || obs.len() != rows * self.obs_dim
            || states.len() != rows * h * self.obs_dim
            || actions.len() != rows * h * self.act_dim
        {
            return Err(Error::Input(format!(
                "residual act: {} observation, {} context state and {} context action values are not rows × {}, \
                 rows × {h} × {} and rows × {h} × {}",
                obs.len(),
                states.len(),
                actions.len(),
                self.obs_dim,
                self.obs_dim,
                self.act_dim
            )));
        }
        if !self.acting.iter().any(|p| p.rows == rows) {
            let built = self.build_acting(device, rows)?;
            self.acting.push(built);
        }
        let tokens = self.encoder.tokens(states, actions, rows, h);
        let p = self.acting.iter().find(|p| p.rows == rows).expect("built above");
        device.write(p.tokens, &tokens)?;
        device.write(p.obs, obs)?;
        device.run(if deterministic { &p.deterministic } else { &p.stochastic })?;
        device.read(p.out)
    }

    fn build_acting(&self, device: &mut Device, rows: usize) -> Result<ActingRows> {
        let (o, a, c) = (self.obs_dim, self.act_dim, &self.encoder.config);
        let label = format!("residual.act{rows}");
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let tokens = t("tokens", &[rows, c.token_channels(), 2 * c.context])?;
        let obs = t("obs", &[rows, o])?;
        let z = t("z", &[rows, c.latent_dim])?;
        let state = t("state", &[rows, o + a + c.latent_dim])?;
        let (res_mean, res_mean_action) = (t("res_mean", &[rows, a])?, t("res_mean_action", &[rows, a])?);
        let (mixed, out) = (t("mixed", &[rows, a])?, t("out", &[rows, 2 * a])?);
        let encoder_acts: Activations =
            self.encoder.encoder.activations(device, &format!("{label}.encoder"), tokens, false)?;
        let off = OfflineAction::new(device, &format!("{label}.off"), &self.offline, obs, rows)?;
        let residual = self.nets.actor.sample_tensors(device, &format!("{label}.res"), state, rows)?;
        let w = self.config.offline_weight;
        let record = |b: &mut ProgramBuilder<'_>, deterministic: bool| -> Result<()> {
            self.encoder.encoder.forward(b, &encoder_acts)?;
            b.copy(encoder_acts.output(), z)?;
            off.record(b, &self.offline)?;
            record_state(b, (obs, off.action, z), state)?;
            let a_res = if deterministic {
                self.nets.actor.record_mean_action(b, &residual, res_mean, res_mean_action)?;
                res_mean_action
            } else {
                self.nets.actor.record_sample(b, &residual, self.act_counter, self.seed, "residual.noise.act")?;
                b.increment(self.act_counter)?;
                residual.action
            };
            b.scale(a_res, 1.0 - w, mixed)?;
            b.add_scaled(off.action, w, mixed)?;
            b.copy_columns(off.action, 0, out, 0, a, Accumulate::Overwrite)?;
            b.copy_columns(mixed, 0, out, a, a, Accumulate::Overwrite)
        };
        let stochastic = device.program(&format!("{label}.stochastic"), |b| record(b, false))?;
        let deterministic = device.program(&format!("{label}.deterministic"), |b| record(b, true))?;
        Ok(ActingRows { rows, tokens, obs, out, stochastic, deterministic })
    }
}
