//! The native CPU backend: every `Kernel` in plain f32 Rust, each run by its op family's
//! `KernelOp::execute` (`ops/<family>.rs`); this file holds the buffers, the program runner and
//! what the families share (threads, products, the fused epilogue, scalar math). This is the
//! executable definition of each kernel's semantics and the fast choice on machines without a
//! GPU. Loops run in the order the kernels' docs give, so results are deterministic.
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
use super::kernel::{
    Accumulate, Activation, ActivationBackward, Adam, Binary, BufferId, Conv1d, Conv1dBackwardInput,
    Conv1dBackwardWeight, GruSequence, GruSequenceBackward, Kernel, Polyak, Reduce, Unary,
};
use super::ops::conv1d::ConvDims;
use super::ops::gru::step_macs;
use super::ops::matmul::member_macs;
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

/// A table of buffers (32-bit words; f32 tensors are viewed through bytemuck) and the conv and GRU
/// kernels' scratch: what one thread needs to execute kernels.
#[derive(Default)]
pub(crate) struct Worker {
    pub(crate) buffers: Vec<Vec<u32>>,
    /// The conv kernels' im2col matrices and products, kept between runs so that a step allocates
    /// nothing once the largest conv has run.
    pub(crate) conv_cols: Vec<f32>,
    pub(crate) conv_rows: Vec<f32>,
    /// The GRU kernels' per-step scratch: the batch's states (or state gradients) and gh.
    pub(crate) gru_state: Vec<f32>,
    pub(crate) gru_gates: Vec<f32>,
}

impl CpuBackend {
    pub(crate) fn new() -> Self {
        CpuBackend { main: Worker::default(), side: Worker::default(), programs: Vec::new(), profile: None }
    }
}

impl Worker {
    /// An f32 tensor's values.
    pub(crate) fn floats(&self, id: BufferId) -> &[f32] {
        bytemuck::cast_slice(&self.buffers[id as usize])
    }

    /// A tensor's 32-bit words (u32 tensors: indices, counters).
    pub(crate) fn words(&self, id: BufferId) -> &[u32] {
        &self.buffers[id as usize]
    }

    /// Takes an output buffer out of the table so inputs can be borrowed beside it (outputs never
    /// alias inputs); `put` returns it.
    pub(crate) fn take(&mut self, id: BufferId) -> Vec<u32> {
        std::mem::take(&mut self.buffers[id as usize])
    }

    pub(crate) fn put(&mut self, id: BufferId, words: Vec<u32>) {
        self.buffers[id as usize] = words;
    }

    /// Runs `f` on the f32 outputs `ids`, taken out of the table, beside the worker that holds the
    /// inputs; puts them back in order.
    pub(crate) fn with_outputs<const N: usize>(
        &mut self,
        ids: [BufferId; N],
        f: impl FnOnce(&Worker, [&mut [f32]; N]),
    ) {
        let mut outputs = ids.map(|id| self.take(id));
        f(self, outputs.each_mut().map(|words| bytemuck::cast_slice_mut(words)));
        for (id, words) in ids.into_iter().zip(outputs) {
            self.put(id, words);
        }
    }

