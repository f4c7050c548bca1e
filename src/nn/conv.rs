//! Conv1d layers (channels first, stride 1, no padding) and stacks of them, as the ReLCE context
//! encoder uses (16 channels, kernels 4, 2, 1, ReLU, no bias), with explicit backward.

use super::param::{Init, Param, init_bias, init_weight};
use crate::Result;
use crate::compute::rng::HostStream;
use crate::compute::{Activation, Device, ProgramBuilder, Tensor};

/// One conv1d layer: weight (C_out, C_in, K), optional bias (C_out).
#[derive(Clone, Debug)]
pub struct Conv1d {
    pub weight: Param,
    pub bias: Option<Param>,
    pub c_in: usize,
    pub c_out: usize,
    pub kernel: usize,
    pub act: Activation,
}

/// A stack of conv1d layers applied in order, each with its own kernel size and activation.
#[derive(Clone, Debug)]
pub struct Conv1dStack {
    pub layers: Vec<Conv1d>,
}

/// Per-batch intermediates of a `Conv1dStack`, as in `MlpActivations`.
#[derive(Clone, Debug)]
pub struct Conv1dActivations {
    pub input: Tensor,
    pub outputs: Vec<Tensor>,
    pub pres: Vec<Option<Tensor>>,
    pub d_outputs: Vec<Tensor>,
    pub d_pres: Vec<Option<Tensor>>,
    pub d_input: Option<Tensor>,
}

impl Conv1dActivations {
    pub fn output(&self) -> Tensor {
        *self.outputs.last().expect("a stack has at least one layer")
    }

    pub fn d_output(&self) -> Tensor {
        *self
            .d_outputs
            .last()
            .expect("a stack has at least one layer")
    }
}

impl Conv1dStack {
    /// `channels` = [C_0, C_1, …, C_n] and `kernels` = [K_1, …, K_n]; parameters `name.c<k>.weight|bias`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        device: &mut Device,
        name: &str,
        channels: &[usize],
        kernels: &[usize],
        act: Activation,
        bias: bool,
        init: Init,
        stream: &mut HostStream,
    ) -> Result<Conv1dStack> {
        assert_eq!(
            channels.len(),
            kernels.len() + 1,
            "one kernel size per layer"
        );
        let mut layers = Vec::new();
        for (k, (pair, &kernel)) in channels.windows(2).zip(kernels).enumerate() {
            let (c_in, c_out) = (pair[0], pair[1]);
            let fan_in = c_in * kernel;
            let lname = format!("{name}.c{k}");
            let w = init_weight(init, stream, c_out * c_in * kernel, fan_in);
            let weight = Param::new(
                device,
                &format!("{lname}.weight"),
                &[c_out, c_in, kernel],
                &w,
            )?;
            let bias = if bias {
                let b = init_bias(init, stream, c_out, fan_in);
                Some(Param::new(device, &format!("{lname}.bias"), &[c_out], &b)?)
            } else {
                None
            };
            layers.push(Conv1d {
                weight,
                bias,
                c_in,
                c_out,
                kernel,
                act,
            });
        }
        Ok(Conv1dStack { layers })
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.layers
            .iter()
            .flat_map(|l| std::iter::once(&l.weight).chain(l.bias.as_ref()))
    }

    /// Sequence length after the stack for an input of length `len`.
    pub fn output_len(&self, len: usize) -> usize {
        self.layers
            .iter()
            .fold(len, |l, layer| l + 1 - layer.kernel)
    }

    /// Allocates intermediates for `input` of shape (batch, C_0, len).
    pub fn activations(
        &self,
        device: &mut Device,
        label: &str,
        input: Tensor,
        input_grad: bool,
    ) -> Result<Conv1dActivations> {
        let shape = device.tensor_info(input).shape.clone();
        let (batch, mut len) = (shape[0], shape[2]);
        let (mut outputs, mut pres, mut d_outputs, mut d_pres) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (k, layer) in self.layers.iter().enumerate() {
            len = len + 1 - layer.kernel;
            let s = [batch, layer.c_out, len];
            outputs.push(device.tensor(&format!("{label}.c{k}.out"), &s)?);
            pres.push(if layer.act.backward_needs_pre() {
                Some(device.tensor(&format!("{label}.c{k}.pre"), &s)?)
            } else {
                None
            });
            d_outputs.push(device.tensor(&format!("{label}.c{k}.d_out"), &s)?);
            d_pres.push(if layer.act == Activation::Identity {
                None
            } else {
                Some(device.tensor(&format!("{label}.c{k}.d_pre"), &s)?)
            });
        }
        let d_input = if input_grad {
            Some(device.tensor(&format!("{label}.d_in"), &shape)?)
        } else {
            None
        };
        Ok(Conv1dActivations {
            input,
            outputs,
            pres,
            d_outputs,
            d_pres,
            d_input,
        })
    }

    pub fn forward(&self, b: &mut ProgramBuilder<'_>, acts: &Conv1dActivations) -> Result<()> {
        let mut x = acts.input;
        for (k, layer) in self.layers.iter().enumerate() {
            b.conv1d(
                x,
                layer.weight.value,
                layer.bias.as_ref().map(|p| p.value),
                acts.outputs[k],
                acts.pres[k],
                layer.act,
            )?;
            x = acts.outputs[k];
        }
        Ok(())
    }

    /// Backward from `acts.d_output()`, as `Mlp::backward`.
    pub fn backward(
        &self,
        b: &mut ProgramBuilder<'_>,
        acts: &Conv1dActivations,
        accumulate: bool,
    ) -> Result<()> {
        for (k, layer) in self.layers.iter().enumerate().rev() {
            let d_pre = match acts.d_pres[k] {
                Some(d_pre) => {
                    let saved = acts.pres[k].unwrap_or(acts.outputs[k]);
                    b.activation_backward(acts.d_outputs[k], saved, d_pre, layer.act, false)?;
                    d_pre
                }
                None => acts.d_outputs[k],
            };
            let x = if k == 0 {
                acts.input
            } else {
                acts.outputs[k - 1]
            };
            b.conv1d_backward_weight(
                d_pre,
                x,
                layer.weight.grad,
                layer.bias.as_ref().map(|p| p.grad),
                accumulate,
            )?;
            let d_x = if k == 0 {
                acts.d_input
            } else {
                Some(acts.d_outputs[k - 1])
            };
            if let Some(d_x) = d_x {
                b.conv1d_backward_input(d_pre, layer.weight.value, d_x, false)?;
            }
        }
        Ok(())
    }
}
