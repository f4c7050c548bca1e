//! 1-D convolution, channels first, stride 1, no padding (`shaders/conv1d.wgsl`), with its input and
//! weight gradients. The CPU backend runs each as one product with an im2col matrix.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::{BiasLayout, Gemm, Worker, epilogue, in_halves, store};
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{Accumulate, Activation, BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, Tuning, flat, optional_input, optional_output, slot};

/// x: (batch, c_in, len_in), w: (c_out, c_in, kernel), bias: (c_out), y: (batch, c_out, len_out)
/// with len_out = len_in − kernel + 1: `y[b,o,l] = act(Σ_{i,k} x[b,i,l+k] · w[o,i,k] + bias[o])`;
/// `pre` as in `Matmul`. Each backend fixes its own summation order (the CPU: one product of
/// W with the im2col matrix).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Conv1d {
    pub x: BufferId,
    pub w: BufferId,
    pub bias: Option<BufferId>,
    pub y: BufferId,
    pub pre: Option<BufferId>,
    pub batch: u32,
    pub c_in: u32,
    pub c_out: u32,
    pub len_in: u32,
    pub kernel: u32,
    pub act: Activation,
}

/// `dx[b,i,l] (+)= Σ_{o,k: 0 ≤ l−k < len_out} dy[b,o,l−k] · w[o,i,k]`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Conv1dBackwardInput {
    pub dy: BufferId,
    pub w: BufferId,
    pub dx: BufferId,
    pub batch: u32,
    pub c_in: u32,
    pub c_out: u32,
    pub len_in: u32,
    pub kernel: u32,
    pub accumulate: Accumulate,
}

/// `dw[o,i,k] (+)= Σ_{b,l} dy[b,o,l] · x[b,i,l+k]`, and when `d_bias`
/// is set, `d_bias[o] (+)= Σ_{b,l} dy[b,o,l]`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Conv1dBackwardWeight {
    pub dy: BufferId,
    pub x: BufferId,
    pub dw: BufferId,
    pub d_bias: Option<BufferId>,
    pub batch: u32,
    pub c_in: u32,
    pub c_out: u32,
    pub len_in: u32,
    pub kernel: u32,
    pub accumulate: Accumulate,
}

impl ProgramBuilder<'_> {
    fn conv_dims(&self, op: &str, x: Tensor, w: Tensor, y: Tensor) -> Result<[u32; 5]> {
        let (xs, ws, ys) = (self.shape(x), self.shape(w), self.shape(y));
        let ok = match (xs, ws, ys) {
            ([b, ci, l], [co, wci, k], [yb, yco, yl]) => {
                ci == wci && b == yb && co == yco && *k >= 1 && l >= k && *yl == l - k + 1
            }
            _ => false,
        };
        if !ok {
            return Err(self.err(
                op,
                format!(
                    "x {}, w {}, y {}: expected x (B, C_in, L), w (C_out, C_in, K) with K ≤ L, y (B, C_out, L − K + 1)",
                    self.describe(x),
                    self.describe(w),
                    self.describe(y)
                ),
            ));
        }
        Ok([xs[0] as u32, xs[1] as u32, ws[0] as u32, xs[2] as u32, ws[2] as u32])
    }

    /// `y = act(conv1d(x, w) + b)`.
    pub fn conv1d(
        &mut self,
        x: Tensor,
        w: Tensor,
        b: Option<Tensor>,
        y: Tensor,
        pre: Option<Tensor>,
        act: Activation,
    ) -> Result<()> {
        const OP: &str = "conv1d";
        self.check_fused(OP, x, w, b, y, pre, act)?;
        let [batch, c_in, c_out, len_in, kernel] = self.conv_dims(OP, x, w, y)?;
        if let Some(b) = b
            && self.len(b) != c_out as usize
        {
            return Err(self.err(OP, format!("bias {} must have C_out = {c_out} elements", self.describe(b))));
        }
        self.push(Kernel::Conv1d(Conv1d {
            x: x.id(),
            w: w.id(),
            bias: b.map(Tensor::id),
            y: y.id(),
            pre: pre.map(Tensor::id),
            batch,
            c_in,
            c_out,
            len_in,
            kernel,
            act,
        }));
        Ok(())
    }

    /// Gradient of conv1d w.r.t. its input.
    pub fn conv1d_backward_input(&mut self, dy: Tensor, w: Tensor, dx: Tensor, accumulate: Accumulate) -> Result<()> {
        const OP: &str = "conv1d_backward_input";
        self.check(OP, &[dy, w], &[dx], DType::F32)?;
        let [batch, c_in, c_out, len_in, kernel] = self.conv_dims(OP, dx, w, dy)?;
        self.push(Kernel::Conv1dBackwardInput(Conv1dBackwardInput {
            dy: dy.id(),
            w: w.id(),
            dx: dx.id(),
            batch,
            c_in,
            c_out,
            len_in,
            kernel,
            accumulate,
        }));
        Ok(())
    }

    /// Gradients of conv1d w.r.t. its weights and (optionally) bias.
    pub fn conv1d_backward_weight(
        &mut self,
        dy: Tensor,
        x: Tensor,
        dw: Tensor,
        d_bias: Option<Tensor>,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "conv1d_backward_weight";
        let outputs: Vec<Tensor> = [Some(dw), d_bias].into_iter().flatten().collect();
        self.check(OP, &[dy, x], &outputs, DType::F32)?;
        let [batch, c_in, c_out, len_in, kernel] = self.conv_dims(OP, x, dw, dy)?;
        if let Some(db) = d_bias
            && self.len(db) != c_out as usize
        {
            return Err(self.err(OP, format!("d_bias {} must have C_out = {c_out} elements", self.describe(db))));
        }
        self.push(Kernel::Conv1dBackwardWeight(Conv1dBackwardWeight {
            dy: dy.id(),
            x: x.id(),
            dw: dw.id(),
            d_bias: d_bias.map(Tensor::id),
            batch,
            c_in,
            c_out,
            len_in,
            kernel,
            accumulate,
        }));
        Ok(())
    }
}

