//! The policy head and loss kernels (`shaders/losses.wgsl`): the tanh-Gaussian sample with its
//! log-probability, the soft clamp between learned bounds, the Gaussian negative log-likelihood,
//! the log-likelihood of a Gaussian with a state-independent log-std (IQL's and PEX's policies),
//! and their gradients.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::{Worker, sigmoid, softplus, store};
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{Accumulate, BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, Tuning, flat, optional_input, slot};

/// head: (rows, 2·cols) = [mean | raw log-std], noise ε: (rows, cols). With
/// ls = clamp(raw, ls_min, ls_max), u = mean + e^ls·ε, the kernel writes action = tanh(u)
/// (rows, cols) and log_prob (rows) = Σ_j [−ε²/2 − ls − ln(2π)/2 − ln(1 − action² + 1e-6)],
/// with 1 − action² computed as sech²(u) = 4e^{−2|u|}/(1 + e^{−2|u|})² (1 − tanh² in f32 rounds
/// to 0 once |u| > 9; the backward uses the same form).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TanhGaussian {
    pub head: BufferId,
    pub noise: BufferId,
    pub action: BufferId,
    pub log_prob: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub ls_min: f32,
    pub ls_max: f32,
}

/// Gradient of `TanhGaussian` w.r.t. `head` given upstream gradients of the action (rows, cols)
/// and/or of the log-probability (rows); an absent one counts as zero. The clamp passes
/// gradient only strictly inside (ls_min, ls_max).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TanhGaussianBackward {
    pub head: BufferId,
    pub noise: BufferId,
    pub action: BufferId,
    pub d_action: Option<BufferId>,
    pub d_log_prob: Option<BufferId>,
    pub d_head: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub ls_min: f32,
    pub ls_max: f32,
    pub accumulate: Accumulate,
}

/// x: (rows, cols), lo/hi: (cols). `t = hi − softplus(hi − x)`, `y = lo + softplus(t − lo)`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SoftClamp {
    pub x: BufferId,
    pub lo: BufferId,
    pub hi: BufferId,
    pub y: BufferId,
    pub rows: u32,
    pub cols: u32,
}

/// Gradients of `SoftClamp`: dx (rows, cols) elementwise; dlo, dhi (cols) summed over rows in
/// increasing order.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SoftClampBackward {
    pub x: BufferId,
    pub lo: BufferId,
    pub hi: BufferId,
    pub dy: BufferId,
    pub dx: BufferId,
    pub dlo: BufferId,
    pub dhi: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub accumulate: Accumulate,
}

/// Elementwise `loss[i] = (mean[i] − target[i % target_len])² · e^{−logvar[i]} + logvar[i]`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GaussianNll {
    pub mean: BufferId,
    pub logvar: BufferId,
    pub target: BufferId,
    pub loss: BufferId,
    pub len: u32,
    pub target_len: u32,
}

/// Gradients of `GaussianNll` given `d_loss[i % d_loss_len]`:
/// dmean = 2(mean − target)e^{−logvar}·g, dlogvar = (1 − (mean − target)²e^{−logvar})·g.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GaussianNllBackward {
    pub mean: BufferId,
    pub logvar: BufferId,
    pub target: BufferId,
    pub d_loss: BufferId,
    pub d_mean: BufferId,
    pub d_logvar: BufferId,
    pub len: u32,
    pub target_len: u32,
    pub d_loss_len: u32,
    pub accumulate: Accumulate,
}

/// mean (rows, cols), log_std (cols), action (rows, cols). With ls = clamp(log_std, ls_min, ls_max)
/// and σ = e^ls, `log_prob (rows) = Σ_j [−(a − μ)²/(2σ²) − ls − ln(2π)/2]`, j increasing: the
/// log-density of unsquashed samples of a diagonal Gaussian whose std is one parameter per action
/// dimension (not a head output).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GaussianLogProb {
    pub mean: BufferId,
    pub log_std: BufferId,
    pub action: BufferId,
    pub log_prob: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub ls_min: f32,
    pub ls_max: f32,
}

