//! The probabilistic dynamics ensemble of COMBO (SPEC §5.2, §5.3): E members that map a
//! standardised [s, a] to a Gaussian over [s' − s, r], trained together (one batched dispatch per
//! layer, one device program per gradient step) with a holdout split, per-member snapshots of the
//! best weights, early stopping and elite selection; imagination steps and model rollouts that feed
//! COMBO's model buffer; and a single-file artifact (safetensors with JSON metadata).
//!
//! It does not own the model buffer or the policy: `rollout` returns `Transitions` for the caller to
//! push, and takes its actions from an `ActionSource` the caller provides.
//! Training cannot checkpoint mid-way: a stop signal ends it at the next minibatch, and a resume
//! trains the ensemble again from its first epoch.
//! Reference implementation: OfflineRL-Kit `offlinerlkit/dynamics/ensemble_dynamics.py` (as copied
//! into ReLCE's `offline_policy/dynamics.py`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::algo::Dims;
use crate::algo::combo::rollout::Imagination;
use crate::compute::rng::HostStream;
use crate::compute::{Accumulate, Activation, AdamConfig, BinaryOp, Device, Program, ProgramBuilder, ReduceOp};
use crate::compute::{Tensor, UnaryOp};
use crate::data::Dataset;
use crate::nn::{Activations, Adam, Init, Mlp, Param, ParamGrads};
use crate::run::config::zero_is_none;
use crate::run::{Section, Validate, signal};
use crate::{Error, Result};

/// Hyper-parameters of the ensemble (SPEC §5.2, §5.6); also the offline config's `[dynamics]`
/// section, where the task's dimensions are filled in. What no config file sets is in `spec`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DynamicsConfig {
    #[serde(skip)]
    pub obs_dim: usize,
    #[serde(skip)]
    pub act_dim: usize,
    /// A trained ensemble for the offline job to reuse (path; empty: train one).
    pub path: PathBuf,
    /// Ensemble members (count, 1..=64; 7).
    pub members: usize,
    /// Members used for imagination, the lowest holdout losses (count, 1..=members; 5).
    pub elites: usize,
    /// Hidden widths, swish after each (units; [200; 4]).
    pub hidden: Vec<usize>,
    /// L2 weight decay per layer, hidden layers then output (len = hidden + 1;
    /// [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]).
    pub weight_decays: Vec<f32>,
    /// Adam learning rate (in (0, 1]; 1e-3).
    pub lr: f32,
    /// Minibatch rows per member (rows, 1..=65536; 256).
    pub batch: usize,
    /// Upper bound on training epochs (epochs; 0 in TOML: none, until early stopping).
    #[serde(with = "zero_is_none")]
    pub max_epochs: Option<usize>,
    /// The SPEC's fixed values (not a TOML key; kept in the saved artifact).
    #[serde(skip)]
    pub spec: DynamicsSpec,
}

/// The ensemble's SPEC values that no config file sets (tests change some).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSpec {
    /// Holdout share of the data (0.2), capped at `max_holdout` (1000) rows.
    pub holdout_fraction: f64,
    pub max_holdout: usize,
    /// Initial learnable log-variance bounds (0.5 and −10).
    pub max_logvar_init: f32,
    pub min_logvar_init: f32,
    /// Coefficient of 0.01·Σ max_logvar − 0.01·Σ min_logvar.
    pub logvar_penalty: f32,
    /// Stop after this many epochs in which no member improved (5).
    pub patience: usize,
    /// Relative holdout improvement (old − new)/old a member needs to count as improved (0.01).
    pub min_improvement: f64,
    /// Rows per imagination program: a rollout step runs ⌈rows / chunk⌉ programs. Memory grows as
    /// members · chunk · widest hidden (10 000 → about 170 MB at the SPEC widths).
    pub rollout_chunk: usize,
}

impl Default for DynamicsSpec {
    fn default() -> Self {
        DynamicsSpec {
            holdout_fraction: 0.2,
            max_holdout: 1000,
            max_logvar_init: 0.5,
            min_logvar_init: -10.0,
            logvar_penalty: 0.01,
            patience: 5,
            min_improvement: 0.01,
            rollout_chunk: 10_000,
        }
    }
}

impl Default for DynamicsConfig {
    /// SPEC defaults with no task dimensions yet.
    fn default() -> Self {
        DynamicsConfig {
            obs_dim: 0,
            act_dim: 0,
            path: PathBuf::new(),
            members: 7,
            elites: 5,
            hidden: vec![200; 4],
            weight_decays: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            lr: 1e-3,
            batch: 256,
            max_epochs: None,
            spec: DynamicsSpec::default(),
        }
    }
}

impl Validate for DynamicsConfig {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.in_range("members", self.members, 1, 64);
        v.in_range("elites", self.elites, 1, self.members.max(1));
        v.widths("hidden", &self.hidden);
        v.rule(
            "weight_decays",
            self.weight_decays.len() == self.hidden.len() + 1,
            format_args!("expected {} values: one per hidden layer plus the output layer", self.hidden.len() + 1),
        );
        v.rule(
            "weight_decays",
            self.weight_decays.iter().all(|w| (0.0..=1.0).contains(w)),
            "expected values in [0, 1]",
        );
        v.in_range_open_low("lr", f64::from(self.lr), 0.0, 1.0);
        v.in_range("batch", self.batch, 1, 65536);
    }
}

