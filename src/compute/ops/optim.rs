//! In-place parameter updates (`shaders/optim.wgsl`): Adam and Polyak averaging.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::{Worker, halfway, in_halves, wide};
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, Tuning, flat, slot};

/// Adam hyper-parameters for one parameter tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// Cosine annealing of the rate over this many steps (torch `CosineAnnealingLR(T_max)`, η_min 0,
    /// stepped after each update): step t uses lr·(1 + cos(π·(t − 1)/T))/2. `None`: constant.
    pub cosine_steps: Option<u32>,
}

impl AdamConfig {
    /// PyTorch's defaults (β 0.9/0.999, ε 1e-8) at learning rate `lr`.
    pub fn new(lr: f32) -> Self {
        AdamConfig { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, cosine_steps: None }
    }

    /// This config with its rate cosine-annealed to 0 over `steps` steps (≥ 1).
    pub fn cosine(self, steps: u32) -> Self {
        AdamConfig { cosine_steps: Some(steps.max(1)), ..self }
    }
}

/// The rate of Adam step t (≥ 1) under a cosine schedule of T steps: lr·(1 + cos(π·(t − 1)/T))/2,
/// in f32 as the shader computes it.
pub fn cosine_lr(lr: f32, t: u32, steps: u32) -> f32 {
    let phase = std::f32::consts::PI * (t.saturating_sub(1) as f32) / steps as f32;
    lr * 0.5 * (1.0 + phase.cos())
}

/// In place on param, m, v (len each), with t = step[0] (u32, already incremented, ≥ 1):
/// m = β1·m + (1−β1)·grad; v = β2·v + (1−β2)·grad²;
/// param −= lr_t · (m / (1 − β1ᵗ)) / (√(v / (1 − β2ᵗ)) + ε), with lr_t = lr, or [`cosine_lr`] when
/// `cosine_steps` T > 0 (the rate follows the device step counter: no host write per step).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Adam {
    pub param: BufferId,
    pub grad: BufferId,
    pub m: BufferId,
    pub v: BufferId,
    pub step: BufferId,
    pub len: u32,
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub cosine_steps: u32,
}

/// In place: `target = (1 − τ)·target + τ·source`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Polyak {
    pub target: BufferId,
    pub source: BufferId,
    pub len: u32,
    pub tau: f32,
}

impl ProgramBuilder<'_> {
    /// One Adam step on `param` (in place), with `step` a u32 counter already incremented this update.
    pub fn adam(
        &mut self,
        param: Tensor,
        grad: Tensor,
        m: Tensor,
        v: Tensor,
        step: Tensor,
        config: AdamConfig,
    ) -> Result<()> {
        const OP: &str = "adam";
        self.check(OP, &[grad], &[param, m, v], DType::F32)?;
        self.check(OP, &[step], &[], DType::U32)?;
        let len = self.same_len(OP, param, grad)?;
        self.same_len(OP, param, m)?;
        self.same_len(OP, param, v)?;
        if param == m || param == v || m == v {
            return Err(
                self.err(OP, format!("param {}, m and v must be three different tensors", self.describe(param)))
            );
        }
        self.push(Kernel::Adam(Adam {
            param: param.id(),
            grad: grad.id(),
            m: m.id(),
            v: v.id(),
            step: step.id(),
            len,
            lr: config.lr,
            beta1: config.beta1,
            beta2: config.beta2,
            eps: config.eps,
            cosine_steps: config.cosine_steps.unwrap_or(0),
        }));
        Ok(())
    }

    /// `target = (1 − τ)·target + τ·source`.
    pub fn polyak(&mut self, target: Tensor, source: Tensor, tau: f32) -> Result<()> {
        const OP: &str = "polyak";
        self.check(OP, &[source], &[target], DType::F32)?;
        let len = self.same_len(OP, target, source)?;
        self.push(Kernel::Polyak(Polyak { target: target.id(), source: source.id(), len, tau }));
        Ok(())
    }
}

impl KernelOp for Adam {
    fn execute(&self, worker: &mut Worker) {
        let Adam { param, grad, m, v, step, len, lr, beta1, beta2, eps, cosine_steps } = *self;
        let t = worker.words(step)[0];
        let lr = if cosine_steps > 0 { cosine_lr(lr, t, cosine_steps) } else { lr };
        let (bc1, bc2) = (1.0 - beta1.powi(t as i32), 1.0 - beta2.powi(t as i32));
        worker.with_outputs([param, m, v], |w, [ps, ms, vs]| {
            let g = w.floats(grad);
            let len = len as usize;
            let update = |ps: &mut [f32], ms: &mut [f32], vs: &mut [f32], g: &[f32]| {
                for (((p, m), v), &g) in ps.iter_mut().zip(ms).zip(vs).zip(g) {
                    *m = beta1 * *m + (1.0 - beta1) * g;
                    *v = beta2 * *v + (1.0 - beta2) * g * g;
                    *p -= lr * (*m / bc1) / ((*v / bc2).sqrt() + eps);
                }
            };
            let (ps, ms, vs, g) = (&mut ps[..len], &mut ms[..len], &mut vs[..len], &g[..len]);
            match halfway(len, 1, len) {
                None => wide(|| update(ps, ms, vs, g)),
                Some(at) => {
                    let ((p0, p1), (m0, m1), (v0, v1)) =
                        (ps.split_at_mut(at), ms.split_at_mut(at), vs.split_at_mut(at));
                    rayon::join(|| wide(|| update(p0, m0, v0, &g[..at])), || wide(|| update(p1, m1, v1, &g[at..])));
                }
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Adam { param, grad, m, v, step, len, lr, beta1, beta2, eps, cosine_steps } = *self;
        let params = AdamParams { len, lr, beta1, beta2, eps, cosine_steps, _pad: [0; 2] };
        flat(Entry::Adam, params, vec![slot(grad), slot(step), slot(param), slot(m), slot(v)], len, tuning)
    }
}

impl KernelOp for Polyak {
    fn execute(&self, worker: &mut Worker) {
        let Polyak { target, source, len, tau } = *self;
        worker.with_outputs([target], |w, [t]| {
            let s = w.floats(source);
            in_halves(&mut t[..len as usize], 1, len as usize, |t, start| {
                t.iter_mut().zip(&s[start..]).for_each(|(t, &s)| *t = (1.0 - tau) * *t + tau * s);
            });
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Polyak { target, source, len, tau } = *self;
        flat(Entry::Polyak, PolyakParams { len, tau, _pad: [0; 2] }, vec![slot(source), slot(target)], len, tuning)
    }
}

// Params structs: field for field the WGSL structs of the same name in `shaders/optim.wgsl`.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct AdamParams {
    len: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    cosine_steps: u32,
    _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct PolyakParams {
    len: u32,
    tau: f32,
    _pad: [u32; 2],
}