/// Gradients of `GaussianLogProb` given d_log_prob (rows): d_mean (rows, cols) = g·(a − μ)/σ²,
/// d_log_std (cols) = Σ_r g_r·((a − μ)²/σ² − 1), rows summed in increasing order, zero where the
/// clamp is active (log_std outside (ls_min, ls_max)).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GaussianLogProbBackward {
    pub mean: BufferId,
    pub log_std: BufferId,
    pub action: BufferId,
    pub d_log_prob: BufferId,
    pub d_mean: BufferId,
    pub d_log_std: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub ls_min: f32,
    pub ls_max: f32,
    pub accumulate: Accumulate,
}

impl ProgramBuilder<'_> {
    fn gaussian_dims(
        &self,
        op: &str,
        head: Tensor,
        noise: Tensor,
        action: Tensor,
        log_prob: Tensor,
    ) -> Result<(u32, u32)> {
        let (rows, two_cols) = self.rows_cols(head);
        let cols = two_cols / 2;
        if two_cols % 2 != 0
            || self.rows_cols(noise) != (rows, cols)
            || self.rows_cols(action) != (rows, cols)
            || self.len(log_prob) != rows
        {
            return Err(self.err(
                op,
                format!(
                    "head {}, noise {}, action {}, log_prob {}: expected head (R, 2A) = [mean | log-std], noise and action (R, A), log_prob (R)",
                    self.describe(head),
                    self.describe(noise),
                    self.describe(action),
                    self.describe(log_prob)
                ),
            ));
        }
        Ok((rows as u32, cols as u32))
    }

    /// Tanh-Gaussian sample with reparameterisation: action = tanh(mean + e^clamp(ls)·noise) and its log-probability.
    pub fn tanh_gaussian(
        &mut self,
        head: Tensor,
        noise: Tensor,
        action: Tensor,
        log_prob: Tensor,
        ls_min: f32,
        ls_max: f32,
    ) -> Result<()> {
        const OP: &str = "tanh_gaussian";
        self.check(OP, &[head, noise], &[action, log_prob], DType::F32)?;
        let (rows, cols) = self.gaussian_dims(OP, head, noise, action, log_prob)?;
        self.push(Kernel::TanhGaussian(TanhGaussian {
            head: head.id(),
            noise: noise.id(),
            action: action.id(),
            log_prob: log_prob.id(),
            rows,
            cols,
            ls_min,
            ls_max,
        }));
        Ok(())
    }

    /// Gradient of `tanh_gaussian` w.r.t. the head, from upstream gradients of action and/or log-prob.
    #[allow(clippy::too_many_arguments)]
    pub fn tanh_gaussian_backward(
        &mut self,
        head: Tensor,
        noise: Tensor,
        action: Tensor,
        log_prob_shape: Tensor,
        d_action: Option<Tensor>,
        d_log_prob: Option<Tensor>,
        d_head: Tensor,
        ls_min: f32,
        ls_max: f32,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "tanh_gaussian_backward";
        let inputs: Vec<Tensor> =
            [Some(head), Some(noise), Some(action), d_action, d_log_prob].into_iter().flatten().collect();
        self.check(OP, &inputs, &[d_head], DType::F32)?;
        let (rows, cols) = self.gaussian_dims(OP, head, noise, action, log_prob_shape)?;
        self.same_len(OP, head, d_head)?;
        if let Some(da) = d_action {
            self.same_len(OP, action, da)?;
        }
        if let Some(dl) = d_log_prob {
            self.same_len(OP, log_prob_shape, dl)?;
        }
        if d_action.is_none() && d_log_prob.is_none() {
            return Err(self.err(OP, "needs d_action, d_log_prob or both".into()));
        }
        self.push(Kernel::TanhGaussianBackward(TanhGaussianBackward {
            head: head.id(),
            noise: noise.id(),
            action: action.id(),
            d_action: d_action.map(Tensor::id),
            d_log_prob: d_log_prob.map(Tensor::id),
            d_head: d_head.id(),
            rows,
            cols,
            ls_min,
            ls_max,
            accumulate,
        }));
        Ok(())
    }

    fn clamp_dims(&self, op: &str, x: Tensor, lo: Tensor, hi: Tensor) -> Result<(u32, u32)> {
        let (rows, cols) = self.rows_cols(x);
        if self.len(lo) != cols || self.len(hi) != cols {
            return Err(self.err(
                op,
                format!(
                    "bounds {} and {} must have one value per column of {}",
                    self.describe(lo),
                    self.describe(hi),
                    self.describe(x)
                ),
            ));
        }
        Ok((rows as u32, cols as u32))
    }

    /// Soft clamp between learnable per-column bounds (softplus form).
    pub fn soft_clamp(&mut self, x: Tensor, lo: Tensor, hi: Tensor, y: Tensor) -> Result<()> {
        const OP: &str = "soft_clamp";
        self.check(OP, &[x, lo, hi], &[y], DType::F32)?;
        let (rows, cols) = self.clamp_dims(OP, x, lo, hi)?;
        self.same_len(OP, x, y)?;
        self.push(Kernel::SoftClamp(SoftClamp { x: x.id(), lo: lo.id(), hi: hi.id(), y: y.id(), rows, cols }));
        Ok(())
    }

    /// Gradients of `soft_clamp` w.r.t. x and both bounds.
    #[allow(clippy::too_many_arguments)]
    pub fn soft_clamp_backward(
        &mut self,
        x: Tensor,
        lo: Tensor,
        hi: Tensor,
        dy: Tensor,
        dx: Tensor,
        dlo: Tensor,
        dhi: Tensor,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "soft_clamp_backward";
        self.check(OP, &[x, lo, hi, dy], &[dx, dlo, dhi], DType::F32)?;
        let (rows, cols) = self.clamp_dims(OP, x, lo, hi)?;
        self.same_len(OP, x, dy)?;
        self.same_len(OP, x, dx)?;
        self.same_len(OP, lo, dlo)?;
        self.same_len(OP, hi, dhi)?;
        self.push(Kernel::SoftClampBackward(SoftClampBackward {
            x: x.id(),
            lo: lo.id(),
            hi: hi.id(),
            dy: dy.id(),
            dx: dx.id(),
            dlo: dlo.id(),
            dhi: dhi.id(),
            rows,
            cols,
            accumulate,
        }));
        Ok(())
    }

    fn trailing_len(&self, op: &str, operand: Tensor, full: Tensor) -> Result<u32> {
        let (l, n) = (self.len(operand), self.len(full));
        if l == n || (l > 0 && n % l == 0 && self.shape(full).ends_with(self.shape(operand))) || l == 1 {
            Ok(l as u32)
        } else {
            Err(self.err(
                op,
                format!(
                    "{} must match {}, a trailing block of its shape, or be a scalar",
                    self.describe(operand),
                    self.describe(full)
                ),
            ))
        }
    }

    /// Elementwise Gaussian negative log-likelihood (without constants) with learned log-variance.
    pub fn gaussian_nll(&mut self, mean: Tensor, logvar: Tensor, target: Tensor, loss: Tensor) -> Result<()> {
        const OP: &str = "gaussian_nll";
        self.check(OP, &[mean, logvar, target], &[loss], DType::F32)?;
        let len = self.same_len(OP, mean, logvar)?;
        self.same_len(OP, mean, loss)?;
        let target_len = self.trailing_len(OP, target, mean)?;
        self.push(Kernel::GaussianNll(GaussianNll {
            mean: mean.id(),
            logvar: logvar.id(),
            target: target.id(),
            loss: loss.id(),
            len,
            target_len,
        }));
        Ok(())
    }

    /// Gradients of `gaussian_nll` w.r.t. mean and log-variance.
    #[allow(clippy::too_many_arguments)]
    pub fn gaussian_nll_backward(
        &mut self,
        mean: Tensor,
        logvar: Tensor,
        target: Tensor,
        d_loss: Tensor,
        d_mean: Tensor,
        d_logvar: Tensor,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "gaussian_nll_backward";
        self.check(OP, &[mean, logvar, target, d_loss], &[d_mean, d_logvar], DType::F32)?;
        let len = self.same_len(OP, mean, logvar)?;
        self.same_len(OP, mean, d_mean)?;
        self.same_len(OP, mean, d_logvar)?;
        let target_len = self.trailing_len(OP, target, mean)?;
        let d_loss_len = self.trailing_len(OP, d_loss, mean)?;
        self.push(Kernel::GaussianNllBackward(GaussianNllBackward {
            mean: mean.id(),
            logvar: logvar.id(),
            target: target.id(),
            d_loss: d_loss.id(),
            d_mean: d_mean.id(),
            d_logvar: d_logvar.id(),
            len,
            target_len,
            d_loss_len,
            accumulate,
        }));
        Ok(())
    }
}

