//! The native CPU backend: every `Kernel` in plain f32 Rust. This is the executable definition of
//! each kernel's semantics and the fast choice on machines without a GPU. Loops run in the order
//! `kernel.rs` documents, so results are deterministic.
//!
//! Matrix products go through faer (`private-gemm-x86`: AVX-512 or AVX2 kernels chosen at run
//! time, plus its matrix-vector and rank-1 paths for N = 1 and K = 1) on safe row- or
//! column-major views; every product the program builder records has one unit stride, and a conv is
//! one product of W with its im2col matrix (C_in·K, B·L_out).
//! Two threads at most: a program with a product of at least 2¹⁸ multiply-adds or an element-wise
//! pass over at least 2¹⁵ values runs on a rayon worker. Each such product is split into two halves
//! of its output (rows or columns), each one single-threaded faer product (an even ensemble, such
//! as twin critics, puts half its members on each thread instead), and each such pass
//! (bias and activation after a product, activation gradients, reductions, Adam, Polyak, the
//! convs' im2col copies) into two halves of its outputs;
//! another worker, polling while the program runs, takes the second half. faer computes an element
//! the same way whatever the block it sits in (a test checks it), and a pass computes each value on
//! its own, so the split, and the thread count, never change a value. A program whose tail falls
//! into two groups of kernels that share no buffer either writes (`schedule.rs`) runs the groups
//! side by side, the second on the other worker with its buffers moved into that worker's table;
//! each kernel still sees exactly the inputs it sees in program order.
//! Those passes and Adam are compiled a second time for AVX2+FMA and chosen at run time (`wide`,
//! `EpilogueBlock`, `Map2`): the same arithmetic, eight values per instruction. σ and swish use
//! an inline e^x (`exp`) so that their loops vectorise too.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use faer::linalg::matmul::matmul as matmul_into;
use faer::{Accum, MatMut, MatRef, Par};

use super::backend::Backend;
use super::device::{BackendInfo, DType, KernelTime, TensorInfo};
use super::kernel::{Activation, BinaryOp, Broadcast, BufferId, Distribution, Kernel, Matmul, ReduceOp, UnaryOp};
use super::rng;
use super::schedule::{Fork, plan_fork};
use crate::Result;

/// A compiled program: its kernels, whether any of them shares its work with the other thread
/// (`splits`), and its fork. Either makes it run on rayon's pool.
struct CpuProgram {
    label: String,
    kernels: Vec<Kernel>,
    splits: bool,
    fork: Option<Fork>,
}

pub(crate) struct CpuBackend {
    /// Every buffer lives here between runs; the side worker holds a fork's side buffers while
    /// the fork runs.
    main: Worker,
    side: Worker,
    programs: Vec<CpuProgram>,
    /// While profiling: the runs of each program and the time of each of its kernels.
    profile: Option<Vec<(u64, Vec<Duration>)>>,
}

/// A table of buffers (32-bit words; f32 tensors are viewed through bytemuck) and the conv
/// kernels' scratch: what one thread needs to execute kernels.
#[derive(Default)]
struct Worker {
    buffers: Vec<Vec<u32>>,
    /// The conv kernels' im2col matrices and products, kept between runs so that a step allocates
    /// nothing once the largest conv has run.
    conv_cols: Vec<f32>,
    conv_rows: Vec<f32>,
}

impl CpuBackend {
    pub(crate) fn new() -> Self {
        CpuBackend { main: Worker::default(), side: Worker::default(), programs: Vec::new(), profile: None }
    }
}

impl Worker {
    fn f(&self, id: BufferId) -> &[f32] {
        bytemuck::cast_slice(&self.buffers[id as usize])
    }

    /// Takes an output buffer out of the table so inputs can be borrowed beside it (outputs never
    /// alias inputs); `put` returns it.
    fn take(&mut self, id: BufferId) -> Vec<u32> {
        std::mem::take(&mut self.buffers[id as usize])
    }

    fn put(&mut self, id: BufferId, words: Vec<u32>) {
        self.buffers[id as usize] = words;
    }

