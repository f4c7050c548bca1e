//! Model rollouts (SPEC §5.3): the imagination step of the trained ensemble (one device program per
//! `rollout_chunk` rows: the elites' weights gathered on the device, one elite picked per row, the
//! next state and reward sampled from its Gaussian, termination by the task's rule) and the
//! `rollout_length`-step rollouts from dataset states that fill COMBO's model buffer. Actions come
//! from an `ActionSource` the caller provides (uniform noise, ReLCE's default, or a policy).

use serde::Serialize;

use crate::algo::combo::dynamics::EnsembleDynamics;
use crate::algo::combo::termination::is_terminal;
use crate::algo::replay::Transitions;
use crate::compute::rng::HostStream;
use crate::compute::{Accumulate, BinaryOp, Device, Distribution, Program, Tensor, UnaryOp};
use crate::env::Task;
use crate::run::signal;
use crate::{Error, Result};

/// Where rollout actions come from: uniform noise (ReLCE's default) or a policy the caller wraps.
pub trait ActionSource {
    /// Actions for `obs` (rows × obs_dim), rows × act_dim values.
    fn actions(&mut self, device: &mut Device, obs: &[f32], rows: usize) -> Result<Vec<f32>>;
}

/// U(−1, 1)^act_dim actions from a named host stream (`uniform_rollout = True`).
#[derive(Clone, Debug)]
pub struct UniformActions {
    pub stream: HostStream,
    pub act_dim: usize,
}

impl UniformActions {
    pub fn new(seed: u64, stream: &str, act_dim: usize) -> Self {
        UniformActions { stream: HostStream::new(seed, stream), act_dim }
    }
}

impl ActionSource for UniformActions {
    fn actions(&mut self, _device: &mut Device, _obs: &[f32], rows: usize) -> Result<Vec<f32>> {
        Ok((0..rows * self.act_dim).map(|_| self.stream.uniform(-1.0, 1.0)).collect())
    }
}

/// One imagined step of `rows` rows.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutput {
    pub next_obs: Vec<f32>,
    pub reward: Vec<f32>,
    pub terminated: Vec<bool>,
}

/// Counts of one rollout.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RolloutStats {
    /// Rows alive at the start of each step that ran.
    pub rows_per_step: Vec<usize>,
    /// Rows that terminated, over all steps.
    pub terminated: usize,
    /// Mean imagined reward over all stored transitions.
    pub mean_reward: f32,
}

/// The imagination program for `rollout_chunk` rows, built at the first step.
pub(super) struct Imagination {
    rows: usize,
    obs: Tensor,
    action: Tensor,
    /// u32, one per parameter: the ensemble rows (`Mlp::member_rows` of the elites) the program
    /// gathers into its own elites-only MLP first, so that the non-elites are not evaluated.
    elite_rows: Vec<Tensor>,
    /// u32 (rows): j·rows + row, the row of the (elites·rows, 2·out) head each row takes (elite j).
    pick: Tensor,
    /// (rows, out): [s' | r] sampled.
    out: Tensor,
    program: Program,
}

