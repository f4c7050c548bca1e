//! Reductions and row-wise normalisations (`shaders/reduce.wgsl`): sum, mean, max and min along an
//! axis, log-sum-exp and L2 normalisation of rows, and their gradients, each in a fixed order.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::{Worker, in_halves, store};
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{Accumulate, BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, Tuning, flat, slot};

/// Reductions along the middle axis of an (outer, n, inner) view.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum ReduceOp {
    Sum,
    Mean,
    Max,
    Min,
}

impl ReduceOp {
    pub(crate) fn code(self) -> u32 {
        self as u32
    }
}

/// View x as (outer, n, inner): `y[o·inner + j] (+)= op_{k<n} x[(o·n + k)·inner + j]`, k increasing.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Reduce {
    pub x: BufferId,
    pub y: BufferId,
    pub outer: u32,
    pub n: u32,
    pub inner: u32,
    pub op: ReduceOp,
    pub accumulate: Accumulate,
}

/// Gradient of `Reduce` (y is its output): Sum: dx = dy; Mean: dx = dy / n; Max/Min: dx = dy at
/// the first k with x == y, 0 elsewhere.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReduceBackward {
    pub x: BufferId,
    pub y: BufferId,
    pub dy: BufferId,
    pub dx: BufferId,
    pub outer: u32,
    pub n: u32,
    pub inner: u32,
    pub op: ReduceOp,
    pub accumulate: Accumulate,
}

/// x: (rows, cols) → y (rows) = T · ln Σ_j exp(x[r,j] / T), computed around the row max.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LogSumExp {
    pub x: BufferId,
    pub y: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub temperature: f32,
}

/// `dx[r,j] (+)= dy[r] · exp((x[r,j] − y[r]) / T)`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LogSumExpBackward {
    pub x: BufferId,
    pub y: BufferId,
    pub dy: BufferId,
    pub dx: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub temperature: f32,
    pub accumulate: Accumulate,
}

/// x: (rows, cols) → `y[r] = x[r] / max(‖x[r]‖₂, 1e-12)`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct L2Normalize {
    pub x: BufferId,
    pub y: BufferId,
    pub rows: u32,
    pub cols: u32,
}

/// `dx[r] (+)= (dy[r] − y[r]·(y[r]·dy[r])) / ‖x[r]‖` when ‖x[r]‖ > 1e-12, else dy[r] / 1e-12.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct L2NormalizeBackward {
    pub x: BufferId,
    pub y: BufferId,
    pub dy: BufferId,
    pub dx: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub accumulate: Accumulate,
}