    fn execute(&mut self, kernel: &Kernel) {
        match *kernel {
            Kernel::Matmul(ref m) => {
                let mut c = self.take(m.c);
                let mut pre = m.pre.map(|p| self.take(p));
                matmul(
                    m,
                    self.f(m.a),
                    self.f(m.b),
                    m.bias.map(|b| self.f(b)),
                    bytemuck::cast_slice_mut(&mut c),
                    pre.as_mut().map(|p| bytemuck::cast_slice_mut(p)),
                );
                self.put(m.c, c);
                if let (Some(id), Some(p)) = (m.pre, pre) {
                    self.put(id, p);
                }
            }
            Kernel::Unary { x, y, len, op, p0, p1, accumulate } => {
                let mut out = self.take(y);
                let (xs, ys): (&[f32], &mut [f32]) = (self.f(x), bytemuck::cast_slice_mut(&mut out));
                unary_into(&mut ys[..len as usize], xs, op, p0, p1, accumulate);
                self.put(y, out);
            }
            Kernel::Binary { a, b, y, len, op, a_bcast, b_bcast, scale, accumulate } => {
                let mut out = self.take(y);
                let (av, bv, ys): (&[f32], &[f32], &mut [f32]) =
                    (self.f(a), self.f(b), bytemuck::cast_slice_mut(&mut out));
                binary_into(&mut ys[..len as usize], av, bv, (a_bcast, b_bcast), op, scale, accumulate);
                self.put(y, out);
            }
            Kernel::ActivationBackward { dy, saved, dx, len, act, accumulate } => {
                let mut out = self.take(dx);
                let (g, s, d): (&[f32], &[f32], &mut [f32]) =
                    (self.f(dy), self.f(saved), bytemuck::cast_slice_mut(&mut out));
                let d = &mut d[..len as usize];
                match act {
                    Activation::Identity => map2(d, g, s, accumulate, |g, _| g),
                    Activation::Relu => {
                        map2(d, g, s, accumulate, |g, s| g * activation_derivative(Activation::Relu, s))
                    }
                    Activation::Tanh => {
                        map2(d, g, s, accumulate, |g, s| g * activation_derivative(Activation::Tanh, s))
                    }
                    Activation::Swish => {
                        map2(d, g, s, accumulate, |g, s| g * activation_derivative(Activation::Swish, s))
                    }
                }
                self.put(dx, out);
            }
            Kernel::Reduce { x, y, outer, n, inner, op, accumulate } => {
                let mut out = self.take(y);
                let (xs, ys): (&[f32], &mut [f32]) = (self.f(x), bytemuck::cast_slice_mut(&mut out));
                let (n, inner) = (n as usize, inner as usize);
                let ys = &mut ys[..outer as usize * inner];
                in_halves(ys, 1, n * ys.len(), |part, start| reduce_outputs(xs, part, start, n, inner, op, accumulate));
                self.put(y, out);
            }
            Kernel::ReduceBackward { x, y, dy, dx, outer, n, inner, op, accumulate } => {
                let mut out = self.take(dx);
                let (xs, ysv, g, d): (&[f32], &[f32], &[f32], &mut [f32]) =
                    (self.f(x), self.f(y), self.f(dy), bytemuck::cast_slice_mut(&mut out));
                let (n, inner) = (n as usize, inner as usize);
                for o in 0..outer as usize {
                    for j in 0..inner {
                        let up = g[o * inner + j];
                        let chosen = (0..n).find(|&k| xs[(o * n + k) * inner + j] == ysv[o * inner + j]);
                        for k in 0..n {
                            let v = match op {
                                ReduceOp::Sum => up,
                                ReduceOp::Mean => up / n as f32,
                                ReduceOp::Max | ReduceOp::Min => {
                                    if chosen == Some(k) {
                                        up
                                    } else {
                                        0.0
                                    }
                                }
                            };
                            store(&mut d[(o * n + k) * inner + j], v, accumulate);
                        }
                    }
                }
                self.put(dx, out);
            }
            Kernel::Conv1d { x, w, bias, y, pre, batch, c_in, c_out, len_in, kernel, act } => {
                let mut out = self.take(y);
                let mut pre_out = pre.map(|p| self.take(p));
                let ys: &mut [f32] = bytemuck::cast_slice_mut(&mut out);
                let conv = ConvDims::new(batch, c_in, c_out, len_in, kernel);
                // One product over every output position: W times the im2col matrix (columns
                // (b, t)), then (o, b, t) → (b, o, t).
                let buffers = &self.buffers;
                let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
                if conv.direct() {
                    conv.forward().run(f(w), f(x), ys);
                } else {
                    conv.im2col(f(x), &mut self.conv_cols);
                    resize(&mut self.conv_rows, conv.positions() * conv.c_out);
                    conv.forward().run(f(w), &self.conv_cols, &mut self.conv_rows);
                    conv.rows_to_channels(&self.conv_rows, ys);
                }
                let pre_slice = pre_out.as_mut().map(|p| bytemuck::cast_slice_mut::<u32, f32>(p));
                epilogue(ys, bias.map(|b| (f(b), BiasLayout::PerRun(conv.l_out))), pre_slice, act);
                self.put(y, out);
                if let (Some(id), Some(p)) = (pre, pre_out) {
                    self.put(id, p);
                }
            }
            Kernel::Conv1dBackwardInput { dy, w, dx, batch, c_in, c_out, len_in, kernel, accumulate } => {
                let mut out = self.take(dx);
                let d: &mut [f32] = bytemuck::cast_slice_mut(&mut out);
                let conv = ConvDims::new(batch, c_in, c_out, len_in, kernel);
                // d(im2col) = Wᵀ times dy as (o, (b, t)), scattered back onto dx.
                let buffers = &self.buffers;
                let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
                if conv.direct() {
                    conv.backward_input(accumulate).run(f(w), f(dy), d);
                } else {
                    conv.channels_to_rows(f(dy), &mut self.conv_rows);
                    resize(&mut self.conv_cols, conv.positions() * conv.c_in * conv.kernel);
                    conv.backward_input(false).run(f(w), &self.conv_rows, &mut self.conv_cols);
                    if !accumulate {
                        d.fill(0.0);
                    }
                    conv.col2im_add(&self.conv_cols, d);
                }
                self.put(dx, out);
            }
            Kernel::Conv1dBackwardWeight { dy, x, dw, d_bias, batch, c_in, c_out, len_in, kernel, accumulate } => {
                let mut out = self.take(dw);
                let mut db_out = d_bias.map(|b| self.take(b));
                let d: &mut [f32] = bytemuck::cast_slice_mut(&mut out);
                let conv = ConvDims::new(batch, c_in, c_out, len_in, kernel);
                // dW (+)= dy as (o, (b, t)) times im2col(x)ᵀ.
                let buffers = &self.buffers;
                let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
                let (rows, cols) = if conv.direct() {
                    (f(dy), f(x))
                } else {
                    conv.im2col(f(x), &mut self.conv_cols);
                    conv.channels_to_rows(f(dy), &mut self.conv_rows);
                    (&self.conv_rows[..], &self.conv_cols[..])
                };
                conv.backward_weight(accumulate).run(rows, cols, d);
                if let Some(db) = db_out.as_mut() {
                    let g = f(dy);
                    let db: &mut [f32] = bytemuck::cast_slice_mut(db);
                    for (o, slot) in db[..conv.c_out].iter_mut().enumerate() {
                        let mut acc = 0.0f32;
                        for b in 0..conv.batch {
                            let row = (b * conv.c_out + o) * conv.l_out;
                            acc += g[row..row + conv.l_out].iter().sum::<f32>();
                        }
                        store(slot, acc, accumulate);
                    }
                }
                self.put(dw, out);
                if let (Some(id), Some(db)) = (d_bias, db_out) {
                    self.put(id, db);
                }
            }
            Kernel::TanhGaussian { head, noise, action, log_prob, rows, cols, ls_min, ls_max } => {
                let (mut act_out, mut lp_out) = (self.take(action), self.take(log_prob));
                let (h, e): (&[f32], &[f32]) = (self.f(head), self.f(noise));
                let (a, lp): (&mut [f32], &mut [f32]) =
                    (bytemuck::cast_slice_mut(&mut act_out), bytemuck::cast_slice_mut(&mut lp_out));
                let c = cols as usize;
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
                self.put(action, act_out);
                self.put(log_prob, lp_out);
            }
            Kernel::TanhGaussianBackward {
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
            } => {
                let mut out = self.take(d_head);
                let (h, e, a) = (self.f(head), self.f(noise), self.f(action));
                let (da, dl) = (d_action.map(|t| self.f(t)), d_log_prob.map(|t| self.f(t)));
                let dh: &mut [f32] = bytemuck::cast_slice_mut(&mut out);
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
                self.put(d_head, out);
            }
            Kernel::SoftClamp { x, lo, hi, y, rows, cols } => {
                let mut out = self.take(y);
                let (xs, l, h, ys): (&[f32], &[f32], &[f32], &mut [f32]) =
                    (self.f(x), self.f(lo), self.f(hi), bytemuck::cast_slice_mut(&mut out));
                let c = cols as usize;
                for i in 0..(rows as usize * c) {
                    let (lo, hi) = (l[i % c], h[i % c]);
                    let t = hi - softplus(hi - xs[i]);
                    ys[i] = lo + softplus(t - lo);
                }
                self.put(y, out);
            }
            Kernel::SoftClampBackward { x, lo, hi, dy, dx, dlo, dhi, rows, cols, accumulate } => {
                let (mut dx_out, mut dlo_out, mut dhi_out) = (self.take(dx), self.take(dlo), self.take(dhi));
                let (xs, l, h, g) = (self.f(x), self.f(lo), self.f(hi), self.f(dy));
                let (dxs, dls, dhs): (&mut [f32], &mut [f32], &mut [f32]) = (
                    bytemuck::cast_slice_mut(&mut dx_out),
                    bytemuck::cast_slice_mut(&mut dlo_out),
                    bytemuck::cast_slice_mut(&mut dhi_out),
                );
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
                self.put(dx, dx_out);
                self.put(dlo, dlo_out);
                self.put(dhi, dhi_out);
            }
            Kernel::GaussianNll { mean, logvar, target, loss, len, target_len } => {
                let mut out = self.take(loss);
                let (m, lv, t, ls): (&[f32], &[f32], &[f32], &mut [f32]) =
                    (self.f(mean), self.f(logvar), self.f(target), bytemuck::cast_slice_mut(&mut out));
                for i in 0..len as usize {
                    let diff = m[i] - t[i % target_len as usize];
                    ls[i] = diff * diff * (-lv[i]).exp() + lv[i];
                }
                self.put(loss, out);
            }
            Kernel::GaussianNllBackward {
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
            } => {
                let (mut dm_out, mut dlv_out) = (self.take(d_mean), self.take(d_logvar));
                let (m, lv, t, g) = (self.f(mean), self.f(logvar), self.f(target), self.f(d_loss));
                let (dm, dlv): (&mut [f32], &mut [f32]) =
                    (bytemuck::cast_slice_mut(&mut dm_out), bytemuck::cast_slice_mut(&mut dlv_out));
                for i in 0..len as usize {
                    let diff = m[i] - t[i % target_len as usize];
                    let inv_var = (-lv[i]).exp();
                    let up = g[i % d_loss_len as usize];
                    store(&mut dm[i], 2.0 * diff * inv_var * up, accumulate);
                    store(&mut dlv[i], (1.0 - diff * diff * inv_var) * up, accumulate);
                }
                self.put(d_mean, dm_out);
                self.put(d_logvar, dlv_out);
            }
            Kernel::LogSumExp { x, y, rows, cols, temperature } => {
                let mut out = self.take(y);
                let (xs, ys): (&[f32], &mut [f32]) = (self.f(x), bytemuck::cast_slice_mut(&mut out));
                let c = cols as usize;
                for r in 0..rows as usize {
                    let row = &xs[r * c..(r + 1) * c];
                    let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) / temperature;
                    let sum: f32 = row.iter().map(|&v| (v / temperature - max).exp()).sum();
                    ys[r] = temperature * (max + sum.ln());
                }
                self.put(y, out);
            }
            Kernel::LogSumExpBackward { x, y, dy, dx, rows, cols, temperature, accumulate } => {
                let mut out = self.take(dx);
                let (xs, ys, g, d): (&[f32], &[f32], &[f32], &mut [f32]) =
                    (self.f(x), self.f(y), self.f(dy), bytemuck::cast_slice_mut(&mut out));
                let c = cols as usize;
                for r in 0..rows as usize {
                    for j in 0..c {
                        let i = r * c + j;
                        store(&mut d[i], g[r] * ((xs[i] - ys[r]) / temperature).exp(), accumulate);
                    }
                }
                self.put(dx, out);
            }
            Kernel::L2Normalize { x, y, rows, cols } => {
                let mut out = self.take(y);
                let (xs, ys): (&[f32], &mut [f32]) = (self.f(x), bytemuck::cast_slice_mut(&mut out));
                let c = cols as usize;
                for r in 0..rows as usize {
                    let norm = row_norm(&xs[r * c..(r + 1) * c]).max(L2_EPS);
                    for j in 0..c {
                        ys[r * c + j] = xs[r * c + j] / norm;
                    }
                }
                self.put(y, out);
            }
            Kernel::L2NormalizeBackward { x, y, dy, dx, rows, cols, accumulate } => {
                let mut out = self.take(dx);
                let (xs, ys, g, d): (&[f32], &[f32], &[f32], &mut [f32]) =
                    (self.f(x), self.f(y), self.f(dy), bytemuck::cast_slice_mut(&mut out));
                let c = cols as usize;
                for r in 0..rows as usize {
                    let norm = row_norm(&xs[r * c..(r + 1) * c]);
                    let row = r * c..(r + 1) * c;
                    if norm > L2_EPS {
                        let dot: f32 = ys[row.clone()].iter().zip(&g[row]).map(|(a, b)| a * b).sum();
                        for j in 0..c {
                            store(&mut d[r * c + j], (g[r * c + j] - ys[r * c + j] * dot) / norm, accumulate);
                        }
                    } else {
                        for j in 0..c {
                            store(&mut d[r * c + j], g[r * c + j] / L2_EPS, accumulate);
                        }
                    }
                }
                self.put(dx, out);
            }
            Kernel::CopyColumns { x, y, rows, width, x_stride, x_off, y_stride, y_off, accumulate } => {
                let mut out = self.take(y);
                let (xs, ys): (&[f32], &mut [f32]) = (self.f(x), bytemuck::cast_slice_mut(&mut out));
                for r in 0..rows as usize {
                    for j in 0..width as usize {
                        let v = xs[r * x_stride as usize + x_off as usize + j];
                        store(&mut ys[r * y_stride as usize + y_off as usize + j], v, accumulate);
                    }
                }
                self.put(y, out);
            }
            Kernel::GatherRows { x, index, y, rows, cols, x_rows } => {
                let mut out = self.take(y);
                let (xs, idx, ys): (&[f32], &[u32], &mut [f32]) =
                    (self.f(x), &self.buffers[index as usize], bytemuck::cast_slice_mut(&mut out));
                let c = cols as usize;
                for r in 0..rows as usize {
                    let src = idx[r];
                    for j in 0..c {
                        ys[r * c + j] = if src < x_rows { xs[src as usize * c + j] } else { 0.0 };
                    }
                }
                self.put(y, out);
            }
            Kernel::Random { y, counter, bound, len, key, stream, dist } => {
                let draw = self.buffers[counter as usize][0];
                let dist = match (dist, bound) {
                    (Distribution::Index { .. }, Some(b)) => Distribution::Index { n: self.buffers[b as usize][0] },
                    _ => dist,
                };
                let out = &mut self.buffers[y as usize];
                for i in 0..len {
                    let block = rng::device_block(key, stream, draw, i);
                    out[i as usize] = match dist {
                        Distribution::Normal { mean, std } => (mean + std * rng::normal_from_block(block)).to_bits(),
                        Distribution::Uniform { lo, hi } => (lo + (hi - lo) * rng::unit_f32(block[0])).to_bits(),
                        Distribution::Index { n } => rng::index_from_word(block[0], n),
                    };
                }
            }
            Kernel::Increment { counter } => {
                let c = &mut self.buffers[counter as usize][0];
                *c = c.wrapping_add(1);
            }
            Kernel::Adam { param, grad, m, v, step, len, lr, beta1, beta2, eps } => {
                let t = self.buffers[step as usize][0] as i32;
                let (bc1, bc2) = (1.0 - beta1.powi(t), 1.0 - beta2.powi(t));
                let (mut p_out, mut m_out, mut v_out) = (self.take(param), self.take(m), self.take(v));
                let g = self.f(grad);
                let (ps, ms, vs): (&mut [f32], &mut [f32], &mut [f32]) = (
                    bytemuck::cast_slice_mut(&mut p_out),
                    bytemuck::cast_slice_mut(&mut m_out),
                    bytemuck::cast_slice_mut(&mut v_out),
                );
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
                self.put(param, p_out);
                self.put(m, m_out);
                self.put(v, v_out);
            }
            Kernel::Polyak { target, source, len, tau } => {
                let mut out = self.take(target);
                let (s, t): (&[f32], &mut [f32]) = (self.f(source), bytemuck::cast_slice_mut(&mut out));
                in_halves(&mut t[..len as usize], 1, len as usize, |t, start| {
                    t.iter_mut().zip(&s[start..]).for_each(|(t, &s)| *t = (1.0 - tau) * *t + tau * s);
                });
                self.put(target, out);
            }
            Kernel::Fill { y, len, bits } => {
                self.buffers[y as usize][..len as usize].fill(bits);
            }
        }
    }
}

