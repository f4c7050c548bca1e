//! The lowered op set: every kernel a backend must implement, with its exact semantics. A `Kernel`
//! names its buffers by tensor id and carries every size and constant it needs, already validated
//! by `ProgramBuilder` (`program.rs`): a backend never checks shapes, it only executes. The CPU
//! backend (`cpu.rs`) is the executable definition; the WGSL files in `shaders/` follow it.
//!
//! Conventions for every kernel:
//! - Buffers are flat, row-major, f32 unless a field says u32.
//! - `accumulate: true` means "add the result to what the output holds" (gradient accumulation);
//!   `false` overwrites. Outputs never alias inputs (the builder rejects it), except where a kernel
//!   documents an in-place update (Adam, Polyak, Increment).
//! - Reductions run in a fixed order so the same inputs give bit-identical results on a backend.

use serde::Serialize;

/// Index of a tensor in its device's table.
pub type BufferId = u32;

/// Activation fused into a linear or conv1d forward, and undone by `ActivationBackward`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Activation {
    Identity,
    Relu,
    /// x·σ(x); its backward needs the pre-activation, so the forward must store it.
    Swish,
    Tanh,
}

impl Activation {
    /// Whether `ActivationBackward` needs the pre-activation (else it uses the output).
    pub fn backward_needs_pre(self) -> bool {
        self == Activation::Swish
    }

    pub(crate) fn code(self) -> u32 {
        match self {
            Activation::Identity => 0,
            Activation::Relu => 1,
            Activation::Swish => 2,
            Activation::Tanh => 3,
        }
    }
}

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
    pub accumulate: bool,
}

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

/// Which counter-based random distribution a `Random` kernel draws.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum Distribution {
    /// f32 with the given mean and standard deviation (Box–Muller on one Philox block).
    Normal { mean: f32, std: f32 },
    /// f32 uniform in [lo, hi).
    Uniform { lo: f32, hi: f32 },
    /// u32 uniform in [0, n) (multiply-high of one word by n); the output tensor is u32.
    Index { n: u32 },
}

