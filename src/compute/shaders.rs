//! The shader registry: the one table from kernel kind to WGSL file (`shaders/`, embedded with
//! `include_str!`), entry point, binding layout and `Params` struct, plus what the lowering of a
//! `Kernel` into a `Launch` (entry, params bytes, buffers per binding, workgroup counts) needs; each
//! op family lowers its own kernels (`KernelOp::lower` in `ops/<family>.rs`). It owns no wgpu
//! objects; `wgpu_backend.rs` turns launches into pipelines and bind groups.
//!
//! Binding convention (`shaders/README.md`): group 0, binding 0 is the entry's `Params` uniform;
//! then the read-only storage inputs; then the read-write outputs. Every `Params` struct (beside
//! its family's lowering) has a twin of the same name in its WGSL file, all fields 32-bit, padded
//! to a multiple of 16 bytes (a test checks both layouts with naga).

use bytemuck::Pod;

use super::kernel::{BufferId, Kernel};
use super::ops::conv1d::ConvParams;
use super::ops::copy::{CopyColumnsParams, GatherRowsParams};
use super::ops::elementwise::{ActivationBackwardParams, BinaryParams, FillParams, UnaryParams};
use super::ops::gru::GruParams;
use super::ops::losses::{NllParams, SoftClampParams, TanhGaussianParams};
use super::ops::matmul::MatmulParams;
use super::ops::optim::{AdamParams, PolyakParams};
use super::ops::random::{IncrementParams, RandomParams};
use super::ops::reduce::{ReduceParams, RowParams};

/// A WGSL file of `shaders/`; `source` is `shaders/common.wgsl` followed by the file.
pub struct ShaderFile {
    pub name: &'static str,
    pub source: &'static str,
}

/// The shared math every kernel file is compiled with (WGSL has no include).
pub const COMMON: &str = include_str!("../../shaders/common.wgsl");

/// A registry entry: `shaders/<name>` behind the common functions.
macro_rules! shader_file {
    ($name:literal) => {
        ShaderFile {
            name: $name,
            source: concat!(include_str!("../../shaders/common.wgsl"), include_str!(concat!("../../shaders/", $name))),
        }
    };
}

/// Every kernel file, by name. Entries refer to them by index.
pub static FILES: [ShaderFile; 9] = [
    shader_file!("matmul.wgsl"),
    shader_file!("elementwise.wgsl"),
    shader_file!("reduce.wgsl"),
    shader_file!("conv1d.wgsl"),
    shader_file!("losses.wgsl"),
    shader_file!("copy.wgsl"),
    shader_file!("random.wgsl"),
    shader_file!("optim.wgsl"),
    shader_file!("gru.wgsl"),
];

const MATMUL: usize = 0;
const ELEMENTWISE: usize = 1;
const REDUCE: usize = 2;
const CONV1D: usize = 3;
const LOSSES: usize = 4;
const COPY: usize = 5;
const RANDOM: usize = 6;
const OPTIM: usize = 7;
const GRU: usize = 8;

/// How a storage binding after the params uniform is accessed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
}

use Access::{Read as R, ReadWrite as W};

/// One entry point of the registry.
#[derive(Clone, Copy, Debug)]
pub struct EntrySpec {
    /// Index into `FILES`.
    pub file: usize,
    pub entry_point: &'static str,
    /// Name of the WGSL struct bound at binding 0 (and of its Rust twin).
    pub params_struct: &'static str,
    pub params_size: usize,
    /// Bindings 1, 2, …: storage buffers.
    pub bindings: &'static [Access],
}

/// Every pipeline entry the backend can build.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Entry {
    Matmul,
    Unary,
    Binary,
    ActivationBackward,
    Fill,
    Reduce,
    ReduceBackward,
    LogSumExp,
    LogSumExpBackward,
    L2Normalize,
    L2NormalizeBackward,
    Conv1d,
    Conv1dBackwardInput,
    Conv1dBackwardWeight,
    GruSequence,
    GruSequenceBackward,
    TanhGaussian,
    TanhGaussianBackward,
    SoftClamp,
    SoftClampBackward,
    GaussianNll,
    GaussianNllBackward,
    GaussianLogProb,
    GaussianLogProbBackward,
    CopyColumns,
    GatherRows,
    Random,
    Increment,
    Adam,
    Polyak,
}

macro_rules! spec {
    ($file:expr, $entry:literal, $params:ty, [$($acc:expr),*]) => {
        EntrySpec {
            file: $file,
            entry_point: $entry,
            params_struct: stringify!($params),
            params_size: std::mem::size_of::<$params>(),
            bindings: &[$($acc),*],
        }
    };
}