impl CpuBackend {
    /// Runs a program's kernels: in order on this thread while profiling (each kernel timed) or
    /// without a fork; with one, the head here, then the two groups side by side, the side group's
    /// buffers in the side worker's table meanwhile.
    fn run_kernels(&mut self, program: usize) {
        let CpuBackend { main, side, programs, profile } = self;
        let CpuProgram { kernels, fork, .. } = &programs[program];
        if let Some(profile) = profile.as_mut() {
            if profile.len() <= program {
                profile.resize_with(program + 1, || (0, Vec::new()));
            }
            let (runs, times) = &mut profile[program];
            times.resize(kernels.len(), Duration::ZERO);
            *runs += 1;
            for (kernel, time) in kernels.iter().zip(times) {
                let start = Instant::now();
                main.execute(kernel);
                *time += start.elapsed();
            }
            return;
        }
        let Some(fork) = fork else {
            return kernels.iter().for_each(|kernel| main.execute(kernel));
        };
        kernels[..fork.start].iter().for_each(|kernel| main.execute(kernel));
        for &id in &fork.moved {
            side.buffers[id as usize] = std::mem::take(&mut main.buffers[id as usize]);
        }
        for &id in &fork.copied {
            side.buffers[id as usize].clone_from(&main.buffers[id as usize]);
        }
        rayon::join(
            || fork.main.iter().for_each(|&k| main.execute(&kernels[k])),
            || fork.side.iter().for_each(|&k| side.execute(&kernels[k])),
        );
        for &id in &fork.moved {
            main.buffers[id as usize] = std::mem::take(&mut side.buffers[id as usize]);
        }
    }
}

/// Ends the poll when the program returns or panics (a panic then reaches the caller instead of
/// leaving the scope waiting on the poll for ever).
struct StopPoll<'a>(&'a AtomicBool);

impl Drop for StopPoll<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

