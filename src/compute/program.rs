//! Recording programs: one typed method per op. Each method checks the shapes and dtypes of the
//! tensors it is given against each other, then appends the lowered `Kernel`s. Shape errors name
//! the program, the op, every tensor's label and shape, and what was expected; a backend never
//! sees an unchecked kernel.
//!
//! Shape conventions: a linear layer over an ensemble of E members takes x (E, B, I) — or (B, I)
//! feeding every member — weights (E, I, O), bias (E, O) and gives y (E, B, O); with E = 1 the
//! leading axis may be dropped everywhere. Row-wise ops view a tensor as (rows, last axis).

use super::device::{DType, Tensor, TensorInfo};
use super::kernel::{Activation, BinaryOp, Broadcast, Distribution, Kernel, Matmul, ReduceOp, UnaryOp};
use super::rng;
use crate::{Error, Result};

/// Adam hyper-parameters for one parameter tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl AdamConfig {
    /// PyTorch's defaults (β 0.9/0.999, ε 1e-8) at learning rate `lr`.
    pub fn new(lr: f32) -> Self {
        AdamConfig { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// Records kernels for one program; obtained from `Device::builder` or `Device::program`.
pub struct ProgramBuilder<'d> {
    label: String,
    tensors: &'d [TensorInfo],
    kernels: Vec<Kernel>,
}

/// (E, rows, cols) view of a tensor of rank 2 or 3.
struct Ebd {
    e: usize,
    b: usize,
    d: usize,
}

impl<'d> ProgramBuilder<'d> {
    pub(crate) fn new(label: &str, tensors: &'d [TensorInfo]) -> Self {
        ProgramBuilder { label: label.to_string(), tensors, kernels: Vec::new() }
    }

    /// The recorded kernels.
    pub fn finish(self) -> Vec<Kernel> {
        self.kernels
    }

    pub fn label(&self) -> &str {
        &self.label
    }

    /// The shape of a tensor of this builder's device.
    pub fn shape_of(&self, t: Tensor) -> &'d [usize] {
        self.shape(t)
    }

    fn info(&self, t: Tensor) -> Result<&'d TensorInfo> {
        self.tensors.get(t.id() as usize).ok_or_else(|| Error::Tensor {
            label: format!("#{}", t.id()),
            detail: "tensor does not belong to this device".into(),
        })
    }

    fn err(&self, op: &str, detail: String) -> Error {
        Error::Shape { op: format!("{}/{op}", self.label), detail }
    }

    fn describe(&self, t: Tensor) -> String {
        match self.info(t) {
            Ok(info) => format!("`{}` {:?}", info.label, info.shape),
            Err(_) => format!("#{} (foreign tensor)", t.id()),
        }
    }

    /// Checks dtypes and that no output is also an input; returns the element counts.
    fn check(&self, op: &str, inputs: &[Tensor], outputs: &[Tensor], dtype: DType) -> Result<()> {
        for &t in inputs.iter().chain(outputs) {
            let info = self.info(t)?;
            if info.dtype != dtype {
                return Err(self.err(op, format!("{} is {:?}, expected {dtype:?}", self.describe(t), info.dtype)));
            }
        }
        for &o in outputs {
            if inputs.contains(&o) {
                return Err(
                    self.err(op, format!("{} is both an input and an output; use a separate tensor", self.describe(o)))
                );
            }
        }
        Ok(())
    }

    fn len(&self, t: Tensor) -> usize {
        self.tensors[t.id() as usize].len()
    }

    fn shape(&self, t: Tensor) -> &'d [usize] {
        &self.tensors[t.id() as usize].shape
    }

    fn same_len(&self, op: &str, a: Tensor, b: Tensor) -> Result<u32> {
        if self.len(a) != self.len(b) {
            return Err(self.err(
                op,
                format!("{} and {} must have the same number of elements", self.describe(a), self.describe(b)),
            ));
        }
        Ok(self.len(a) as u32)
    }

    fn ebd(&self, op: &str, t: Tensor) -> Result<Ebd> {
        match *self.shape(t) {
            [b, d] => Ok(Ebd { e: 1, b, d }),
            [e, b, d] => Ok(Ebd { e, b, d }),
            _ => {
                Err(self
                    .err(op, format!("{} must have rank 2 (rows, cols) or 3 (members, rows, cols)", self.describe(t))))
            }
        }
    }

    /// (rows, cols) view: cols = last axis.
    fn rows_cols(&self, t: Tensor) -> (usize, usize) {
        let shape = self.shape(t);
        let cols = *shape.last().expect("tensors have rank ≥ 1");
        (self.len(t) / cols, cols)
    }

    fn broadcast_of(&self, op: &str, operand: Tensor, out: Tensor) -> Result<Broadcast> {
        let (n, l) = (self.len(out), self.len(operand));
        let out_shape = self.shape(out);
        let cols = *out_shape.last().expect("rank ≥ 1");
        let opnd = self.shape(operand);
        if l == n {
            Ok(Broadcast { div: 1, len: l as u32 })
        } else if l == 1 {
            Ok(Broadcast { div: 1, len: 1 })
        } else if out_shape.ends_with(opnd) || (opnd.len() > 1 && opnd[0] == 1 && out_shape.ends_with(&opnd[1..])) {
            Ok(Broadcast { div: 1, len: l as u32 })
        } else if opnd.last() == Some(&1) && l * cols == n {
            Ok(Broadcast { div: cols as u32, len: l as u32 })
        } else {
            Err(self.err(
                op,
                format!(
                    "{} does not broadcast to {}: expected the same shape, a scalar, a trailing block of its shape, or its shape with the last axis 1",
                    self.describe(operand),
                    self.describe(out)
                ),
            ))
        }
    }

    /// The checks every op with a fused bias and activation shares (linear, conv1d): dtypes, no
    /// aliasing, and a pre-activation tensor of y's size whenever the activation's backward needs one.
    #[allow(clippy::too_many_arguments)]
    fn check_fused(
        &self,
        op: &str,
        x: Tensor,
        w: Tensor,
        b: Option<Tensor>,
        y: Tensor,
        pre: Option<Tensor>,
        act: Activation,
    ) -> Result<()> {
        let inputs: Vec<Tensor> = [Some(x), Some(w), b].into_iter().flatten().collect();
        let outputs: Vec<Tensor> = [Some(y), pre].into_iter().flatten().collect();
        self.check(op, &inputs, &outputs, DType::F32)?;
        if let Some(p) = pre {
            self.same_len(op, p, y)?;
        }
        if act.backward_needs_pre() && pre.is_none() {
            return Err(self
                .err(op, format!("{act:?} into {} needs a pre-activation tensor for its backward", self.describe(y))));
        }
        Ok(())
    }

    // ---------------------------------------------------------------------------------------------
    // Linear layers over an ensemble dimension
    // ---------------------------------------------------------------------------------------------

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
        self.kernels.push(Kernel::Matmul(Matmul {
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
            accumulate: false,
        }));
        Ok(())
    }

    /// Gradient of a linear layer w.r.t. its input: `dx[e] (+)= dy[e]·w[e]ᵀ`, summed over members
    /// when one x fed them all.
    pub fn linear_backward_input(&mut self, dy: Tensor, w: Tensor, dx: Tensor, accumulate: bool) -> Result<()> {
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
        let member_product = |batch: usize, a_off: usize, b_off: usize, accumulate: bool| {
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
            self.kernels.push(member_product(e, 0, 0, accumulate));
        } else {
            // One x fed every member: dx = Σ_e dy[e]·w[e]ᵀ, as E accumulating products in member order.
            for member in 0..e {
                self.kernels.push(member_product(1, member * bsz * o, member * i * o, accumulate || member > 0));
            }
        }
        Ok(())
    }

    /// Gradient of a linear layer w.r.t. its weights: `dw[e] (+)= x[e]ᵀ·dy[e]`.
    pub fn linear_backward_weight(&mut self, x: Tensor, dy: Tensor, dw: Tensor, accumulate: bool) -> Result<()> {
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
        self.kernels.push(Kernel::Matmul(Matmul {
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
    pub fn bias_backward(&mut self, dy: Tensor, db: Tensor, accumulate: bool) -> Result<()> {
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
        self.kernels.push(Kernel::Reduce {
            x: dy.id(),
            y: db.id(),
            outer: dys.e as u32,
            n: dys.b as u32,
            inner: dys.d as u32,
            op: ReduceOp::Sum,
            accumulate,
        });
        Ok(())
    }

    /// `dx (+)= dy · act'(saved)`: saved is the pre-activation for swish, the output otherwise.
    pub fn activation_backward(
        &mut self,
        dy: Tensor,
        saved: Tensor,
        dx: Tensor,
        act: Activation,
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "activation_backward";
        self.check(OP, &[dy, saved], &[dx], DType::F32)?;
        let len = self.same_len(OP, dy, saved)?;
        self.same_len(OP, dy, dx)?;
        self.kernels.push(Kernel::ActivationBackward {
            dy: dy.id(),
            saved: saved.id(),
            dx: dx.id(),
            len,
            act,
            accumulate,
        });
        Ok(())
    }

    // ---------------------------------------------------------------------------------------------
    // Elementwise and reductions
    // ---------------------------------------------------------------------------------------------

    /// `y (+)= f(x)` elementwise; see `UnaryOp` for the meaning of p0, p1.
    pub fn unary(&mut self, x: Tensor, y: Tensor, op: UnaryOp, p0: f32, p1: f32, accumulate: bool) -> Result<()> {
        let name = "unary";
        self.check(name, &[x], &[y], DType::F32)?;
        let len = self.same_len(name, x, y)?;
        if op == UnaryOp::Clamp && !(p0 <= p1) {
            return Err(self.err(name, format!("clamp of {} needs lo ≤ hi, got [{p0}, {p1}]", self.describe(x))));
        }
        self.kernels.push(Kernel::Unary { x: x.id(), y: y.id(), len, op, p0, p1, accumulate });
        Ok(())
    }

    /// `y = x`.
    pub fn copy(&mut self, x: Tensor, y: Tensor) -> Result<()> {
        self.unary(x, y, UnaryOp::Affine, 1.0, 0.0, false)
    }

    /// `y (+)= scale · f(a, b)` elementwise, a and b broadcast to y's shape (see `Broadcast`).
    pub fn binary(
        &mut self,
        a: Tensor,
        b: Tensor,
        y: Tensor,
        op: BinaryOp,
        scale: f32,
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "binary";
        self.check(OP, &[a, b], &[y], DType::F32)?;
        let (a_bcast, b_bcast) = (self.broadcast_of(OP, a, y)?, self.broadcast_of(OP, b, y)?);
        self.kernels.push(Kernel::Binary {
            a: a.id(),
            b: b.id(),
            y: y.id(),
            len: self.len(y) as u32,
            op,
            a_bcast,
            b_bcast,
            scale,
            accumulate,
        });
        Ok(())
    }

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
    pub fn reduce(&mut self, x: Tensor, axis: usize, y: Tensor, op: ReduceOp, accumulate: bool) -> Result<()> {
        const OP: &str = "reduce";
        self.check(OP, &[x], &[y], DType::F32)?;
        let (outer, n, inner) = self.reduce_view(OP, x, axis, y)?;
        self.kernels.push(Kernel::Reduce { x: x.id(), y: y.id(), outer, n, inner, op, accumulate });
        Ok(())
    }

    /// Sum or mean of all elements into a one-element tensor.
    pub fn reduce_all(&mut self, x: Tensor, y: Tensor, op: ReduceOp, accumulate: bool) -> Result<()> {
        const OP: &str = "reduce_all";
        self.check(OP, &[x], &[y], DType::F32)?;
        if self.len(y) != 1 {
            return Err(self.err(OP, format!("output {} must have one element", self.describe(y))));
        }
        self.kernels.push(Kernel::Reduce {
            x: x.id(),
            y: y.id(),
            outer: 1,
            n: self.len(x) as u32,
            inner: 1,
            op,
            accumulate,
        });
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
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "reduce_backward";
        self.check(OP, &[x, y, dy], &[dx], DType::F32)?;
        let (outer, n, inner) = self.reduce_view(OP, x, axis, y)?;
        self.same_len(OP, y, dy)?;
        self.same_len(OP, x, dx)?;
        self.kernels.push(Kernel::ReduceBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            outer,
            n,
            inner,
            op,
            accumulate,
        });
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
        accumulate: bool,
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
        self.kernels.push(Kernel::ReduceBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            outer: 1,
            n,
            inner: 1,
            op,
            accumulate,
        });
        Ok(())
    }

    // ---------------------------------------------------------------------------------------------
    // Conv1d (channels first, stride 1, no padding)
    // ---------------------------------------------------------------------------------------------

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
        self.kernels.push(Kernel::Conv1d {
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
        });
        Ok(())
    }

    /// Gradient of conv1d w.r.t. its input.
    pub fn conv1d_backward_input(&mut self, dy: Tensor, w: Tensor, dx: Tensor, accumulate: bool) -> Result<()> {
        const OP: &str = "conv1d_backward_input";
        self.check(OP, &[dy, w], &[dx], DType::F32)?;
        let [batch, c_in, c_out, len_in, kernel] = self.conv_dims(OP, dx, w, dy)?;
        self.kernels.push(Kernel::Conv1dBackwardInput {
            dy: dy.id(),
            w: w.id(),
            dx: dx.id(),
            batch,
            c_in,
            c_out,
            len_in,
            kernel,
            accumulate,
        });
        Ok(())
    }

    /// Gradients of conv1d w.r.t. its weights and (optionally) bias.
    pub fn conv1d_backward_weight(
        &mut self,
        dy: Tensor,
        x: Tensor,
        dw: Tensor,
        d_bias: Option<Tensor>,
        accumulate: bool,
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
        self.kernels.push(Kernel::Conv1dBackwardWeight {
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
        });
        Ok(())
    }

    // ---------------------------------------------------------------------------------------------
    // Loss pieces
    // ---------------------------------------------------------------------------------------------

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
        self.kernels.push(Kernel::TanhGaussian {
            head: head.id(),
            noise: noise.id(),
            action: action.id(),
            log_prob: log_prob.id(),
            rows,
            cols,
            ls_min,
            ls_max,
        });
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
        accumulate: bool,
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
        self.kernels.push(Kernel::TanhGaussianBackward {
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
        });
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
        self.kernels.push(Kernel::SoftClamp { x: x.id(), lo: lo.id(), hi: hi.id(), y: y.id(), rows, cols });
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
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "soft_clamp_backward";
        self.check(OP, &[x, lo, hi, dy], &[dx, dlo, dhi], DType::F32)?;
        let (rows, cols) = self.clamp_dims(OP, x, lo, hi)?;
        self.same_len(OP, x, dy)?;
        self.same_len(OP, x, dx)?;
        self.same_len(OP, lo, dlo)?;
        self.same_len(OP, hi, dhi)?;
        self.kernels.push(Kernel::SoftClampBackward {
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
        });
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
        self.kernels.push(Kernel::GaussianNll {
            mean: mean.id(),
            logvar: logvar.id(),
            target: target.id(),
            loss: loss.id(),
            len,
            target_len,
        });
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
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "gaussian_nll_backward";
        self.check(OP, &[mean, logvar, target, d_loss], &[d_mean, d_logvar], DType::F32)?;
        let len = self.same_len(OP, mean, logvar)?;
        self.same_len(OP, mean, d_mean)?;
        self.same_len(OP, mean, d_logvar)?;
        let target_len = self.trailing_len(OP, target, mean)?;
        let d_loss_len = self.trailing_len(OP, d_loss, mean)?;
        self.kernels.push(Kernel::GaussianNllBackward {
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
        });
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
        self.kernels.push(Kernel::LogSumExp { x: x.id(), y: y.id(), rows, cols, temperature });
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
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "logsumexp_backward";
        self.check(OP, &[x, y, dy], &[dx], DType::F32)?;
        let (rows, cols) = self.row_reduce_dims(OP, x, y)?;
        self.same_len(OP, y, dy)?;
        self.same_len(OP, x, dx)?;
        self.kernels.push(Kernel::LogSumExpBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            rows,
            cols,
            temperature,
            accumulate,
        });
        Ok(())
    }

    /// Rows scaled to unit L2 norm.
    pub fn l2_normalize(&mut self, x: Tensor, y: Tensor) -> Result<()> {
        const OP: &str = "l2_normalize";
        self.check(OP, &[x], &[y], DType::F32)?;
        self.same_len(OP, x, y)?;
        let (rows, cols) = self.rows_cols(x);
        self.kernels.push(Kernel::L2Normalize { x: x.id(), y: y.id(), rows: rows as u32, cols: cols as u32 });
        Ok(())
    }

    /// Gradient of `l2_normalize`.
    pub fn l2_normalize_backward(
        &mut self,
        x: Tensor,
        y: Tensor,
        dy: Tensor,
        dx: Tensor,
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "l2_normalize_backward";
        self.check(OP, &[x, y, dy], &[dx], DType::F32)?;
        self.same_len(OP, x, y)?;
        self.same_len(OP, x, dy)?;
        self.same_len(OP, x, dx)?;
        let (rows, cols) = self.rows_cols(x);
        self.kernels.push(Kernel::L2NormalizeBackward {
            x: x.id(),
            y: y.id(),
            dy: dy.id(),
            dx: dx.id(),
            rows: rows as u32,
            cols: cols as u32,
            accumulate,
        });
        Ok(())
    }

    // ---------------------------------------------------------------------------------------------
    // Data movement
    // ---------------------------------------------------------------------------------------------

    /// `y[:, y_off..y_off+width] (+)= x[:, x_off..x_off+width]` on (rows, last axis) views: concat and split.
    pub fn copy_columns(
        &mut self,
        x: Tensor,
        x_off: usize,
        y: Tensor,
        y_off: usize,
        width: usize,
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "copy_columns";
        self.check(OP, &[x], &[y], DType::F32)?;
        let ((xr, xc), (yr, yc)) = (self.rows_cols(x), self.rows_cols(y));
        if xr != yr || x_off + width > xc || y_off + width > yc || width == 0 {
            return Err(self.err(
                OP,
                format!(
                    "columns {x_off}..{} of {} into columns {y_off}..{} of {}: row counts must match and both ranges fit",
                    x_off + width,
                    self.describe(x),
                    y_off + width,
                    self.describe(y)
                ),
            ));
        }
        self.kernels.push(Kernel::CopyColumns {
            x: x.id(),
            y: y.id(),
            rows: xr as u32,
            width: width as u32,
            x_stride: xc as u32,
            x_off: x_off as u32,
            y_stride: yc as u32,
            y_off: y_off as u32,
            accumulate,
        });
        Ok(())
    }

    /// `y[y_off + r·y_stride + j] (+)= x[x_off + r·x_stride + j]` for r < rows, j < width, on the
    /// flat elements: for layouts that are not column blocks of the tensors' shapes, such as
    /// stacking row blocks (rows = 1) or interleaving per-state groups of samples.
    #[allow(clippy::too_many_arguments)]
    pub fn copy_strided(
        &mut self,
        x: Tensor,
        (x_off, x_stride): (usize, usize),
        y: Tensor,
        (y_off, y_stride): (usize, usize),
        rows: usize,
        width: usize,
        accumulate: bool,
    ) -> Result<()> {
        const OP: &str = "copy_strided";
        self.check(OP, &[x], &[y], DType::F32)?;
        let end = |off: usize, stride: usize| off + (rows.max(1) - 1) * stride + width;
        // Overlapping destination rows would race on the GPU.
        if rows == 0
            || width == 0
            || end(x_off, x_stride) > self.len(x)
            || end(y_off, y_stride) > self.len(y)
            || (rows > 1 && width > y_stride)
        {
            return Err(self.err(
                OP,
                format!(
                    "{rows} rows of {width} from {} (offset {x_off}, stride {x_stride}) into {} (offset {y_off}, stride {y_stride}): both ranges must fit and destination rows must not overlap",
                    self.describe(x),
                    self.describe(y)
                ),
            ));
        }
        self.kernels.push(Kernel::CopyColumns {
            x: x.id(),
            y: y.id(),
            rows: rows as u32,
            width: width as u32,
            x_stride: x_stride as u32,
            x_off: x_off as u32,
            y_stride: y_stride as u32,
            y_off: y_off as u32,
            accumulate,
        });
        Ok(())
    }

    /// `y[r] = x[index[r]]` on (rows, last axis) views; index is a u32 tensor with one entry per row of y.
    pub fn gather_rows(&mut self, x: Tensor, index: Tensor, y: Tensor) -> Result<()> {
        const OP: &str = "gather_rows";
        self.check(OP, &[x], &[y], DType::F32)?;
        self.check(OP, &[index], &[], DType::U32)?;
        let ((xr, xc), (yr, yc)) = (self.rows_cols(x), self.rows_cols(y));
        if xc != yc || self.len(index) != yr {
            return Err(self.err(
                OP,
                format!(
                    "x {}, index {}, y {}: expected y (R, C), index (R), x (N, C)",
                    self.describe(x),
                    self.describe(index),
                    self.describe(y)
                ),
            ));
        }
        self.kernels.push(Kernel::GatherRows {
            x: x.id(),
            index: index.id(),
            y: y.id(),
            rows: yr as u32,
            cols: yc as u32,
            x_rows: xr as u32,
        });
        Ok(())
    }

    // ---------------------------------------------------------------------------------------------
    // Random numbers, optimisers, state
    // ---------------------------------------------------------------------------------------------

    /// Fills y from the named stream of `seed` at the draw given by the device counter (a one-element
    /// u32 tensor; advance it with `increment`, so each run of the program draws new numbers).
    pub fn random(&mut self, y: Tensor, counter: Tensor, seed: u64, stream: &str, dist: Distribution) -> Result<()> {
        const OP: &str = "random";
        let dtype = if matches!(dist, Distribution::Index { .. }) { DType::U32 } else { DType::F32 };
        self.check(OP, &[], &[y], dtype)?;
        self.check(OP, &[counter], &[], DType::U32)?;
        if let Distribution::Index { n: 0 } = dist {
            return Err(self.err(OP, format!("index range of {} is empty (n = 0)", self.describe(y))));
        }
        self.kernels.push(Kernel::Random {
            y: y.id(),
            counter: counter.id(),
            bound: None,
            len: self.len(y) as u32,
            key: rng::key_of_seed(seed),
            stream: rng::stream_id(stream),
            dist,
        });
        Ok(())
    }

    /// Uniform u32 indices in [0, count[0]) where `count` is a one-element u32 tensor on the device
    /// (the filled size of a replay buffer), drawn as `random` draws.
    pub fn random_index_below(
        &mut self,
        y: Tensor,
        counter: Tensor,
        count: Tensor,
        seed: u64,
        stream: &str,
    ) -> Result<()> {
        const OP: &str = "random_index_below";
        self.check(OP, &[counter, count], &[y], DType::U32)?;
        self.kernels.push(Kernel::Random {
            y: y.id(),
            counter: counter.id(),
            bound: Some(count.id()),
            len: self.len(y) as u32,
            key: rng::key_of_seed(seed),
            stream: rng::stream_id(stream),
            dist: Distribution::Index { n: 0 },
        });
        Ok(())
    }

    /// `counter[0] += 1` on a u32 tensor.
    pub fn increment(&mut self, counter: Tensor) -> Result<()> {
        self.check("increment", &[], &[counter], DType::U32)?;
        self.kernels.push(Kernel::Increment { counter: counter.id() });
        Ok(())
    }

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
        self.kernels.push(Kernel::Adam {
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
        });
        Ok(())
    }

    /// `target = (1 − τ)·target + τ·source`.
    pub fn polyak(&mut self, target: Tensor, source: Tensor, tau: f32) -> Result<()> {
        const OP: &str = "polyak";
        self.check(OP, &[source], &[target], DType::F32)?;
        let len = self.same_len(OP, target, source)?;
        self.kernels.push(Kernel::Polyak { target: target.id(), source: source.id(), len, tau });
        Ok(())
    }

    /// `y[:] = value` (f32).
    pub fn fill(&mut self, y: Tensor, value: f32) -> Result<()> {
        self.check("fill", &[], &[y], DType::F32)?;
        self.kernels.push(Kernel::Fill { y: y.id(), len: self.len(y) as u32, bits: value.to_bits() });
        Ok(())
    }

    /// `y[:] = value` (u32).
    pub fn fill_u32(&mut self, y: Tensor, value: u32) -> Result<()> {
        self.check("fill_u32", &[], &[y], DType::U32)?;
        self.kernels.push(Kernel::Fill { y: y.id(), len: self.len(y) as u32, bits: value });
        Ok(())
    }
}