impl DynamicsConfig {
    /// SPEC defaults for a task of these dimensions.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        DynamicsConfig { obs_dim, act_dim, ..DynamicsConfig::default() }
    }

    /// A fresh ensemble of this config for a task of `dims` (see [`EnsembleDynamics::new`]).
    pub fn init(&self, device: &mut Device, dims: Dims, seed: u64) -> Result<EnsembleDynamics> {
        let config = DynamicsConfig { obs_dim: dims.obs_dim, act_dim: dims.act_dim, ..self.clone() };
        EnsembleDynamics::new(device, "dynamics", config, seed)
    }

    /// Inputs [s, a].
    pub fn in_dim(&self) -> usize {
        self.obs_dim + self.act_dim
    }

    /// Targets [s' − s, r].
    pub fn out_dim(&self) -> usize {
        self.obs_dim + 1
    }

    fn validate(&self) -> Result<()> {
        let bad = |detail: String| Err(Error::Input(format!("dynamics config: {detail}")));
        if self.obs_dim == 0 || self.act_dim == 0 || self.batch == 0 || self.spec.rollout_chunk == 0 {
            return bad("obs_dim, act_dim, batch and rollout_chunk must be positive".into());
        }
        if self.elites == 0 || self.elites > self.members {
            return bad(format!("elites ({}) must be in 1..={} (members)", self.elites, self.members));
        }
        if self.weight_decays.len() != self.hidden.len() + 1 {
            return bad(format!(
                "{} weight decays for {} layers (hidden {:?} plus the output layer)",
                self.weight_decays.len(),
                self.hidden.len() + 1,
                self.hidden
            ));
        }
        Ok(())
    }
}

/// Per-column standardisation of the inputs, fitted on the training split (SPEC §5.2: population
/// std, std < 1e-12 → 1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scaler {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Scaler {
    /// The identity scaler of `cols` columns.
    pub fn identity(cols: usize) -> Self {
        Scaler { mean: vec![0.0; cols], std: vec![1.0; cols] }
    }

    /// Mean and population std of every column of `rows` (row-major, `cols` wide), in f64.
    pub fn fit(rows: &[f32], cols: usize) -> Self {
        Self::fit_ddof(rows, cols, 0.0)
    }

    /// Mean and unbiased (n − 1) std of every column, in f64 (the encoder's Δs statistics, SPEC §7.2).
    pub fn fit_unbiased(rows: &[f32], cols: usize) -> Self {
        Self::fit_ddof(rows, cols, 1.0)
    }

    fn fit_ddof(rows: &[f32], cols: usize, ddof: f64) -> Self {
        let n = (rows.len() / cols) as f64;
        let mut mean = vec![0.0f64; cols];
        for row in rows.chunks_exact(cols) {
            for (m, &x) in mean.iter_mut().zip(row) {
                *m += f64::from(x);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0f64; cols];
        for row in rows.chunks_exact(cols) {
            for ((v, &x), m) in var.iter_mut().zip(row).zip(&mean) {
                *v += (f64::from(x) - m).powi(2);
            }
        }
        let std = var
            .iter()
            .map(|v| (v / (n - ddof).max(1.0)).sqrt())
            .map(|s| if s < 1e-12 { 1.0 } else { s as f32 })
            .collect();
        Scaler { mean: mean.iter().map(|&m| m as f32).collect(), std }
    }

    /// Standardises `rows` in place.
    pub fn transform(&self, rows: &mut [f32]) {
        for row in rows.chunks_exact_mut(self.mean.len()) {
            for ((x, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *x = (*x - m) / s;
            }
        }
    }
}

/// Model inputs [s, a] and targets [s' − s, r] of every transition of `dataset`, row-major.
pub fn model_data(dataset: &Dataset) -> (Vec<f32>, Vec<f32>) {
    let n = dataset.rewards.len();
    let (mut inputs, mut targets) = (Vec::new(), Vec::new());
    for i in 0..n {
        let (s, s_next) = (dataset.observations.row(i), dataset.next_observations.row(i));
        inputs.extend_from_slice(s);
        inputs.extend_from_slice(dataset.actions.row(i));
        targets.extend(s_next.iter().zip(s).map(|(b, a)| b - a));
        targets.push(dataset.rewards[i]);
    }
    (inputs, targets)
}

/// What one training epoch measured.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpochLog {
    /// 1-based.
    pub epoch: usize,
    /// Mean over the epoch's minibatches of the full loss (NLL, decay and bound penalty).
    pub train_loss: f32,
    /// Per member: MSE of the mean prediction on the holdout rows.
    pub holdout: Vec<f32>,
    /// Mean of the `elites` lowest holdout losses (what the reference code logs).
    pub holdout_elites: f32,
    /// Members whose weights were snapshotted this epoch.
    pub improved: Vec<usize>,
}

/// The outcome of `train`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrainReport {
    pub epochs: Vec<EpochLog>,
    /// Best holdout loss of every member (its restored weights').
    pub best_holdout: Vec<f32>,
    /// Elite members, lowest best holdout first.
    pub elites: Vec<usize>,
    pub train_rows: usize,
    /// The rows of the data held out for validation.
    pub holdout_index: Vec<usize>,
}

/// Early stopping and elite selection on per-member holdout losses (SPEC §5.2): best losses start
/// at 1e10; a member improves when (best − new)/best exceeds `min_improvement`; training stops after
/// `patience` epochs in a row with no member improving.
#[derive(Clone, Debug, PartialEq)]
pub struct EarlyStopping {
    pub best: Vec<f32>,
    pub epochs_since_improvement: usize,
    min_improvement: f64,
    patience: usize,
}

impl EarlyStopping {
    pub fn new(members: usize, min_improvement: f64, patience: usize) -> Self {
        EarlyStopping { best: vec![1e10; members], epochs_since_improvement: 0, min_improvement, patience }
    }

