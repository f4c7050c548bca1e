//! Elementwise kernels (`shaders/elementwise.wgsl`): unary and broadcasting binary functions, the
//! gradient of a fused activation, and fills.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::{Worker, map2, sigmoid, softplus, store};
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{Accumulate, Activation, BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, Tuning, flat, slot};

/// Elementwise unary functions `y = f(x)`; `p0`, `p1` are the op's constants.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum UnaryOp {
    /// p0·x + p1
    Affine,
    Exp,
    /// ln x
    Log,
    Tanh,
    Relu,
    Sigmoid,
    /// ln(1 + eˣ), computed as max(x, 0) + ln(1 + e^{-|x|})
    Softplus,
    /// clamp(x, p0, p1)
    Clamp,
    Abs,
    Sqrt,
    /// x²
    Square,
}

impl UnaryOp {
    pub(crate) fn code(self) -> u32 {
        self as u32
    }
}

/// Elementwise binary functions `y = p0 · f(a, b)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum BinaryOp {
    Add,
    Sub,
    Mul,
    Div,
    Min,
    Max,
    /// (a − b)²
    SquaredDiff,
    /// 1 where a > b, else 0 (a mask; no gradient)
    Greater,
}

impl BinaryOp {
    pub(crate) fn code(self) -> u32 {
        self as u32
    }
}

/// How an operand of an elementwise kernel is indexed for output element i: `(i / div) % len`.
/// `div = 1, len = n` is the plain case; `len = 1` broadcasts a scalar; `div = 1, len = cols`
/// repeats a row vector over rows; `div = cols, len = rows` repeats a column over columns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Broadcast {
    pub div: u32,
    pub len: u32,
}

/// `y[i] (+)= f(x[i])` for i < len.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Unary {
    pub x: BufferId,
    pub y: BufferId,
    pub len: u32,
    pub op: UnaryOp,
    pub p0: f32,
    pub p1: f32,
    pub accumulate: Accumulate,
}

/// `y[i] (+)= scale · f(a[ia], b[ib])` for i < len, with ia, ib given by the broadcasts.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Binary {
    pub a: BufferId,
    pub b: BufferId,
    pub y: BufferId,
    pub len: u32,
    pub op: BinaryOp,
    pub a_bcast: Broadcast,
    pub b_bcast: Broadcast,
    pub scale: f32,
    pub accumulate: Accumulate,
}

/// `dx[i] (+)= dy[i] · act'(saved[i])`, where `saved` is the pre-activation for Swish and the
/// forward output for the others (relu: y > 0; tanh: 1 − y²; identity: 1).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ActivationBackward {
    pub dy: BufferId,
    pub saved: BufferId,
    pub dx: BufferId,
    pub len: u32,
    pub act: Activation,
    pub accumulate: Accumulate,
}

/// `y[i] = value` (f32 bits written as given; u32 tensors take the raw bits).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Fill {
    pub y: BufferId,
    pub len: u32,
    pub bits: u32,
}