impl ProgramBuilder<'_> {
    fn log_prob_dims(
        &self,
        op: &str,
        mean: Tensor,
        log_std: Tensor,
        action: Tensor,
        log_prob: Tensor,
    ) -> Result<(u32, u32)> {
        let (rows, cols) = self.rows_cols(mean);
        if self.len(log_std) != cols || self.rows_cols(action) != (rows, cols) || self.len(log_prob) != rows {
            return Err(self.err(
                op,
                format!(
                    "mean {}, log_std {}, action {}, log_prob {}: expected mean and action (R, A), log_std (A), log_prob (R)",
                    self.describe(mean),
                    self.describe(log_std),
                    self.describe(action),
                    self.describe(log_prob)
                ),
            ));
        }
        Ok((rows as u32, cols as u32))
    }

    /// Log-density of `action` under N(mean, e^{2·clamp(log_std)}) per row, log_std shared by all rows.
    pub fn gaussian_log_prob(
        &mut self,
        mean: Tensor,
        log_std: Tensor,
        action: Tensor,
        log_prob: Tensor,
        (ls_min, ls_max): (f32, f32),
    ) -> Result<()> {
        const OP: &str = "gaussian_log_prob";
        self.check(OP, &[mean, log_std, action], &[log_prob], DType::F32)?;
        let (rows, cols) = self.log_prob_dims(OP, mean, log_std, action, log_prob)?;
        self.push(Kernel::GaussianLogProb(GaussianLogProb {
            mean: mean.id(),
            log_std: log_std.id(),
            action: action.id(),
            log_prob: log_prob.id(),
            rows,
            cols,
            ls_min,
            ls_max,
        }));
        Ok(())
    }

    /// Gradients of `gaussian_log_prob` w.r.t. mean and log_std (the action gets none).
    #[allow(clippy::too_many_arguments)]
    pub fn gaussian_log_prob_backward(
        &mut self,
        mean: Tensor,
        log_std: Tensor,
        action: Tensor,
        d_log_prob: Tensor,
        d_mean: Tensor,
        d_log_std: Tensor,
        (ls_min, ls_max): (f32, f32),
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "gaussian_log_prob_backward";
        self.check(OP, &[mean, log_std, action, d_log_prob], &[d_mean, d_log_std], DType::F32)?;
        let (rows, cols) = self.log_prob_dims(OP, mean, log_std, action, d_log_prob)?;
        self.same_len(OP, mean, d_mean)?;
        self.same_len(OP, log_std, d_log_std)?;
        self.push(Kernel::GaussianLogProbBackward(GaussianLogProbBackward {
            mean: mean.id(),
            log_std: log_std.id(),
            action: action.id(),
            d_log_prob: d_log_prob.id(),
            d_mean: d_mean.id(),
            d_log_std: d_log_std.id(),
            rows,
            cols,
            ls_min,
            ls_max,
            accumulate,
        }));
        Ok(())
    }
}

