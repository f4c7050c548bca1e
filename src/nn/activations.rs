//! The per-batch tensors of a layer stack: each layer's output (and pre-activation when its
//! backward needs it), the gradients flowing back, and optionally the gradient w.r.t. the input.
//! Shared by `Mlp` and `Conv1dStack`, whose backward passes walk it from the last layer down.

use crate::Result;
use crate::compute::{Accumulate, Activation, Device, ProgramBuilder, Tensor};

/// What a backward pass does with parameter gradients.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamGrads {
    /// Write them (the usual case: one loss per parameter set).
    Overwrite,
    /// Add them to what the gradients hold (several losses into one set).
    Add,
    /// Leave them alone: only the input gradient is wanted (e.g. the actor's loss through the critic).
    Skip,
}

impl ParamGrads {
    /// Whether the backward pass records parameter gradients, and if so whether it accumulates.
    pub(crate) fn mode(self) -> Option<Accumulate> {
        match self {
            ParamGrads::Overwrite => Some(Accumulate::Overwrite),
            ParamGrads::Add => Some(Accumulate::Add),
            ParamGrads::Skip => None,
        }
    }
}

#[derive(Clone, Debug)]
pub struct Activations {
    pub input: Tensor,
    pub outputs: Vec<Tensor>,
    pub pres: Vec<Option<Tensor>>,
    /// Gradient w.r.t. each layer's output; the caller fills the last one (dL/dy) before backward.
    pub d_outputs: Vec<Tensor>,
    /// Gradient w.r.t. each layer's pre-activation (absent for identity layers: it equals d_output).
    pub d_pres: Vec<Option<Tensor>>,
    /// Gradient w.r.t. the input, when requested.
    pub d_input: Option<Tensor>,
}

impl Activations {
    /// Empty stack over `input`; `input_grad` allocates the input gradient.
    pub(crate) fn new(device: &mut Device, label: &str, input: Tensor, input_grad: bool) -> Result<Activations> {
        let d_input = if input_grad {
            let shape = device.tensor_info(input).shape.clone();
            Some(device.tensor(&format!("{label}.d_in"), &shape)?)
        } else {
            None
        };
        Ok(Activations {
            input,
            outputs: Vec::new(),
            pres: Vec::new(),
            d_outputs: Vec::new(),
            d_pres: Vec::new(),
            d_input,
        })
    }

    /// Allocates the tensors of the next layer (named `label`), whose output has `shape`.
    pub(crate) fn push_layer(
        &mut self,
        device: &mut Device,
        label: &str,
        shape: &[usize],
        act: Activation,
    ) -> Result<()> {
        self.outputs.push(device.tensor(&format!("{label}.out"), shape)?);
        self.pres.push(if act.backward_needs_pre() {
            Some(device.tensor(&format!("{label}.pre"), shape)?)
        } else {
            None
        });
        self.d_outputs.push(device.tensor(&format!("{label}.d_out"), shape)?);
        self.d_pres.push(if act == Activation::Identity {
            None
        } else {
            Some(device.tensor(&format!("{label}.d_pre"), shape)?)
        });
        Ok(())
    }

    pub fn output(&self) -> Tensor {
        *self.outputs.last().expect("a stack has at least one layer")
    }

    /// Where the caller writes dL/d(output) before recording the backward pass.
    pub fn d_output(&self) -> Tensor {
        *self.d_outputs.last().expect("a stack has at least one layer")
    }

    /// The input of layer k.
    pub(crate) fn layer_input(&self, k: usize) -> Tensor {
        if k == 0 { self.input } else { self.outputs[k - 1] }
    }

    /// Where the gradient w.r.t. layer k's input goes (none for layer 0 without an input gradient).
    pub(crate) fn d_layer_input(&self, k: usize) -> Option<Tensor> {
        if k == 0 { self.d_input } else { Some(self.d_outputs[k - 1]) }
    }

    /// Records the activation backward of layer k; returns the tensor holding dL/d(pre-activation).
    pub(crate) fn record_d_pre(&self, b: &mut ProgramBuilder<'_>, k: usize, act: Activation) -> Result<Tensor> {
        match self.d_pres[k] {
            Some(d_pre) => {
                let saved = self.pres[k].unwrap_or(self.outputs[k]);
                b.activation_backward(self.d_outputs[k], saved, d_pre, act, Accumulate::Overwrite)?;
                Ok(d_pre)
            }
            None => Ok(self.d_outputs[k]),
        }
    }
}