impl ProgramBuilder<'_> {
    /// `y (+)= f(x)` elementwise; see `UnaryOp` for the meaning of p0, p1.
    pub fn unary(&mut self, x: Tensor, y: Tensor, op: UnaryOp, p0: f32, p1: f32, accumulate: Accumulate) -> Result<()> {
        const OP: &str = "unary";
        self.check(OP, &[x], &[y], DType::F32)?;
        let len = self.same_len(OP, x, y)?;
        if op == UnaryOp::Clamp && (p0 > p1 || p0.is_nan() || p1.is_nan()) {
            return Err(self.err(OP, format!("clamp of {} needs lo ≤ hi, got [{p0}, {p1}]", self.describe(x))));
        }
        self.push(Kernel::Unary(Unary { x: x.id(), y: y.id(), len, op, p0, p1, accumulate }));
        Ok(())
    }

    /// `y = x`.
    pub fn copy(&mut self, x: Tensor, y: Tensor) -> Result<()> {
        self.unary(x, y, UnaryOp::Affine, 1.0, 0.0, Accumulate::Overwrite)
    }

    /// `y = c·x`.
    pub fn scale(&mut self, x: Tensor, c: f32, y: Tensor) -> Result<()> {
        self.unary(x, y, UnaryOp::Affine, c, 0.0, Accumulate::Overwrite)
    }

    /// `y += c·x`: one more term of a sum (a loss, a gradient).
    pub fn add_scaled(&mut self, x: Tensor, c: f32, y: Tensor) -> Result<()> {
        self.unary(x, y, UnaryOp::Affine, c, 0.0, Accumulate::Add)
    }

    /// `y (+)= a·x + c`.
    pub fn affine(&mut self, x: Tensor, a: f32, c: f32, y: Tensor, accumulate: Accumulate) -> Result<()> {
        self.unary(x, y, UnaryOp::Affine, a, c, accumulate)
    }

    /// `y (+)= scale · f(a, b)` elementwise, a and b broadcast to y's shape (see `Broadcast`).
    pub fn binary(
        &mut self,
        a: Tensor,
        b: Tensor,
        y: Tensor,
        op: BinaryOp,
        scale: f32,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "binary";
        self.check(OP, &[a, b], &[y], DType::F32)?;
        let (a_bcast, b_bcast) = (self.broadcast_of(OP, a, y)?, self.broadcast_of(OP, b, y)?);
        self.push(Kernel::Binary(Binary {
            a: a.id(),
            b: b.id(),
            y: y.id(),
            len: self.len(y) as u32,
            op,
            a_bcast,
            b_bcast,
            scale,
            accumulate,
        }));
        Ok(())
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

    /// `dx (+)= dy · act'(saved)`: saved is the pre-activation for swish, the output otherwise.
    pub fn activation_backward(
        &mut self,
        dy: Tensor,
        saved: Tensor,
        dx: Tensor,
        act: Activation,
        accumulate: Accumulate,
    ) -> Result<()> {
        const OP: &str = "activation_backward";
        self.check(OP, &[dy, saved], &[dx], DType::F32)?;
        let len = self.same_len(OP, dy, saved)?;
        self.same_len(OP, dy, dx)?;
        self.push(Kernel::ActivationBackward(ActivationBackward {
            dy: dy.id(),
            saved: saved.id(),
            dx: dx.id(),
            len,
            act,
            accumulate,
        }));
        Ok(())
    }

    /// `y[:] = value` (f32).
    pub fn fill(&mut self, y: Tensor, value: f32) -> Result<()> {
        self.check("fill", &[], &[y], DType::F32)?;
        self.push(Kernel::Fill(Fill { y: y.id(), len: self.len(y) as u32, bits: value.to_bits() }));
        Ok(())
    }

    /// `y[:] = value` (u32).
    pub fn fill_u32(&mut self, y: Tensor, value: u32) -> Result<()> {
        self.check("fill_u32", &[], &[y], DType::U32)?;
        self.push(Kernel::Fill(Fill { y: y.id(), len: self.len(y) as u32, bits: value }));
        Ok(())
    }
}

// The element-wise loops below take the op as a closure chosen outside the loop, so each loop is
// a plain vectorisable pass (a `match` per element kept LLVM from vectorising them; same
// arithmetic per element, so results are unchanged).

impl KernelOp for Unary {
    fn execute(&self, worker: &mut Worker) {
        let Unary { x, y, len, op, p0, p1, accumulate } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (xs, ys) = (w.floats(x), &mut ys[..len as usize]);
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
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Unary { x, y, len, op, p0, p1, accumulate } = *self;
        let params = UnaryParams { len, op: op.code(), p0, p1, accumulate: accumulate.into(), _pad: [0; 3] };
        flat(Entry::Unary, params, vec![slot(x), slot(y)], len, tuning)
    }
}