    fn execute(&mut self, kernel: &Kernel) {
        kernel.op().execute(self);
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
        let fork = plan_fork(kernels, |id| tensors[id as usize].len(), all_products, SPLIT_MACS as f64);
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
// Machinery the op families share: element-wise passes, threads, products and their epilogue
// -------------------------------------------------------------------------------------------------

pub(crate) fn store(slot: &mut f32, value: f32, accumulate: Accumulate) {
    match accumulate {
        Accumulate::Add => *slot += value,
        Accumulate::Overwrite => *slot = value,
    }
}

/// `y[i] (+)= f(a[i], b[i])` over `y`'s length, in two halves on two threads when long.
pub(crate) fn map2(ys: &mut [f32], a: &[f32], b: &[f32], accumulate: Accumulate, f: impl Fn(f32, f32) -> f32 + Sync) {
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
    accumulate: Accumulate,
    f: &'a F,
}

impl<F: Fn(f32, f32) -> f32> pulp::WithSimd for Map2<'_, F> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Map2 { ys, a, b, accumulate, f } = self;
        if accumulate == Accumulate::Add {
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
pub(crate) fn halfway(len: usize, unit: usize, work: usize) -> Option<usize> {
    let rows = len / unit;
    (work >= SPLIT_VALUES && rows >= 2).then_some(rows / 2 * unit)
}

/// `f(part, start)` over `out`: once whole, or as two halves (cut between `unit`-long rows) on two
/// threads when `work` is large enough; `start` is the part's offset in `out`. Each value is
/// computed the same way either way.
pub(crate) fn in_halves<T: Send>(out: &mut [T], unit: usize, work: usize, f: impl Fn(&mut [T], usize) + Sync) {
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
/// `perf annotate`), which stay SSE2; the epilogue, `map2` and the reductions' row combines
/// (`reduce.rs`) are pulp operations instead, which always are. The arithmetic is the same: Rust
/// fuses or reorders nothing on its own.
#[inline(always)]
pub(crate) fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = pulp::x86::V3::try_new() {
        return simd.vectorize(f);
    }
    f()
}

/// σ(x) = 1/(1 + e^{−x}), as the shaders compute it.
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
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

/// tanh as `shaders/common.wgsl`'s `tanh_f` computes it (Cephes' tanhf: a polynomial below 0.625,
/// 1 − 2/(e^{2|x|} + 1) above, saturating past 15) on the inline `exp`, so that loops over it
/// vectorise (glibc's `tanhf` was a sixth of the GRU forward's time).
#[inline(always)]
pub(crate) fn tanh(x: f32) -> f32 {
    let z = x.abs();
    if z >= 0.625 {
        let s = exp(2.0 * z.min(15.0));
        (1.0 - 2.0 / (s + 1.0)).copysign(x)
    } else {
        let s = x * x;
        ((((-5.704_988_7e-3 * s + 2.063_909e-2) * s - 5.373_971_6e-2) * s + 1.333_144_2e-1) * s - 3.333_328e-1) * s * x
            + x
    }
}

pub(crate) fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// One strided product `c = a·b` (or `c += a·b`): a (m, k), b (k, n), c (m, n), each operand
/// given as (base offset, row stride, column stride) into its buffer.
pub(crate) struct Gemm {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub a: (usize, usize, usize),
    pub b: (usize, usize, usize),
    pub c: (usize, usize, usize),
    pub accumulate: Accumulate,
}

impl Gemm {
    pub(crate) fn run(&self, a: &[f32], b: &[f32], c: &mut [f32]) {
        self.run_with(a, b, c, product);
    }

    /// `run` through `how`: `product` (split when large) or `faer_product` (this thread only).
    pub(crate) fn run_with(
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
        let beta = match self.accumulate {
            Accumulate::Add => Accum::Add,
            Accumulate::Overwrite => Accum::Replace,
        };
        how(cv, beta, av, bv);
    }
}

/// Products of at least this many multiply-adds run as two halves on rayon's pool (an even
/// ensemble's members instead go half to each thread, see `matmul`).
pub(crate) const SPLIT_MACS: usize = 1 << 18;

/// Whether a kernel shares its work with the other thread: a product of at least `SPLIT_MACS`
/// multiply-adds or a pass over at least `SPLIT_VALUES` values (an element-wise kernel's, the bias
/// and activation after a product, a conv's copies).
fn splits(kernel: &Kernel) -> bool {
    let values = match kernel {
        Kernel::Unary(Unary { len, .. })
        | Kernel::Binary(Binary { len, .. })
        | Kernel::ActivationBackward(ActivationBackward { len, .. })
        | Kernel::Adam(Adam { len, .. })
        | Kernel::Polyak(Polyak { len, .. }) => *len as usize,
        Kernel::Reduce(Reduce { outer, n, inner, .. }) => *outer as usize * *n as usize * *inner as usize,
        Kernel::Matmul(m) => m.batch as usize * m.rows as usize * m.cols as usize,
        _ => conv_dims(kernel).map_or(0, |d| d.pass_values()),
    };
    largest_product(kernel) >= SPLIT_MACS || values >= SPLIT_VALUES
}

/// Multiply-adds of the largest single product a kernel runs (0 for kernels without one).
fn largest_product(kernel: &Kernel) -> usize {
    match kernel {
        Kernel::Matmul(m) => member_macs(m),
        Kernel::GruSequence(GruSequence { batch, hidden, .. })
        | Kernel::GruSequenceBackward(GruSequenceBackward { batch, hidden, .. }) => step_macs(*batch, *hidden),
        _ => conv_dims(kernel).map_or(0, |d| d.product_macs()),
    }
}

/// Multiply-adds of all of a kernel's products (a fork's balance): its largest product, or for the
/// GRU kernels, which run one product per step, all their steps'.
fn all_products(kernel: &Kernel) -> usize {
    match kernel {
        Kernel::GruSequence(GruSequence { steps, .. })
        | Kernel::GruSequenceBackward(GruSequenceBackward { steps, .. }) => *steps as usize * largest_product(kernel),
        _ => largest_product(kernel),
    }
}

/// The sizes of a conv kernel; `None` for the others.
fn conv_dims(kernel: &Kernel) -> Option<ConvDims> {
    match *kernel {
        Kernel::Conv1d(Conv1d { batch, c_in, c_out, len_in, kernel, .. })
        | Kernel::Conv1dBackwardInput(Conv1dBackwardInput { batch, c_in, c_out, len_in, kernel, .. })
        | Kernel::Conv1dBackwardWeight(Conv1dBackwardWeight { batch, c_in, c_out, len_in, kernel, .. }) => {
            Some(ConvDims::new(batch, c_in, c_out, len_in, kernel))
        }
        _ => None,
    }
}

/// c (+)= a·b. A large product is split in two fixed halves (rows when c is at least as tall as
/// wide, else columns, at a multiple of 8), each one faer product on one thread, run through
/// `rayon::join`: the split depends only on the shape, so every element is computed the same way
/// whatever the thread count (with one thread the halves run one after the other).
pub(crate) fn product(c: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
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
pub(crate) fn faer_product(mut c: MatMut<'_, f32>, beta: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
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

/// How a fused bias lines up with an output block.
#[derive(Clone, Copy)]
pub(crate) enum BiasLayout {
    /// One value per column of rows of `bias.len()` (matmul: bias[n]).
    PerColumn,
    /// One value per run of `run` elements, cycling through the bias (conv: bias[channel] over L_out).
    PerRun(usize),
}

/// Adds the bias, stores the pre-activation and applies the activation, in place, in one pass
/// over the block (it is still in cache from the product); a long block as two halves on two
/// threads, cut where the bias pattern repeats.
pub(crate) fn epilogue(
    block: &mut [f32],
    bias: Option<(&[f32], BiasLayout)>,
    pre: Option<&mut [f32]>,
    act: Activation,
) {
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
pub(crate) fn split_optional(s: Option<&mut [f32]>, at: usize) -> (Option<&mut [f32]>, Option<&mut [f32]>) {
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

    #[test]
    fn tanh_is_within_two_ulp_of_f64() {
        let mut worst = 0.0f64;
        let mut x = -20.0f32;
        while x < 20.0 {
            let (got, want) = (tanh(x) as f64, (x as f64).tanh());
            let ulp = ((want as f32).abs().next_up() - (want as f32).abs()) as f64;
            worst = worst.max((got - want).abs() / ulp);
            x += 3.7e-4;
        }
        assert!(worst <= 2.0, "tanh is {worst} ulp off");
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(30.0), 1.0);
        assert_eq!(tanh(-30.0), -1.0);
    }
}