impl KernelOp for Conv1d {
    fn execute(&self, worker: &mut Worker) {
        let Conv1d { x, w, bias, y, pre, batch, c_in, c_out, len_in, kernel, act } = *self;
        let mut out = worker.take(y);
        let mut pre_out = pre.map(|p| worker.take(p));
        let ys: &mut [f32] = bytemuck::cast_slice_mut(&mut out);
        let conv = ConvDims::new(batch, c_in, c_out, len_in, kernel);
        // One product over every output position: W times the im2col matrix (columns
        // (b, t)), then (o, b, t) → (b, o, t).
        let Worker { buffers, conv_cols, conv_rows, .. } = worker;
        let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
        if conv.direct() {
            conv.forward().run(f(w), f(x), ys);
        } else {
            conv.im2col(f(x), conv_cols);
            resize(conv_rows, conv.positions() * conv.c_out);
            conv.forward().run(f(w), conv_cols, conv_rows);
            conv.rows_to_channels(conv_rows, ys);
        }
        let pre_slice = pre_out.as_mut().map(|p| bytemuck::cast_slice_mut::<u32, f32>(p));
        epilogue(ys, bias.map(|b| (f(b), BiasLayout::PerRun(conv.l_out))), pre_slice, act);
        worker.put(y, out);
        if let (Some(id), Some(p)) = (pre, pre_out) {
            worker.put(id, p);
        }
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Conv1d { x, w, bias, y, pre, batch, c_in, c_out, len_in, kernel, act } = *self;
        let params = ConvParams {
            batch,
            c_in,
            c_out,
            len_in,
            kernel,
            act: act.code(),
            flags: u32::from(bias.is_some()) | (u32::from(pre.is_some()) << 1),
            accumulate: 0,
        };
        let slots = vec![slot(x), slot(w), optional_input(bias), slot(y), optional_output(pre)];
        flat(Entry::Conv1d, params, slots, batch * c_out * (len_in - kernel + 1), tuning)
    }
}

impl KernelOp for Conv1dBackwardInput {
    fn execute(&self, worker: &mut Worker) {
        let Conv1dBackwardInput { dy, w, dx, batch, c_in, c_out, len_in, kernel, accumulate } = *self;
        let mut out = worker.take(dx);
        let d: &mut [f32] = bytemuck::cast_slice_mut(&mut out);
        let conv = ConvDims::new(batch, c_in, c_out, len_in, kernel);
        // d(im2col) = Wᵀ times dy as (o, (b, t)), scattered back onto dx.
        let Worker { buffers, conv_cols, conv_rows, .. } = worker;
        let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
        if conv.direct() {
            conv.backward_input(accumulate).run(f(w), f(dy), d);
        } else {
            conv.channels_to_rows(f(dy), conv_rows);
            resize(conv_cols, conv.positions() * conv.c_in * conv.kernel);
            conv.backward_input(Accumulate::Overwrite).run(f(w), conv_rows, conv_cols);
            if accumulate == Accumulate::Overwrite {
                d.fill(0.0);
            }
            conv.col2im_add(conv_cols, d);
        }
        worker.put(dx, out);
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Conv1dBackwardInput { dy, w, dx, batch, c_in, c_out, len_in, kernel, accumulate } = *self;
        let params = ConvParams { batch, c_in, c_out, len_in, kernel, act: 0, flags: 0, accumulate: accumulate.into() };
        flat(Entry::Conv1dBackwardInput, params, vec![slot(dy), slot(w), slot(dx)], batch * c_in * len_in, tuning)
    }
}

