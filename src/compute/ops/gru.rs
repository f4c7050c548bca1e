//! The GRU recurrence over whole sequences (`shaders/gru.wgsl`), forward and backward, PyTorch's
//! gate order r, z, n. The input projections `xi = x·W_ih + b_ih` are one `linear` outside; these
//! kernels run the part that cannot be batched over time: per step, `gh = s·W_hh + b_hh` and the
//! gate math. The CPU runs each step as one product over the whole batch, the WGSL one workgroup
//! per sequence with its state in workgroup memory.
//!
//! Sequence tensors are 2-D with rows b-major: B sequences of T steps of width W are (B·T, W), row
//! b·T + t, so per-step layers apply to them directly.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::{Gemm, Worker, sigmoid, tanh, wide};
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{Accumulate, BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, Slot, Tuning, bytes, flat_groups, optional_input, optional_output, slot};

/// The largest hidden width the WGSL kernels hold in workgroup memory (`MAX_H` in `gru.wgsl`): the
/// forward's two state copies (4 KiB) and the backward's state gradient and 3·H gate gradients
/// (8 KiB), within the 16 KiB every adapter offers even if an adapter counted both entries at once.
pub const GRU_MAX_HIDDEN: usize = 512;

/// `GruSequence`: for each sequence b < batch, state s (s_{−1} = h0[b], zeros without h0), steps
/// t < steps in order, row i = b·steps + t, gh = s·W_hh + b_hh (w_hh (H, 3H), columns r | z | n):
/// `r = σ(xi_r + gh_r)`, `z = σ(xi_z + gh_z)`, `n = tanh(xi_n + r ⊙ gh_n)`, `h = (1 − z) ⊙ n + z ⊙ s`.
/// A valid step (mask[i] ≠ 0, or no mask) sets s ← h and y[i] = h; a masked step (mask[i] = 0)
/// leaves s alone and writes y[i] = 0. With `saved`: gates[i] = [r, z, n, gh_n] (zeros at a masked
/// step) and h_prev[i] = s before the step, what the backward needs.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GruSequence {
    pub xi: BufferId,
    pub w_hh: BufferId,
    pub b_hh: BufferId,
    pub h0: Option<BufferId>,
    pub mask: Option<BufferId>,
    pub y: BufferId,
    pub gates: Option<BufferId>,
    pub h_prev: Option<BufferId>,
    pub batch: u32,
    pub steps: u32,
    pub hidden: u32,
}

/// `GruSequenceBackward`: from dy = dL/dy and the forward's saved gates and h_prev, t from
/// steps − 1 down, with ds = dL/ds carried back (zero after the last step): at a valid step,
/// dh = dy[i] + ds, then d_xi[i] = [dr̃, dz̃, dñ] and d_gh[i] = [dr̃, dz̃, dñ ⊙ r] for the
/// pre-activation gradients dñ = dh(1 − z)(1 − n²), dz̃ = dh(s − n)z(1 − z), dr̃ = dñ·gh_n·r(1 − r),
/// and ds ← dh ⊙ z + d_gh[i]·W_hhᵀ. A masked step writes zeros to both rows and passes ds through.
/// Both outputs are overwritten. The gradient w.r.t. h0 is not computed: training starts every
/// sequence from a zero state (or from a state it does not train through).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GruSequenceBackward {
    pub dy: BufferId,
    pub w_hh: BufferId,
    pub gates: BufferId,
    pub h_prev: BufferId,
    pub mask: Option<BufferId>,
    pub d_xi: BufferId,
    pub d_gh: BufferId,
    pub batch: u32,
    pub steps: u32,
    pub hidden: u32,
}

