//! The shader registry: the one table from kernel kind to WGSL file (`shaders/`, embedded with
//! `include_str!`), entry point, binding layout and `Params` struct, plus the lowering of a
//! `Kernel` into a `Launch` (entry, params bytes, buffers per binding, workgroup counts). It owns no
//! wgpu objects; `wgpu_backend.rs` turns launches into pipelines and bind groups.
//!
//! Binding convention (`shaders/README.md`): group 0, binding 0 is the entry's `Params` uniform;
//! then the read-only storage inputs; then the read-write outputs. Every `Params` struct below has
//! a twin of the same name in its WGSL file, all fields 32-bit, padded to a multiple of 16 bytes
//! (a test checks both layouts with naga).

use bytemuck::{Pod, Zeroable};

use super::kernel::{Activation, BufferId, Distribution, Kernel, Matmul};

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
pub static FILES: [ShaderFile; 8] = [
    shader_file!("matmul.wgsl"),
    shader_file!("elementwise.wgsl"),
    shader_file!("reduce.wgsl"),
    shader_file!("conv1d.wgsl"),
    shader_file!("losses.wgsl"),
    shader_file!("copy.wgsl"),
    shader_file!("random.wgsl"),
    shader_file!("optim.wgsl"),
];

const MATMUL: usize = 0;
const ELEMENTWISE: usize = 1;
const REDUCE: usize = 2;
const CONV1D: usize = 3;
const LOSSES: usize = 4;
const COPY: usize = 5;
const RANDOM: usize = 6;
const OPTIM: usize = 7;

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
    TanhGaussian,
    TanhGaussianBackward,
    SoftClamp,
    SoftClampBackward,
    GaussianNll,
    GaussianNllBackward,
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
    pub const ALL: [Entry; 26] = [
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
        Entry::TanhGaussian,
        Entry::TanhGaussianBackward,
        Entry::SoftClamp,
        Entry::SoftClampBackward,
        Entry::GaussianNll,
        Entry::GaussianNllBackward,
        Entry::CopyColumns,
        Entry::GatherRows,
        Entry::Random,
        Entry::Increment,
        Entry::Adam,
        Entry::Polyak,
    ];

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
// Params structs: field for field the WGSL structs of the same name.
// -------------------------------------------------------------------------------------------------