    /// Records one epoch's holdout losses; returns the members that improved (their best updated).
    pub fn update(&mut self, holdout: &[f32]) -> Vec<usize> {
        let improved: Vec<usize> = (0..self.best.len())
            .filter(|&m| {
                let (old, new) = (f64::from(self.best[m]), f64::from(holdout[m]));
                (old - new) / old > self.min_improvement
            })
            .collect();
        for &m in &improved {
            self.best[m] = holdout[m];
        }
        self.epochs_since_improvement = if improved.is_empty() { self.epochs_since_improvement + 1 } else { 0 };
        improved
    }

    pub fn should_stop(&self) -> bool {
        self.epochs_since_improvement >= self.patience
    }

    /// The `k` members with the lowest best loss, lowest first (ties: lower index).
    pub fn elites(&self, k: usize) -> Vec<usize> {
        let mut ranked: Vec<usize> = (0..self.best.len()).collect();
        ranked.sort_by(|&a, &b| self.best[a].total_cmp(&self.best[b]).then(a.cmp(&b)));
        ranked.truncate(k);
        ranked
    }
}

// -------------------------------------------------------------------------------------------------
// The loss of one minibatch per member, recorded into a program
// -------------------------------------------------------------------------------------------------

/// The tensors of the SPEC §5.2 loss and its gradient at a fixed number of rows per member.
struct LossBatch {
    /// (E, B, in) standardised inputs and (E, B, out) targets: each member's own rows.
    inputs: Tensor,
    targets: Tensor,
    acts: Activations,
    mean: Tensor,
    raw_logvar: Tensor,
    logvar: Tensor,
    nll: Tensor,
    /// 1/(B·out): dL/d nll of every element, since L = Σ_members mean_{batch,dim} nll.
    d_nll: Tensor,
    d_mean: Tensor,
    d_logvar: Tensor,
    d_raw_logvar: Tensor,
    nll_mean: Tensor,
    /// Squares of each layer's weights and their sum, for the decay term of the loss value.
    squares: Vec<Tensor>,
    square_sum: Tensor,
    bound_sum: Tensor,
    /// The full loss (1).
    loss: Tensor,
}

/// The ensemble's trainable parts, borrowed by the recording helpers.
struct Net<'a> {
    config: &'a DynamicsConfig,
    mlp: &'a Mlp,
    max_logvar: &'a Param,
    min_logvar: &'a Param,
}

impl LossBatch {
    fn new(device: &mut Device, label: &str, net: &Net<'_>, rows: usize) -> Result<LossBatch> {
        let (e, i, d) = (net.config.members, net.config.in_dim(), net.config.out_dim());
        let inputs = device.tensor(&format!("{label}.inputs"), &[e, rows, i])?;
        let acts = net.mlp.activations(device, label, inputs, rows, false)?;
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let batch = LossBatch {
            inputs,
            targets: t("targets", &[e, rows, d])?,
            acts,
            mean: t("mean", &[e, rows, d])?,
            raw_logvar: t("raw_logvar", &[e, rows, d])?,
            logvar: t("logvar", &[e, rows, d])?,
            nll: t("nll", &[e, rows, d])?,
            d_nll: t("d_nll", &[1])?,
            d_mean: t("d_mean", &[e, rows, d])?,
            d_logvar: t("d_logvar", &[e, rows, d])?,
            d_raw_logvar: t("d_raw_logvar", &[e, rows, d])?,
            nll_mean: t("nll_mean", &[1])?,
            squares: Vec::new(),
            square_sum: t("square_sum", &[1])?,
            bound_sum: t("bound_sum", &[1])?,
            loss: t("loss", &[1])?,
        };
        let squares = net
            .mlp
            .layers
            .iter()
            .enumerate()
            .map(|(k, l)| device.tensor(&format!("{label}.l{k}.weight_sq"), &l.weight.shape))
            .collect::<Result<Vec<_>>>()?;
        device.write(batch.d_nll, &[1.0 / (rows * d) as f32])?;
        Ok(LossBatch { squares, ..batch })
    }

