//! The strided batched matrix product (`shaders/matmul.wgsl`) and the linear layers over an
//! ensemble dimension that it serves, forward and backward.

use serde::Serialize;

use super::KernelOp;
use super::reduce::{Reduce, ReduceOp};
use crate::Result;
use crate::compute::cpu::{BiasLayout, Gemm, SPLIT_MACS, Worker, epilogue, faer_product, product, split_optional};
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{Accumulate, Activation, BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, MAX_GROUPS, Tuning, bytes, optional_input, optional_output, slot};

/// `Matmul`: for e < batch, m < rows, n < cols:
/// `c[c_off + e·c_se + m·cols + n] (+)= act(Σ_{k<depth} a[a_off + e·a_se + m·a_sm + k·a_sk] · b[b_off + e·b_se + k·b_sk + n·b_sn] + bias[e·cols + n])`,
/// summing k in increasing order. When `pre` is set, the value before the activation is stored
/// there (same layout as `c`). `accumulate` is only allowed with `Identity` and no bias.
/// Strides express transposes and broadcasting (a stride of 0 reuses one operand for every e).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Matmul {
    pub a: BufferId,
    pub b: BufferId,
    pub bias: Option<BufferId>,
    pub c: BufferId,
    pub pre: Option<BufferId>,
    pub batch: u32,
    pub rows: u32,
    pub cols: u32,
    pub depth: u32,
    pub a_off: u32,
    pub a_se: u32,
    pub a_sm: u32,
    pub a_sk: u32,
    pub b_off: u32,
    pub b_se: u32,
    pub b_sk: u32,
    pub b_sn: u32,
    pub c_off: u32,
    pub c_se: u32,
    pub act: Activation,
    pub accumulate: Accumulate,
}