impl Backend for CpuBackend {
    fn info(&self) -> BackendInfo {
        BackendInfo {
            backend: "cpu".into(),
            adapter: format!("native f32, faer gemm on {} thread(s)", rayon::current_num_threads().min(2)),
            api: String::new(),
            driver: String::new(),
            software: false,
        }
    }

    fn create(&mut self, id: BufferId, info: &TensorInfo) -> Result<()> {
        debug_assert_eq!(id as usize, self.main.buffers.len(), "ids are assigned densely");
        debug_assert!(matches!(info.dtype, DType::F32 | DType::U32));
        self.main.buffers.push(vec![0; info.len()]);
        self.side.buffers.push(Vec::new());
        Ok(())
    }

    fn write(&mut self, id: BufferId, offset: usize, words: &[u32]) -> Result<()> {
        self.main.buffers[id as usize][offset..offset + words.len()].copy_from_slice(words);
        Ok(())
    }

    fn read(&mut self, id: BufferId) -> Result<Vec<u32>> {
        Ok(self.main.buffers[id as usize].clone())
    }

    fn compile(&mut self, label: &str, kernels: &[Kernel], tensors: &[TensorInfo]) -> Result<usize> {
        // A fork wakes the other thread, worth it only for as much work as a split product.
        let fork = plan_fork(kernels, |id| tensors[id as usize].len(), largest_product, SPLIT_MACS as f64);
        let splits = kernels.iter().any(splits);
        self.programs.push(CpuProgram { label: label.to_string(), kernels: kernels.to_vec(), splits, fork });
        Ok(self.programs.len() - 1)
    }

    fn run(&mut self, program: usize) -> Result<()> {
        let CpuProgram { splits, fork, .. } = &self.programs[program];
        if !splits && fork.is_none() {
            self.run_kernels(program);
            return Ok(());
        }
        // The program runs on a rayon worker, so the products' `join`s push their second halves
        // (and a fork its side group) where another worker takes them at once; that worker is kept
        // polling for them for the length of the program (asleep between products, it wakes too
        // late to help). Without a second thread the poll never starts: `scope` runs it after the
        // program, `done` set, and a fork's groups run one after the other.
        let done = AtomicBool::new(false);
        rayon::scope(|scope| {
            scope.spawn(|_| {
                while !done.load(Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::thread::yield_now();
                    }
                }
            });
            let _stop = StopPoll(&done);
            self.run_kernels(program);
        });
        Ok(())
    }

    fn sync(&mut self) -> Result<()> {
        Ok(())
    }

    fn start_profile(&mut self) -> Result<()> {
        self.profile = Some(Vec::new());
        Ok(())
    }

    fn profile(&self) -> Vec<KernelTime> {
        let Some(profile) = &self.profile else { return Vec::new() };
        let mut rows = Vec::new();
        for (program, (runs, times)) in profile.iter().enumerate() {
            for (kernel, time) in self.programs[program].kernels.iter().zip(times) {
                rows.push(KernelTime {
                    program: self.programs[program].label.clone(),
                    kernel: kernel.summary(),
                    runs: *runs,
                    seconds: time.as_secs_f64(),
                });
            }
        }
        rows
    }
}

// -------------------------------------------------------------------------------------------------
// Scalar definitions shared by the kernels above
// -------------------------------------------------------------------------------------------------

/// ln(2π)/2, the Gaussian log-density constant per dimension.
pub(crate) const HALF_LN_TAU: f32 = 0.918_938_5;
/// The ε inside ln(1 − tanh² + ε) of the tanh-Gaussian log-probability (SPEC §5.1).
pub(crate) const TANH_EPS: f32 = 1e-6;
/// Norm floor of `L2Normalize`.
pub(crate) const L2_EPS: f32 = 1e-12;

/// The outputs `start..start + ys.len()` of a reduction over the middle axis of x (outer, n, inner).
/// Whole row segments at a time (contiguous, vectorised) rather than one strided column per output:
/// each output still combines k = 0, 1, … in order, so results are unchanged.
fn reduce_outputs(xs: &[f32], ys: &mut [f32], start: usize, n: usize, inner: usize, op: ReduceOp, accumulate: bool) {
    let mut acc = Vec::with_capacity(inner.min(ys.len()));
    let mut done = 0;
    while done < ys.len() {
        let (o, j) = ((start + done) / inner, (start + done) % inner);
        let width = (inner - j).min(ys.len() - done);
        let block = &xs[o * n * inner..(o + 1) * n * inner];
        acc.clear();
        acc.extend_from_slice(&block[j..j + width]);
        for row in block.chunks_exact(inner).skip(1) {
            combine_row(&mut acc, &row[j..j + width], op);
        }
        for (y, &a) in ys[done..done + width].iter_mut().zip(&acc) {
            store(y, if op == ReduceOp::Mean { a / n as f32 } else { a }, accumulate);
        }
        done += width;
    }
}

/// `acc[j] = op(acc[j], row[j])`, one loop per op so each vectorises.
fn combine_row(acc: &mut [f32], row: &[f32], op: ReduceOp) {
    match op {
        ReduceOp::Sum | ReduceOp::Mean => acc.iter_mut().zip(row).for_each(|(a, &v)| *a += v),
        ReduceOp::Max => acc.iter_mut().zip(row).for_each(|(a, &v)| *a = a.max(v)),
        ReduceOp::Min => acc.iter_mut().zip(row).for_each(|(a, &v)| *a = a.min(v)),
    }
}

fn store(slot: &mut f32, value: f32, accumulate: bool) {
    if accumulate {
        *slot += value;
    } else {
        *slot = value;
    }
}

/// `(i / div) % len` for i = 0, 1, 2, … (a `Broadcast`'s index) without a division per element.
struct BroadcastIndex {
    div: usize,
    len: usize,
    within: usize,
    index: usize,
}

impl BroadcastIndex {
    fn new(b: Broadcast) -> Self {
        BroadcastIndex { div: b.div as usize, len: b.len as usize, within: 0, index: 0 }
    }

    fn next(&mut self) -> usize {
        let current = self.index;
        self.within += 1;
        if self.within == self.div {
            self.within = 0;
            self.index += 1;
            if self.index == self.len {
                self.index = 0;
            }
        }
        current
    }
}

// The element-wise loops below take the op as a closure chosen outside the loop, so each loop is
// a plain vectorisable pass (a `match` per element kept LLVM from vectorising them; same
// arithmetic per element, so results are unchanged).

/// `y[i] (+)= f(a[i], b[i])` over `y`'s length, in two halves on two threads when long.
fn map2(ys: &mut [f32], a: &[f32], b: &[f32], accumulate: bool, f: impl Fn(f32, f32) -> f32 + Sync) {
    in_halves(ys, 1, ys.len(), |ys, start| {
        let (a, b) = (&a[start..start + ys.len()], &b[start..start + ys.len()]);
        pulp::Arch::new().dispatch(Map2 { ys, a, b, accumulate, f: &f })
    });
}

/// One part of `map2` as a pulp operation, so that its loops are compiled into the AVX2+FMA code
/// whatever `f` inlines to (see `EpilogueBlock`).
struct Map2<'a, F> {
    ys: &'a mut [f32],
    a: &'a [f32],
    b: &'a [f32],
    accumulate: bool,
    f: &'a F,
}

impl<F: Fn(f32, f32) -> f32> pulp::WithSimd for Map2<'_, F> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Map2 { ys, a, b, accumulate, f } = self;
        if accumulate {
            for ((y, &a), &b) in ys.iter_mut().zip(a).zip(b) {
                *y += f(a, b);
            }
        } else {
            for ((y, &a), &b) in ys.iter_mut().zip(a).zip(b) {
                *y = f(a, b);
            }
        }
    }
}

/// Element-wise work over at least this many values runs as two halves on rayon's pool.
const SPLIT_VALUES: usize = 1 << 15;