    /// Records the loss value and every gradient (overwritten) from `inputs` and `targets`:
    /// L = Σ_e mean[(μ − y)²·e^{−logvar}] + Σ_e mean[logvar] + Σ_k wd_k·½ΣW_k² + c·Σmax − c·Σmin.
    fn record(&self, b: &mut ProgramBuilder<'_>, net: &Net<'_>) -> Result<()> {
        let (config, mlp) = (net.config, net.mlp);
        let (e, d) = (config.members as f32, config.out_dim());
        let (max, min) = (net.max_logvar, net.min_logvar);
        let c = config.spec.logvar_penalty;
        // Forward: head = [μ | raw logvar], logvar soft-clamped between the learned bounds.
        mlp.forward(b, &self.acts)?;
        let head = self.acts.output();
        b.copy_columns(head, 0, self.mean, 0, d, Accumulate::Overwrite)?;
        b.copy_columns(head, d, self.raw_logvar, 0, d, Accumulate::Overwrite)?;
        b.soft_clamp(self.raw_logvar, min.value, max.value, self.logvar)?;
        b.gaussian_nll(self.mean, self.logvar, self.targets, self.nll)?;
        // Loss value: E · mean over (E, B, out) is the sum over members of per-member means.
        b.reduce_all(self.nll, self.nll_mean, ReduceOp::Mean, Accumulate::Overwrite)?;
        b.scale(self.nll_mean, e, self.loss)?;
        for ((layer, &wd), sq) in mlp.layers.iter().zip(&config.weight_decays).zip(&self.squares) {
            b.unary(layer.weight.value, *sq, UnaryOp::Square, 0.0, 0.0, Accumulate::Overwrite)?;
            b.reduce_all(*sq, self.square_sum, ReduceOp::Sum, Accumulate::Overwrite)?;
            b.add_scaled(self.square_sum, 0.5 * wd, self.loss)?;
        }
        b.reduce_all(max.value, self.bound_sum, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.add_scaled(self.bound_sum, c, self.loss)?;
        b.reduce_all(min.value, self.bound_sum, ReduceOp::Sum, Accumulate::Overwrite)?;
        b.add_scaled(self.bound_sum, -c, self.loss)?;
        // Backward: NLL → (μ, logvar) → soft clamp → head → network; the bounds get the clamp's
        // gradient summed over rows plus the constant penalty gradient ±c.
        b.gaussian_nll_backward(
            self.mean,
            self.logvar,
            self.targets,
            self.d_nll,
            self.d_mean,
            self.d_logvar,
            Accumulate::Overwrite,
        )?;
        b.soft_clamp_backward(
            self.raw_logvar,
            min.value,
            max.value,
            self.d_logvar,
            self.d_raw_logvar,
            min.grad()?,
            max.grad()?,
            Accumulate::Overwrite,
        )?;
        b.affine(max.value, 0.0, c, max.grad()?, Accumulate::Add)?;
        b.affine(min.value, 0.0, -c, min.grad()?, Accumulate::Add)?;
        let d_head = self.acts.d_output();
        b.copy_columns(self.d_mean, 0, d_head, 0, d, Accumulate::Overwrite)?;
        b.copy_columns(self.d_raw_logvar, 0, d_head, d, d, Accumulate::Overwrite)?;
        mlp.backward(b, &self.acts, ParamGrads::Overwrite)?;
        // Weight decay as an explicit loss term: the gradient of wd·½ΣW² is wd·W, added here to the
        // gradient (Adam itself decays nothing), so the gradient tensors hold the gradient of the
        // whole SPEC loss and can be checked against it. Biases and the log-variance bounds are not
        // decayed (SPEC: weights only).
        for (layer, &wd) in mlp.layers.iter().zip(&config.weight_decays) {
            b.add_scaled(layer.weight.value, wd, layer.weight.grad()?)?;
        }
        Ok(())
    }
}

// -------------------------------------------------------------------------------------------------
// The ensemble
// -------------------------------------------------------------------------------------------------

/// The trained (or training) ensemble: network, learned log-variance bounds, input scaler, elites.
pub struct EnsembleDynamics {
    pub config: DynamicsConfig,
    /// E members: in → hidden (swish) → 2·out (identity) = [μ | raw logvar].
    pub mlp: Mlp,
    /// (out) learnable bounds, shared by the members.
    pub max_logvar: Param,
    pub min_logvar: Param,
    pub scaler: Scaler,
    /// Elite members, lowest holdout loss first (all members, in order, before training).
    pub elites: Vec<usize>,
    /// Best holdout loss of every member (empty before training).
    pub holdout_losses: Vec<f32>,
    /// Start states and elite picks of rollouts (host stream `<name>.rollout`).
    pub rollout_stream: HostStream,
    pub(super) name: String,
    pub(super) seed: u64,
    adam: Adam,
    pub(super) scaler_mean: Tensor,
    pub(super) scaler_std: Tensor,
    /// u32 draw counter of the imagination noise.
    pub noise_counter: Tensor,
    pub(super) imagination: Option<Imagination>,
}

impl EnsembleDynamics {
    /// A fresh ensemble with weights from the `<name>.init` stream of `seed` (truncated normal with
    /// std 1/(2√fan_in), zero biases) and an identity scaler.
    pub fn new(device: &mut Device, name: &str, config: DynamicsConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut init = HostStream::new(seed, &format!("{name}.init"));
        let (e, d) = (config.members, config.out_dim());
        let sizes: Vec<usize> = std::iter::once(config.in_dim()).chain(config.hidden.clone()).chain([2 * d]).collect();
        let (swish, identity) = (Activation::Swish, Activation::Identity);
        let mlp = Mlp::new(device, name, e, &sizes, swish, identity, true, Init::TruncatedNormalFanIn, &mut init)?;
        let max_logvar =
            Param::new(device, &format!("{name}.max_logvar"), &[d], &vec![config.spec.max_logvar_init; d])?;
        let min_logvar =
            Param::new(device, &format!("{name}.min_logvar"), &[d], &vec![config.spec.min_logvar_init; d])?;
        let mut adam = Adam::new(device, &format!("{name}.adam"))?;
        adam.add(mlp.params(), AdamConfig::new(config.lr));
        adam.add([&max_logvar, &min_logvar], AdamConfig::new(config.lr));
        let scaler = Scaler::identity(config.in_dim());
        let scaler_mean = device.tensor_from(&format!("{name}.scaler.mean"), &[config.in_dim()], &scaler.mean)?;
        let scaler_std = device.tensor_from(&format!("{name}.scaler.std"), &[config.in_dim()], &scaler.std)?;
        Ok(EnsembleDynamics {
            elites: (0..config.elites).collect(),
            holdout_losses: Vec::new(),
            rollout_stream: HostStream::new(seed, &format!("{name}.rollout")),
            noise_counter: device.tensor_u32(&format!("{name}.rollout.counter"), &[1])?,
            config,
            mlp,
            max_logvar,
            min_logvar,
            scaler,
            name: name.to_string(),
            seed,
            adam,
            scaler_mean,
            scaler_std,
            imagination: None,
        })
    }

    fn net(&self) -> Net<'_> {
        Net { config: &self.config, mlp: &self.mlp, max_logvar: &self.max_logvar, min_logvar: &self.min_logvar }
    }