impl EnsembleDynamics {
    fn build_imagination(&self, device: &mut Device) -> Result<Imagination> {
        let (o, a, d) = (self.config.obs_dim, self.config.act_dim, self.config.out_dim());
        let rows = self.config.spec.rollout_chunk;
        let label = format!("{}.imagine", self.name);
        let mut t = |name: &str, shape: &[usize]| device.tensor(&format!("{label}.{name}"), shape);
        let (obs, action, x, centred, xn) = (
            t("obs", &[rows, o])?,
            t("action", &[rows, a])?,
            t("x", &[rows, o + a])?,
            t("centred", &[rows, o + a])?,
            t("xn", &[rows, o + a])?,
        );
        let (head, mean, raw, logvar, half, std) = (
            t("head", &[rows, 2 * d])?,
            t("mean", &[rows, d])?,
            t("raw_logvar", &[rows, d])?,
            t("logvar", &[rows, d])?,
            t("half_logvar", &[rows, d])?,
            t("std", &[rows, d])?,
        );
        let (noise, scaled, sample, s_pad, out) = (
            t("noise", &[rows, d])?,
            t("scaled", &[rows, d])?,
            t("sample", &[rows, d])?,
            t("s_pad", &[rows, d])?,
            t("out", &[rows, d])?,
        );
        let pick = device.tensor_u32(&format!("{label}.pick"), &[rows])?;
        let elite_mlp = self.mlp.members_like(device, &format!("{label}.elites"), self.elites.len())?;
        let elite_rows = (self.mlp.member_rows(&self.elites).iter().enumerate())
            .map(|(k, rows)| device.tensor_u32(&format!("{label}.elite_rows{k}"), &[rows.len()]))
            .collect::<Result<Vec<_>>>()?;
        let acts = elite_mlp.inference_activations(device, &label, xn, rows)?;
        let (seed, stream, counter) = (self.seed, format!("{}.rollout.noise", self.name), self.noise_counter);
        let program = device.program(&label, |b| {
            // The elites' current weights: training, loading and tests change them and the elite list.
            self.mlp.record_copy_members(b, &elite_rows, &elite_mlp)?;
            b.copy_columns(obs, 0, x, 0, o, Accumulate::Overwrite)?;
            b.copy_columns(action, 0, x, o, a, Accumulate::Overwrite)?;
            b.binary(x, self.scaler_mean, centred, BinaryOp::Sub, 1.0, Accumulate::Overwrite)?;
            b.binary(centred, self.scaler_std, xn, BinaryOp::Div, 1.0, Accumulate::Overwrite)?;
            elite_mlp.forward(b, &acts)?;
            // Every elite predicts; each row keeps its chosen elite's head before sampling, which
            // draws the same distribution as sampling all elites and choosing after, with 1/E the noise.
            b.gather_rows(acts.output(), pick, head)?;
            b.copy_columns(head, 0, mean, 0, d, Accumulate::Overwrite)?;
            b.copy_columns(head, d, raw, 0, d, Accumulate::Overwrite)?;
            b.soft_clamp(raw, self.min_logvar.value, self.max_logvar.value, logvar)?;
            b.scale(logvar, 0.5, half)?;
            b.unary(half, std, UnaryOp::Exp, 0.0, 0.0, Accumulate::Overwrite)?;
            b.random(noise, counter, seed, &stream, Distribution::Normal { mean: 0.0, std: 1.0 })?;
            b.binary(noise, std, scaled, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            b.binary(mean, scaled, sample, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            // s' = s + Δ: s_pad is [s | 0], its reward column never written.
            b.copy_columns(obs, 0, s_pad, 0, o, Accumulate::Overwrite)?;
            b.binary(sample, s_pad, out, BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            b.increment(counter)
        })?;
        Ok(Imagination { rows, obs, action, elite_rows, pick, out, program })
    }

    /// One imagined step for `obs` (rows × obs_dim) and `action` (rows × act_dim): next observation,
    /// reward (one elite chosen uniformly per row) and termination by `task`'s rule (SPEC §6).
    /// Runs ⌈rows / rollout_chunk⌉ programs, each with one upload and one readback; termination runs
    /// on the host, which has the next observations for dropping terminated rows anyway.
    pub fn step(&mut self, device: &mut Device, task: Task, obs: &[f32], action: &[f32]) -> Result<StepOutput> {
        let (o, a, d) = (self.config.obs_dim, self.config.act_dim, self.config.out_dim());
        let rows = obs.len() / o;
        if obs.len() != rows * o || action.len() != rows * a || task.obs_dim() != o {
            return Err(Error::Input(format!(
                "imagination step: {} obs and {} action values for obs_dim {o}, act_dim {a} (task {} has obs_dim {})",
                obs.len(),
                action.len(),
                task.name(),
                task.obs_dim()
            )));
        }
        if self.imagination.is_none() {
            self.imagination = Some(self.build_imagination(device)?);
        }
        let im = self.imagination.as_ref().expect("built above");
        for (&t, rows) in im.elite_rows.iter().zip(self.mlp.member_rows(&self.elites)) {
            device.write_u32(t, &rows)?;
        }
        let mut result =
            StepOutput { next_obs: Vec::with_capacity(rows * o), reward: Vec::new(), terminated: Vec::new() };
        let mut pick = vec![0u32; im.rows];
        for lo in (0..rows).step_by(im.rows) {
            // A rollout half done cannot be checkpointed (its streams have moved): a signal stops it.
            signal::check(|| format!("a model rollout ({rows} rows)"))?;
            let n = (rows - lo).min(im.rows);
            device.write_at(im.obs, 0, &obs[lo * o..(lo + n) * o])?;
            device.write_at(im.action, 0, &action[lo * a..(lo + n) * a])?;
            // Rows past n keep stale values from the previous chunk; their results are ignored.
            for (r, p) in pick.iter_mut().enumerate().take(n) {
                let elite = self.rollout_stream.choose_index(self.elites.len());
                *p = (elite * im.rows + r) as u32;
            }
            device.write_u32(im.pick, &pick)?;
            device.run(&im.program)?;
            let out = device.read(im.out)?;
            for row in out.chunks_exact(d).take(n) {
                result.next_obs.extend_from_slice(&row[..o]);
                result.reward.push(row[o]);
                result.terminated.push(is_terminal(task, &row[..o]));
            }
        }
        Ok(result)
    }

    /// A model rollout (SPEC §5.3): `rows` start states drawn uniformly from `start_obs` (row-major
    /// observations, e.g. the dataset's), `horizon` steps with actions from `actions`; each step's
    /// transitions are stored, and terminated rows are dropped before the next step.
    pub fn rollout(
        &mut self,
        device: &mut Device,
        task: Task,
        start_obs: &[f32],
        rows: usize,
        horizon: usize,
        actions: &mut dyn ActionSource,
    ) -> Result<(Transitions, RolloutStats)> {
        let o = self.config.obs_dim;
        let available = start_obs.len() / o;
        if available == 0 {
            return Err(Error::Input("rollout: no start states".into()));
        }
        let mut obs: Vec<f32> = (0..rows)
            .flat_map(|_| {
                let i = self.rollout_stream.choose_index(available);
                start_obs[i * o..(i + 1) * o].to_vec()
            })
            .collect();
        let mut out = Transitions::default();
        let mut stats = RolloutStats { rows_per_step: Vec::new(), terminated: 0, mean_reward: 0.0 };
        for _ in 0..horizon {
            let alive = obs.len() / o;
            if alive == 0 {
                break;
            }
            stats.rows_per_step.push(alive);
            let action = actions.actions(device, &obs, alive)?;
            let step = self.step(device, task, &obs, &action)?;
            out.obs.extend_from_slice(&obs);
            out.action.extend_from_slice(&action);
            out.reward.extend_from_slice(&step.reward);
            out.next_obs.extend_from_slice(&step.next_obs);
            out.terminated.extend(step.terminated.iter().map(|&t| if t { 1.0 } else { 0.0 }));
            obs.clear();
            for (row, &done) in step.next_obs.chunks_exact(o).zip(&step.terminated) {
                if done {
                    stats.terminated += 1;
                } else {
                    obs.extend_from_slice(row);
                }
            }
        }
        stats.mean_reward = out.reward.iter().sum::<f32>() / out.len().max(1) as f32;
        Ok((out, stats))
    }
}