/// Where `in_halves` cuts `len` values made of `unit`-long rows: a whole number of rows near the
/// middle, or `None` when the work (values read and written) is too small to share.
fn halfway(len: usize, unit: usize, work: usize) -> Option<usize> {
    let rows = len / unit;
    (work >= SPLIT_VALUES && rows >= 2).then_some(rows / 2 * unit)
}

/// `f(part, start)` over `out`: once whole, or as two halves (cut between `unit`-long rows) on two
/// threads when `work` is large enough; `start` is the part's offset in `out`. Each value is
/// computed the same way either way.
fn in_halves<T: Send>(out: &mut [T], unit: usize, work: usize, f: impl Fn(&mut [T], usize) + Sync) {
    match halfway(out.len(), unit, work) {
        None => wide(|| f(out, 0)),
        Some(at) => {
            let (lo, hi) = out.split_at_mut(at);
            rayon::join(|| wide(|| f(lo, 0)), || wide(|| f(hi, at)));
        }
    }
}

/// Runs `f` compiled for AVX2 and FMA when the CPU has them (pulp's runtime dispatch), so that its
/// loops vectorise eight values wide. That holds only where the compiler inlines `f` into the AVX2
/// code: it does for Adam's update, not for the reductions' or the conv copies' closures (seen in
/// `perf annotate`), which stay SSE2; the epilogue and `map2` are pulp operations instead, which
/// always are. The arithmetic is the same: Rust fuses or reorders nothing on its own.
#[inline(always)]
fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = pulp::x86::V3::try_new() {
        return simd.vectorize(f);
    }
    f()
}

fn unary_into(ys: &mut [f32], xs: &[f32], op: UnaryOp, p0: f32, p1: f32, accumulate: bool) {
    let f = |op: UnaryOp| move |x: f32, _: f32| unary(op, x, p0, p1);
    match op {
        UnaryOp::Affine => map2(ys, xs, xs, accumulate, f(UnaryOp::Affine)),
        UnaryOp::Exp => map2(ys, xs, xs, accumulate, f(UnaryOp::Exp)),
        UnaryOp::Log => map2(ys, xs, xs, accumulate, f(UnaryOp::Log)),
        UnaryOp::Tanh => map2(ys, xs, xs, accumulate, f(UnaryOp::Tanh)),
        UnaryOp::Relu => map2(ys, xs, xs, accumulate, f(UnaryOp::Relu)),
        UnaryOp::Sigmoid => map2(ys, xs, xs, accumulate, f(UnaryOp::Sigmoid)),
        UnaryOp::Softplus => map2(ys, xs, xs, accumulate, f(UnaryOp::Softplus)),
        UnaryOp::Clamp => map2(ys, xs, xs, accumulate, f(UnaryOp::Clamp)),
        UnaryOp::Abs => map2(ys, xs, xs, accumulate, f(UnaryOp::Abs)),
        UnaryOp::Sqrt => map2(ys, xs, xs, accumulate, f(UnaryOp::Sqrt)),
        UnaryOp::Square => map2(ys, xs, xs, accumulate, f(UnaryOp::Square)),
    }
}

/// `y[i] (+)= scale · op(a[at(a_b, i)], b[at(b_b, i)])`.
fn binary_into(
    ys: &mut [f32],
    a: &[f32],
    b: &[f32],
    (a_b, b_b): (Broadcast, Broadcast),
    op: BinaryOp,
    scale: f32,
    accumulate: bool,
) {
    let n = ys.len();
    let whole = |x: Broadcast| x.div == 1 && x.len as usize >= n;
    if !(whole(a_b) && whole(b_b)) {
        let (mut ia, mut ib) = (BroadcastIndex::new(a_b), BroadcastIndex::new(b_b));
        for y in ys.iter_mut() {
            store(y, scale * binary(op, a[ia.next()], b[ib.next()]), accumulate);
        }
        return;
    }
    let f = |op: BinaryOp| move |x: f32, y: f32| scale * binary(op, x, y);
    match op {
        BinaryOp::Add => map2(ys, a, b, accumulate, f(BinaryOp::Add)),
        BinaryOp::Sub => map2(ys, a, b, accumulate, f(BinaryOp::Sub)),
        BinaryOp::Mul => map2(ys, a, b, accumulate, f(BinaryOp::Mul)),
        BinaryOp::Div => map2(ys, a, b, accumulate, f(BinaryOp::Div)),
        BinaryOp::Min => map2(ys, a, b, accumulate, f(BinaryOp::Min)),
        BinaryOp::Max => map2(ys, a, b, accumulate, f(BinaryOp::Max)),
        BinaryOp::SquaredDiff => map2(ys, a, b, accumulate, f(BinaryOp::SquaredDiff)),
        BinaryOp::Greater => map2(ys, a, b, accumulate, f(BinaryOp::Greater)),
    }
}

/// σ(x) = 1/(1 + e^{−x}), as the shaders compute it.
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// e^x without a libm call, so that the loops over swish and σ vectorise (a call per value was a
/// third of a dynamics rollout's time). Cephes' `expf`: x = n·ln 2 + r with |r| ≤ ln 2 / 2, a
/// degree-6 polynomial for e^r, and 2ⁿ built from exponent bits. Within 1 ulp of e^x (the unit test
/// checks it against f64), 0 below the smallest normal result, +inf above f32::MAX, NaN for NaN.
#[inline(always)]
fn exp(x: f32) -> f32 {
    // Adding 1.5·2²³ rounds x·log₂e to the nearest integer n and leaves n in the low mantissa
    // bits, so that n is read with integer arithmetic (no float-to-int conversion, which would
    // not vectorise).
    const ROUND: f32 = 12_582_912.0;
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let k = (shifted.to_bits() as i32 - ROUND.to_bits() as i32).clamp(-127, 128);
    // ln 2 = C1 + C2 with C1 short enough that n·C1 is exact.
    let r = (x - n * 0.693_359_4) - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65) * r
        + 0.5;
    // 2ⁿ as 2^⌊n/2⌋ · 2^⌈n/2⌉: both factors stay normal over the whole range.
    let power = |k: i32| f32::from_bits(((k + 127) as u32) << 23);
    let e = (p * (r * r) + r + 1.0) * power(k >> 1) * power(k - (k >> 1));
    if x > 88.722_83 {
        f32::INFINITY
    } else if x < -87.336_55 {
        0.0
    } else {
        e
    }
}

fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// 1 − tanh²(u) = 4e^{−2|u|}/(1 + e^{−2|u|})², exact where 1 − tanh(u)² in f32 rounds to 0.
fn one_minus_tanh_squared(u: f32) -> f32 {
    let e = (-2.0 * u.abs()).exp();
    4.0 * e / ((1.0 + e) * (1.0 + e))
}

fn row_norm(row: &[f32]) -> f32 {
    row.iter().map(|v| v * v).sum::<f32>().sqrt()
}

