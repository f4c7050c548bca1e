//! Data movement (`shaders/copy.wgsl`): blocks of columns or strided rows (concat, split and their
//! gradients) and row gathers by a u32 index.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::Worker;
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{Accumulate, BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::shaders::{Entry, Launch, Tuning, flat, slot};

/// `y[r·y_stride + y_off + j] (+)= x[r·x_stride + x_off + j]` for r < rows, j < width:
/// column blocks, used for concat and split and their gradients.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CopyColumns {
    pub x: BufferId,
    pub y: BufferId,
    pub rows: u32,
    pub width: u32,
    pub x_stride: u32,
    pub x_off: u32,
    pub y_stride: u32,
    pub y_off: u32,
    pub accumulate: Accumulate,
}

/// `y[r, :] = x[index[r], :]` for r < rows; index is u32 and every value must be < x_rows
/// (an out-of-range index yields zeros).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GatherRows {
    pub x: BufferId,
    pub index: BufferId,
    pub y: BufferId,
    pub rows: u32,
    pub cols: u32,
    pub x_rows: u32,
}

impl ProgramBuilder<'_> {
    /// `y[:, y_off..y_off+width] (+)= x[:, x_off..x_off+width]` on (rows, last axis) views: concat and split.
    pub fn copy_columns(
        &mut self,
        x: Tensor,
        x_off: usize,
        y: Tensor,
        y_off: usize,
        width: usize,
        accumulate: Accumulate,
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
        self.push(Kernel::CopyColumns(CopyColumns {
            x: x.id(),
            y: y.id(),
            rows: xr as u32,
            width: width as u32,
            x_stride: xc as u32,
            x_off: x_off as u32,
            y_stride: yc as u32,
            y_off: y_off as u32,
            accumulate,
        }));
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
        accumulate: Accumulate,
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
        self.push(Kernel::CopyColumns(CopyColumns {
            x: x.id(),
            y: y.id(),
            rows: rows as u32,
            width: width as u32,
            x_stride: x_stride as u32,
            x_off: x_off as u32,
            y_stride: y_stride as u32,
            y_off: y_off as u32,
            accumulate,
        }));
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
        self.push(Kernel::GatherRows(GatherRows {
            x: x.id(),
            index: index.id(),
            y: y.id(),
            rows: yr as u32,
            cols: yc as u32,
            x_rows: xr as u32,
        }));
        Ok(())
    }
}

impl KernelOp for CopyColumns {
    fn execute(&self, worker: &mut Worker) {
        let CopyColumns { x, y, rows, width, x_stride, x_off, y_stride, y_off, accumulate } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (xs, width) = (w.floats(x), width as usize);
            // One row's columns at a time as slices (a bounds check and an `accumulate` test per
            // value made these few-column copies cost several microseconds each).
            for r in 0..rows as usize {
                let from = &xs[r * x_stride as usize + x_off as usize..][..width];
                let to = &mut ys[r * y_stride as usize + y_off as usize..][..width];
                match accumulate {
                    Accumulate::Overwrite => to.copy_from_slice(from),
                    Accumulate::Add => to.iter_mut().zip(from).for_each(|(y, &v)| *y += v),
                }
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let CopyColumns { x, y, rows, width, x_stride, x_off, y_stride, y_off, accumulate } = *self;
        let params =
            CopyColumnsParams { rows, width, x_stride, x_off, y_stride, y_off, accumulate: accumulate.into(), _pad: 0 };
        flat(Entry::CopyColumns, params, vec![slot(x), slot(y)], rows * width, tuning)
    }
}

impl KernelOp for GatherRows {
    fn execute(&self, worker: &mut Worker) {
        let GatherRows { x, index, y, rows, cols, x_rows } = *self;
        worker.with_outputs([y], |w, [ys]| {
            let (xs, idx, c) = (w.floats(x), w.words(index), cols as usize);
            for r in 0..rows as usize {
                let src = idx[r];
                for j in 0..c {
                    ys[r * c + j] = if src < x_rows { xs[src as usize * c + j] } else { 0.0 };
                }
            }
        });
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let GatherRows { x, index, y, rows, cols, x_rows } = *self;
        let params = GatherRowsParams { rows, cols, x_rows, _pad: 0 };
        flat(Entry::GatherRows, params, vec![slot(x), slot(index), slot(y)], rows * cols, tuning)
    }
}

// Params structs: field for field the WGSL structs of the same name in `shaders/copy.wgsl`.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct CopyColumnsParams {
    rows: u32,
    width: u32,
    x_stride: u32,
    x_off: u32,
    y_stride: u32,
    y_off: u32,
    accumulate: u32,
    _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct GatherRowsParams {
    rows: u32,
    cols: u32,
    x_rows: u32,
    _pad: u32,
}