    fn set_scaler(&mut self, device: &mut Device, scaler: Scaler) -> Result<()> {
        device.write(self.scaler_mean, &scaler.mean)?;
        device.write(self.scaler_std, &scaler.std)?;
        self.scaler = scaler;
        Ok(())
    }

    /// The loss of one minibatch per member and its gradients, without an optimiser step: `inputs`
    /// (E × rows × in, already standardised) and `targets` (E × rows × out). The gradients are left
    /// in the parameters' `grad` tensors. Builds a program per call (for checks, not for training).
    pub fn loss_and_gradients(&self, device: &mut Device, inputs: &[f32], targets: &[f32]) -> Result<f32> {
        let per_row = self.config.members * self.config.in_dim();
        if inputs.is_empty() || !inputs.len().is_multiple_of(per_row) {
            return Err(Error::Input(format!(
                "{} input values are not E × rows × in ({per_row} per row)",
                inputs.len()
            )));
        }
        let rows = inputs.len() / per_row;
        let batch = LossBatch::new(device, &format!("{}.check", self.name), &self.net(), rows)?;
        device.write(batch.inputs, inputs)?;
        device.write(batch.targets, targets)?;
        let net = self.net();
        let program = device.program(&format!("{}.check", self.name), |b| batch.record(b, &net))?;
        device.run(&program)?;
        Ok(device.read(batch.loss)?[0])
    }

    /// Per-member MSE of the mean prediction on `inputs` [s, a] (raw, standardised here) and
    /// `targets` [s' − s, r]: the validation measure of training. Builds a program per call.
    pub fn holdout_mse(&self, device: &mut Device, inputs: &[f32], targets: &[f32]) -> Result<Vec<f32>> {
        let (in_dim, d) = (self.config.in_dim(), self.config.out_dim());
        let rows = inputs.len() / in_dim;
        if rows == 0 || inputs.len() != rows * in_dim || targets.len() != rows * d {
            return Err(Error::Input(format!(
                "holdout: {} input and {} target values are not N × {in_dim} and N × {d}",
                inputs.len(),
                targets.len()
            )));
        }
        let mut x = inputs.to_vec();
        self.scaler.transform(&mut x);
        let label = format!("{}.eval", self.name);
        let x = device.tensor_from(&format!("{label}.inputs"), &[rows, in_dim], &x)?;
        let y = device.tensor_from(&format!("{label}.targets"), &[rows, d], targets)?;
        let (program, mse) = self.holdout_program(device, x, y, rows)?;
        device.run(&program)?;
        device.read(mse)
    }

    /// Trains on every transition of `dataset` (SPEC §5.2).
    pub fn train(&mut self, device: &mut Device, dataset: &Dataset) -> Result<TrainReport> {
        let (inputs, targets) = model_data(dataset);
        self.train_on(device, &inputs, &targets)
    }