/// act'(·) from what `ActivationBackward` is given: the pre-activation for swish, else the output.
fn activation_derivative(act: Activation, saved: f32) -> f32 {
    match act {
        Activation::Identity => 1.0,
        Activation::Relu => {
            if saved > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Activation::Swish => {
            let s = sigmoid(saved);
            s + saved * s * (1.0 - s)
        }
        Activation::Tanh => 1.0 - saved * saved,
    }
}

fn unary(op: UnaryOp, x: f32, p0: f32, p1: f32) -> f32 {
    match op {
        UnaryOp::Affine => p0 * x + p1,
        UnaryOp::Exp => x.exp(),
        UnaryOp::Log => x.ln(),
        UnaryOp::Tanh => x.tanh(),
        UnaryOp::Relu => x.max(0.0),
        UnaryOp::Sigmoid => sigmoid(x),
        UnaryOp::Softplus => softplus(x),
        UnaryOp::Clamp => x.clamp(p0, p1),
        UnaryOp::Abs => x.abs(),
        UnaryOp::Sqrt => x.sqrt(),
        UnaryOp::Square => x * x,
    }
}

fn binary(op: BinaryOp, a: f32, b: f32) -> f32 {
    match op {
        BinaryOp::Add => a + b,
        BinaryOp::Sub => a - b,
        BinaryOp::Mul => a * b,
        BinaryOp::Div => a / b,
        BinaryOp::Min => a.min(b),
        BinaryOp::Max => a.max(b),
        BinaryOp::SquaredDiff => (a - b) * (a - b),
        BinaryOp::Greater => {
            if a > b {
                1.0
            } else {
                0.0
            }
        }
    }
}

/// (dx, dlo, dhi) of `y = lo + softplus(hi − softplus(hi − x) − lo)` times the upstream gradient.
fn soft_clamp_grads(x: f32, lo: f32, hi: f32, dy: f32) -> (f32, f32, f32) {
    let t = hi - softplus(hi - x);
    let s_outer = sigmoid(t - lo); // dy/dt
    let s_inner = sigmoid(hi - x); // dt/dx; dt/dhi = 1 − s_inner
    let dt = dy * s_outer;
    (dt * s_inner, dy * (1.0 - s_outer), dt * (1.0 - s_inner))
}

/// One strided product `c = a·b` (or `c += a·b`): a (m, k), b (k, n), c (m, n), each operand
/// given as (base offset, row stride, column stride) into its buffer.
struct Gemm {
    m: usize,
    k: usize,
    n: usize,
    a: (usize, usize, usize),
    b: (usize, usize, usize),
    c: (usize, usize, usize),
    accumulate: bool,
}

impl Gemm {
    fn run(&self, a: &[f32], b: &[f32], c: &mut [f32]) {
        self.run_with(a, b, c, product);
    }

    /// `run` through `how`: `product` (split when large) or `faer_product` (this thread only).
    fn run_with(
        &self,
        a: &[f32],
        b: &[f32],
        c: &mut [f32],
        how: fn(MatMut<'_, f32>, Accum, MatRef<'_, f32>, MatRef<'_, f32>),
    ) {
        let unit = "every product has a unit-stride layout (the builder and the conv lowering ensure it)";
        let av = view(a, self.a, self.m, self.k).expect(unit);
        let bv = view(b, self.b, self.k, self.n).expect(unit);
        let cv = view_mut(c, self.c, self.m, self.n).expect(unit);
        let beta = if self.accumulate { Accum::Add } else { Accum::Replace };
        how(cv, beta, av, bv);
    }
}

/// Products of at least this many multiply-adds run as two halves on rayon's pool (an even
/// ensemble's members instead go half to each thread, see `matmul`).
const SPLIT_MACS: usize = 1 << 18;

/// Whether a kernel shares its work with the other thread: a product of at least `SPLIT_MACS`
/// multiply-adds or a pass over at least `SPLIT_VALUES` values (an element-wise kernel's, the bias
/// and activation after a product, a conv's copies).
fn splits(kernel: &Kernel) -> bool {
    let values = match *kernel {
        Kernel::Unary { len, .. }
        | Kernel::Binary { len, .. }
        | Kernel::ActivationBackward { len, .. }
        | Kernel::Adam { len, .. }
        | Kernel::Polyak { len, .. } => len as usize,
        Kernel::Reduce { outer, n, inner, .. } => outer as usize * n as usize * inner as usize,
        Kernel::Matmul(ref m) => m.batch as usize * m.rows as usize * m.cols as usize,
        Kernel::Conv1d { batch, c_in, c_out, len_in, kernel, .. }
        | Kernel::Conv1dBackwardInput { batch, c_in, c_out, len_in, kernel, .. }
        | Kernel::Conv1dBackwardWeight { batch, c_in, c_out, len_in, kernel, .. } => {
            let d = ConvDims::new(batch, c_in, c_out, len_in, kernel);
            d.positions() * (d.c_in * d.kernel).max(d.c_out)
        }
        _ => 0,
    };
    largest_product(kernel) >= SPLIT_MACS || values >= SPLIT_VALUES
}

/// Multiply-adds of one member's product of a batched matmul.
fn member_macs(m: &Matmul) -> usize {
    m.rows as usize * m.cols as usize * m.depth as usize
}

/// Multiply-adds of the largest single product a kernel runs (0 for kernels without one).
fn largest_product(kernel: &Kernel) -> usize {
    let conv = |batch: u32, c_in: u32, c_out: u32, len_in: u32, kernel: u32| {
        let d = ConvDims::new(batch, c_in, c_out, len_in, kernel);
        d.positions() * d.c_in * d.kernel * d.c_out
    };
    match *kernel {
        Kernel::Matmul(ref m) => member_macs(m),
        Kernel::Conv1d { batch, c_in, c_out, len_in, kernel, .. }
        | Kernel::Conv1dBackwardInput { batch, c_in, c_out, len_in, kernel, .. }
        | Kernel::Conv1dBackwardWeight { batch, c_in, c_out, len_in, kernel, .. } => {
            conv(batch, c_in, c_out, len_in, kernel)
        }
        _ => 0,
    }
}

/// c (+)= a·b. A large product is split in two fixed halves (rows when c is at least as tall as
/// wide, else columns, at a multiple of 8), each one faer product on one thread, run through
/// `rayon::join`: the split depends only on the shape, so every element is computed the same way
/// whatever the thread count (with one thread the halves run one after the other).
fn product(c: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let (m, n, k) = (c.nrows(), c.ncols(), a.ncols());
    if m * n * k < SPLIT_MACS || m.max(n) < 16 {
        return faer_product(c, beta, a, b);
    }
    let half = |len: usize| (len / 2).next_multiple_of(8).min(len - 1);
    if m >= n {
        let (c0, c1) = c.split_at_row_mut(half(m));
        let (a0, a1) = a.split_at_row(half(m));
        rayon::join(|| faer_product(c0, beta, a0, b), || faer_product(c1, beta, a1, b));
    } else {
        let (c0, c1) = c.split_at_col_mut(half(n));
        let (b0, b1) = b.split_at_col(half(n));
        rayon::join(|| faer_product(c0, beta, a, b0), || faer_product(c1, beta, a, b1));
    }
}

/// Depth pieces of a deep product with a wide output: a weight gradient over many rows.
const DEPTH_PIECE: usize = 128;

/// One faer product on this thread. A product deeper than 4·`DEPTH_PIECE` whose output is at least
/// 64 × 64 accumulates `DEPTH_PIECE`-deep pieces: faer runs such a product about 20 % slower whole
/// (COMBO's critic weight gradients over 3840 rows, 256 × 3840 × 256: 61 → 75 GFLOP/s on one
/// thread, 120 → 148 on both of this 2-core AMD EPYC; thinner outputs, such as the encoder's conv
/// weight gradients, lose by it). The pieces depend only on the shape.
///
/// faer's AVX kernels return with the upper halves of the vector registers in use, and until they
/// are cleared glibc's `expf` and `logf` run about 27× slower (measured on an AMD EPYC CI machine:
/// 5 → 135 ns per call; on the AVX-512 Xeon an earlier measurement saw swish over the ensemble's
/// activations go from 0.057 s to 2.9 s), so every product ends with `vzeroupper`.
fn faer_product(mut c: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let depth = a.ncols();
    if depth > 4 * DEPTH_PIECE && c.nrows() >= 64 && c.ncols() >= 64 {
        for start in (0..depth).step_by(DEPTH_PIECE) {
            let len = DEPTH_PIECE.min(depth - start);
            let beta = if start == 0 { beta } else { Accum::Add };
            matmul_into(c.as_mut(), beta, a.subcols(start, len), b.subrows(start, len), 1.0, Par::Seq);
        }
    } else {
        matmul_into(c, beta, a, b, 1.0, Par::Seq);
    }
    #[cfg(target_arch = "x86_64")]
    if let Some(avx) = pulp::core_arch::x86::Avx::try_new() {
        avx._mm256_zeroupper();
    }
}

/// The elements an operand (offset, row stride, column stride) of `rows × cols` spans.
fn span((off, rs, cs): (usize, usize, usize), rows: usize, cols: usize) -> std::ops::Range<usize> {
    off..off + (rows - 1) * rs + (cols - 1) * cs + 1
}

/// A faer view of a row-major or column-major operand; `None` when neither stride is 1.
fn view(s: &[f32], layout: (usize, usize, usize), rows: usize, cols: usize) -> Option<MatRef<'_, f32>> {
    let s = &s[span(layout, rows, cols)];
    let (_, rs, cs) = layout;
    if cs == 1 && (rs >= cols || rows == 1) {
        Some(MatRef::from_row_major_slice_with_stride(s, rows, cols, rs.max(cols)))
    } else if rs == 1 && (cs >= rows || cols == 1) {
        Some(MatRef::from_column_major_slice_with_stride(s, rows, cols, cs.max(rows)))
    } else {
        None
    }
}

/// `view` for the output. Row-major goes through the column-major constructor and a transpose:
/// faer 0.24.4's `from_row_major_slice_with_stride_mut` builds a column-major view (faer-rs PR #267).
fn view_mut(s: &mut [f32], layout: (usize, usize, usize), rows: usize, cols: usize) -> Option<MatMut<'_, f32>> {
    let s = &mut s[span(layout, rows, cols)];
    let (_, rs, cs) = layout;
    if cs == 1 && (rs >= cols || rows == 1) {
        Some(MatMut::from_column_major_slice_with_stride_mut(s, cols, rows, rs.max(cols)).transpose_mut())
    } else if rs == 1 && (cs >= rows || cols == 1) {
        Some(MatMut::from_column_major_slice_with_stride_mut(s, rows, cols, cs.max(rows)))
    } else {
        None
    }
}