impl ProgramBuilder<'_> {
    /// (batch, hidden) of a GRU over `steps`-long sequences: w_hh (H, 3H) with H ≤
    /// `GRU_MAX_HIDDEN`, each of `widths` (tensor, name, width) of (B·T, width), the first one's
    /// rows (B·T) divisible by `steps`, h0 (B, H) and the mask B·T elements.
    fn gru_dims(
        &self,
        op: &str,
        w_hh: Tensor,
        steps: usize,
        widths: &[(Tensor, &str, usize)],
        h0: Option<Tensor>,
        mask: Option<Tensor>,
    ) -> Result<(u32, u32)> {
        let hidden = match *self.shape(w_hh) {
            [h, three_h] if h >= 1 && three_h == 3 * h && h <= GRU_MAX_HIDDEN => h,
            _ => {
                return Err(self.err(
                    op,
                    format!(
                        "w_hh {} must be (H, 3H) with 1 ≤ H ≤ {GRU_MAX_HIDDEN} (the WGSL kernels keep the state in workgroup memory)",
                        self.describe(w_hh)
                    ),
                ));
            }
        };
        let rows_of = widths[0].0;
        let (rows, _) = self.rows_cols(rows_of);
        if steps == 0 || rows % steps != 0 || rows == 0 {
            return Err(self.err(
                op,
                format!(
                    "{} has {rows} rows, not a positive multiple of steps = {steps} (sequence tensors are (B·T, width), row b·T + t)",
                    self.describe(rows_of)
                ),
            ));
        }
        let batch = rows / steps;
        for &(t, name, width) in widths {
            if self.shape(t) != [rows, width] {
                return Err(self.err(
                    op,
                    format!(
                        "{name} {} must be (B·T, {width}) = ({rows}, {width}) for B = {batch}, T = {steps}, H = {hidden}",
                        self.describe(t)
                    ),
                ));
            }
        }
        if let Some(h0) = h0
            && self.shape(h0) != [batch, hidden]
        {
            return Err(self.err(
                op,
                format!("h0 {} must be (B, H) = ({batch}, {hidden}): one state per sequence", self.describe(h0)),
            ));
        }
        if let Some(mask) = mask
            && self.len(mask) != rows
        {
            return Err(self.err(
                op,
                format!("mask {} must have B·T = {rows} elements (one per step, 0 = padded)", self.describe(mask)),
            ));
        }
        Ok((batch as u32, hidden as u32))
    }

    /// The GRU over `steps`-long sequences (`GruSequence`): xi (B·T, 3H) the input projections,
    /// w_hh (H, 3H), b_hh (3H), optional h0 (B, H) and mask (B·T), y (B·T, H); `saved` =
    /// (gates (B·T, 4H), h_prev (B·T, H)) for the backward, `None` for inference.
    #[allow(clippy::too_many_arguments)]
    pub fn gru_sequence(
        &mut self,
        xi: Tensor,
        w_hh: Tensor,
        b_hh: Tensor,
        h0: Option<Tensor>,
        mask: Option<Tensor>,
        y: Tensor,
        saved: Option<(Tensor, Tensor)>,
        steps: usize,
    ) -> Result<()> {
        const OP: &str = "gru_sequence";
        let inputs: Vec<Tensor> = [Some(xi), Some(w_hh), Some(b_hh), h0, mask].into_iter().flatten().collect();
        let outputs: Vec<Tensor> = [Some(y), saved.map(|s| s.0), saved.map(|s| s.1)].into_iter().flatten().collect();
        self.check(OP, &inputs, &outputs, DType::F32)?;
        let h = self.shape(w_hh).first().copied().unwrap_or(0);
        let mut widths = vec![(xi, "xi", 3 * h), (y, "y", h)];
        if let Some((gates, h_prev)) = saved {
            widths.extend([(gates, "gates", 4 * h), (h_prev, "h_prev", h)]);
        }
        let (batch, hidden) = self.gru_dims(OP, w_hh, steps, &widths, h0, mask)?;
        if self.len(b_hh) != 3 * hidden as usize {
            return Err(self.err(OP, format!("b_hh {} must have 3H = {} elements", self.describe(b_hh), 3 * hidden)));
        }
        self.push(Kernel::GruSequence(GruSequence {
            xi: xi.id(),
            w_hh: w_hh.id(),
            b_hh: b_hh.id(),
            h0: h0.map(Tensor::id),
            mask: mask.map(Tensor::id),
            y: y.id(),
            gates: saved.map(|s| s.0.id()),
            h_prev: saved.map(|s| s.1.id()),
            batch,
            steps: steps as u32,
            hidden,
        }));
        Ok(())
    }

    /// The gradients of `gru_sequence` w.r.t. xi and gh (`GruSequenceBackward`): dy (B·T, H),
    /// `saved` as the forward wrote it, d_xi and d_gh (B·T, 3H), both overwritten.
    #[allow(clippy::too_many_arguments)]
    pub fn gru_sequence_backward(
        &mut self,
        dy: Tensor,
        w_hh: Tensor,
        saved: (Tensor, Tensor),
        mask: Option<Tensor>,
        d_xi: Tensor,
        d_gh: Tensor,
        steps: usize,
    ) -> Result<()> {
        const OP: &str = "gru_sequence_backward";
        let (gates, h_prev) = saved;
        let inputs: Vec<Tensor> =
            [Some(dy), Some(w_hh), Some(gates), Some(h_prev), mask].into_iter().flatten().collect();
        self.check(OP, &inputs, &[d_xi, d_gh], DType::F32)?;
        if d_xi == d_gh {
            return Err(self.err(OP, format!("d_xi and d_gh are both {}; use two tensors", self.describe(d_xi))));
        }
        let h = self.shape(w_hh).first().copied().unwrap_or(0);
        let widths = [
            (dy, "dy", h),
            (gates, "gates", 4 * h),
            (h_prev, "h_prev", h),
            (d_xi, "d_xi", 3 * h),
            (d_gh, "d_gh", 3 * h),
        ];
        let (batch, hidden) = self.gru_dims(OP, w_hh, steps, &widths, None, mask)?;
        self.push(Kernel::GruSequenceBackward(GruSequenceBackward {
            dy: dy.id(),
            w_hh: w_hh.id(),
            gates: gates.id(),
            h_prev: h_prev.id(),
            mask: mask.map(Tensor::id),
            d_xi: d_xi.id(),
            d_gh: d_gh.id(),
            batch,
            steps: steps as u32,
            hidden,
        }));
        Ok(())
    }
}