    /// Trains on `inputs` [s, a] and `targets` [s' − s, r] (row-major): holdout split, scaler fit on
    /// the training split, bootstrap minibatches, per-epoch holdout MSE, snapshots, early stopping,
    /// elites, and the best snapshot of every member restored at the end. A stop signal ends it at
    /// the next minibatch with [`Error::Stopped`].
    pub fn train_on(&mut self, device: &mut Device, inputs: &[f32], targets: &[f32]) -> Result<TrainReport> {
        let (e, in_dim, d) = (self.config.members, self.config.in_dim(), self.config.out_dim());
        let n = inputs.len() / in_dim;
        if inputs.len() != n * in_dim || targets.len() != n * d {
            return Err(Error::Input(format!(
                "dynamics data: {} input and {} target values are not N × {in_dim} and N × {d}",
                inputs.len(),
                targets.len()
            )));
        }
        let holdout_rows = ((self.config.spec.holdout_fraction * n as f64) as usize).min(self.config.spec.max_holdout);
        if holdout_rows == 0 || holdout_rows == n {
            let needed = (1.0 / self.config.spec.holdout_fraction).ceil();
            return Err(Error::Input(format!(
                "dynamics data: {n} transitions leave no holdout or no training rows: the dataset needs at least {needed} transitions"
            )));
        }
        let name = self.name.clone();

        // Split: a random permutation, holdout = its first rows (as the reference code).
        let mut split = HostStream::new(self.seed, &format!("{name}.split"));
        let mut order: Vec<usize> = (0..n).collect();
        shuffle(&mut split, &mut order);
        let rows_of = |idx: &[usize], data: &[f32], cols: usize| -> Vec<f32> {
            idx.iter().flat_map(|&i| data[i * cols..(i + 1) * cols].iter().copied()).collect()
        };
        let (holdout_idx, train_idx) = order.split_at(holdout_rows);
        let n_train = train_idx.len();
        let mut train_x = rows_of(train_idx, inputs, in_dim);
        let mut holdout_x = rows_of(holdout_idx, inputs, in_dim);
        self.set_scaler(device, Scaler::fit(&train_x, in_dim))?;
        self.scaler.transform(&mut train_x);
        self.scaler.transform(&mut holdout_x);
        let train_x = device.tensor_from(&format!("{name}.train.inputs"), &[n_train, in_dim], &train_x)?;
        let train_y =
            device.tensor_from(&format!("{name}.train.targets"), &[n_train, d], &rows_of(train_idx, targets, d))?;
        let holdout_x = device.tensor_from(&format!("{name}.holdout.inputs"), &[holdout_rows, in_dim], &holdout_x)?;
        let holdout_y = device.tensor_from(
            &format!("{name}.holdout.targets"),
            &[holdout_rows, d],
            &rows_of(holdout_idx, targets, d),
        )?;

        // One step program per minibatch size: full batches, and the shorter last one of an epoch.
        let epoch_loss = device.tensor(&format!("{name}.epoch_loss"), &[1])?;
        let batch = self.config.batch.min(n_train);
        let mut steps = vec![self.step_program(device, "step", batch, train_x, train_y, epoch_loss)?];
        if !n_train.is_multiple_of(batch) {
            steps.push(self.step_program(device, "step_last", n_train % batch, train_x, train_y, epoch_loss)?);
        }
        let (holdout_program, holdout_mse) = self.holdout_program(device, holdout_x, holdout_y, holdout_rows)?;
        let snapshots = Snapshots::new(device, &name, &self.mlp)?;

        // Bootstrap: each member's own index vector, drawn with replacement, permuted every epoch.
        let mut bootstrap = HostStream::new(self.seed, &format!("{name}.bootstrap"));
        let mut index: Vec<Vec<u32>> =
            (0..e).map(|_| (0..n_train).map(|_| bootstrap.choose_index(n_train) as u32).collect()).collect();
        let mut shuffler = HostStream::new(self.seed, &format!("{name}.shuffle"));
        let mut stopping = EarlyStopping::new(e, self.config.spec.min_improvement, self.config.spec.patience);
        let mut epochs = Vec::new();
        let mut step_index = Vec::with_capacity(e * batch);
        loop {
            device.write(epoch_loss, &[0.0])?;
            let batches = n_train.div_ceil(batch);
            for k in 0..batches {
                // Training holds no checkpointable state between its start and its end: a signal
                // stops it here, and a resume trains the ensemble again from its first epoch.
                signal::check(|| {
                    format!(
                        "dynamics training (epoch {}; a resume trains the ensemble again from the start)",
                        epochs.len() + 1
                    )
                })?;
                let (lo, hi) = (k * batch, ((k + 1) * batch).min(n_train));
                let step = &steps[usize::from(hi - lo != batch)];
                step_index.clear();
                for member in &index {
                    step_index.extend_from_slice(&member[lo..hi]);
                }
                device.write_u32(step.index, &step_index)?;
                device.run(&step.program)?;
            }
            device.run(&holdout_program)?;
            let holdout = device.read(holdout_mse)?;
            let train_loss = device.read(epoch_loss)?[0] / batches as f32;
            for member in &mut index {
                shuffle(&mut shuffler, member);
            }
            let improved = stopping.update(&holdout);
            if !improved.is_empty() {
                snapshots.save(device, &improved, e)?;
            }
            let mut sorted = holdout.clone();
            sorted.sort_by(f32::total_cmp);
            let holdout_elites = sorted[..self.config.elites].iter().sum::<f32>() / self.config.elites as f32;
            epochs.push(EpochLog { epoch: epochs.len() + 1, train_loss, holdout, holdout_elites, improved });
            if !train_loss.is_finite() {
                return Err(Error::Diverged {
                    metric: format!("{name}/train_loss"),
                    step: epochs.len() as u64,
                    value: f64::from(train_loss),
                    last_good: None,
                });
            }
            if stopping.should_stop() || self.config.max_epochs.is_some_and(|m| epochs.len() >= m) {
                break;
            }
        }
        snapshots.restore(device)?;
        self.elites = stopping.elites(self.config.elites);
        self.holdout_losses = stopping.best.clone();
        Ok(TrainReport {
            epochs,
            best_holdout: stopping.best,
            elites: self.elites.clone(),
            train_rows: n_train,
            holdout_index: holdout_idx.to_vec(),
        })
    }

    /// One gradient step on `rows` rows per member: gather each member's rows by the uploaded index,
    /// loss and gradients, Adam, and the epoch's loss sum.
    fn step_program(
        &self,
        device: &mut Device,
        label: &str,
        rows: usize,
        train_x: Tensor,
        train_y: Tensor,
        epoch_loss: Tensor,
    ) -> Result<StepProgram> {
        let label = format!("{}.{label}", self.name);
        let batch = LossBatch::new(device, &label, &self.net(), rows)?;
        let index = device.tensor_u32(&format!("{label}.index"), &[self.config.members * rows])?;
        let net = self.net();
        let program = device.program(&label, |b| {
            b.gather_rows(train_x, index, batch.inputs)?;
            b.gather_rows(train_y, index, batch.targets)?;
            batch.record(b, &net)?;
            self.adam.record_step(b)?;
            b.add_scaled(batch.loss, 1.0, epoch_loss)
        })?;
        Ok(StepProgram { index, program })
    }

    /// Per-member MSE of the mean prediction over all holdout rows and outputs, into an (E) tensor.
    fn holdout_program(
        &self,
        device: &mut Device,
        holdout_x: Tensor,
        holdout_y: Tensor,
        rows: usize,
    ) -> Result<(Program, Tensor)> {
        let (e, d) = (self.config.members, self.config.out_dim());
        let label = format!("{}.holdout", self.name);
        let acts = self.mlp.inference_activations(device, &label, holdout_x, rows)?;
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let (mean, squared, per_dim, mse) =
            (t("mean", &[e, rows, d])?, t("squared", &[e, rows, d])?, t("per_dim", &[e, d])?, t("mse", &[e])?);
        let program = device.program(&label, |b| {
            self.mlp.forward(b, &acts)?;
            b.copy_columns(acts.output(), 0, mean, 0, d, Accumulate::Overwrite)?;
            b.binary(mean, holdout_y, squared, BinaryOp::SquaredDiff, 1.0, Accumulate::Overwrite)?;
            b.reduce(squared, 1, per_dim, ReduceOp::Mean, Accumulate::Overwrite)?;
            b.reduce(per_dim, 1, mse, ReduceOp::Mean, Accumulate::Overwrite)
        })?;
        Ok((program, mse))
    }