impl KernelOp for Conv1dBackwardWeight {
    fn execute(&self, worker: &mut Worker) {
        let Conv1dBackwardWeight { dy, x, dw, d_bias, batch, c_in, c_out, len_in, kernel, accumulate } = *self;
        let mut out = worker.take(dw);
        let mut db_out = d_bias.map(|b| worker.take(b));
        let d: &mut [f32] = bytemuck::cast_slice_mut(&mut out);
        let conv = ConvDims::new(batch, c_in, c_out, len_in, kernel);
        // dW (+)= dy as (o, (b, t)) times im2col(x)ᵀ.
        let Worker { buffers, conv_cols, conv_rows, .. } = worker;
        let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
        let (rows, cols) = if conv.direct() {
            (f(dy), f(x))
        } else {
            conv.im2col(f(x), conv_cols);
            conv.channels_to_rows(f(dy), conv_rows);
            (&conv_rows[..], &conv_cols[..])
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
        worker.put(dw, out);
        if let (Some(id), Some(db)) = (d_bias, db_out) {
            worker.put(id, db);
        }
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Conv1dBackwardWeight { dy, x, dw, d_bias, batch, c_in, c_out, len_in, kernel, accumulate } = *self;
        let params = ConvParams {
            batch,
            c_in,
            c_out,
            len_in,
            kernel,
            act: 0,
            flags: d_bias.is_some().into(),
            accumulate: accumulate.into(),
        };
        let slots = vec![slot(dy), slot(x), slot(dw), optional_output(d_bias)];
        flat(Entry::Conv1dBackwardWeight, params, slots, c_out * c_in * kernel + c_out, tuning)
    }
}

/// Conv1d sizes and the gemm of each (batch element, kernel tap): x (B, C_in, L), w (C_out, C_in,
/// K), y (B, C_out, L_out). Tap k of w is the (C_out, C_in) matrix with strides (C_in·K, K).
pub(crate) struct ConvDims {
    batch: usize,
    c_in: usize,
    c_out: usize,
    len: usize,
    kernel: usize,
    l_out: usize,
}

impl ConvDims {
    pub(crate) fn new(batch: u32, c_in: u32, c_out: u32, len: u32, kernel: u32) -> Self {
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
        Gemm { m: self.c_out, k: ck, n: self.positions(), a: (0, ck, 1), b, c, accumulate: Accumulate::Overwrite }
    }

    /// dcols (+)= Wᵀ · drows: a = w, b = drows, c = dcols.
    fn backward_input(&self, accumulate: Accumulate) -> Gemm {
        let ck = self.c_in * self.kernel;
        let (b, c) = (self.rows_layout(), self.cols_layout());
        Gemm { m: ck, k: self.c_out, n: self.positions(), a: (0, 1, ck), b, c, accumulate }
    }

    /// dW (C_out, C_in·K) (+)= drows · colsᵀ: a = drows, b = cols, c = dw.
    fn backward_weight(&self, accumulate: Accumulate) -> Gemm {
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

    /// Values one pass over the conv's matrices touches: what decides whether it shares its work
    /// with the other thread.
    pub(crate) fn pass_values(&self) -> usize {
        self.positions() * (self.c_in * self.kernel).max(self.c_out)
    }

    /// Multiply-adds of the conv's one product.
    pub(crate) fn product_macs(&self) -> usize {
        self.positions() * self.c_in * self.kernel * self.c_out
    }
}

/// Sets `v` to `len` elements, keeping its allocation (the contents are overwritten by the caller).
fn resize(v: &mut Vec<f32>, len: usize) {
    v.resize(len, 0.0);
}

/// `conv1d.wgsl` `ConvParams` (shared by the three entries).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct ConvParams {
    batch: u32,
    c_in: u32,
    c_out: u32,
    len_in: u32,
    kernel: u32,
    act: u32,
    flags: u32,
    accumulate: u32,
}