/// One valid step of one sequence (H units): from its xi row (3H), gh = s·W_hh (3H) and b_hh, the
/// new state into `s` and `y`, and with `SAVE` [r, z, n, gh_n] into `g` (4H). Every slice is cut
/// to H first, so the loop has no bounds checks and vectorises (σ and tanh are inline).
#[inline(always)]
fn step_row<const SAVE: bool>(x: &[f32], gh: &[f32], bias: &[f32], s: &mut [f32], y: &mut [f32], g: &mut [f32]) {
    let h = s.len();
    let (xr, xz, xn) = (&x[..h], &x[h..2 * h], &x[2 * h..3 * h]);
    let (gr, gz, gn) = (&gh[..h], &gh[h..2 * h], &gh[2 * h..3 * h]);
    let (br, bz, bn) = (&bias[..h], &bias[h..2 * h], &bias[2 * h..3 * h]);
    let y = &mut y[..h];
    let (g_r, rest) = g.split_at_mut(if SAVE { h } else { 0 });
    let (g_z, rest) = rest.split_at_mut(if SAVE { h } else { 0 });
    let (g_n, g_gh) = rest.split_at_mut(if SAVE { h } else { 0 });
    for j in 0..h {
        let r = sigmoid(xr[j] + (gr[j] + br[j]));
        let z = sigmoid(xz[j] + (gz[j] + bz[j]));
        let gh_n = gn[j] + bn[j];
        let n = tanh(xn[j] + r * gh_n);
        let new = (1.0 - z) * n + z * s[j];
        y[j] = new;
        s[j] = new;
        if SAVE {
            [g_r[j], g_z[j], g_n[j], g_gh[j]] = [r, z, n, gh_n];
        }
    }
}

/// Whether row `i` is a valid step.
fn valid(mask: Option<&[f32]>, i: usize) -> bool {
    mask.is_none_or(|m| m[i] != 0.0)
}

