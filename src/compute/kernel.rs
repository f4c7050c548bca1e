//! The lowered op set: `Kernel` is the one table of every kernel a backend must implement. Each
//! variant carries a payload defined, with its exact semantics, in its op family's file
//! (`ops/<family>.rs`, re-exported here). A payload names its buffers by tensor id and carries
//! every size and constant it needs, already validated by `ProgramBuilder`: a backend never checks
//! shapes, it only executes. The CPU backend is the executable definition; the WGSL files in
//! `shaders/` follow it.
//!
//! Conventions for every kernel:
//! - Buffers are flat, row-major, f32 unless a field says u32.
//! - `(+)=` in a kernel's doc is its `accumulate` field: `Accumulate::Add` adds the result to what
//!   the output holds (gradient accumulation), `Accumulate::Overwrite` writes it. Outputs never
//!   alias inputs (the builder rejects it), except where a kernel documents an in-place update
//!   (Adam, Polyak, Increment).
//! - Reductions run in a fixed order so the same inputs give bit-identical results on a backend.

use serde::Serialize;

use super::ops::KernelOp;
pub use super::ops::conv1d::{Conv1d, Conv1dBackwardInput, Conv1dBackwardWeight};
pub use super::ops::copy::{CopyColumns, GatherRows};
pub use super::ops::elementwise::{ActivationBackward, Binary, BinaryOp, Broadcast, Fill, Unary, UnaryOp};
pub use super::ops::gru::{GRU_MAX_HIDDEN, GruSequence, GruSequenceBackward};
pub use super::ops::losses::{
    GaussianLogProb, GaussianLogProbBackward, GaussianNll, GaussianNllBackward, SoftClamp, SoftClampBackward,
    TanhGaussian, TanhGaussianBackward,
};
pub use super::ops::matmul::Matmul;
pub use super::ops::optim::{Adam, Polyak};
pub use super::ops::random::{Distribution, Increment, Random};
pub use super::ops::reduce::{
    L2Normalize, L2NormalizeBackward, LogSumExp, LogSumExpBackward, Reduce, ReduceBackward, ReduceOp,
};

/// Index of a tensor in its device's table.
pub type BufferId = u32;

/// Whether an op writes its result or adds it to what its output holds (several gradient terms
/// into one tensor). Serialised as the flag it is (`Kernel::summary` shows `Add` as `+=`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(into = "bool")]
pub enum Accumulate {
    /// `y = result`
    Overwrite,
    /// `y += result`
    Add,
}

impl From<Accumulate> for bool {
    fn from(accumulate: Accumulate) -> bool {
        accumulate == Accumulate::Add
    }
}

/// The params field of the WGSL kernels: 1 adds, 0 overwrites.
impl From<Accumulate> for u32 {
    fn from(accumulate: Accumulate) -> u32 {
        bool::from(accumulate).into()
    }
}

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

/// One lowered kernel, by op family (`ops/<family>.rs` defines each payload and implements it on
/// both backends).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum Kernel {
    // matmul.rs
    Matmul(Matmul),
    // elementwise.rs
    Unary(Unary),
    Binary(Binary),
    ActivationBackward(ActivationBackward),
    Fill(Fill),
    // reduce.rs
    Reduce(Reduce),
    ReduceBackward(ReduceBackward),
    LogSumExp(LogSumExp),
    LogSumExpBackward(LogSumExpBackward),
    L2Normalize(L2Normalize),
    L2NormalizeBackward(L2NormalizeBackward),
    // conv1d.rs
    Conv1d(Conv1d),
    Conv1dBackwardInput(Conv1dBackwardInput),
    Conv1dBackwardWeight(Conv1dBackwardWeight),
    // gru.rs
    GruSequence(GruSequence),
    GruSequenceBackward(GruSequenceBackward),
    // losses.rs
    TanhGaussian(TanhGaussian),
    TanhGaussianBackward(TanhGaussianBackward),
    SoftClamp(SoftClamp),
    SoftClampBackward(SoftClampBackward),
    GaussianNll(GaussianNll),
    GaussianNllBackward(GaussianNllBackward),
    GaussianLogProb(GaussianLogProb),
    GaussianLogProbBackward(GaussianLogProbBackward),
    // copy.rs
    CopyColumns(CopyColumns),
    GatherRows(GatherRows),
    // random.rs
    Random(Random),
    Increment(Increment),
    // optim.rs
    Adam(Adam),
    Polyak(Polyak),
}

impl Kernel {
    /// The payload, as the backends run it: `execute` on the CPU, `lower` to a WGSL launch.
    pub(super) fn op(&self) -> &dyn KernelOp {
        match self {
            Kernel::Matmul(k) => k,
            Kernel::Unary(k) => k,
            Kernel::Binary(k) => k,
            Kernel::ActivationBackward(k) => k,
            Kernel::Fill(k) => k,
            Kernel::Reduce(k) => k,
            Kernel::ReduceBackward(k) => k,
            Kernel::LogSumExp(k) => k,
            Kernel::LogSumExpBackward(k) => k,
            Kernel::L2Normalize(k) => k,
            Kernel::L2NormalizeBackward(k) => k,
            Kernel::Conv1d(k) => k,
            Kernel::Conv1dBackwardInput(k) => k,
            Kernel::Conv1dBackwardWeight(k) => k,
            Kernel::GruSequence(k) => k,
            Kernel::GruSequenceBackward(k) => k,
            Kernel::TanhGaussian(k) => k,
            Kernel::TanhGaussianBackward(k) => k,
            Kernel::SoftClamp(k) => k,
            Kernel::SoftClampBackward(k) => k,
            Kernel::GaussianNll(k) => k,
            Kernel::GaussianNllBackward(k) => k,
            Kernel::GaussianLogProb(k) => k,
            Kernel::GaussianLogProbBackward(k) => k,
            Kernel::CopyColumns(k) => k,
            Kernel::GatherRows(k) => k,
            Kernel::Random(k) => k,
            Kernel::Increment(k) => k,
            Kernel::Adam(k) => k,
            Kernel::Polyak(k) => k,
        }
    }

    /// The kind and sizes, without buffer ids: `Matmul 2×(64·256→256) Relu` (an ensemble of 2,
    /// 64 rows, depth 256, 256 columns) or `Binary Mul len=16384` (profiles group kernels by it).
    pub fn summary(&self) -> String {
        if let Kernel::Matmul(m) = self {
            let ensemble = if m.batch > 1 { format!("{}×", m.batch) } else { String::new() };
            let accumulate = if m.accumulate == Accumulate::Add { " +=" } else { "" };
            return format!("Matmul {ensemble}({}·{}→{}) {:?}{accumulate}", m.rows, m.depth, m.cols, m.act);
        }
        // Every other kernel: its variant name, then its size fields and op codes in field order.
        const SHOWN: [&str; 18] = [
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
            "steps",
            "hidden",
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