impl KernelOp for Binary {
    fn execute(&self, worker: &mut Worker) {
        let Binary { a, b, y, len, op, a_bcast, b_bcast, scale, accumulate } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (a, b, ys) = (w.floats(a), w.floats(b), &mut ys[..len as usize]);
            let operands = [(a, a_bcast), (b, b_bcast)];
            let f = |op: BinaryOp| move |x: f32, y: f32| scale * binary(op, x, y);
            match op {
                BinaryOp::Add => broadcast_map2(ys, operands, accumulate, f(BinaryOp::Add)),
                BinaryOp::Sub => broadcast_map2(ys, operands, accumulate, f(BinaryOp::Sub)),
                BinaryOp::Mul => broadcast_map2(ys, operands, accumulate, f(BinaryOp::Mul)),
                BinaryOp::Div => broadcast_map2(ys, operands, accumulate, f(BinaryOp::Div)),
                BinaryOp::Min => broadcast_map2(ys, operands, accumulate, f(BinaryOp::Min)),
                BinaryOp::Max => broadcast_map2(ys, operands, accumulate, f(BinaryOp::Max)),
                BinaryOp::SquaredDiff => broadcast_map2(ys, operands, accumulate, f(BinaryOp::SquaredDiff)),
                BinaryOp::Greater => broadcast_map2(ys, operands, accumulate, f(BinaryOp::Greater)),
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Binary { a, b, y, len, op, a_bcast, b_bcast, scale, accumulate } = *self;
        let params = BinaryParams {
            len,
            op: op.code(),
            scale,
            accumulate: accumulate.into(),
            a_div: a_bcast.div,
            a_len: a_bcast.len,
            b_div: b_bcast.div,
            b_len: b_bcast.len,
        };
        flat(Entry::Binary, params, vec![slot(a), slot(b), slot(y)], len, tuning)
    }
}

impl KernelOp for ActivationBackward {
    fn execute(&self, worker: &mut Worker) {
        let ActivationBackward { dy, saved, dx, len, act, accumulate } = *self;
        worker.with_outputs([dx], |w, [d]| {
            let (g, s, d) = (w.floats(dy), w.floats(saved), &mut d[..len as usize]);
            match act {
                Activation::Identity => map2(d, g, s, accumulate, |g, _| g),
                Activation::Relu => map2(d, g, s, accumulate, |g, s| g * activation_derivative(Activation::Relu, s)),
                Activation::Tanh => map2(d, g, s, accumulate, |g, s| g * activation_derivative(Activation::Tanh, s)),
                Activation::Swish => map2(d, g, s, accumulate, |g, s| g * activation_derivative(Activation::Swish, s)),
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let ActivationBackward { dy, saved, dx, len, act, accumulate } = *self;
        let params = ActivationBackwardParams { len, act: act.code(), accumulate: accumulate.into(), _pad: 0 };
        flat(Entry::ActivationBackward, params, vec![slot(dy), slot(saved), slot(dx)], len, tuning)
    }
}

impl KernelOp for Fill {
    fn execute(&self, worker: &mut Worker) {
        worker.buffers[self.y as usize][..self.len as usize].fill(self.bits);
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Fill { y, len, bits } = *self;
        flat(Entry::Fill, FillParams { len, bits, _pad: [0; 2] }, vec![slot(y)], len, tuning)
    }
}

/// An input of an element-wise kernel with its broadcast.
type Operand<'a> = (&'a [f32], Broadcast);

/// `y[i] (+)= f(a[ia], b[ib])` over `ys` with the broadcasts' indices. Two whole operands go through
/// `map2`; one whole operand beside a row broadcast (`div` > 1: one value per output row, such as
/// a per-row loss weight) or beside a shorter repeating block runs one such piece at a time, the
/// broadcast value fixed over it (a vectorised loop instead of an index step per element); any
/// other pair steps both indices per element. Each value is `f` of the same two inputs either way.
fn broadcast_map2(
    ys: &mut [f32],
    [(a, ab), (b, bb)]: [Operand<'_>; 2],
    accumulate: Accumulate,
    f: impl Fn(f32, f32) -> f32 + Sync,
) {
    let n = ys.len();
    let whole = |x: Broadcast| x.div == 1 && x.len as usize >= n;
    match (whole(ab), whole(bb)) {
        (true, true) => map2(ys, a, b, accumulate, f),
        (true, false) => pieces(ys, a, (b, bb), accumulate, &f),
        (false, true) => pieces(ys, b, (a, ab), accumulate, |y, x| f(x, y)),
        (false, false) => {
            let (mut ia, mut ib) = (BroadcastIndex::new(ab), BroadcastIndex::new(bb));
            for y in ys.iter_mut() {
                store(y, f(a[ia.next()], b[ib.next()]), accumulate);
            }
        }
    }
}

/// `broadcast_map2` with `full` whole and `(part, bcast)` broadcast, `f(full value, part value)`:
/// a scalar or row broadcast one run of equal values at a time (all of `ys`, or an output row of
/// `div` values), a repeating block one block at a time.
fn pieces(
    ys: &mut [f32],
    full: &[f32],
    (part, bcast): Operand<'_>,
    accumulate: Accumulate,
    f: impl Fn(f32, f32) -> f32,
) {
    let (div, len) = (bcast.div as usize, bcast.len as usize);
    let add = accumulate == Accumulate::Add;
    if div > 1 || len == 1 {
        let run = if len == 1 { ys.len().max(1) } else { div };
        for (row, (ys, full)) in ys.chunks_mut(run).zip(full.chunks(run)).enumerate() {
            let v = part[row % len];
            if add {
                ys.iter_mut().zip(full).for_each(|(y, &x)| *y += f(x, v));
            } else {
                ys.iter_mut().zip(full).for_each(|(y, &x)| *y = f(x, v));
            }
        }
    } else {
        let block = &part[..len];
        for (ys, full) in ys.chunks_mut(len).zip(full.chunks(len)) {
            if add {
                ys.iter_mut().zip(full).zip(block).for_each(|((y, &x), &p)| *y += f(x, p));
            } else {
                ys.iter_mut().zip(full).zip(block).for_each(|((y, &x), &p)| *y = f(x, p));
            }
        }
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

// Params structs: field for field the WGSL structs of the same name in `shaders/elementwise.wgsl`.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct UnaryParams {
    len: u32,
    op: u32,
    p0: f32,
    p1: f32,
    accumulate: u32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct BinaryParams {
    len: u32,
    op: u32,
    scale: f32,
    accumulate: u32,
    a_div: u32,
    a_len: u32,
    b_div: u32,
    b_len: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct ActivationBackwardParams {
    len: u32,
    act: u32,
    accumulate: u32,
    _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct FillParams {
    len: u32,
    bits: u32,
    _pad: [u32; 2],
}