impl ProgramBuilder<'_> {
    fn reduce_view(&self, op: &str, x: Tensor, axis: usize, y: Tensor) -> Result<(u32, u32, u32)> {
        let shape = self.shape(x);
        if axis >= shape.len() {
            return Err(self.err(op, format!("axis {axis} out of range for {}", self.describe(x))));
        }
        let outer: usize = shape[..axis].iter().product();
        let inner: usize = shape[axis + 1..].iter().product();
        if self.len(y) != outer * inner {
            return Err(self.err(
                op,
                format!(
                    "reducing {} over axis {axis} gives {} elements, but {} has {}",
                    self.describe(x),
                    outer * inner,
                    self.describe(y),
                    self.len(y)
                ),
            ));
        }
        Ok((outer as u32, shape[axis] as u32, inner as u32))
    }

    /// `y (+)= op over axis of x`, in a fixed order.
    pub fn reduce(&mut self, x: Tensor, axis: usize, y: Tensor, op: ReduceOp, accumulate: Accumulate) -> Result<()> {
        const OP: &str = "reduce";
        self.check(OP, &[x], &[y], DType::F32)?;
        let (outer, n, inner) = self.reduce_view(OP, x, axis, y)?;
        self.push(Kernel::Reduce(Reduce { x: x.id(), y: y.id(), outer, n, inner, op, accumulate }));
        Ok(())
    }

    /// Sum or mean of all elements into a one-element tensor.
    pub fn reduce_all(&mut self, x: Tensor, y: Tensor, op: ReduceOp, accumulate: Accumulate) -> Result<()> {
        const OP: &str = "reduce_all";
        self.check(OP, &[x], &[y], DType::F32)?;
        if self.len(y) != 1 {
            return Err(self.err(OP, format!("output {} must have one element", self.describe(y))));
        }
        self.push(Kernel::Reduce(Reduce {
            x: x.id(),
            y: y.id(),
            outer: 1,
            n: self.len(x) as u32,
            inner: 1,
            op,
            accumulate,
        }));
        Ok(())
    }

    /// Gradient of `reduce` (y is its output, dy its upstream gradient).
    #[allow(clippy::too_many_arguments)]
    pub fn reduce_backward(
        &mut self,
        x: Tensor,
        axis: usize,
        y: Tensor,
        dy: Tensor,
        dx: Tensor,
        op: ReduceOp,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "reduce_backward";
        self.check(OP, &[x, y, dy], &[dx], DType::F32)?;
        let (outer, n, inner) = self.reduce_view(OP, x, axis, y)?;
        self.same_len(OP, y, dy)?;
        self.same_len(OP, x, dx)?;
        self.push(Kernel::ReduceBackward(ReduceBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            outer,
            n,
            inner,
            op,
            accumulate,
        }));
        Ok(())
    }

    /// Gradient of `reduce_all`.
    pub fn reduce_all_backward(
        &mut self,
        x: Tensor,
        y: Tensor,
        dy: Tensor,
        dx: Tensor,
        op: ReduceOp,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "reduce_all_backward";
        self.check(OP, &[x, y, dy], &[dx], DType::F32)?;
        self.same_len(OP, x, dx)?;
        if self.len(y) != 1 || self.len(dy) != 1 {
            return Err(
                self.err(OP, format!("y {} and dy {} must have one element", self.describe(y), self.describe(dy)))
            );
        }
        let n = self.len(x) as u32;
        self.push(Kernel::ReduceBackward(ReduceBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            outer: 1,
            n,
            inner: 1,
            op,
            accumulate,
        }));
        Ok(())
    }

    fn row_reduce_dims(&self, op: &str, x: Tensor, y: Tensor) -> Result<(u32, u32)> {
        let (rows, cols) = self.rows_cols(x);
        if self.len(y) != rows {
            return Err(self.err(
                op,
                format!("{} must have one value per row of {} ({rows})", self.describe(y), self.describe(x)),
            ));
        }
        Ok((rows as u32, cols as u32))
    }

    /// `y[r] = T · ln Σ_j exp(x[r, j] / T)`.
    pub fn logsumexp(&mut self, x: Tensor, y: Tensor, temperature: f32) -> Result<()> {
        const OP: &str = "logsumexp";
        self.check(OP, &[x], &[y], DType::F32)?;
        let (rows, cols) = self.row_reduce_dims(OP, x, y)?;
        self.push(Kernel::LogSumExp(LogSumExp { x: x.id(), y: y.id(), rows, cols, temperature }));
        Ok(())
    }

    /// Gradient of `logsumexp`.
    pub fn logsumexp_backward(
        &mut self,
        x: Tensor,
        y: Tensor,
        dy: Tensor,
        dx: Tensor,
        temperature: f32,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "logsumexp_backward";
        self.check(OP, &[x, y, dy], &[dx], DType::F32)?;
        let (rows, cols) = self.row_reduce_dims(OP, x, y)?;
        self.same_len(OP, y, dy)?;
        self.same_len(OP, x, dx)?;
        self.push(Kernel::LogSumExpBackward(LogSumExpBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            rows,
            cols,
            temperature,
            accumulate,
        }));
        Ok(())
    }

    /// Rows scaled to unit L2 norm.
    pub fn l2_normalize(&mut self, x: Tensor, y: Tensor) -> Result<()> {
        const OP: &str = "l2_normalize";
        self.check(OP, &[x], &[y], DType::F32)?;
        self.same_len(OP, x, y)?;
        let (rows, cols) = self.rows_cols(x);
        self.push(Kernel::L2Normalize(L2Normalize { x: x.id(), y: y.id(), rows: rows as u32, cols: cols as u32 }));
        Ok(())
    }

    /// Gradient of `l2_normalize`.
    pub fn l2_normalize_backward(
        &mut self,
        x: Tensor,
        y: Tensor,
        dy: Tensor,
        dx: Tensor,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "l2_normalize_backward";
        self.check(OP, &[x, y, dy], &[dx], DType::F32)?;
        self.same_len(OP, x, y)?;
        self.same_len(OP, x, dy)?;
        self.same_len(OP, x, dx)?;
        let (rows, cols) = self.rows_cols(x);
        self.push(Kernel::L2NormalizeBackward(L2NormalizeBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            rows: rows as u32,
            cols: cols as u32,
            accumulate,
        }));
        Ok(())
    }
}