impl KernelOp for GruSequence {
    fn execute(&self, worker: &mut Worker) {
        let GruSequence { xi, w_hh, b_hh, h0, mask, y, gates, h_prev, batch, steps, hidden } = *self;
        let (bsz, t_len, h) = (batch as usize, steps as usize, hidden as usize);
        let mut y_out = worker.take(y);
        let mut saved = gates.zip(h_prev).map(|(g, p)| (worker.take(g), worker.take(p)));
        let Worker { buffers, gru_state, gru_gates, .. } = worker;
        let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
        let (xs, w, bias, mask) = (f(xi), f(w_hh), f(b_hh), mask.map(f));
        let ys: &mut [f32] = bytemuck::cast_slice_mut(&mut y_out);
        // The states of all sequences (B, H), and gh (B, 3H) of the current step.
        gru_state.clear();
        match h0 {
            Some(h0) => gru_state.extend_from_slice(&f(h0)[..bsz * h]),
            None => gru_state.resize(bsz * h, 0.0),
        }
        gru_gates.resize(bsz * 3 * h, 0.0);
        let product = Gemm {
            m: bsz,
            k: h,
            n: 3 * h,
            a: (0, h, 1),
            b: (0, 3 * h, 1),
            c: (0, 3 * h, 1),
            accumulate: Accumulate::Overwrite,
        };
        for t in 0..t_len {
            product.run(gru_state, w, gru_gates);
            for b in 0..bsz {
                let i = b * t_len + t;
                let s = &mut gru_state[b * h..(b + 1) * h];
                let y_row = &mut ys[i * h..(i + 1) * h];
                let mut saved_rows = saved.as_mut().map(|(g, p)| {
                    let (g, p): (&mut [f32], &mut [f32]) = (bytemuck::cast_slice_mut(g), bytemuck::cast_slice_mut(p));
                    p[i * h..(i + 1) * h].copy_from_slice(s);
                    &mut g[i * 4 * h..(i + 1) * 4 * h]
                });
                if !valid(mask, i) {
                    y_row.fill(0.0);
                    if let Some(g) = saved_rows.as_mut() {
                        g.fill(0.0);
                    }
                    continue;
                }
                let x_row = &xs[i * 3 * h..(i + 1) * 3 * h];
                let gh = &gru_gates[b * 3 * h..(b + 1) * 3 * h];
                match saved_rows {
                    Some(g) => wide(|| step_row::<true>(x_row, gh, bias, s, y_row, g)),
                    None => wide(|| step_row::<false>(x_row, gh, bias, s, y_row, &mut [])),
                }
            }
        }
        worker.put(y, y_out);
        if let (Some(g), Some(p), Some((g_out, p_out))) = (gates, h_prev, saved) {
            worker.put(g, g_out);
            worker.put(p, p_out);
        }
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let GruSequence { xi, w_hh, b_hh, h0, mask, y, gates, h_prev, batch, steps, hidden } = *self;
        let flags = u32::from(h0.is_some()) | (u32::from(mask.is_some()) << 1) | (u32::from(gates.is_some()) << 2);
        let params = GruParams { batch, steps, hidden, flags };
        let slots = vec![
            slot(xi),
            slot(w_hh),
            slot(b_hh),
            optional_input(h0),
            optional_input(mask),
            slot(y),
            optional_output(gates),
            optional_output(h_prev),
        ];
        sequence_launch(Entry::GruSequence, params, slots, tuning)
    }
}

