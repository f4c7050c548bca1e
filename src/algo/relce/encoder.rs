//! The ReLCE context encoder and its decoder (SPEC §7.1–§7.3 with the Decisions): the encoder maps
//! a window of H states and actions to a latent z; the decoder predicts the normalised state change
//! from [s, a, z]. One device program per update computes the latents of all B·N windows, the
//! one-step loss, the K-step open-loop rollout loss (γ^k-weighted, padded targets masked out), the
//! consistency loss, their explicit backward passes and one Adam step. Small separate programs
//! compute latents for acting and for the residual agent's states.
//!
//! Rollout step k's error averages over the windows whose target row H + k is real (a masked mean);
//! with no padding this is the released code's MSE, and a step with no real rows counts 0.
//!
//! Layout choices (equivalent to the released model, SPEC §7.1):
//! - The two bias-free token embeddings act on disjoint inputs, so they are one kernel-1 conv over a
//!   channel-first token sequence in which state tokens carry [s, 0] and action tokens [0, a]; its
//!   weight (16, obs + act, 1) holds the state embedding in its first obs input channels.
//! - The bias-free Linear(16·L → latent) on the channel-major flatten is a conv whose kernel spans
//!   the whole remaining length L (output length 1): the same sum with the same fan-in.
//!
//! So the encoder is one `Conv1dStack` and reuses its backward. The host turns a `TrajectoryBatch`
//! into the program's inputs (tokens, rollout actions, normalised targets, per-step weights); it
//! never touches parameters.

use serde::{Deserialize, Serialize};

use crate::algo::Dims;
use crate::algo::relce::trajectory::TrajectoryBatch;
use crate::compute::rng::HostStream;
use crate::compute::{
    Accumulate, Activation, AdamConfig, BinaryOp, Device, Program, ProgramBuilder, ReduceOp, Tensor, UnaryOp,
};
use crate::nn::param::init_weight;
use crate::nn::{Activations, Adam, Conv1d, Conv1dStack, Init, Mlp, Param, ParamGrads};
use crate::run::{Section, Validate};
use crate::{Error, Result};

/// Hyper-parameters of the encoder and its training (SPEC §7.7 and Decisions 2); also the ReLCE
/// config's `[encoder]` section, where the task's dimensions are filled in from the task.
/// H = `context`, K = `horizon`, N = `windows`, B = `batch`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    #[serde(skip)]
    pub obs_dim: usize,
    #[serde(skip)]
    pub act_dim: usize,
    /// Context length H: states and actions per window fed to the encoder (steps, ≥ 1; 10).
    pub context: usize,
    /// Open-loop rollout steps K after the context's last state (steps, ≥ 1; 5).
    pub horizon: usize,
    /// Windows per item N (count, ≥ 2 for the consistency loss; 4).
    pub windows: usize,
    /// Items per update B (count, 1..=65536; 64); also the residual agent's SAC batch, whose
    /// update runs on the same items.
    pub batch: usize,
    /// Channels of the token embeddings and conv layers (channels, ≥ 1; 16).
    pub token_width: usize,
    /// Kernel sizes of the ReLU conv layers (each ≥ 1, fitting 2H tokens; [4, 2, 1]).
    pub kernels: Vec<usize>,
    /// Size of z (values, ≥ 1; 8).
    pub latent_dim: usize,
    /// Hidden widths of the decoder (units; [256, 256]).
    pub decoder_hidden: Vec<usize>,
    /// Adam learning rate over encoder and decoder (in (0, 1]; 1e-4).
    pub lr: f32,
    /// ω, the weight of the consistency loss (≥ 0; 0.1, the paper's value).
    pub consistency_weight: f32,
    /// Rollout step k's loss is weighted γ^k (in (0, 1]; 0.99, the paper's); 1 is the released
    /// code's plain sum.
    pub rollout_discount: f32,
}

impl Default for EncoderConfig {
    /// SPEC defaults with no task dimensions yet (a config section before its task is known).
    fn default() -> Self {
        EncoderConfig {
            obs_dim: 0,
            act_dim: 0,
            context: 10,
            horizon: 5,
            windows: 4,
            batch: 64,
            token_width: 16,
            kernels: vec![4, 2, 1],
            latent_dim: 8,
            decoder_hidden: vec![256, 256],
            lr: 1e-4,
            consistency_weight: 0.1,
            rollout_discount: 0.99,
        }
    }
}