impl Entry {
    pub const ALL: [Entry; 30] = [
        Entry::Matmul,
        Entry::Unary,
        Entry::Binary,
        Entry::ActivationBackward,
        Entry::Fill,
        Entry::Reduce,
        Entry::ReduceBackward,
        Entry::LogSumExp,
        Entry::LogSumExpBackward,
        Entry::L2Normalize,
        Entry::L2NormalizeBackward,
        Entry::Conv1d,
        Entry::Conv1dBackwardInput,
        Entry::Conv1dBackwardWeight,
        Entry::GruSequence,
        Entry::GruSequenceBackward,
        Entry::TanhGaussian,
        Entry::TanhGaussianBackward,
        Entry::SoftClamp,
        Entry::SoftClampBackward,
        Entry::GaussianNll,
        Entry::GaussianNllBackward,
        Entry::GaussianLogProb,
        Entry::GaussianLogProbBackward,
        Entry::CopyColumns,
        Entry::GatherRows,
        Entry::Random,
        Entry::Increment,
        Entry::Adam,
        Entry::Polyak,
    ];

    /// Whether the entry runs over several copies of its tensors in one dispatch (the seeds of a
    /// shared device, `shared.rs`): it takes the `Instances` uniform (`shaders/common.wgsl`) at the
    /// binding after its outputs and reads grid axis z as the copy.
    pub fn instanced(self) -> bool {
        matches!(
            self,
            Entry::Matmul
                | Entry::Unary
                | Entry::Binary
                | Entry::ActivationBackward
                | Entry::Fill
                | Entry::Reduce
                | Entry::ReduceBackward
                | Entry::L2Normalize
                | Entry::L2NormalizeBackward
                | Entry::LogSumExp
                | Entry::LogSumExpBackward
                | Entry::Conv1d
                | Entry::Conv1dBackwardInput
                | Entry::Conv1dBackwardWeight
                | Entry::CopyColumns
                | Entry::GatherRows
                | Entry::TanhGaussian
                | Entry::TanhGaussianBackward
                | Entry::SoftClamp
                | Entry::SoftClampBackward
                | Entry::GaussianNll
                | Entry::GaussianNllBackward
                | Entry::GaussianLogProb
                | Entry::GaussianLogProbBackward
                | Entry::Increment
                | Entry::Adam
                | Entry::Polyak
        )
    }

    /// The registry row of this entry.
    pub fn spec(self) -> EntrySpec {
        match self {
            Entry::Matmul => spec!(MATMUL, "matmul", MatmulParams, [R, R, R, W, W]),
            Entry::Unary => spec!(ELEMENTWISE, "unary", UnaryParams, [R, W]),
            Entry::Binary => spec!(ELEMENTWISE, "binary", BinaryParams, [R, R, W]),
            Entry::ActivationBackward => spec!(ELEMENTWISE, "activation_backward", ActivationBackwardParams, [R, R, W]),
            Entry::Fill => spec!(ELEMENTWISE, "fill", FillParams, [W]),
            Entry::Reduce => spec!(REDUCE, "reduce", ReduceParams, [R, W]),
            Entry::ReduceBackward => {
                spec!(REDUCE, "reduce_backward", ReduceParams, [R, R, R, W])
            }
            Entry::LogSumExp => spec!(REDUCE, "logsumexp", RowParams, [R, W]),
            Entry::LogSumExpBackward => {
                spec!(REDUCE, "logsumexp_backward", RowParams, [R, R, R, W])
            }
            Entry::L2Normalize => spec!(REDUCE, "l2_normalize", RowParams, [R, W]),
            Entry::L2NormalizeBackward => {
                spec!(REDUCE, "l2_normalize_backward", RowParams, [R, R, R, W])
            }
            Entry::Conv1d => spec!(CONV1D, "conv1d", ConvParams, [R, R, R, W, W]),
            Entry::Conv1dBackwardInput => {
                spec!(CONV1D, "conv1d_backward_input", ConvParams, [R, R, W])
            }
            Entry::Conv1dBackwardWeight => {
                spec!(CONV1D, "conv1d_backward_weight", ConvParams, [R, R, W, W])
            }
            Entry::GruSequence => spec!(GRU, "gru_sequence", GruParams, [R, R, R, R, R, W, W, W]),
            Entry::GruSequenceBackward => spec!(GRU, "gru_sequence_backward", GruParams, [R, R, R, R, R, W, W]),
            Entry::TanhGaussian => {
                spec!(LOSSES, "tanh_gaussian", TanhGaussianParams, [R, R, W, W])
            }
            Entry::TanhGaussianBackward => {
                spec!(LOSSES, "tanh_gaussian_backward", TanhGaussianParams, [R, R, R, R, R, W])
            }
            Entry::SoftClamp => spec!(LOSSES, "soft_clamp", SoftClampParams, [R, R, R, W]),
            Entry::SoftClampBackward => spec!(LOSSES, "soft_clamp_backward", SoftClampParams, [R, R, R, R, W, W, W]),
            Entry::GaussianNll => spec!(LOSSES, "gaussian_nll", NllParams, [R, R, R, W]),
            Entry::GaussianNllBackward => spec!(LOSSES, "gaussian_nll_backward", NllParams, [R, R, R, R, W, W]),
            Entry::GaussianLogProb => spec!(LOSSES, "gaussian_log_prob", TanhGaussianParams, [R, R, R, W]),
            Entry::GaussianLogProbBackward => {
                spec!(LOSSES, "gaussian_log_prob_backward", TanhGaussianParams, [R, R, R, R, W, W])
            }
            Entry::CopyColumns => spec!(COPY, "copy_columns", CopyColumnsParams, [R, W]),
            Entry::GatherRows => spec!(COPY, "gather_rows", GatherRowsParams, [R, R, W]),
            Entry::Random => spec!(RANDOM, "random", RandomParams, [R, R, W]),
            Entry::Increment => spec!(RANDOM, "increment", IncrementParams, [W]),
            Entry::Adam => spec!(OPTIM, "adam", AdamParams, [R, R, W, W, W]),
            Entry::Polyak => spec!(OPTIM, "polyak", PolyakParams, [R, W]),
        }
    }
}