fn matmul(m: &Matmul, a: &[f32], b: &[f32], bias: Option<&[f32]>, c: &mut [f32], pre: Option<&mut [f32]>) {
    let members = m.batch as usize;
    if members % 2 == 1 || member_macs(m) < SPLIT_MACS {
        return members_matmul(m, 0..members, 0, a, b, bias, c, pre);
    }
    // An even ensemble (twin critics): half the members on each thread, each product whole (one
    // hand-over instead of one per member, and larger products per thread; faer computes each
    // element the same way in either case).
    let half = members / 2;
    let at = m.c_off as usize + half * m.c_se as usize;
    let ((c0, c1), (p0, p1)) = (c.split_at_mut(at), split_optional(pre, at));
    rayon::join(
        || members_matmul(m, 0..half, 0, a, b, bias, c0, p0),
        || members_matmul(m, half..members, at, a, b, bias, c1, p1),
    );
}

/// The products of `members` of a batched matmul into `c` and `pre`, which start at element
/// `c_start` of the output; each product split in halves unless its members run beside others.
#[allow(clippy::too_many_arguments)]
fn members_matmul(
    m: &Matmul,
    members: std::ops::Range<usize>,
    c_start: usize,
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    c: &mut [f32],
    mut pre: Option<&mut [f32]>,
) {
    let (rows, cols) = (m.rows as usize, m.cols as usize);
    let whole = members.len() < m.batch as usize;
    for e in members {
        let c_base = m.c_off as usize + e * m.c_se as usize - c_start;
        let gemm = Gemm {
            m: rows,
            k: m.depth as usize,
            n: cols,
            a: (m.a_off as usize + e * m.a_se as usize, m.a_sm as usize, m.a_sk as usize),
            b: (m.b_off as usize + e * m.b_se as usize, m.b_sk as usize, m.b_sn as usize),
            c: (c_base, cols, 1),
            accumulate: m.accumulate,
        };
        gemm.run_with(a, b, c, if whole { faer_product } else { product });
        let block = c_base..c_base + rows * cols;
        let member_bias = bias.map(|b| &b[e * cols..(e + 1) * cols]);
        epilogue(
            &mut c[block.clone()],
            member_bias.map(|b| (b, BiasLayout::PerColumn)),
            pre.as_mut().map(|p| &mut p[block]),
            m.act,
        );
    }
}

/// How a fused bias lines up with an output block.
#[derive(Clone, Copy)]
enum BiasLayout {
    /// One value per column of rows of `bias.len()` (matmul: bias[n]).
    PerColumn,
    /// One value per run of `run` elements, cycling through the bias (conv: bias[channel] over L_out).
    PerRun(usize),
}

/// Adds the bias, stores the pre-activation and applies the activation, in place, in one pass
/// over the block (it is still in cache from the product); a long block as two halves on two
/// threads, cut where the bias pattern repeats.
fn epilogue(block: &mut [f32], bias: Option<(&[f32], BiasLayout)>, pre: Option<&mut [f32]>, act: Activation) {
    if bias.is_none() && pre.is_none() && act == Activation::Identity {
        return;
    }
    let unit = match bias {
        Some((b, BiasLayout::PerColumn)) => b.len(),
        Some((b, BiasLayout::PerRun(run))) => run * b.len(),
        None => 1,
    };
    match halfway(block.len(), unit, block.len()) {
        None => EpilogueBlock { block, bias, pre, act }.run(),
        Some(at) => {
            let ((b0, b1), (p0, p1)) = (block.split_at_mut(at), split_optional(pre, at));
            rayon::join(
                || EpilogueBlock { block: b0, bias, pre: p0, act }.run(),
                || EpilogueBlock { block: b1, bias, pre: p1, act }.run(),
            );
        }
    }
}

/// `split_at_mut` of an optional output (the saved pre-activation).
fn split_optional(s: Option<&mut [f32]>, at: usize) -> (Option<&mut [f32]>, Option<&mut [f32]>) {
    match s.map(|s| s.split_at_mut(at)) {
        Some((lo, hi)) => (Some(lo), Some(hi)),
        None => (None, None),
    }
}

/// One thread's part of `epilogue`, as a pulp operation: its `with_simd` and everything below it
/// are `#[inline(always)]`, so all of it is compiled into the AVX2+FMA code (a closure given to
/// `wide` is inlined only when the compiler finds it small, and this one is not).
struct EpilogueBlock<'a> {
    block: &'a mut [f32],
    bias: Option<(&'a [f32], BiasLayout)>,
    pre: Option<&'a mut [f32]>,
    act: Activation,
}

impl EpilogueBlock<'_> {
    fn run(self) {
        pulp::Arch::new().dispatch(self)
    }
}

impl pulp::WithSimd for EpilogueBlock<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        epilogue_block(self.block, self.bias, self.pre, self.act)
    }
}

/// One thread's part of `epilogue`. The activation is a type parameter of `epilogue_with`, so each
/// loop is specialised and vectorises (inlined into `EpilogueBlock`'s AVX2 code).
#[inline(always)]
fn epilogue_block(block: &mut [f32], bias: Option<(&[f32], BiasLayout)>, pre: Option<&mut [f32]>, act: Activation) {
    match act {
        Activation::Identity => epilogue_with(block, bias, pre, |v| v),
        Activation::Relu => epilogue_with(block, bias, pre, |v| v.max(0.0)),
        Activation::Swish => epilogue_with(block, bias, pre, |v| v * sigmoid(v)),
        Activation::Tanh => epilogue_with(block, bias, pre, f32::tanh),
    }
}