impl Validate for EncoderConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("context", self.context >= 1, "expected ≥ 1 step");
        v.rule("horizon", self.horizon >= 1, "expected ≥ 1 step");
        v.rule("windows", self.windows >= 2, "expected ≥ 2 windows (the consistency loss compares them)");
        v.in_range("batch", self.batch, 1, 65536);
        v.rule("token_width", self.token_width >= 1, "expected ≥ 1 channel");
        v.rule(
            "kernels",
            self.conv_output_len().is_some(),
            format_args!("expected kernels ≥ 1 that fit the 2·context = {} tokens", 2 * self.context),
        );
        v.rule("latent_dim", self.latent_dim >= 1, "expected ≥ 1");
        v.widths("decoder_hidden", &self.decoder_hidden);
        v.in_range_open_low("lr", f64::from(self.lr), 0.0, 1.0);
        v.in_range("consistency_weight", f64::from(self.consistency_weight), 0.0, 1e4);
        v.in_range_open_low("rollout_discount", f64::from(self.rollout_discount), 0.0, 1.0);
    }
}

impl EncoderConfig {
    /// SPEC defaults for a task of these dimensions.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        EncoderConfig { obs_dim, act_dim, ..EncoderConfig::default() }
    }

    /// A fresh encoder of this config for a task of `dims` (see [`ContextEncoder::new`]).
    pub fn init(
        &self,
        device: &mut Device,
        dims: Dims,
        delta_mean: Vec<f32>,
        delta_std: Vec<f32>,
        seed: u64,
    ) -> Result<ContextEncoder> {
        let config = EncoderConfig { obs_dim: dims.obs_dim, act_dim: dims.act_dim, ..self.clone() };
        ContextEncoder::new(device, "encoder", config, delta_mean, delta_std, seed)
    }

    /// Rows of a sampled window: the context and the rollout's targets (H + K).
    pub fn window_rows(&self) -> usize {
        self.context + self.horizon
    }

    /// Channels of a token: [s, a] with the other half zero.
    pub fn token_channels(&self) -> usize {
        self.obs_dim + self.act_dim
    }

    /// Sequence length after the conv layers, which the output projection spans.
    fn conv_output_len(&self) -> Option<usize> {
        self.kernels.iter().try_fold(2 * self.context, |len, &k| (k >= 1 && len >= k).then(|| len + 1 - k))
    }

    fn decoder_in(&self) -> usize {
        self.obs_dim + self.act_dim + self.latent_dim
    }
}

/// The loss terms of the last update, read back only when logged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EncoderMetrics {
    /// Mean squared error of the one-step prediction, normalised Δs.
    pub one_step: f32,
    /// Σ_k γ^k · (masked mean squared error of rollout step k).
    pub rollout: f32,
    /// −(1/(N−1))·mean_b Σ_{i≠j} cos(z_i, z_j), unweighted.
    pub consistency: f32,
    /// one_step + rollout + ω·consistency.
    pub total: f32,
}

/// One rollout step's tensors: the decoder input [ŝ_k | a_k | z] and its stack, and the uploaded
/// action, normalised target and weight γ^k·mask/count of the step.
#[derive(Clone, Debug)]
struct RolloutStep {
    input: Tensor,
    acts: Activations,
    action: Tensor,
    target: Tensor,
    weight: Tensor,
    /// ŝ_{k+1} = σ_Δ·pred_k + μ_Δ + ŝ_k (absent for the last step).
    next_state: Option<Tensor>,
    /// dL/dŝ_k through every later step (absent for k = 0: ŝ_0 is data).
    d_state: Option<Tensor>,
}

/// The update program's inputs and intermediates, allocated once for B items.
#[derive(Clone, Debug)]
struct UpdateTensors {
    tokens: Tensor,
    encoder: Activations,
    /// (B, N, latent) and its gradient.
    z: Tensor,
    dz: Tensor,
    start: Tensor,
    steps: Vec<RolloutStep>,
    /// (N, latent): row n* is ones, the others zero; picks the one-step loss's latent.
    select: Tensor,
    /// z_{b,n*} (B, latent): `weighted` = z ⊙ select summed over the windows.
    selected: Tensor,
    d_selected: Tensor,
    weighted: Tensor,
    d_weighted: Tensor,
    /// The one-step loss's [s, a] (uploaded), decoder input [s | a | z_{b,n*}], stack and target.
    one_sa: Tensor,
    one_input: Tensor,
    one_acts: Activations,
    one_target: Tensor,
    one_sq: Tensor,
    /// Scratch (B·N, obs) for squared errors and their gradients.
    scratch: [Tensor; 2],
    /// Consistency: ẑ = z/‖z‖ (B, N, latent), Σ_n ẑ (B, latent) and its spread back over N.
    z_unit: Tensor,
    z_sum: Tensor,
    z_sum_spread: Tensor,
    d_z_unit: Tensor,
    /// ẑ² and (Σ_n ẑ)², and their sums Σ‖ẑ_i‖², Σ_b‖Σ_i ẑ_i‖².
    squares: [Tensor; 2],
    similarity: [Tensor; 2],
    one_step_loss: Tensor,
    rollout_loss: Tensor,
    consistency_loss: Tensor,
    total_loss: Tensor,
    /// μ_Δ and σ_Δ, (obs).
    delta_mean: Tensor,
    delta_std: Tensor,
}