/// One lowered kernel. Field docs give shapes as (rows, cols) of the flat buffers.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum Kernel {
    Matmul(Matmul),
    /// `y[i] (+)= f(x[i])` for i < len.
    Unary {
        x: BufferId,
        y: BufferId,
        len: u32,
        op: UnaryOp,
        p0: f32,
        p1: f32,
        accumulate: bool,
    },
    /// `y[i] (+)= scale · f(a[ia], b[ib])` for i < len, with ia, ib given by the broadcasts.
    Binary {
        a: BufferId,
        b: BufferId,
        y: BufferId,
        len: u32,
        op: BinaryOp,
        a_bcast: Broadcast,
        b_bcast: Broadcast,
        scale: f32,
        accumulate: bool,
    },
    /// `dx[i] (+)= dy[i] · act'(saved[i])`, where `saved` is the pre-activation for Swish and the
    /// forward output for the others (relu: y > 0; tanh: 1 − y²; identity: 1).
    ActivationBackward {
        dy: BufferId,
        saved: BufferId,
        dx: BufferId,
        len: u32,
        act: Activation,
        accumulate: bool,
    },
    /// View x as (outer, n, inner): `y[o·inner + j] (+)= op_{k<n} x[(o·n + k)·inner + j]`, k increasing.
    Reduce {
        x: BufferId,
        y: BufferId,
        outer: u32,
        n: u32,
        inner: u32,
        op: ReduceOp,
        accumulate: bool,
    },
    /// Gradient of `Reduce` (y is its output): Sum: dx = dy; Mean: dx = dy / n; Max/Min: dx = dy at
    /// the first k with x == y, 0 elsewhere.
    ReduceBackward {
        x: BufferId,
        y: BufferId,
        dy: BufferId,
        dx: BufferId,
        outer: u32,
        n: u32,
        inner: u32,
        op: ReduceOp,
        accumulate: bool,
    },
    /// x: (batch, c_in, len_in), w: (c_out, c_in, kernel), bias: (c_out), y: (batch, c_out, len_out)
    /// with len_out = len_in − kernel + 1: `y[b,o,l] = act(Σ_{i,k} x[b,i,l+k] · w[o,i,k] + bias[o])`;
    /// `pre` as in `Matmul`. Each backend fixes its own summation order (the CPU: one product of
    /// W with the im2col matrix).
    Conv1d {
        x: BufferId,
        w: BufferId,
        bias: Option<BufferId>,
        y: BufferId,
        pre: Option<BufferId>,
        batch: u32,
        c_in: u32,
        c_out: u32,
        len_in: u32,
        kernel: u32,
        act: Activation,
    },
    /// `dx[b,i,l] (+)= Σ_{o,k: 0 ≤ l−k < len_out} dy[b,o,l−k] · w[o,i,k]`.
    Conv1dBackwardInput {
        dy: BufferId,
        w: BufferId,
        dx: BufferId,
        batch: u32,
        c_in: u32,
        c_out: u32,
        len_in: u32,
        kernel: u32,
        accumulate: bool,
    },
    /// `dw[o,i,k] (+)= Σ_{b,l} dy[b,o,l] · x[b,i,l+k]`, and when `d_bias`
    /// is set, `d_bias[o] (+)= Σ_{b,l} dy[b,o,l]`.
    Conv1dBackwardWeight {
        dy: BufferId,
        x: BufferId,
        dw: BufferId,
        d_bias: Option<BufferId>,
        batch: u32,
        c_in: u32,
        c_out: u32,
        len_in: u32,
        kernel: u32,
        accumulate: bool,
    },
    /// head: (rows, 2·cols) = [mean | raw log-std], noise ε: (rows, cols). With
    /// ls = clamp(raw, ls_min, ls_max), u = mean + e^ls·ε, the kernel writes action = tanh(u)
    /// (rows, cols) and log_prob (rows) = Σ_j [−ε²/2 − ls − ln(2π)/2 − ln(1 − action² + 1e-6)],
    /// with 1 − action² computed as sech²(u) = 4e^{−2|u|}/(1 + e^{−2|u|})² (1 − tanh² in f32 rounds
    /// to 0 once |u| > 9; the backward uses the same form).
    TanhGaussian {
        head: BufferId,
        noise: BufferId,
        action: BufferId,
        log_prob: BufferId,
        rows: u32,
        cols: u32,
        ls_min: f32,
        ls_max: f32,
    },
    /// Gradient of `TanhGaussian` w.r.t. `head` given upstream gradients of the action (rows, cols)
    /// and/or of the log-probability (rows); an absent one counts as zero. The clamp passes
    /// gradient only strictly inside (ls_min, ls_max).
    TanhGaussianBackward {
        head: BufferId,
        noise: BufferId,
        action: BufferId,
        d_action: Option<BufferId>,
        d_log_prob: Option<BufferId>,
        d_head: BufferId,
        rows: u32,
        cols: u32,
        ls_min: f32,
        ls_max: f32,
        accumulate: bool,
    },
    /// x: (rows, cols), lo/hi: (cols). `t = hi − softplus(hi − x)`, `y = lo + softplus(t − lo)`.
    SoftClamp {
        x: BufferId,
        lo: BufferId,
        hi: BufferId,
        y: BufferId,
        rows: u32,
        cols: u32,
    },
    /// Gradients of `SoftClamp`: dx (rows, cols) elementwise; dlo, dhi (cols) summed over rows in
    /// increasing order.
    SoftClampBackward {
        x: BufferId,
        lo: BufferId,
        hi: BufferId,
        dy: BufferId,
        dx: BufferId,
        dlo: BufferId,
        dhi: BufferId,
        rows: u32,
        cols: u32,
        accumulate: bool,
    },
    /// Elementwise `loss[i] = (mean[i] − target[i % target_len])² · e^{−logvar[i]} + logvar[i]`.
    GaussianNll {
        mean: BufferId,
        logvar: BufferId,
        target: BufferId,
        loss: BufferId,
        len: u32,
        target_len: u32,
    },
    /// Gradients of `GaussianNll` given `d_loss[i % d_loss_len]`:
    /// dmean = 2(mean − target)e^{−logvar}·g, dlogvar = (1 − (mean − target)²e^{−logvar})·g.
    GaussianNllBackward {
        mean: BufferId,
        logvar: BufferId,
        target: BufferId,
        d_loss: BufferId,
        d_mean: BufferId,
        d_logvar: BufferId,
        len: u32,
        target_len: u32,
        d_loss_len: u32,
        accumulate: bool,
    },
    /// x: (rows, cols) → y (rows) = T · ln Σ_j exp(x[r,j] / T), computed around the row max.
    LogSumExp {
        x: BufferId,
        y: BufferId,
        rows: u32,
        cols: u32,
        temperature: f32,
    },
    /// `dx[r,j] (+)= dy[r] · exp((x[r,j] − y[r]) / T)`.
    LogSumExpBackward {
        x: BufferId,
        y: BufferId,
        dy: BufferId,
        dx: BufferId,
        rows: u32,
        cols: u32,
        temperature: f32,
        accumulate: bool,
    },
    /// x: (rows, cols) → `y[r] = x[r] / max(‖x[r]‖₂, 1e-12)`.
    L2Normalize {
        x: BufferId,
        y: BufferId,
        rows: u32,
        cols: u32,
    },
    /// `dx[r] (+)= (dy[r] − y[r]·(y[r]·dy[r])) / ‖x[r]‖` when ‖x[r]‖ > 1e-12, else dy[r] / 1e-12.
    L2NormalizeBackward {
        x: BufferId,
        y: BufferId,
        dy: BufferId,
        dx: BufferId,
        rows: u32,
        cols: u32,
        accumulate: bool,
    },
    /// `y[r·y_stride + y_off + j] (+)= x[r·x_stride + x_off + j]` for r < rows, j < width:
    /// column blocks, used for concat and split and their gradients.
    CopyColumns {
        x: BufferId,
        y: BufferId,
        rows: u32,
        width: u32,
        x_stride: u32,
        x_off: u32,
        y_stride: u32,
        y_off: u32,
        accumulate: bool,
    },
    /// `y[r, :] = x[index[r], :]` for r < rows; index is u32 and every value must be < x_rows
    /// (an out-of-range index yields zeros).
    GatherRows {
        x: BufferId,
        index: BufferId,
        y: BufferId,
        rows: u32,
        cols: u32,
        x_rows: u32,
    },
    /// Element i of y gets Philox4x32-10 block with key `key` and counter
    /// `[i, counter[0], stream, 0]` turned into the distribution (see `rng.rs`). With `bound` set
    /// (only for `Index`), the range is [0, bound[0]) read from that u32 tensor instead of [0, n):
    /// minibatches from the filled part of a growing replay buffer (bound[0] = 0 gives 0).
    Random {
        y: BufferId,
        counter: BufferId,
        bound: Option<BufferId>,
        len: u32,
        key: [u32; 2],
        stream: u32,
        dist: Distribution,
    },
    /// `counter[0] += 1` (u32, wrapping): advances RNG draws and Adam steps on the device.
    Increment {
        counter: BufferId,
    },
    /// In place on param, m, v (len each), with t = step[0] (u32, already incremented, ≥ 1):
    /// m = β1·m + (1−β1)·grad; v = β2·v + (1−β2)·grad²;
    /// param −= lr · (m / (1 − β1ᵗ)) / (√(v / (1 − β2ᵗ)) + ε).
    Adam {
        param: BufferId,
        grad: BufferId,
        m: BufferId,
        v: BufferId,
        step: BufferId,
        len: u32,
        lr: f32,
        beta1: f32,
        beta2: f32,
        eps: f32,
    },
    /// In place: `target = (1 − τ)·target + τ·source`.
    Polyak {
        target: BufferId,
        source: BufferId,
        len: u32,
        tau: f32,
    },
    /// `y[i] = value` (f32 bits written as given; u32 tensors take the raw bits).
    Fill {
        y: BufferId,
        len: u32,
        bits: u32,
    },
}