impl KernelOp for Reduce {
    fn execute(&self, worker: &mut Worker) {
        let Reduce { x, y, outer, n, inner, op, accumulate } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (xs, n, inner) = (w.floats(x), n as usize, inner as usize);
            let ys = &mut ys[..outer as usize * inner];
            in_halves(ys, 1, n * ys.len(), |part, start| reduce_outputs(xs, part, start, n, inner, op, accumulate));
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Reduce { x, y, outer, n, inner, op, accumulate } = *self;
        let params = ReduceParams { outer, n, inner, op: op.code(), accumulate: accumulate.into(), _pad: [0; 3] };
        flat(Entry::Reduce, params, vec![slot(x), slot(y)], outer * inner, tuning)
    }
}

impl KernelOp for ReduceBackward {
    fn execute(&self, worker: &mut Worker) {
        let ReduceBackward { x, y, dy, dx, outer, n, inner, op, accumulate } = *self;
        worker.with_outputs([dx], |w, [d]| {
            let (xs, ysv, g) = (w.floats(x), w.floats(y), w.floats(dy));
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
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let ReduceBackward { x, y, dy, dx, outer, n, inner, op, accumulate } = *self;
        let params = ReduceParams { outer, n, inner, op: op.code(), accumulate: accumulate.into(), _pad: [0; 3] };
        flat(Entry::ReduceBackward, params, vec![slot(x), slot(y), slot(dy), slot(dx)], outer * inner, tuning)
    }
}

impl KernelOp for LogSumExp {
    fn execute(&self, worker: &mut Worker) {
        let LogSumExp { x, y, rows, cols, temperature } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (xs, c) = (w.floats(x), cols as usize);
            for r in 0..rows as usize {
                let row = &xs[r * c..(r + 1) * c];
                let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) / temperature;
                let sum: f32 = row.iter().map(|&v| (v / temperature - max).exp()).sum();
                ys[r] = temperature * (max + sum.ln());
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let LogSumExp { x, y, rows, cols, temperature } = *self;
        flat(
            Entry::LogSumExp,
            RowParams { rows, cols, temperature, accumulate: 0 },
            vec![slot(x), slot(y)],
            rows,
            tuning,
        )
    }
}

impl KernelOp for LogSumExpBackward {
    fn execute(&self, worker: &mut Worker) {
        let LogSumExpBackward { x, y, dy, dx, rows, cols, temperature, accumulate } = *self;
        worker.with_outputs([dx], |w, [d]| {
            let (xs, ys, g, c) = (w.floats(x), w.floats(y), w.floats(dy), cols as usize);
            for r in 0..rows as usize {
                for j in 0..c {
                    let i = r * c + j;
                    store(&mut d[i], g[r] * ((xs[i] - ys[r]) / temperature).exp(), accumulate);
                }
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let LogSumExpBackward { x, y, dy, dx, rows, cols, temperature, accumulate } = *self;
        let params = RowParams { rows, cols, temperature, accumulate: accumulate.into() };
        flat(Entry::LogSumExpBackward, params, vec![slot(x), slot(y), slot(dy), slot(dx)], rows * cols, tuning)
    }
}

impl KernelOp for L2Normalize {
    fn execute(&self, worker: &mut Worker) {
        let L2Normalize { x, y, rows, cols } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (xs, c) = (w.floats(x), cols as usize);
            for r in 0..rows as usize {
                let norm = row_norm(&xs[r * c..(r + 1) * c]).max(L2_EPS);
                for j in 0..c {
                    ys[r * c + j] = xs[r * c + j] / norm;
                }
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let L2Normalize { x, y, rows, cols } = *self;
        let params = RowParams { rows, cols, temperature: 1.0, accumulate: 0 };
        flat(Entry::L2Normalize, params, vec![slot(x), slot(y)], rows, tuning)
    }
}

impl KernelOp for L2NormalizeBackward {
    fn execute(&self, worker: &mut Worker) {
        let L2NormalizeBackward { x, y, dy, dx, rows, cols, accumulate } = *self;
        worker.with_outputs([dx], |w, [d]| {
            let (xs, ys, g, c) = (w.floats(x), w.floats(y), w.floats(dy), cols as usize);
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
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let L2NormalizeBackward { x, y, dy, dx, rows, cols, accumulate } = *self;
        let params = RowParams { rows, cols, temperature: 1.0, accumulate: accumulate.into() };
        flat(Entry::L2NormalizeBackward, params, vec![slot(x), slot(y), slot(dy), slot(dx)], rows, tuning)
    }
}

/// Norm floor of `L2Normalize`.
const L2_EPS: f32 = 1e-12;

fn row_norm(row: &[f32]) -> f32 {
    row.iter().map(|v| v * v).sum::<f32>().sqrt()
}

/// The outputs `start..start + ys.len()` of a reduction over the middle axis of x (outer, n, inner).
/// Whole row segments at a time (contiguous, vectorised) rather than one strided column per output:
/// each output still combines k = 0, 1, … in order, so results are unchanged.
fn reduce_outputs(
    xs: &[f32],
    ys: &mut [f32],
    start: usize,
    n: usize,
    inner: usize,
    op: ReduceOp,
    accumulate: Accumulate,
) {
    let finish = |a: f32| if op == ReduceOp::Mean { a / n as f32 } else { a };
    if inner == 1 {
        // Each output folds one contiguous run of n values (a loss's sum): the same order, without
        // a one-value row step per element.
        for (y, o) in ys.iter_mut().zip(start..) {
            let run = &xs[o * n..(o + 1) * n];
            let first = run[0];
            let folded = match op {
                ReduceOp::Sum | ReduceOp::Mean => run[1..].iter().fold(first, |a, &v| a + v),
                ReduceOp::Max => run[1..].iter().fold(first, |a, &v| a.max(v)),
                ReduceOp::Min => run[1..].iter().fold(first, |a, &v| a.min(v)),
            };
            store(y, finish(folded), accumulate);
        }
        return;
    }
    let mut acc = Vec::with_capacity(inner.min(ys.len()));
    let mut done = 0;
    while done < ys.len() {
        let (o, j) = ((start + done) / inner, (start + done) % inner);
        let width = (inner - j).min(ys.len() - done);
        let block = &xs[o * n * inner..(o + 1) * n * inner];
        acc.clear();
        acc.extend_from_slice(&block[j..j + width]);
        combine_rows(&mut acc, block, inner, j, op);
        for (y, &a) in ys[done..done + width].iter_mut().zip(&acc) {
            store(y, finish(a), accumulate);
        }
        done += width;
    }
}

/// `acc[i] = op(acc[i], row[at + i])` for every row of `block` after the first (rows `inner` long),
/// in order; one loop per op so each vectorises, as a pulp operation so that the loops are compiled
/// into the AVX2+FMA code (as a closure under `wide` they stayed SSE2; see `EpilogueBlock` in
/// `cpu.rs`). The same element-wise arithmetic either way.
fn combine_rows(acc: &mut [f32], block: &[f32], inner: usize, at: usize, op: ReduceOp) {
    pulp::Arch::new().dispatch(CombineRows { acc, block, inner, at, op })
}

struct CombineRows<'a> {
    acc: &'a mut [f32],
    block: &'a [f32],
    inner: usize,
    at: usize,
    op: ReduceOp,
}

impl pulp::WithSimd for CombineRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let CombineRows { acc, block, inner, at, op } = self;
        let width = acc.len();
        for row in block.chunks_exact(inner).skip(1) {
            let row = &row[at..at + width];
            match op {
                ReduceOp::Sum | ReduceOp::Mean => acc.iter_mut().zip(row).for_each(|(a, &v)| *a += v),
                ReduceOp::Max => acc.iter_mut().zip(row).for_each(|(a, &v)| *a = a.max(v)),
                ReduceOp::Min => acc.iter_mut().zip(row).for_each(|(a, &v)| *a = a.min(v)),
            }
        }
    }
}

// Params structs: field for field the WGSL structs of the same name in `shaders/reduce.wgsl`.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct ReduceParams {
    outer: u32,
    n: u32,
    inner: u32,
    op: u32,
    accumulate: u32,
    _pad: [u32; 3],
}

/// `RowParams`: log-sum-exp and L2 normalisation (`temperature` is 1 for the latter).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct RowParams {
    rows: u32,
    cols: u32,
    temperature: f32,
    accumulate: u32,
}