/// A latent program for `items` groups of `group` windows: the latents and their per-group mean.
#[derive(Debug)]
struct LatentRows {
    items: usize,
    group: usize,
    tokens: Tensor,
    mean: Tensor,
    program: Program,
}

/// Encoder, decoder, their optimiser and programs.
pub struct ContextEncoder {
    pub config: EncoderConfig,
    /// Token embedding, ReLU conv layers and output projection (see the module doc).
    pub encoder: Conv1dStack,
    /// [s, a, z] → hidden → normalised Δs, ReLU, biases.
    pub decoder: Mlp,
    pub adam: Adam,
    /// Draws n*, the window whose latent the one-step loss uses, once per update.
    pub window_stream: HostStream,
    name: String,
    delta_mean: Vec<f32>,
    delta_std: Vec<f32>,
    update: Program,
    t: UpdateTensors,
    latent_programs: Vec<LatentRows>,
    decode_programs: Vec<DecodeRows>,
}

/// A decoder forward program for `rows` rows of [s | a | z].
#[derive(Debug)]
struct DecodeRows {
    rows: usize,
    acts: Activations,
    program: Program,
}

impl ContextEncoder {
    /// Builds the networks (initialised from `seed`'s `<name>.init` stream, PyTorch's default
    /// uniform fan-in init) and the update program. `delta_mean` and `delta_std` are the offline
    /// dataset's per-dimension mean and unbiased std of s′ − s (SPEC §7.2).
    pub fn new(
        device: &mut Device,
        name: &str,
        config: EncoderConfig,
        delta_mean: Vec<f32>,
        delta_std: Vec<f32>,
        seed: u64,
    ) -> Result<ContextEncoder> {
        let o = config.obs_dim;
        let conv_len = config.conv_output_len().filter(|&l| l >= 1);
        if delta_mean.len() != o || delta_std.len() != o || !delta_std.iter().all(|&s| s > 0.0) {
            return Err(Error::Input(format!(
                "encoder Δs statistics: {} means and {} stds for obs_dim {o}; every std must be > 0",
                delta_mean.len(),
                delta_std.len()
            )));
        }
        if config.windows < 2 || config.context < 1 || config.horizon < 1 || config.batch < 1 || conv_len.is_none() {
            return Err(Error::Input(format!(
                "encoder: needs N ≥ 2 windows, H ≥ 1, K ≥ 1, B ≥ 1 and kernels {:?} that fit 2H = {} tokens",
                config.kernels,
                2 * config.context
            )));
        }
        let mut init = HostStream::new(seed, &format!("{name}.init"));
        let encoder = Self::build_encoder(device, name, &config, conv_len.expect("checked"), &mut init)?;
        let sizes: Vec<usize> =
            std::iter::once(config.decoder_in()).chain(config.decoder_hidden.iter().copied()).chain([o]).collect();
        let decoder = Mlp::new(
            device,
            &format!("{name}.decoder"),
            1,
            &sizes,
            Activation::Relu,
            Activation::Identity,
            true,
            Init::UniformFanIn,
            &mut init,
        )?;
        let mut adam = Adam::new(device, &format!("{name}.adam"))?;
        adam.add(encoder.params().chain(decoder.params()), AdamConfig::new(config.lr));
        let label = format!("{name}.update");
        let t = UpdateTensors::new(device, &label, &config, (&encoder, &decoder), (&delta_mean, &delta_std))?;
        let update = device.program(&label, |b| t.record(b, &config, &encoder, &decoder, &adam))?;
        Ok(ContextEncoder {
            config,
            encoder,
            decoder,
            adam,
            window_stream: HostStream::new(seed, &format!("{name}.window")),
            name: name.to_string(),
            delta_mean,
            delta_std,
            update,
            t,
            latent_programs: Vec::new(),
            decode_programs: Vec::new(),
        })
    }