#[inline(always)]
fn epilogue_with(
    block: &mut [f32],
    bias: Option<(&[f32], BiasLayout)>,
    mut pre: Option<&mut [f32]>,
    act: impl Fn(f32) -> f32,
) {
    // Rows of one bias pattern: a row of columns (matmul) or one channel's run (conv).
    let run = match bias {
        Some((b, BiasLayout::PerColumn)) => b.len(),
        Some((_, BiasLayout::PerRun(run))) => run,
        None => block.len(),
    };
    if run == 0 {
        return;
    }
    for (i, row) in block.chunks_exact_mut(run).enumerate() {
        let pre_row = pre.as_deref_mut().map(|p| &mut p[i * run..(i + 1) * run]);
        match (bias, pre_row) {
            (Some((b, BiasLayout::PerColumn)), Some(p)) => {
                for ((v, p), b) in row.iter_mut().zip(p).zip(b) {
                    *p = *v + b;
                    *v = act(*p);
                }
            }
            (Some((b, BiasLayout::PerColumn)), None) => row.iter_mut().zip(b).for_each(|(v, b)| *v = act(*v + b)),
            (Some((b, BiasLayout::PerRun(_))), Some(p)) => {
                let b = b[i % b.len()];
                for (v, p) in row.iter_mut().zip(p) {
                    *p = *v + b;
                    *v = act(*p);
                }
            }
            (Some((b, BiasLayout::PerRun(_))), None) => {
                let b = b[i % b.len()];
                row.iter_mut().for_each(|v| *v = act(*v + b));
            }
            (None, Some(p)) => {
                for (v, p) in row.iter_mut().zip(p) {
                    *p = *v;
                    *v = act(*v);
                }
            }
            (None, None) => row.iter_mut().for_each(|v| *v = act(*v)),
        }
    }
}

/// Conv1d sizes and the gemm of each (batch element, kernel tap): x (B, C_in, L), w (C_out, C_in,
/// K), y (B, C_out, L_out). Tap k of w is the (C_out, C_in) matrix with strides (C_in·K, K).
struct ConvDims {
    batch: usize,
    c_in: usize,
    c_out: usize,
    len: usize,
    kernel: usize,
    l_out: usize,
}

impl ConvDims {
    fn new(batch: u32, c_in: u32, c_out: u32, len: u32, kernel: u32) -> Self {
        let (len, kernel) = (len as usize, kernel as usize);
        ConvDims {
            batch: batch as usize,
            c_in: c_in as usize,
            c_out: c_out as usize,
            len,
            kernel,
            l_out: len - kernel + 1,
        }
    }

    /// Output positions (b, t): the columns of the im2col matrix.
    fn positions(&self) -> usize {
        self.batch * self.l_out
    }

    /// `cols` (C_in·K, B·L_out): row i·K + k holds x[b, i, t + k] at column b·L_out + t, so rows
    /// match W (C_out, C_in·K) and every copy is a contiguous run of L_out values.
    fn im2col(&self, x: &[f32], cols: &mut Vec<f32>) {
        let (p, l) = (self.positions(), self.l_out);
        resize(cols, self.c_in * self.kernel * p);
        let work = cols.len();
        in_halves(cols, p, work, |part, start| {
            for (row, ik) in part.chunks_exact_mut(p).zip(start / p..) {
                let (i, k) = (ik / self.kernel, ik % self.kernel);
                for (run, b) in row.chunks_exact_mut(l).zip(0..) {
                    run.copy_from_slice(&x[(b * self.c_in + i) * self.len + k..][..l]);
                }
            }
        });
    }

    /// `dx[b, i, t + k] += dcols[i·K + k, b·L_out + t]`, over i, k, b, t in that order (the halves
    /// are batch ranges, so each element still adds its terms in that order).
    fn col2im_add(&self, dcols: &[f32], dx: &mut [f32]) {
        let (p, l, sample) = (self.positions(), self.l_out, self.c_in * self.len);
        in_halves(&mut dx[..self.batch * sample], sample, dcols.len(), |part, start| {
            let first = start / sample;
            for (row, ik) in dcols.chunks_exact(p).zip(0..) {
                let (i, k) = (ik / self.kernel, ik % self.kernel);
                let runs = row[first * l..].chunks_exact(l);
                for (run, b) in runs.zip(0..part.len() / sample) {
                    let out = &mut part[(b * self.c_in + i) * self.len + k..][..l];
                    out.iter_mut().zip(run).for_each(|(o, v)| *o += v);
                }
            }
        });
    }

    /// rows (C_out, B·L_out) → y (B, C_out, L_out).
    fn rows_to_channels(&self, rows: &[f32], y: &mut [f32]) {
        let (p, l, sample) = (self.positions(), self.l_out, self.c_out * self.l_out);
        in_halves(&mut y[..self.batch * sample], sample, self.batch * sample, |part, start| {
            for (block, b) in part.chunks_exact_mut(sample).zip(start / sample..) {
                for (o, out) in block.chunks_exact_mut(l).enumerate() {
                    out.copy_from_slice(&rows[o * p + b * l..][..l]);
                }
            }
        });
    }

    /// dy (B, C_out, L_out) → rows (C_out, B·L_out).
    fn channels_to_rows(&self, dy: &[f32], rows: &mut Vec<f32>) {
        let (p, l, sample) = (self.positions(), self.l_out, self.c_out * self.l_out);
        resize(rows, self.c_out * p);
        let work = rows.len();
        in_halves(rows, p, work, |part, start| {
            for (row, o) in part.chunks_exact_mut(p).zip(start / p..) {
                for (run, b) in row.chunks_exact_mut(l).zip(0..) {
                    run.copy_from_slice(&dy[b * sample + o * l..][..l]);
                }
            }
        });
    }

    /// Whether the kernel spans the whole input (L_out = 1): then the im2col matrix is xᵀ and the
    /// product yᵀ, so the products read x and write y in place (the encoder's flattening layer).
    fn direct(&self) -> bool {
        self.l_out == 1
    }

    /// The im2col matrix (C_in·K, B·L_out): its own buffer, or x viewed transposed.
    fn cols_layout(&self) -> (usize, usize, usize) {
        if self.direct() { (0, 1, self.c_in * self.kernel) } else { (0, self.positions(), 1) }
    }

    /// The product rows (C_out, B·L_out): their own buffer, or y viewed transposed.
    fn rows_layout(&self) -> (usize, usize, usize) {
        if self.direct() { (0, 1, self.c_out) } else { (0, self.positions(), 1) }
    }

    /// rows = W · cols: a = w, b = cols, c = rows.
    fn forward(&self) -> Gemm {
        let ck = self.c_in * self.kernel;
        let (b, c) = (self.cols_layout(), self.rows_layout());
        Gemm { m: self.c_out, k: ck, n: self.positions(), a: (0, ck, 1), b, c, accumulate: false }
    }

    /// dcols (+)= Wᵀ · drows: a = w, b = drows, c = dcols.
    fn backward_input(&self, accumulate: bool) -> Gemm {
        let ck = self.c_in * self.kernel;
        let (b, c) = (self.rows_layout(), self.cols_layout());
        Gemm { m: ck, k: self.c_out, n: self.positions(), a: (0, 1, ck), b, c, accumulate }
    }

    /// dW (C_out, C_in·K) (+)= drows · colsᵀ: a = drows, b = cols, c = dw.
    fn backward_weight(&self, accumulate: bool) -> Gemm {
        let ck = self.c_in * self.kernel;
        let (off, rs, cs) = self.cols_layout();
        Gemm {
            m: self.c_out,
            k: self.positions(),
            n: ck,
            a: self.rows_layout(),
            b: (off, cs, rs),
            c: (0, ck, 1),
            accumulate,
        }
    }
}

/// Sets `v` to `len` elements, keeping its allocation (the contents are overwritten by the caller).
fn resize(v: &mut Vec<f32>, len: usize) {
    v.resize(len, 0.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_one_ulp_of_f64() {
        let mut worst = 0.0f64;
        let mut x = -87.3f32;
        while x < 88.7 {
            let (got, want) = (exp(x) as f64, (x as f64).exp());
            let ulp = (want as f32).next_up() as f64 - want as f32 as f64;
            worst = worst.max((got - want).abs() / ulp);
            x += 1.37e-4;
        }
        assert!(worst <= 1.0, "exp is {worst} ulp off");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(89.0), f32::INFINITY);
        assert_eq!(exp(f32::INFINITY), f32::INFINITY);
        assert_eq!(exp(-88.0), 0.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert!(exp(f32::NAN).is_nan());
    }
}