impl ProgramBuilder<'_> {
    /// `y[e] = act(x[e]·w[e] + b[e])`; `pre` keeps the pre-activation (needed by swish's backward).
    pub fn linear(
        &mut self,
        x: Tensor,
        w: Tensor,
        b: Option<Tensor>,
        y: Tensor,
        pre: Option<Tensor>,
        act: Activation,
    ) -> Result<()> {
        const OP: &str = "linear";
        self.check_fused(OP, x, w, b, y, pre, act)?;
        let (xs, ws, ys) = (self.ebd(OP, x)?, self.ebd(OP, w)?, self.ebd(OP, y)?);
        let (e, i, o) = (ws.e, ws.b, ws.d);
        if (xs.e != e && xs.e != 1) || xs.d != i || ys.e != e || ys.b != xs.b || ys.d != o {
            return Err(self.err(
                OP,
                format!(
                    "x {} · w {} → y {}: expected x (E or 1, B, I), w (E, I, O), y (E, B, O)",
                    self.describe(x),
                    self.describe(w),
                    self.describe(y)
                ),
            ));
        }
        if let Some(b) = b
            && self.len(b) != e * o
        {
            return Err(self.err(
                OP,
                format!("bias {} must have E·O = {} elements for w {}", self.describe(b), e * o, self.describe(w)),
            ));
        }
        let bsz = xs.b;
        self.push(Kernel::Matmul(Matmul {
            a: x.id(),
            b: w.id(),
            bias: b.map(Tensor::id),
            c: y.id(),
            pre: pre.map(Tensor::id),
            batch: e as u32,
            rows: bsz as u32,
            cols: o as u32,
            depth: i as u32,
            a_off: 0,
            a_se: if xs.e == 1 { 0 } else { (bsz * i) as u32 },
            a_sm: i as u32,
            a_sk: 1,
            b_off: 0,
            b_se: (i * o) as u32,
            b_sk: o as u32,
            b_sn: 1,
            c_off: 0,
            c_se: (bsz * o) as u32,
            act,
            accumulate: Accumulate::Overwrite,
        }));
        Ok(())
    }

    /// Gradient of a linear layer w.r.t. its input: `dx[e] (+)= dy[e]·w[e]ᵀ`, summed over members
    /// when one x fed them all.
    pub fn linear_backward_input(&mut self, dy: Tensor, w: Tensor, dx: Tensor, accumulate: Accumulate) -> Result<()> {
        const OP: &str = "linear_backward_input";
        self.check(OP, &[dy, w], &[dx], DType::F32)?;
        let (dys, ws, dxs) = (self.ebd(OP, dy)?, self.ebd(OP, w)?, self.ebd(OP, dx)?);
        let (e, i, o) = (ws.e, ws.b, ws.d);
        if dys.e != e || dys.d != o || (dxs.e != e && dxs.e != 1) || dxs.b != dys.b || dxs.d != i {
            return Err(self.err(
                OP,
                format!(
                    "dy {} with w {} → dx {}: expected dy (E, B, O), w (E, I, O), dx (E or 1, B, I)",
                    self.describe(dy),
                    self.describe(w),
                    self.describe(dx)
                ),
            ));
        }
        let bsz = dys.b;
        let member_product = |batch: usize, a_off: usize, b_off: usize, accumulate: Accumulate| {
            Kernel::Matmul(Matmul {
                a: dy.id(),
                b: w.id(),
                bias: None,
                c: dx.id(),
                pre: None,
                batch: batch as u32,
                rows: bsz as u32,
                cols: i as u32,
                depth: o as u32,
                a_off: a_off as u32,
                a_se: (bsz * o) as u32,
                a_sm: o as u32,
                a_sk: 1,
                b_off: b_off as u32,
                b_se: (i * o) as u32,
                b_sk: 1,
                b_sn: o as u32,
                c_off: 0,
                c_se: (bsz * i) as u32,
                act: Activation::Identity,
                accumulate,
            })
        };
        if dxs.e == e {
            self.push(member_product(e, 0, 0, accumulate));
        } else {
            // One x fed every member: dx = Σ_e dy[e]·w[e]ᵀ, as E accumulating products in member order.
            for member in 0..e {
                self.push(member_product(
                    1,
                    member * bsz * o,
                    member * i * o,
                    if member > 0 { Accumulate::Add } else { accumulate },
                ));
            }
        }
        Ok(())
    }

    /// Gradient of a linear layer w.r.t. its weights: `dw[e] (+)= x[e]ᵀ·dy[e]`.
    pub fn linear_backward_weight(&mut self, x: Tensor, dy: Tensor, dw: Tensor, accumulate: Accumulate) -> Result<()> {
        const OP: &str = "linear_backward_weight";
        self.check(OP, &[x, dy], &[dw], DType::F32)?;
        let (xs, dys, dws) = (self.ebd(OP, x)?, self.ebd(OP, dy)?, self.ebd(OP, dw)?);
        let (e, i, o) = (dws.e, dws.b, dws.d);
        if (xs.e != e && xs.e != 1) || xs.d != i || dys.e != e || dys.b != xs.b || dys.d != o {
            return Err(self.err(
                OP,
                format!(
                    "x {} and dy {} → dw {}: expected x (E or 1, B, I), dy (E, B, O), dw (E, I, O)",
                    self.describe(x),
                    self.describe(dy),
                    self.describe(dw)
                ),
            ));
        }
        let bsz = xs.b;
        self.push(Kernel::Matmul(Matmul {
            a: x.id(),
            b: dy.id(),
            bias: None,
            c: dw.id(),
            pre: None,
            batch: e as u32,
            rows: i as u32,
            cols: o as u32,
            depth: bsz as u32,
            a_off: 0,
            a_se: if xs.e == 1 { 0 } else { (bsz * i) as u32 },
            a_sm: 1,
            a_sk: i as u32,
            b_off: 0,
            b_se: (bsz * o) as u32,
            b_sk: o as u32,
            b_sn: 1,
            c_off: 0,
            c_se: (i * o) as u32,
            act: Activation::Identity,
            accumulate,
        }));
        Ok(())
    }

    /// Gradient w.r.t. a bias: `db[e] (+)= Σ_b dy[e, b]`.
    pub fn bias_backward(&mut self, dy: Tensor, db: Tensor, accumulate: Accumulate) -> Result<()> {
        const OP: &str = "bias_backward";
        self.check(OP, &[dy], &[db], DType::F32)?;
        let dys = self.ebd(OP, dy)?;
        if self.len(db) != dys.e * dys.d {
            return Err(self.err(
                OP,
                format!(
                    "db {} must have E·O = {} elements for dy {}",
                    self.describe(db),
                    dys.e * dys.d,
                    self.describe(dy)
                ),
            ));
        }
        self.push(Kernel::Reduce(Reduce {
            x: dy.id(),
            y: db.id(),
            outer: dys.e as u32,
            n: dys.b as u32,
            inner: dys.d as u32,
            op: ReduceOp::Sum,
            accumulate,
        }));
        Ok(())
    }
}