    /// Embedding, conv layers and projection as one stack: see the module doc.
    fn build_encoder(
        device: &mut Device,
        name: &str,
        config: &EncoderConfig,
        conv_len: usize,
        init: &mut HostStream,
    ) -> Result<Conv1dStack> {
        let (o, a, w) = (config.obs_dim, config.act_dim, config.token_width);
        let f = config.token_channels();
        // PyTorch's Linear(obs → w) and Linear(act → w) weights, (w, obs) and (w, act) row-major,
        // each with its own fan-in, placed side by side along the input channels.
        let state_w = init_weight(Init::UniformFanIn, init, w * o, o);
        let action_w = init_weight(Init::UniformFanIn, init, w * a, a);
        let embed_w: Vec<f32> =
            (0..w).flat_map(|c| state_w[c * o..][..o].iter().chain(&action_w[c * a..][..a]).copied()).collect();
        let embed = Conv1d {
            weight: Param::new(device, &format!("{name}.embed.weight"), &[w, f, 1], &embed_w)?,
            bias: None,
            c_in: f,
            c_out: w,
            kernel: 1,
            act: Activation::Identity,
        };
        let channels = vec![w; config.kernels.len() + 1];
        let conv = Conv1dStack::new(
            device,
            &format!("{name}.conv"),
            &channels,
            &config.kernels,
            Activation::Relu,
            false,
            Init::UniformFanIn,
            init,
        )?;
        let head = Conv1dStack::new(
            device,
            &format!("{name}.head"),
            &[w, config.latent_dim],
            &[conv_len],
            Activation::Identity,
            false,
            Init::UniformFanIn,
            init,
        )?;
        Ok(Conv1dStack { layers: std::iter::once(embed).chain(conv.layers).chain(head.layers).collect() })
    }