impl KernelOp for GruSequenceBackward {
    fn execute(&self, worker: &mut Worker) {
        let GruSequenceBackward { dy, w_hh, gates, h_prev, mask, d_xi, d_gh, batch, steps, hidden } = *self;
        let (bsz, t_len, h) = (batch as usize, steps as usize, hidden as usize);
        let (mut dxi_out, mut dgh_out) = (worker.take(d_xi), worker.take(d_gh));
        let Worker { buffers, gru_state, .. } = worker;
        let f = |id: BufferId| -> &[f32] { bytemuck::cast_slice(&buffers[id as usize]) };
        let (dys, w, g, prev, mask) = (f(dy), f(w_hh), f(gates), f(h_prev), mask.map(f));
        let (dxs, dghs): (&mut [f32], &mut [f32]) =
            (bytemuck::cast_slice_mut(&mut dxi_out), bytemuck::cast_slice_mut(&mut dgh_out));
        // ds = dL/ds (B, H), carried from step t to step t − 1.
        gru_state.clear();
        gru_state.resize(bsz * h, 0.0);
        // ds += d_gh rows of step t (B, 3H, row stride T·3H) · W_hhᵀ (W_hh column-major).
        let back = |t: usize| Gemm {
            m: bsz,
            k: 3 * h,
            n: h,
            a: (t * 3 * h, t_len * 3 * h, 1),
            b: (0, 1, 3 * h),
            c: (0, h, 1),
            accumulate: Accumulate::Add,
        };
        for t in (0..t_len).rev() {
            for b in 0..bsz {
                let i = b * t_len + t;
                let ds = &mut gru_state[b * h..(b + 1) * h];
                let (dx_row, dgh_row) = (&mut dxs[i * 3 * h..(i + 1) * 3 * h], &mut dghs[i * 3 * h..(i + 1) * 3 * h]);
                if !valid(mask, i) {
                    dx_row.fill(0.0);
                    dgh_row.fill(0.0);
                    continue;
                }
                let (g_row, s, dy_row) = (&g[i * 4 * h..(i + 1) * 4 * h], &prev[i * h..(i + 1) * h], &dys[i * h..]);
                for j in 0..h {
                    let [r, z, n, gh_n] = [g_row[j], g_row[h + j], g_row[2 * h + j], g_row[3 * h + j]];
                    let dh = dy_row[j] + ds[j];
                    let d_n = dh * (1.0 - z) * (1.0 - n * n);
                    let d_z = dh * (s[j] - n) * z * (1.0 - z);
                    let d_r = d_n * gh_n * r * (1.0 - r);
                    [dx_row[j], dx_row[h + j], dx_row[2 * h + j]] = [d_r, d_z, d_n];
                    [dgh_row[j], dgh_row[h + j], dgh_row[2 * h + j]] = [d_r, d_z, d_n * r];
                    ds[j] = dh * z;
                }
            }
            // Masked rows of d_gh are zeros: their sequences' ds gets exactly + 0.
            back(t).run(dghs, w, gru_state);
        }
        worker.put(d_xi, dxi_out);
        worker.put(d_gh, dgh_out);
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let GruSequenceBackward { dy, w_hh, gates, h_prev, mask, d_xi, d_gh, batch, steps, hidden } = *self;
        let params = GruParams { batch, steps, hidden, flags: u32::from(mask.is_some()) << 1 };
        let slots = vec![slot(dy), slot(w_hh), slot(gates), slot(h_prev), optional_input(mask), slot(d_xi), slot(d_gh)];
        sequence_launch(Entry::GruSequenceBackward, params, slots, tuning)
    }
}

/// One `tuning.wg`-wide workgroup per sequence (a 2-D grid past 65535 sequences).
fn sequence_launch(entry: Entry, params: GruParams, slots: Vec<Slot>, tuning: &Tuning) -> Launch {
    Launch {
        entry,
        constants: vec![("WG", tuning.wg)],
        params: bytes(params),
        slots,
        groups: flat_groups(params.batch, 1),
    }
}

/// Multiply-adds of the one product per step (B·H·3H): what decides whether the CPU shares it
/// with the other thread.
pub(crate) fn step_macs(batch: u32, hidden: u32) -> usize {
    batch as usize * hidden as usize * 3 * hidden as usize
}

/// `gru.wgsl` `GruParams` (both entries). flags: 1 h0 present, 2 mask present, 4 saved present.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GruParams {
    batch: u32,
    steps: u32,
    hidden: u32,
    flags: u32,
}