impl KernelOp for Matmul {
    fn execute(&self, worker: &mut Worker) {
        let mut c = worker.take(self.c);
        let mut pre = self.pre.map(|p| worker.take(p));
        matmul(
            self,
            worker.floats(self.a),
            worker.floats(self.b),
            self.bias.map(|b| worker.floats(b)),
            bytemuck::cast_slice_mut(&mut c),
            pre.as_mut().map(|p| bytemuck::cast_slice_mut(p)),
        );
        worker.put(self.c, c);
        if let (Some(id), Some(p)) = (self.pre, pre) {
            worker.put(id, p);
        }
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let m = self;
        let (wx, wy) = tuning.matmul_wg;
        let flags = u32::from(m.bias.is_some()) | (u32::from(m.pre.is_some()) << 1) | (u32::from(m.accumulate) << 2);
        let params = MatmulParams {
            rows: m.rows,
            cols: m.cols,
            depth: m.depth,
            batch: m.batch,
            a_off: m.a_off,
            a_se: m.a_se,
            a_sm: m.a_sm,
            a_sk: m.a_sk,
            b_off: m.b_off,
            b_se: m.b_se,
            b_sk: m.b_sk,
            b_sn: m.b_sn,
            c_off: m.c_off,
            c_se: m.c_se,
            act: m.act.code(),
            flags,
        };
        let aligned = |xs: &[u32]| xs.iter().all(|v| v % 4 == 0);
        let a_se = if m.batch > 1 { m.a_se } else { 0 };
        let b_se = if m.batch > 1 { m.b_se } else { 0 };
        let a_mode = if m.a_sk == 1 && aligned(&[m.a_off, a_se, m.a_sm]) {
            1
        } else if m.a_sm == 1 && aligned(&[m.a_off, a_se, m.a_sk]) {
            2
        } else {
            0
        };
        let b_mode = if m.b_sn == 1 && aligned(&[m.b_off, b_se, m.b_sk]) {
            1
        } else if m.b_sk == 1 && aligned(&[m.b_off, b_se, m.b_sn]) {
            2
        } else {
            0
        };
        let groups = [
            m.cols.div_ceil(MATMUL_TILE.1 * wx).min(MAX_GROUPS),
            m.rows.div_ceil(MATMUL_TILE.0 * wy).min(MAX_GROUPS),
            m.batch.min(MAX_GROUPS),
        ];
        Launch {
            entry: Entry::Matmul,
            constants: vec![("WG_X", wx), ("WG_Y", wy), ("A_MODE", a_mode), ("B_MODE", b_mode)],
            params: bytes(params),
            slots: vec![slot(m.a), slot(m.b), optional_input(m.bias), slot(m.c), optional_output(m.pre)],
            groups,
        }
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

/// Multiply-adds of one member's product of a batched matmul.
pub(crate) fn member_macs(m: &Matmul) -> usize {
    m.rows as usize * m.cols as usize * m.depth as usize
}

/// Rows × columns of c each matmul invocation computes (fixed at 4×4 in `matmul.wgsl`; an 8×8 tile measured slower on lavapipe).
const MATMUL_TILE: (u32, u32) = (4, 4);

/// `matmul.wgsl` `MatmulParams`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct MatmulParams {
    rows: u32,
    cols: u32,
    depth: u32,
    batch: u32,
    a_off: u32,
    a_se: u32,
    a_sm: u32,
    a_sk: u32,
    b_off: u32,
    b_se: u32,
    b_sk: u32,
    b_sn: u32,
    c_off: u32,
    c_se: u32,
    act: u32,
    flags: u32,
}