    /// Every trained parameter: encoder, then decoder (for checkpoints).
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.encoder.params().chain(self.decoder.params())
    }

    /// Uploads `batch` (B items of N windows of H + K rows) and queues one update; nothing is read back.
    pub fn update(&mut self, device: &mut Device, batch: &TrajectoryBatch) -> Result<()> {
        self.prepare(device, batch)?;
        device.run(&self.update)
    }

    /// Draws n* and uploads `batch` as the inputs of the next update, for a program that records
    /// [`ContextEncoder::record_update`] itself (the ReLCE step runs it with the agent's update).
    pub fn prepare(&mut self, device: &mut Device, batch: &TrajectoryBatch) -> Result<()> {
        // Checked before the draw, so a rejected batch leaves the stream where it was.
        self.check_batch(batch)?;
        let window = self.window_stream.choose_index(self.config.windows);
        self.upload(device, batch, window)
    }

    /// Records one update on the prepared inputs into another program.
    pub fn record_update(&self, b: &mut ProgramBuilder<'_>) -> Result<()> {
        self.t.record(b, &self.config, &self.encoder, &self.decoder, &self.adam)
    }

    /// (B, N, latent): the latents of the prepared batch's windows as the update computes them,
    /// before its Adam step.
    pub fn batch_latents(&self) -> Tensor {
        self.t.z
    }

    /// Reads the last update's loss terms (a readback: call it only when logging).
    pub fn metrics(&self, device: &mut Device) -> Result<EncoderMetrics> {
        let mut one = |t: Tensor| device.read(t).map(|v| v[0]);
        Ok(EncoderMetrics {
            one_step: one(self.t.one_step_loss)?,
            rollout: one(self.t.rollout_loss)?,
            consistency: one(self.t.consistency_loss)?,
            total: one(self.t.total_loss)?,
        })
    }

    /// Latents of W windows of H rows — `states` (W, H, obs), `actions` (W, H, act) — averaged over
    /// consecutive groups of `group` windows: (W / group, latent). `group` = 1 gives one latent per
    /// window (acting); N gives each item's mean latent (the residual agent's training state).
    pub fn latents(&mut self, device: &mut Device, states: &[f32], actions: &[f32], group: usize) -> Result<Vec<f32>> {
        let (h, o, a) = (self.config.context, self.config.obs_dim, self.config.act_dim);
        let windows = states.len() / (h * o).max(1);
        if group == 0
            || windows == 0
            || !windows.is_multiple_of(group)
            || states.len() != windows * h * o
            || actions.len() != windows * h * a
        {
            return Err(Error::Input(format!(
                "encoder latents: {} state and {} action values are not W windows of {h} rows (obs {o}, act {a}) in groups of {group}",
                states.len(),
                actions.len()
            )));
        }
        let items = windows / group;
        if !self.latent_programs.iter().any(|p| p.items == items && p.group == group) {
            let built = self.build_latents(device, items, group)?;
            self.latent_programs.push(built);
        }
        let tokens = self.tokens(states, actions, windows, h);
        let rows = self.latent_programs.iter().find(|p| p.items == items && p.group == group).expect("built above");
        device.write(rows.tokens, &tokens)?;
        device.run(&rows.program)?;
        device.read(rows.mean)
    }

    /// Each item's mean latent over its N windows' contexts (the first H rows): (B, latent).
    pub fn mean_latents(&mut self, device: &mut Device, batch: &TrajectoryBatch) -> Result<Vec<f32>> {
        let (h, o, a, rows) = (self.config.context, batch.obs_dim, batch.act_dim, batch.rows);
        let contexts = |values: &[f32], d: usize| -> Vec<f32> {
            values.chunks(rows * d).flat_map(|window| window[..h * d].iter().copied()).collect()
        };
        let (states, actions) = (contexts(&batch.states, o), contexts(&batch.actions, a));
        self.latents(device, &states, &actions, batch.windows)
    }

    /// The decoder's next-state predictions s + σ_Δ·d(s, a, z) + μ_Δ for rows of `states` (rows × obs),
    /// `actions` (rows × act) and `latents` (rows × latent): one open-loop model step.
    pub fn predict_next(
        &mut self,
        device: &mut Device,
        states: &[f32],
        actions: &[f32],
        latents: &[f32],
    ) -> Result<Vec<f32>> {
        let (o, a, l) = (self.config.obs_dim, self.config.act_dim, self.config.latent_dim);
        let rows = states.len() / o;
        if rows == 0 || states.len() != rows * o || actions.len() != rows * a || latents.len() != rows * l {
            return Err(Error::Input(format!(
                "decoder prediction: {} state, {} action and {} latent values are not rows × {o}, {a}, {l}",
                states.len(),
                actions.len(),
                latents.len()
            )));
        }
        if !self.decode_programs.iter().any(|p| p.rows == rows) {
            let label = format!("{}.decode{rows}", self.name);
            let input = device.tensor(&format!("{label}.input"), &[rows, self.config.decoder_in()])?;
            let acts = self.decoder.activations(device, &label, input, rows, false)?;
            let program = device.program(&label, |b| self.decoder.forward(b, &acts))?;
            self.decode_programs.push(DecodeRows { rows, acts, program });
        }
        let p = self.decode_programs.iter().find(|p| p.rows == rows).expect("built above");
        let input: Vec<f32> = (0..rows)
            .flat_map(|r| {
                let (s, act, z) = (&states[r * o..][..o], &actions[r * a..][..a], &latents[r * l..][..l]);
                s.iter().chain(act).chain(z).copied()
            })
            .collect();
        device.write(p.acts.input, &input)?;
        device.run(&p.program)?;
        let pred = device.read(p.acts.output())?;
        let (mean, std) = (&self.delta_mean, &self.delta_std);
        Ok(pred
            .chunks(o)
            .zip(states.chunks(o))
            .flat_map(|(d, s)| (0..o).map(move |j| s[j] + std[j] * d[j] + mean[j]))
            .collect())
    }

    fn build_latents(&self, device: &mut Device, items: usize, group: usize) -> Result<LatentRows> {
        let c = &self.config;
        let label = format!("{}.latents{items}x{group}", self.name);
        let tokens = device.tensor(&format!("{label}.tokens"), &[items * group, c.token_channels(), 2 * c.context])?;
        let acts = self.encoder.activations(device, &label, tokens, false)?;
        let z = device.tensor(&format!("{label}.z"), &[items, group, c.latent_dim])?;
        let mean = device.tensor(&format!("{label}.mean"), &[items, c.latent_dim])?;
        let program = device.program(&label, |b| {
            self.encoder.forward(b, &acts)?;
            b.copy(acts.output(), z)?;
            b.reduce(z, 1, mean, ReduceOp::Mean, Accumulate::Overwrite)
        })?;
        Ok(LatentRows { items, group, tokens, mean, program })
    }

    /// Channel-first tokens (W, obs + act, 2H) from the first H rows of each window (rows `stride`
    /// apart): position 2t carries [s_t, 0], position 2t + 1 carries [0, a_t].
    pub fn tokens(&self, states: &[f32], actions: &[f32], windows: usize, stride: usize) -> Vec<f32> {
        let (h, o, a) = (self.config.context, self.config.obs_dim, self.config.act_dim);
        let (f, len) = (o + a, 2 * h);
        let mut tokens = vec![0.0; windows * f * len];
        for w in 0..windows {
            for t in 0..h {
                let row = w * stride + t;
                for j in 0..o {
                    tokens[(w * f + j) * len + 2 * t] = states[row * o + j];
                }
                for j in 0..a {
                    tokens[(w * f + o + j) * len + 2 * t + 1] = actions[row * a + j];
                }
            }
        }
        tokens
    }

    /// Rejects a batch whose sizes differ from the configuration.
    fn check_batch(&self, batch: &TrajectoryBatch) -> Result<()> {
        let c = &self.config;
        let (o, a, rows) = (c.obs_dim, c.act_dim, c.window_rows());
        if batch.items != c.batch
            || batch.windows != c.windows
            || batch.rows != rows
            || batch.obs_dim != o
            || batch.act_dim != a
        {
            return Err(Error::Input(format!(
                "encoder update: batch of {} items × {} windows × {} rows (obs {}, act {}), expected {} × {} × {rows} (obs {o}, act {a})",
                batch.items, batch.windows, batch.rows, batch.obs_dim, batch.act_dim, c.batch, c.windows
            )));
        }
        Ok(())
    }

    /// Writes the update's inputs for `batch`, with window n* = `window` for the one-step loss.
    fn upload(&self, device: &mut Device, batch: &TrajectoryBatch, window: usize) -> Result<()> {
        let c = &self.config;
        let (h, o, a) = (c.context, c.obs_dim, c.act_dim);
        let rows = c.window_rows();
        let windows = c.batch * c.windows;
        let t = &self.t;
        device.write(t.tokens, &self.tokens(&batch.states, &batch.actions, windows, rows))?;
        let state = |w: usize, r: usize| &batch.states[(w * rows + r) * o..][..o];
        let start: Vec<f32> = (0..windows).flat_map(|w| state(w, h - 1).iter().copied()).collect();
        device.write(t.start, &start)?;
        for (k, step) in t.steps.iter().enumerate() {
            let action: Vec<f32> =
                (0..windows).flat_map(|w| batch.actions[(w * rows + h - 1 + k) * a..][..a].iter().copied()).collect();
            let target: Vec<f32> =
                (0..windows).flat_map(|w| self.normalised_delta(state(w, h - 1 + k), state(w, h + k))).collect();
            // Step k's target row is H + k: padding there (and hence at every later row) is masked,
            // and the real rows' errors are averaged.
            let mask: Vec<f32> = (0..windows).map(|w| batch.state_mask[w * rows + h + k]).collect();
            let scale = c.rollout_discount.powi(k as i32) / mask.iter().sum::<f32>().max(1.0);
            let weight: Vec<f32> = mask.iter().map(|m| m * scale).collect();
            device.write(step.action, &action)?;
            device.write(step.target, &target)?;
            device.write(step.weight, &weight)?;
        }
        let tr = &batch.transitions;
        let one_sa: Vec<f32> =
            (0..c.batch).flat_map(|i| tr.obs[i * o..][..o].iter().chain(&tr.action[i * a..][..a]).copied()).collect();
        let one_target: Vec<f32> = (0..c.batch)
            .flat_map(|i| self.normalised_delta(&tr.obs[i * o..][..o], &tr.next_obs[i * o..][..o]))
            .collect();
        device.write(t.one_sa, &one_sa)?;
        device.write(t.one_target, &one_target)?;
        let select: Vec<f32> = (0..c.windows)
            .flat_map(|n| std::iter::repeat_n(if n == window { 1.0 } else { 0.0 }, c.latent_dim))
            .collect();
        device.write(t.select, &select)
    }

    /// n(s′ − s) = (s′ − s − μ_Δ)/σ_Δ.
    fn normalised_delta<'a>(&'a self, s: &'a [f32], next: &'a [f32]) -> impl Iterator<Item = f32> + 'a {
        (0..s.len()).map(move |j| (next[j] - s[j] - self.delta_mean[j]) / self.delta_std[j])
    }
}