impl KernelOp for GaussianLogProb {
    fn execute(&self, worker: &mut Worker) {
        let GaussianLogProb { mean, log_std, action, log_prob, rows, cols, ls_min, ls_max } = *self;
        worker.with_outputs([log_prob], |w, [lp]| {
            let (m, ls, a, c) = (w.floats(mean), w.floats(log_std), w.floats(action), cols as usize);
            for r in 0..rows as usize {
                let mut sum = 0.0f32;
                for j in 0..c {
                    let l = ls[j].clamp(ls_min, ls_max);
                    let z = (a[r * c + j] - m[r * c + j]) * (-l).exp();
                    sum += -0.5 * z * z - l - HALF_LN_TAU;
                }
                lp[r] = sum;
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let GaussianLogProb { mean, log_std, action, log_prob, rows, cols, ls_min, ls_max } = *self;
        let params = TanhGaussianParams { rows, cols, ls_min, ls_max, flags: 0, accumulate: 0, _pad: [0; 2] };
        flat(
            Entry::GaussianLogProb,
            params,
            vec![slot(mean), slot(log_std), slot(action), slot(log_prob)],
            rows,
            tuning,
        )
    }
}

impl KernelOp for GaussianLogProbBackward {
    fn execute(&self, worker: &mut Worker) {
        let GaussianLogProbBackward {
            mean,
            log_std,
            action,
            d_log_prob,
            d_mean,
            d_log_std,
            rows,
            cols,
            ls_min,
            ls_max,
            accumulate,
        } = *self;
        worker.with_outputs([d_mean, d_log_std], |w, [dm, dls]| {
            let (m, ls, a, g) = (w.floats(mean), w.floats(log_std), w.floats(action), w.floats(d_log_prob));
            let c = cols as usize;
            for j in 0..c {
                let l = ls[j].clamp(ls_min, ls_max);
                let inv_std = (-l).exp();
                let mut sum = 0.0f32;
                for r in 0..rows as usize {
                    let z = (a[r * c + j] - m[r * c + j]) * inv_std;
                    store(&mut dm[r * c + j], g[r] * z * inv_std, accumulate);
                    sum += g[r] * (z * z - 1.0);
                }
                let inside = ls[j] > ls_min && ls[j] < ls_max;
                store(&mut dls[j], if inside { sum } else { 0.0 }, accumulate);
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let k = self;
        let params = TanhGaussianParams {
            rows: k.rows,
            cols: k.cols,
            ls_min: k.ls_min,
            ls_max: k.ls_max,
            flags: 0,
            accumulate: k.accumulate.into(),
            _pad: [0; 2],
        };
        let slots =
            vec![slot(k.mean), slot(k.log_std), slot(k.action), slot(k.d_log_prob), slot(k.d_mean), slot(k.d_log_std)];
        // One invocation per element of d_mean, then one per column for d_log_std.
        flat(Entry::GaussianLogProbBackward, params, slots, k.rows * k.cols + k.cols, tuning)
    }
}

impl KernelOp for TanhGaussian {
    fn execute(&self, worker: &mut Worker) {
        let TanhGaussian { head, noise, action, log_prob, rows, cols, ls_min, ls_max } = *self;
        worker.with_outputs([action, log_prob], |w, [a, lp]| {
            let (h, e, c) = (w.floats(head), w.floats(noise), cols as usize);
            for r in 0..rows as usize {
                let mut sum = 0.0f32;
                for j in 0..c {
                    let mean = h[r * 2 * c + j];
                    let ls = h[r * 2 * c + c + j].clamp(ls_min, ls_max);
                    let eps = e[r * c + j];
                    let u = mean + ls.exp() * eps;
                    a[r * c + j] = u.tanh();
                    sum += -0.5 * eps * eps - ls - HALF_LN_TAU - (one_minus_tanh_squared(u) + TANH_EPS).ln();
                }
                lp[r] = sum;
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let TanhGaussian { head, noise, action, log_prob, rows, cols, ls_min, ls_max } = *self;
        let params = TanhGaussianParams { rows, cols, ls_min, ls_max, flags: 0, accumulate: 0, _pad: [0; 2] };
        flat(Entry::TanhGaussian, params, vec![slot(head), slot(noise), slot(action), slot(log_prob)], rows, tuning)
    }
}

impl KernelOp for TanhGaussianBackward {
    fn execute(&self, worker: &mut Worker) {
        let TanhGaussianBackward {
            head,
            noise,
            action,
            d_action,
            d_log_prob,
            d_head,
            rows,
            cols,
            ls_min,
            ls_max,
            accumulate,
        } = *self;
        worker.with_outputs([d_head], |w, [dh]| {
            let (h, e, a) = (w.floats(head), w.floats(noise), w.floats(action));
            let (da, dl) = (d_action.map(|t| w.floats(t)), d_log_prob.map(|t| w.floats(t)));
            let c = cols as usize;
            for r in 0..rows as usize {
                let g_lp = dl.map_or(0.0, |dl| dl[r]);
                for j in 0..c {
                    let raw = h[r * 2 * c + c + j];
                    let ls = raw.clamp(ls_min, ls_max);
                    let (eps, t) = (e[r * c + j], a[r * c + j]);
                    let g_a = da.map_or(0.0, |da| da[r * c + j]);
                    let one_minus = one_minus_tanh_squared(h[r * 2 * c + j] + ls.exp() * eps);
                    // d/du of −ln(1 − tanh²u + ε) = 2t(1 − t²)/(1 − t² + ε)
                    let du = g_a * one_minus + g_lp * 2.0 * t * one_minus / (one_minus + TANH_EPS);
                    let inside = raw > ls_min && raw < ls_max;
                    let dls = if inside { du * eps * ls.exp() - g_lp } else { 0.0 };
                    store(&mut dh[r * 2 * c + j], du, accumulate);
                    store(&mut dh[r * 2 * c + c + j], dls, accumulate);
                }
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let k = self;
        let params = TanhGaussianParams {
            rows: k.rows,
            cols: k.cols,
            ls_min: k.ls_min,
            ls_max: k.ls_max,
            flags: u32::from(k.d_action.is_some()) | (u32::from(k.d_log_prob.is_some()) << 1),
            accumulate: k.accumulate.into(),
            _pad: [0; 2],
        };
        let slots = vec![
            slot(k.head),
            slot(k.noise),
            slot(k.action),
            optional_input(k.d_action),
            optional_input(k.d_log_prob),
            slot(k.d_head),
        ];
        flat(Entry::TanhGaussianBackward, params, slots, k.rows * k.cols, tuning)
    }
}

impl KernelOp for SoftClamp {
    fn execute(&self, worker: &mut Worker) {
        let SoftClamp { x, lo, hi, y, rows, cols } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (xs, l, h, c) = (w.floats(x), w.floats(lo), w.floats(hi), cols as usize);
            for i in 0..(rows as usize * c) {
                let (lo, hi) = (l[i % c], h[i % c]);
                let t = hi - softplus(hi - xs[i]);
                ys[i] = lo + softplus(t - lo);
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let SoftClamp { x, lo, hi, y, rows, cols } = *self;
        let params = SoftClampParams { rows, cols, accumulate: 0, _pad: 0 };
        flat(Entry::SoftClamp, params, vec![slot(x), slot(lo), slot(hi), slot(y)], rows * cols, tuning)
    }
}

impl KernelOp for SoftClampBackward {
    fn execute(&self, worker: &mut Worker) {
        let SoftClampBackward { x, lo, hi, dy, dx, dlo, dhi, rows, cols, accumulate } = *self;
        worker.with_outputs([dx, dlo, dhi], |w, [dxs, dls, dhs]| {
            let (xs, l, h, g) = (w.floats(x), w.floats(lo), w.floats(hi), w.floats(dy));
            let c = cols as usize;
            for j in 0..c {
                let (mut sum_lo, mut sum_hi) = (0.0f32, 0.0f32);
                for r in 0..rows as usize {
                    let i = r * c + j;
                    let (dxv, dlov, dhiv) = soft_clamp_grads(xs[i], l[j], h[j], g[i]);
                    store(&mut dxs[i], dxv, accumulate);
                    sum_lo += dlov;
                    sum_hi += dhiv;
                }
                store(&mut dls[j], sum_lo, accumulate);
                store(&mut dhs[j], sum_hi, accumulate);
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let SoftClampBackward { x, lo, hi, dy, dx, dlo, dhi, rows, cols, accumulate } = *self;
        let params = SoftClampParams { rows, cols, accumulate: accumulate.into(), _pad: 0 };
        let slots = vec![slot(x), slot(lo), slot(hi), slot(dy), slot(dx), slot(dlo), slot(dhi)];
        flat(Entry::SoftClampBackward, params, slots, cols, tuning)
    }
}

impl KernelOp for GaussianNll {
    fn execute(&self, worker: &mut Worker) {
        let GaussianNll { mean, logvar, target, loss, len, target_len } = *self;
        worker.with_outputs([loss], |w, [ls]| {
            let (m, lv, t) = (w.floats(mean), w.floats(logvar), w.floats(target));
            for i in 0..len as usize {
                let diff = m[i] - t[i % target_len as usize];
                ls[i] = diff * diff * (-lv[i]).exp() + lv[i];
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let GaussianNll { mean, logvar, target, loss, len, target_len } = *self;
        let params = NllParams { len, target_len, d_loss_len: 1, accumulate: 0 };
        flat(Entry::GaussianNll, params, vec![slot(mean), slot(logvar), slot(target), slot(loss)], len, tuning)
    }
}

impl KernelOp for GaussianNllBackward {
    fn execute(&self, worker: &mut Worker) {
        let GaussianNllBackward {
            mean,
            logvar,
            target,
            d_loss,
            d_mean,
            d_logvar,
            len,
            target_len,
            d_loss_len,
            accumulate,
        } = *self;
        worker.with_outputs([d_mean, d_logvar], |w, [dm, dlv]| {
            let (m, lv, t, g) = (w.floats(mean), w.floats(logvar), w.floats(target), w.floats(d_loss));
            for i in 0..len as usize {
                let diff = m[i] - t[i % target_len as usize];
                let inv_var = (-lv[i]).exp();
                let up = g[i % d_loss_len as usize];
                store(&mut dm[i], 2.0 * diff * inv_var * up, accumulate);
                store(&mut dlv[i], (1.0 - diff * diff * inv_var) * up, accumulate);
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let k = self;
        let params = NllParams {
            len: k.len,
            target_len: k.target_len,
            d_loss_len: k.d_loss_len,
            accumulate: k.accumulate.into(),
        };
        let slots =
            vec![slot(k.mean), slot(k.logvar), slot(k.target), slot(k.d_loss), slot(k.d_mean), slot(k.d_logvar)];
        flat(Entry::GaussianNllBackward, params, slots, k.len, tuning)
    }
}

/// ln(2π)/2, the Gaussian log-density constant per dimension.
const HALF_LN_TAU: f32 = 0.918_938_5;
/// The ε inside ln(1 − tanh² + ε) of the tanh-Gaussian log-probability (SPEC §5.1).
const TANH_EPS: f32 = 1e-6;

/// 1 − tanh²(u) = 4e^{−2|u|}/(1 + e^{−2|u|})², exact where 1 − tanh(u)² in f32 rounds to 0.
fn one_minus_tanh_squared(u: f32) -> f32 {
    let e = (-2.0 * u.abs()).exp();
    4.0 * e / ((1.0 + e) * (1.0 + e))
}

/// (dx, dlo, dhi) of `y = lo + softplus(hi − softplus(hi − x) − lo)` times the upstream gradient.
fn soft_clamp_grads(x: f32, lo: f32, hi: f32, dy: f32) -> (f32, f32, f32) {
    let t = hi - softplus(hi - x);
    let s_outer = sigmoid(t - lo); // dy/dt
    let s_inner = sigmoid(hi - x); // dt/dx; dt/dhi = 1 − s_inner
    let dt = dy * s_outer;
    (dt * s_inner, dy * (1.0 - s_outer), dt * (1.0 - s_inner))
}

// Params structs: field for field the WGSL structs of the same name in `shaders/losses.wgsl`.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct TanhGaussianParams {
    rows: u32,
    cols: u32,
    ls_min: f32,
    ls_max: f32,
    flags: u32,
    accumulate: u32,
    _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct SoftClampParams {
    rows: u32,
    cols: u32,
    accumulate: u32,
    _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct NllParams {
    len: u32,
    target_len: u32,
    d_loss_len: u32,
    accumulate: u32,
}