    // ---------------------------------------------------------------------------------------------
    // Artifact: one safetensors file, tensors plus JSON metadata
    // ---------------------------------------------------------------------------------------------

    fn artifact_tensors(&self) -> Vec<(String, &Param)> {
        let mut out: Vec<(String, &Param)> = Vec::new();
        for (k, layer) in self.mlp.layers.iter().enumerate() {
            out.push((format!("l{k}.weight"), &layer.weight));
            out.extend(layer.bias.as_ref().map(|b| (format!("l{k}.bias"), b)));
        }
        out.push(("max_logvar".into(), &self.max_logvar));
        out.push(("min_logvar".into(), &self.min_logvar));
        out
    }

    /// Writes the ensemble (weights, bounds, scaler, elites, holdout losses, config) to `path`,
    /// atomically: a temporary file beside it, fsynced, then renamed over `path`.
    pub fn save(&self, device: &mut Device, path: &Path) -> Result<()> {
        let bad = |detail: String| Error::Checkpoint { path: path.to_path_buf(), detail };
        let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
        for (name, p) in self.artifact_tensors() {
            tensors.push((name, p.shape.clone(), device.read(p.value)?));
        }
        let cols = self.config.in_dim();
        tensors.push(("scaler.mean".into(), vec![cols], self.scaler.mean.clone()));
        tensors.push(("scaler.std".into(), vec![cols], self.scaler.std.clone()));
        if let Some((name, _, _)) = tensors.iter().find(|(_, _, v)| v.iter().any(|x| !x.is_finite())) {
            return Err(bad(format!("tensor `{name}` is not finite; refusing to save a diverged model")));
        }
        let meta = ArtifactMeta {
            format: ARTIFACT_FORMAT.into(),
            obs_dim: self.config.obs_dim,
            act_dim: self.config.act_dim,
            config: self.config.clone(),
            spec: self.config.spec.clone(),
            elites: self.elites.clone(),
            holdout_losses: self.holdout_losses.clone(),
        };
        let json = serde_json::to_string(&meta).map_err(|e| bad(format!("metadata: {e}")))?;
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
            .into_iter()
            .map(|(name, shape, data)| (name, data.iter().flat_map(|v| v.to_le_bytes()).collect(), shape))
            .collect();
        let mut views = Vec::with_capacity(bytes.len());
        for (name, raw, shape) in &bytes {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), raw)
                .map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
            views.push((name.clone(), view));
        }
        let file = safetensors::serialize(views, Some(HashMap::from([(META_KEY.to_string(), json)])))
            .map_err(|e| bad(format!("serialising: {e}")))?;
        crate::files::write_atomic(path, file)
    }

    /// Loads an ensemble saved by `save` for a task with these dimensions; weights, scaler, elites
    /// and holdout losses come from the file, the rollout streams from `seed`. A file of other
    /// dimensions, or a tensor of the wrong shape, is an error naming the file and the tensor.
    pub fn load(
        device: &mut Device,
        name: &str,
        path: &Path,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
    ) -> Result<Self> {
        let bad = |detail: String| Error::Checkpoint { path: path.to_path_buf(), detail };
        let bytes = std::fs::read(path).map_err(|e| Error::io("reading", path, e))?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .ok_or_else(|| bad(format!("no `{META_KEY}` metadata: not a relce-gpu dynamics artifact")))?;
        let meta = parse_meta(json).map_err(|e| bad(format!("`{META_KEY}` metadata does not parse: {e}")))?;
        if meta.format != ARTIFACT_FORMAT {
            return Err(bad(format!("format `{}`, this relce-gpu reads `{ARTIFACT_FORMAT}`", meta.format)));
        }
        if (meta.obs_dim, meta.act_dim) != (obs_dim, act_dim) {
            return Err(bad(format!(
                "model of obs_dim {}, act_dim {}; the task needs obs_dim {obs_dim}, act_dim {act_dim}",
                meta.obs_dim, meta.act_dim
            )));
        }
        let config = DynamicsConfig { obs_dim, act_dim, spec: meta.spec, ..meta.config };
        let (members, elites, hidden) = (config.members, config.elites, config.hidden.clone());
        if meta.elites.len() != elites || meta.elites.iter().any(|&m| m >= members) {
            return Err(bad(format!("elites {:?} do not fit {members} members and {elites} elites", meta.elites)));
        }
        let st =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let tensor = |tname: &str, shape: &[usize]| -> Result<Vec<f32>> {
            let view = st.tensor(tname).map_err(|_| bad(format!("no tensor `{tname}`")))?;
            if view.shape() != shape || view.dtype() != safetensors::Dtype::F32 {
                return Err(bad(format!(
                    "tensor `{tname}` is {:?} {:?}, expected F32 {shape:?} (from the file's config: obs_dim {obs_dim}, act_dim {act_dim}, hidden {:?}, {members} members)",
                    view.dtype(),
                    view.shape(),
                    hidden
                )));
            }
            Ok(view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
        };
        let mut model = EnsembleDynamics::new(device, name, config, seed)?;
        for (tname, p) in model.artifact_tensors() {
            device.write(p.value, &tensor(&tname, &p.shape)?)?;
        }
        let cols = model.config.in_dim();
        let scaler = Scaler { mean: tensor("scaler.mean", &[cols])?, std: tensor("scaler.std", &[cols])? };
        model.set_scaler(device, scaler)?;
        model.elites = meta.elites;
        model.holdout_losses = meta.holdout_losses;
        Ok(model)
    }
}