impl UpdateTensors {
    fn new(
        device: &mut Device,
        label: &str,
        c: &EncoderConfig,
        (encoder, decoder): (&Conv1dStack, &Mlp),
        (delta_mean, delta_std): (&[f32], &[f32]),
    ) -> Result<UpdateTensors> {
        let (o, a, l) = (c.obs_dim, c.act_dim, c.latent_dim);
        let (items, n) = (c.batch, c.windows);
        let windows = items * n;
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let tokens = t("tokens", &[windows, c.token_channels(), 2 * c.context])?;
        let (z, dz) = (t("z", &[items, n, l])?, t("dz", &[items, n, l])?);
        let start = t("start", &[windows, o])?;
        let select = t("select", &[n, l])?;
        let (selected, d_selected) = (t("selected", &[items, l])?, t("d_selected", &[items, l])?);
        let (weighted, d_weighted) = (t("weighted", &[items, n, l])?, t("d_weighted", &[items, n, l])?);
        let (one_sa, one_input) = (t("one.sa", &[items, o + a])?, t("one.input", &[items, c.decoder_in()])?);
        let (one_target, one_sq) = (t("one.target", &[items, o])?, t("one.sq", &[items, o])?);
        let scratch = [t("sq", &[windows, o])?, t("weighted_sq", &[windows, o])?];
        let (z_unit, d_z_unit) = (t("z_unit", &[items, n, l])?, t("d_z_unit", &[items, n, l])?);
        let (z_sum, z_sum_spread) = (t("z_sum", &[items, l])?, t("z_sum_spread", &[items, n, l])?);
        let squares = [t("unit_sq", &[items, n, l])?, t("sum_sq", &[items, l])?];
        let similarity = [t("self_similarity", &[1])?, t("total_similarity", &[1])?];
        let losses = [t("one_step_loss", &[1])?, t("rollout_loss", &[1])?, t("consistency_loss", &[1])?];
        let total_loss = t("total_loss", &[1])?;
        let mut raw_steps = Vec::with_capacity(c.horizon);
        for k in 0..c.horizon {
            raw_steps.push((
                t(&format!("roll{k}.input"), &[windows, c.decoder_in()])?,
                t(&format!("roll{k}.action"), &[windows, a])?,
                t(&format!("roll{k}.target"), &[windows, o])?,
                t(&format!("roll{k}.weight"), &[windows, 1])?,
                if k + 1 < c.horizon { Some(t(&format!("roll{k}.next_state"), &[windows, o])?) } else { None },
                if k > 0 { Some(t(&format!("roll{k}.d_state"), &[windows, o])?) } else { None },
            ));
        }
        let delta_mean = device.tensor_from(&format!("{label}.delta_mean"), &[o], delta_mean)?;
        let delta_std = device.tensor_from(&format!("{label}.delta_std"), &[o], delta_std)?;
        let encoder_acts = encoder.activations(device, &format!("{label}.encoder"), tokens, false)?;
        let one_acts = decoder.activations(device, &format!("{label}.one"), one_input, items, true)?;
        let mut steps = Vec::with_capacity(c.horizon);
        for (k, (input, action, target, weight, next_state, d_state)) in raw_steps.into_iter().enumerate() {
            let acts = decoder.activations(device, &format!("{label}.roll{k}"), input, windows, true)?;
            steps.push(RolloutStep { input, acts, action, target, weight, next_state, d_state });
        }
        let [one_step_loss, rollout_loss, consistency_loss] = losses;
        Ok(UpdateTensors {
            tokens,
            encoder: encoder_acts,
            z,
            dz,
            start,
            steps,
            select,
            selected,
            d_selected,
            weighted,
            d_weighted,
            one_sa,
            one_input,
            one_acts,
            one_target,
            one_sq,
            scratch,
            z_unit,
            z_sum,
            z_sum_spread,
            d_z_unit,
            squares,
            similarity,
            one_step_loss,
            rollout_loss,
            consistency_loss,
            total_loss,
            delta_mean,
            delta_std,
        })
    }