impl Kernel {
    /// The kind and sizes, without buffer ids: `Matmul 2×(64·256→256) Relu` (an ensemble of 2,
    /// 64 rows, depth 256, 256 columns) or `Binary Mul len=16384` (profiles group kernels by it).
    pub fn summary(&self) -> String {
        if let Kernel::Matmul(m) = self {
            let ensemble = if m.batch > 1 { format!("{}×", m.batch) } else { String::new() };
            let accumulate = if m.accumulate { " +=" } else { "" };
            return format!("Matmul {ensemble}({}·{}→{}) {:?}{accumulate}", m.rows, m.depth, m.cols, m.act);
        }
        // Every other kernel: its variant name, then its size fields and op codes in field order.
        const SHOWN: [&str; 16] = [
            "op",
            "act",
            "dist",
            "len",
            "rows",
            "cols",
            "width",
            "batch",
            "c_in",
            "c_out",
            "len_in",
            "kernel",
            "outer",
            "n",
            "inner",
            "accumulate",
        ];
        let value = serde_json::to_value(self).unwrap_or_default();
        let Some((name, fields)) = value.as_object().and_then(|o| o.iter().next()) else {
            return format!("{value}");
        };
        let mut text = name.clone();
        for (key, field) in fields.as_object().into_iter().flatten() {
            if SHOWN.contains(&key.as_str()) && field != &serde_json::Value::Bool(false) {
                let shown = match field {
                    serde_json::Value::String(s) => s.clone(),
                    serde_json::Value::Bool(true) => "+=".into(),
                    serde_json::Value::Object(variant) => variant.keys().next().cloned().unwrap_or_default(),
                    other => format!("{key}={other}"),
                };
                text.push(' ');
                text.push_str(&shown);
            }
        }
        text
    }
}