/// `format` value of the artifact metadata; bumped on incompatible changes.
const ARTIFACT_FORMAT: &str = "relce-gpu/dynamics/2";
/// The format before the config types were split: `config` held the dimensions, the `[dynamics]`
/// keys and [`DynamicsSpec`]'s fields in one object (`max_epochs`: null for no bound).
const ARTIFACT_FORMAT_V1: &str = "relce-gpu/dynamics/1";
/// The safetensors metadata key holding the JSON.
const META_KEY: &str = "relce_gpu.dynamics";

/// Parses the artifact metadata, reading a version-1 file into today's layout.
fn parse_meta(json: &str) -> std::result::Result<ArtifactMeta, serde_json::Error> {
    use serde_json::{Map, Value};
    let mut root: Value = serde_json::from_str(json)?;
    if root["format"] == ARTIFACT_FORMAT_V1
        && let Value::Object(flat) = root["config"].take()
    {
        let spec_keys = serde_json::to_value(DynamicsSpec::default())?;
        let (mut config, mut spec) = (Map::new(), Map::new());
        for (key, value) in flat {
            if key == "obs_dim" || key == "act_dim" {
                root[key.as_str()] = value;
            } else if spec_keys.get(&key).is_some() {
                spec.insert(key, value);
            } else if key == "max_epochs" && value.is_null() {
                config.insert(key, 0.into());
            } else {
                config.insert(key, value);
            }
        }
        (root["config"], root["spec"], root["format"]) = (config.into(), spec.into(), ARTIFACT_FORMAT.into());
    }
    serde_json::from_value(root)
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ArtifactMeta {
    format: String,
    obs_dim: usize,
    act_dim: usize,
    /// The `[dynamics]` keys; the dimensions and `spec` are beside it (not TOML keys).
    config: DynamicsConfig,
    spec: DynamicsSpec,
    elites: Vec<usize>,
    holdout_losses: Vec<f32>,
}

/// A gradient step's program and the minibatch index it gathers by. The host uploads each step's
/// E·B indices (7 KB at SPEC sizes) from the members' bootstrap vectors: `gather_rows` has no
/// offset operand, so slicing a device-resident epoch vector would need a new kernel on both
/// backends, and a write queued before a run costs less than the step's first matmul.
struct StepProgram {
    /// u32 (E·rows): member e's rows at e·rows.., uploaded before each run.
    index: Tensor,
    program: Program,
}

/// Device copies of every member's best weights. A member's snapshot is updated by a masked select,
/// `snap = param·m + snap·(1 − m)` with m ∈ {0, 1} per member, which is exact (x·1 + y·0 = x).
/// The shared log-variance bounds are not snapshotted: the reference code saves and restores only
/// the members' layer weights, so the bounds keep their final values.
struct Snapshots {
    entries: Vec<SnapshotEntry>,
    save: Program,
    restore: Program,
}

struct SnapshotEntry {
    snap: Tensor,
    /// Shape of the parameter with its last axis 1, so one value covers a member's row.
    mask: Tensor,
    keep: Tensor,
    /// Values per member in `mask`.
    per_member: usize,
}

impl Snapshots {
    fn new(device: &mut Device, name: &str, mlp: &Mlp) -> Result<Snapshots> {
        let mut entries = Vec::new();
        let mut scratch = Vec::new();
        let params: Vec<Param> = mlp.params().cloned().collect();
        for p in &params {
            let mut mask_shape = p.shape.clone();
            *mask_shape.last_mut().expect("rank ≥ 1") = 1;
            let per_member = mask_shape.iter().product::<usize>() / p.shape[0];
            entries.push(SnapshotEntry {
                snap: device.tensor(&format!("{}.best", p.name), &p.shape)?,
                mask: device.tensor(&format!("{}.best.mask", p.name), &mask_shape)?,
                keep: device.tensor(&format!("{}.best.keep", p.name), &mask_shape)?,
                per_member,
            });
            scratch.push(device.tensor(&format!("{}.best.select", p.name), &p.shape)?);
        }
        let save = device.program(&format!("{name}.snapshot"), |b| {
            for ((p, entry), select) in params.iter().zip(&entries).zip(&scratch) {
                b.binary(p.value, entry.mask, *select, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
                b.binary(entry.snap, entry.keep, *select, BinaryOp::Mul, 1.0, Accumulate::Add)?;
                b.copy(*select, entry.snap)?;
            }
            Ok(())
        })?;
        let restore = device.program(&format!("{name}.restore"), |b| {
            for (p, entry) in params.iter().zip(&entries) {
                b.copy(entry.snap, p.value)?;
            }
            Ok(())
        })?;
        Ok(Snapshots { entries, save, restore })
    }

    /// Snapshots the members in `improved` (of `members`).
    fn save(&self, device: &mut Device, improved: &[usize], members: usize) -> Result<()> {
        for entry in &self.entries {
            let mask: Vec<f32> = (0..members)
                .flat_map(|m| std::iter::repeat_n(if improved.contains(&m) { 1.0 } else { 0.0 }, entry.per_member))
                .collect();
            let keep: Vec<f32> = mask.iter().map(|v| 1.0 - v).collect();
            device.write(entry.mask, &mask)?;
            device.write(entry.keep, &keep)?;
        }
        device.run(&self.save)
    }

    fn restore(&self, device: &mut Device) -> Result<()> {
        device.run(&self.restore)
    }
}

/// Fisher–Yates shuffle from a host stream.
fn shuffle<T>(stream: &mut HostStream, items: &mut [T]) {
    for i in (1..items.len()).rev() {
        items.swap(i, stream.choose_index(i + 1));
    }
}