// -------------------------------------------------------------------------------------------------
// Lowering
// -------------------------------------------------------------------------------------------------

/// What a storage binding is bound to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot {
    Tensor(BufferId),
    /// An absent optional input: a small zero buffer, never read (the params flag says so).
    DummyRead,
    /// An absent optional output: a small scratch buffer, never written.
    DummyWrite,
}

/// Workgroup shapes, per adapter. Every value is an override constant of its shader.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tuning {
    /// `WG` of the one-invocation-per-element kernels.
    pub wg: u32,
    /// `WG_X`, `WG_Y` of `matmul.wgsl` (each invocation computes a 4×4 tile).
    pub matmul_wg: (u32, u32),
}

impl Tuning {
    /// The shapes measured best on lavapipe (see `shaders/README.md`).
    pub fn software() -> Self {
        Tuning { wg: 64, matmul_wg: (8, 8) }
    }

    /// A conventional choice for hardware GPUs (not tuned on one yet).
    pub fn hardware() -> Self {
        Tuning { wg: 64, matmul_wg: (16, 16) }
    }
}

/// A kernel ready for the backend: which pipeline, with which constants, params and buffers.
#[derive(Clone, Debug)]
pub struct Launch {
    pub entry: Entry,
    pub constants: Vec<(&'static str, u32)>,
    pub params: Vec<u8>,
    /// Bindings 1, 2, … in the order of `entry.spec().bindings`.
    pub slots: Vec<Slot>,
    pub groups: [u32; 3],
}

/// The `Instances` uniform of an instanced entry (`shaders/common.wgsl`): how many copies a
/// dispatch covers and, per storage binding, the words from one copy to the next.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct InstancesParams {
    pub count: u32,
    pub _pad: [u32; 3],
    pub strides: [u32; 16],
}

/// Largest workgroup count per dispatch dimension that wgpu's default limits allow.
pub const MAX_GROUPS: u32 = 65535;

/// A 2-D grid of `wg`-wide groups covering `n` invocations (see `flat_index` in the shaders).
pub fn flat_groups(n: u32, wg: u32) -> [u32; 3] {
    let groups = n.div_ceil(wg).max(1);
    if groups <= MAX_GROUPS { [groups, 1, 1] } else { [MAX_GROUPS, groups.div_ceil(MAX_GROUPS), 1] }
}

/// A params struct as the bytes of its uniform buffer.
pub(crate) fn bytes<T: Pod>(p: T) -> Vec<u8> {
    bytemuck::bytes_of(&p).to_vec()
}

/// The binding of tensor `id`.
pub(crate) fn slot(id: BufferId) -> Slot {
    Slot::Tensor(id)
}

/// The binding of an optional input: the tensor, or the dummy the params flag tells the shader to skip.
pub(crate) fn optional_input(id: Option<BufferId>) -> Slot {
    id.map_or(Slot::DummyRead, Slot::Tensor)
}

/// The binding of an optional output: the tensor, or the dummy the shader never writes.
pub(crate) fn optional_output(id: Option<BufferId>) -> Slot {
    id.map_or(Slot::DummyWrite, Slot::Tensor)
}

/// The launch of a one-invocation-per-element kernel over `n` invocations in `tuning.wg`-wide
/// groups (`flat_groups`).
pub(crate) fn flat(entry: Entry, params: impl Pod, slots: Vec<Slot>, n: u32, tuning: &Tuning) -> Launch {
    Launch {
        entry,
        constants: vec![("WG", tuning.wg)],
        params: bytes(params),
        slots,
        groups: flat_groups(n, tuning.wg),
    }
}

/// Lowers one kernel (its family's `KernelOp::lower`). The builder has validated every size, so
/// this only packs fields.
pub fn lower(kernel: &Kernel, tuning: &Tuning) -> Launch {
    kernel.op().lower(tuning)
}