/// `matmul.wgsl` `MatmulParams`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct MatmulParams {
    pub rows: u32,
    pub cols: u32,
    pub depth: u32,
    pub batch: u32,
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
    pub act: u32,
    pub flags: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct UnaryParams {
    pub len: u32,
    pub op: u32,
    pub p0: f32,
    pub p1: f32,
    pub accumulate: u32,
    pub _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct BinaryParams {
    pub len: u32,
    pub op: u32,
    pub scale: f32,
    pub accumulate: u32,
    pub a_div: u32,
    pub a_len: u32,
    pub b_div: u32,
    pub b_len: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct ActivationBackwardParams {
    pub len: u32,
    pub act: u32,
    pub accumulate: u32,
    pub _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct FillParams {
    pub len: u32,
    pub bits: u32,
    pub _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct ReduceParams {
    pub outer: u32,
    pub n: u32,
    pub inner: u32,
    pub op: u32,
    pub accumulate: u32,
    pub _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct RowParams {
    pub rows: u32,
    pub cols: u32,
    pub temperature: f32,
    pub accumulate: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct ConvParams {
    pub batch: u32,
    pub c_in: u32,
    pub c_out: u32,
    pub len_in: u32,
    pub kernel: u32,
    pub act: u32,
    pub flags: u32,
    pub accumulate: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct TanhGaussianParams {
    pub rows: u32,
    pub cols: u32,
    pub ls_min: f32,
    pub ls_max: f32,
    pub flags: u32,
    pub accumulate: u32,
    pub _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct SoftClampParams {
    pub rows: u32,
    pub cols: u32,
    pub accumulate: u32,
    pub _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct NllParams {
    pub len: u32,
    pub target_len: u32,
    pub d_loss_len: u32,
    pub accumulate: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct CopyColumnsParams {
    pub rows: u32,
    pub width: u32,
    pub x_stride: u32,
    pub x_off: u32,
    pub y_stride: u32,
    pub y_off: u32,
    pub accumulate: u32,
    pub _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct GatherRowsParams {
    pub rows: u32,
    pub cols: u32,
    pub x_rows: u32,
    pub _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct RandomParams {
    pub len: u32,
    pub key0: u32,
    pub key1: u32,
    pub stream: u32,
    pub dist: u32,
    pub p0: f32,
    pub p1: f32,
    pub n: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct IncrementParams {
    pub _pad: [u32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct AdamParams {
    pub len: u32,
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct PolyakParams {
    pub len: u32,
    pub tau: f32,
    pub _pad: [u32; 2],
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

/// Largest workgroup count per dispatch dimension that wgpu's default limits allow.
pub const MAX_GROUPS: u32 = 65535;

/// A 2-D grid of `wg`-wide groups covering `n` invocations (see `flat_index` in the shaders).
pub fn flat_groups(n: u32, wg: u32) -> [u32; 3] {
    let groups = n.div_ceil(wg).max(1);
    if groups <= MAX_GROUPS { [groups, 1, 1] } else { [MAX_GROUPS, groups.div_ceil(MAX_GROUPS), 1] }
}

fn bytes<T: Pod>(p: T) -> Vec<u8> {
    bytemuck::bytes_of(&p).to_vec()
}

fn t(id: BufferId) -> Slot {
    Slot::Tensor(id)
}

fn opt_in(id: Option<BufferId>) -> Slot {
    id.map_or(Slot::DummyRead, Slot::Tensor)
}

fn opt_out(id: Option<BufferId>) -> Slot {
    id.map_or(Slot::DummyWrite, Slot::Tensor)
}

fn act_code(act: Activation) -> u32 {
    act.code()
}

/// Rows × columns of c each matmul invocation computes (fixed at 4×4 in `matmul.wgsl`; an 8×8 tile measured slower on lavapipe).
pub const MATMUL_TILE: (u32, u32) = (4, 4);

fn lower_matmul(m: &Matmul, tuning: &Tuning) -> Launch {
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
        act: act_code(m.act),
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
        slots: vec![t(m.a), t(m.b), opt_in(m.bias), t(m.c), opt_out(m.pre)],
        groups,
    }
}

/// Lowers one kernel. The builder has validated every size, so this only packs fields.
pub fn lower(kernel: &Kernel, tuning: &Tuning) -> Launch {
    let wg = tuning.wg;
    let flat = |entry: Entry, params: Vec<u8>, slots: Vec<Slot>, n: u32| Launch {
        entry,
        constants: vec![("WG", wg)],
        params,
        slots,
        groups: flat_groups(n, wg),
    };
    match *kernel {
        Kernel::Matmul(ref m) => lower_matmul(m, tuning),
        Kernel::Unary { x, y, len, op, p0, p1, accumulate } => flat(
            Entry::Unary,
            bytes(UnaryParams { len, op: op.code(), p0, p1, accumulate: accumulate.into(), _pad: [0; 3] }),
            vec![t(x), t(y)],
            len,
        ),
        Kernel::Binary { a, b, y, len, op, a_bcast, b_bcast, scale, accumulate } => flat(
            Entry::Binary,
            bytes(BinaryParams {
                len,
                op: op.code(),
                scale,
                accumulate: accumulate.into(),
                a_div: a_bcast.div,
                a_len: a_bcast.len,
                b_div: b_bcast.div,
                b_len: b_bcast.len,
            }),
            vec![t(a), t(b), t(y)],
            len,
        ),
        Kernel::ActivationBackward { dy, saved, dx, len, act, accumulate } => flat(
            Entry::ActivationBackward,
            bytes(ActivationBackwardParams { len, act: act_code(act), accumulate: accumulate.into(), _pad: 0 }),
            vec![t(dy), t(saved), t(dx)],
            len,
        ),
        Kernel::Reduce { x, y, outer, n, inner, op, accumulate } => flat(
            Entry::Reduce,
            bytes(ReduceParams { outer, n, inner, op: op.code(), accumulate: accumulate.into(), _pad: [0; 3] }),
            vec![t(x), t(y)],
            outer * inner,
        ),
        Kernel::ReduceBackward { x, y, dy, dx, outer, n, inner, op, accumulate } => flat(
            Entry::ReduceBackward,
            bytes(ReduceParams { outer, n, inner, op: op.code(), accumulate: accumulate.into(), _pad: [0; 3] }),
            vec![t(x), t(y), t(dy), t(dx)],
            outer * inner,
        ),
        Kernel::Conv1d { x, w, bias, y, pre, batch, c_in, c_out, len_in, kernel, act } => flat(
            Entry::Conv1d,
            bytes(ConvParams {
                batch,
                c_in,
                c_out,
                len_in,
                kernel,
                act: act_code(act),
                flags: u32::from(bias.is_some()) | (u32::from(pre.is_some()) << 1),
                accumulate: 0,
            }),
            vec![t(x), t(w), opt_in(bias), t(y), opt_out(pre)],
            batch * c_out * (len_in - kernel + 1),
        ),
        Kernel::Conv1dBackwardInput { dy, w, dx, batch, c_in, c_out, len_in, kernel, accumulate } => flat(
            Entry::Conv1dBackwardInput,
            bytes(ConvParams { batch, c_in, c_out, len_in, kernel, act: 0, flags: 0, accumulate: accumulate.into() }),
            vec![t(dy), t(w), t(dx)],
            batch * c_in * len_in,
        ),
        Kernel::Conv1dBackwardWeight { dy, x, dw, d_bias, batch, c_in, c_out, len_in, kernel, accumulate } => flat(
            Entry::Conv1dBackwardWeight,
            bytes(ConvParams {
                batch,
                c_in,
                c_out,
                len_in,
                kernel,
                act: 0,
                flags: d_bias.is_some().into(),
                accumulate: accumulate.into(),
            }),
            vec![t(dy), t(x), t(dw), opt_out(d_bias)],
            c_out * c_in * kernel + c_out,
        ),
        Kernel::TanhGaussian { head, noise, action, log_prob, rows, cols, ls_min, ls_max } => flat(
            Entry::TanhGaussian,
            bytes(TanhGaussianParams { rows, cols, ls_min, ls_max, flags: 0, accumulate: 0, _pad: [0; 2] }),
            vec![t(head), t(noise), t(action), t(log_prob)],
            rows,
        ),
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
        } => flat(
            Entry::TanhGaussianBackward,
            bytes(TanhGaussianParams {
                rows,
                cols,
                ls_min,
                ls_max,
                flags: u32::from(d_action.is_some()) | (u32::from(d_log_prob.is_some()) << 1),
                accumulate: accumulate.into(),
                _pad: [0; 2],
            }),
            vec![t(head), t(noise), t(action), opt_in(d_action), opt_in(d_log_prob), t(d_head)],
            rows * cols,
        ),
        Kernel::SoftClamp { x, lo, hi, y, rows, cols } => flat(
            Entry::SoftClamp,
            bytes(SoftClampParams { rows, cols, accumulate: 0, _pad: 0 }),
            vec![t(x), t(lo), t(hi), t(y)],
            rows * cols,
        ),
        Kernel::SoftClampBackward { x, lo, hi, dy, dx, dlo, dhi, rows, cols, accumulate } => flat(
            Entry::SoftClampBackward,
            bytes(SoftClampParams { rows, cols, accumulate: accumulate.into(), _pad: 0 }),
            vec![t(x), t(lo), t(hi), t(dy), t(dx), t(dlo), t(dhi)],
            cols,
        ),
        Kernel::GaussianNll { mean, logvar, target, loss, len, target_len } => flat(
            Entry::GaussianNll,
            bytes(NllParams { len, target_len, d_loss_len: 1, accumulate: 0 }),
            vec![t(mean), t(logvar), t(target), t(loss)],
            len,
        ),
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
        } => flat(
            Entry::GaussianNllBackward,
            bytes(NllParams { len, target_len, d_loss_len, accumulate: accumulate.into() }),
            vec![t(mean), t(logvar), t(target), t(d_loss), t(d_mean), t(d_logvar)],
            len,
        ),
        Kernel::LogSumExp { x, y, rows, cols, temperature } => {
            flat(Entry::LogSumExp, bytes(RowParams { rows, cols, temperature, accumulate: 0 }), vec![t(x), t(y)], rows)
        }
        Kernel::LogSumExpBackward { x, y, dy, dx, rows, cols, temperature, accumulate } => flat(
            Entry::LogSumExpBackward,
            bytes(RowParams { rows, cols, temperature, accumulate: accumulate.into() }),
            vec![t(x), t(y), t(dy), t(dx)],
            rows * cols,
        ),
        Kernel::L2Normalize { x, y, rows, cols } => flat(
            Entry::L2Normalize,
            bytes(RowParams { rows, cols, temperature: 1.0, accumulate: 0 }),
            vec![t(x), t(y)],
            rows,
        ),
        Kernel::L2NormalizeBackward { x, y, dy, dx, rows, cols, accumulate } => flat(
            Entry::L2NormalizeBackward,
            bytes(RowParams { rows, cols, temperature: 1.0, accumulate: accumulate.into() }),
            vec![t(x), t(y), t(dy), t(dx)],
            rows,
        ),
        Kernel::CopyColumns { x, y, rows, width, x_stride, x_off, y_stride, y_off, accumulate } => flat(
            Entry::CopyColumns,
            bytes(CopyColumnsParams {
                rows,
                width,
                x_stride,
                x_off,
                y_stride,
                y_off,
                accumulate: accumulate.into(),
                _pad: 0,
            }),
            vec![t(x), t(y)],
            rows * width,
        ),
        Kernel::GatherRows { x, index, y, rows, cols, x_rows } => flat(
            Entry::GatherRows,
            bytes(GatherRowsParams { rows, cols, x_rows, _pad: 0 }),
            vec![t(x), t(index), t(y)],
            rows * cols,
        ),
        Kernel::Random { y, counter, bound, len, key, stream, dist } => {
            let (dist, p0, p1, n) = match dist {
                Distribution::Normal { mean, std } => (0, mean, std, 0),
                Distribution::Uniform { lo, hi } => (1, lo, hi, 0),
                Distribution::Index { n } if bound.is_none() => (2, 0.0, 0.0, n),
                Distribution::Index { .. } => (3, 0.0, 0.0, 0),
            };
            flat(
                Entry::Random,
                bytes(RandomParams { len, key0: key[0], key1: key[1], stream, dist, p0, p1, n }),
                vec![t(counter), opt_in(bound), t(y)],
                len,
            )
        }
        Kernel::Increment { counter } => Launch {
            entry: Entry::Increment,
            constants: Vec::new(),
            params: bytes(IncrementParams { _pad: [0; 4] }),
            slots: vec![t(counter)],
            groups: [1, 1, 1],
        },
        Kernel::Adam { param, grad, m, v, step, len, lr, beta1, beta2, eps } => flat(
            Entry::Adam,
            bytes(AdamParams { len, lr, beta1, beta2, eps, _pad: [0; 3] }),
            vec![t(grad), t(step), t(param), t(m), t(v)],
            len,
        ),
        Kernel::Polyak { target, source, len, tau } => {
            flat(Entry::Polyak, bytes(PolyakParams { len, tau, _pad: [0; 2] }), vec![t(source), t(target)], len)
        }
        Kernel::Fill { y, len, bits } => {
            flat(Entry::Fill, bytes(FillParams { len, bits, _pad: [0; 2] }), vec![t(y)], len)
        }
    }
}
