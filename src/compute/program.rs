//! Recording programs: one typed method per op, defined beside its kernels in `ops/<family>.rs`
//! (this file holds the builder and the checks the families share). Each method checks the shapes
//! and dtypes of the tensors it is given against each other, then appends the lowered `Kernel`s.
//! Shape errors name the program, the op, every tensor's label and shape, and what was expected; a
//! backend never sees an unchecked kernel.
//!
//! Shape conventions: a linear layer over an ensemble of E members takes x (E, B, I) — or (B, I)
//! feeding every member — weights (E, I, O), bias (E, O) and gives y (E, B, O); with E = 1 the
//! leading axis may be dropped everywhere. Row-wise ops view a tensor as (rows, last axis).

use super::device::{DType, Tensor, TensorInfo};
use super::kernel::{Activation, Kernel};
use crate::{Error, Result};

/// Records kernels for one program; obtained from `Device::builder` or `Device::program`.
pub struct ProgramBuilder<'d> {
    label: String,
    tensors: &'d [TensorInfo],
    kernels: Vec<Kernel>,
}

/// (E, rows, cols) view of a tensor of rank 2 or 3.
pub(super) struct Ebd {
    pub e: usize,
    pub b: usize,
    pub d: usize,
}

impl<'d> ProgramBuilder<'d> {
    pub(crate) fn new(label: &str, tensors: &'d [TensorInfo]) -> Self {
        ProgramBuilder { label: label.to_string(), tensors, kernels: Vec::new() }
    }

    /// The recorded kernels.
    pub fn finish(self) -> Vec<Kernel> {
        self.kernels
    }

    /// Appends a kernel whose operands the caller has checked.
    pub(super) fn push(&mut self, kernel: Kernel) {
        self.kernels.push(kernel);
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

    pub(super) fn err(&self, op: &str, detail: String) -> Error {
        Error::Shape { op: format!("{}/{op}", self.label), detail }
    }

    pub(super) fn describe(&self, t: Tensor) -> String {
        match self.info(t) {
            Ok(info) => format!("`{}` {:?}", info.label, info.shape),
            Err(_) => format!("#{} (foreign tensor)", t.id()),
        }
    }

    /// Checks dtypes and that no output is also an input; returns the element counts.
    pub(super) fn check(&self, op: &str, inputs: &[Tensor], outputs: &[Tensor], dtype: DType) -> Result<()> {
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

    pub(super) fn len(&self, t: Tensor) -> usize {
        self.tensors[t.id() as usize].len()
    }

    pub(super) fn shape(&self, t: Tensor) -> &'d [usize] {
        &self.tensors[t.id() as usize].shape
    }

    pub(super) fn same_len(&self, op: &str, a: Tensor, b: Tensor) -> Result<u32> {
        if self.len(a) != self.len(b) {
            return Err(self.err(
                op,
                format!("{} and {} must have the same number of elements", self.describe(a), self.describe(b)),
            ));
        }
        Ok(self.len(a) as u32)
    }

    pub(super) fn ebd(&self, op: &str, t: Tensor) -> Result<Ebd> {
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
    pub(super) fn rows_cols(&self, t: Tensor) -> (usize, usize) {
        let shape = self.shape(t);
        let cols = *shape.last().expect("tensors have rank ≥ 1");
        (self.len(t) / cols, cols)
    }

    /// The checks every op with a fused bias and activation shares (linear, conv1d): dtypes, no
    /// aliasing, and a pre-activation tensor of y's size whenever the activation's backward needs one.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn check_fused(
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
}