    /// The whole update: forward, the three losses, backward, one Adam step.
    fn record(
        &self,
        b: &mut ProgramBuilder<'_>,
        c: &EncoderConfig,
        encoder: &Conv1dStack,
        decoder: &Mlp,
        adam: &Adam,
    ) -> Result<()> {
        let t = self;
        let (o, a, l) = (c.obs_dim, c.act_dim, c.latent_dim);
        let (items, n) = (c.batch as f32, c.windows as f32);
        let omega = c.consistency_weight;

        // Latents z_{b,n} of every window.
        encoder.forward(b, &t.encoder)?;
        b.copy(t.encoder.output(), t.z)?;
        b.fill(t.dz, 0.0)?;

        // One-step loss: d(s, a, z_{b,n*}) against n(s′ − s), mean over items and dimensions.
        let one_out = t.one_acts.output();
        b.binary(t.z, t.select, t.weighted, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
        b.reduce(t.weighted, 1, t.selected, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.copy_columns(t.one_sa, 0, t.one_input, 0, o + a, Accumulate::Overwrite)?;
        b.copy_columns(t.selected, 0, t.one_input, o + a, l, Accumulate::Overwrite)?;
        decoder.forward(b, &t.one_acts)?;
        b.binary(one_out, t.one_target, t.one_sq, BinaryOp::SquaredDiff, 1.0, Accumulate::Overwrite)?;
        b.reduce_all(t.one_sq, t.one_step_loss, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.binary(
            one_out,
            t.one_target,
            t.one_acts.d_output(),
            BinaryOp::Sub,
            2.0 / (items * o as f32),
            Accumulate::Overwrite,
        )?;
        decoder.backward(b, &t.one_acts, ParamGrads::Overwrite)?;
        let one_d_in = t.one_acts.d_input.expect("allocated with input_grad");
        b.copy_columns(one_d_in, o + a, t.d_selected, 0, l, Accumulate::Overwrite)?;
        b.reduce_backward(t.weighted, 1, t.selected, t.d_selected, t.d_weighted, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.binary(t.d_weighted, t.select, t.dz, BinaryOp::Mul, 1.0, Accumulate::Add)?;

        // K-step open-loop rollout from the context's last state, each step's loss weighted per row.
        let [sq, weighted_sq] = t.scratch;
        for (k, step) in t.steps.iter().enumerate() {
            let state = if k == 0 { t.start } else { t.steps[k - 1].next_state.expect("every step but the last") };
            b.copy_columns(state, 0, step.input, 0, o, Accumulate::Overwrite)?;
            b.copy_columns(step.action, 0, step.input, o, a, Accumulate::Overwrite)?;
            b.copy_columns(t.z, 0, step.input, o + a, l, Accumulate::Overwrite)?;
            decoder.forward(b, &step.acts)?;
            let pred = step.acts.output();
            b.binary(pred, step.target, sq, BinaryOp::SquaredDiff, 1.0 / o as f32, Accumulate::Overwrite)?;
            b.binary(sq, step.weight, weighted_sq, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            let into_loss = if k == 0 { Accumulate::Overwrite } else { Accumulate::Add };
            b.reduce_all(weighted_sq, t.rollout_loss, ReduceOp::Sum, into_loss)?;
            if let Some(next) = step.next_state {
                b.binary(pred, t.delta_std, next, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
                b.binary(t.delta_mean, state, next, BinaryOp::Add, 1.0, Accumulate::Add)?;
            }
        }
        // Backward through the rollout, last step first: ŝ_{k+1} passes σ_Δ·dL/dŝ_{k+1} to pred_k
        // and dL/dŝ_{k+1} itself to ŝ_k.
        for (k, step) in t.steps.iter().enumerate().rev() {
            let (pred, d_pred) = (step.acts.output(), step.acts.d_output());
            let later = t.steps.get(k + 1).map(|s| s.d_state.expect("every step but the first"));
            b.binary(pred, step.target, sq, BinaryOp::Sub, 2.0 / o as f32, Accumulate::Overwrite)?;
            b.binary(sq, step.weight, d_pred, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            if let Some(d_next) = later {
                b.binary(d_next, t.delta_std, d_pred, BinaryOp::Mul, 1.0, Accumulate::Add)?;
            }
            decoder.backward(b, &step.acts, ParamGrads::Add)?;
            let d_in = step.acts.d_input.expect("allocated with input_grad");
            b.copy_columns(d_in, o + a, t.dz, 0, l, Accumulate::Add)?;
            if let Some(d_state) = step.d_state {
                b.copy_columns(d_in, 0, d_state, 0, o, Accumulate::Overwrite)?;
                if let Some(d_next) = later {
                    b.add_scaled(d_next, 1.0, d_state)?;
                }
            }
        }

        // Consistency: Σ_{i≠j} ẑ_i·ẑ_j = ‖Σ_i ẑ_i‖² − Σ_i ‖ẑ_i‖², so the gradient w.r.t. ẑ_i is
        // proportional to Σ_{j≠i} ẑ_j.
        let scale = -1.0 / ((n - 1.0) * items);
        let [unit_sq, sum_sq] = t.squares;
        let [self_sim, total_sim] = t.similarity;
        b.l2_normalize(t.z, t.z_unit)?;
        b.reduce(t.z_unit, 1, t.z_sum, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.unary(t.z_unit, unit_sq, UnaryOp::Square, 0.0, 0.0, Accumulate::Overwrite)?;
        b.reduce_all(unit_sq, self_sim, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.unary(t.z_sum, sum_sq, UnaryOp::Square, 0.0, 0.0, Accumulate::Overwrite)?;
        b.reduce_all(sum_sq, total_sim, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.binary(total_sim, self_sim, t.consistency_loss, BinaryOp::Sub, scale, Accumulate::Overwrite)?;
        b.reduce_backward(t.z_unit, 1, t.z_sum, t.z_sum, t.z_sum_spread, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.binary(t.z_sum_spread, t.z_unit, t.d_z_unit, BinaryOp::Sub, 2.0 * omega * scale, Accumulate::Overwrite)?;
        b.l2_normalize_backward(t.z, t.z_unit, t.d_z_unit, t.dz, Accumulate::Add)?;

        b.binary(t.one_step_loss, t.rollout_loss, t.total_loss, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
        b.add_scaled(t.consistency_loss, omega, t.total_loss)?;

        // Encoder backward from every latent gradient, then one step over both networks.
        b.copy(t.dz, t.encoder.d_output())?;
        encoder.backward(b, &t.encoder, ParamGrads::Overwrite)?;
        adam.record_step(b)
    }
}
