//! Conv1d layers (channels first, stride 1, no padding) and stacks of them, as the ReLCE context
//! encoder uses (16 channels, kernels 4, 2, 1, ReLU, no bias), with explicit backward.

use super::activations::{Activations, ParamGrads};
use super::param::{Init, Param, init_bias, init_weight};
use crate::Result;
use crate::compute::rng::HostStream;
use crate::compute::{Accumulate, Activation, Device, ProgramBuilder, Tensor};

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
        assert_eq!(channels.len(), kernels.len() + 1, "one kernel size per layer");
        let mut layers = Vec::new();
        for (k, (pair, &kernel)) in channels.windows(2).zip(kernels).enumerate() {
            let (c_in, c_out) = (pair[0], pair[1]);
            let fan_in = c_in * kernel;
            let lname = format!("{name}.c{k}");
            let w = init_weight(init, stream, c_out * c_in * kernel, fan_in);
            let weight = Param::new(device, &format!("{lname}.weight"), &[c_out, c_in, kernel], &w)?;
            let bias = if bias {
                let b = init_bias(init, stream, c_out, fan_in);
                Some(Param::new(device, &format!("{lname}.bias"), &[c_out], &b)?)
            } else {
                None
            };
            layers.push(Conv1d { weight, bias, c_in, c_out, kernel, act });
        }
        Ok(Conv1dStack { layers })
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.layers.iter().flat_map(|l| std::iter::once(&l.weight).chain(l.bias.as_ref()))
    }

    /// Sequence length after the stack for an input of length `len`.
    pub fn output_len(&self, len: usize) -> usize {
        self.layers.iter().fold(len, |l, layer| l + 1 - layer.kernel)
    }

    /// Allocates intermediates for `input` of shape (batch, C_0, len).
    pub fn activations(
        &self,
        device: &mut Device,
        label: &str,
        input: Tensor,
        input_grad: bool,
    ) -> Result<Activations> {
        let shape = device.tensor_info(input).shape.clone();
        let (batch, mut len) = (shape[0], shape[2]);
        let mut acts = Activations::new(device, label, input, input_grad)?;
        for (k, layer) in self.layers.iter().enumerate() {
            len = len + 1 - layer.kernel;
            acts.push_layer(device, &format!("{label}.c{k}"), &[batch, layer.c_out, len], layer.act)?;
        }
        Ok(acts)
    }

    pub fn forward(&self, b: &mut ProgramBuilder<'_>, acts: &Activations) -> Result<()> {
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
    pub fn backward(&self, b: &mut ProgramBuilder<'_>, acts: &Activations, grads: ParamGrads) -> Result<()> {
        for (k, layer) in self.layers.iter().enumerate().rev() {
            let d_pre = acts.record_d_pre(b, k, layer.act)?;
            if let Some(accumulate) = grads.mode() {
                let d_bias = layer.bias.as_ref().map(Param::grad).transpose()?;
                b.conv1d_backward_weight(d_pre, acts.layer_input(k), layer.weight.grad()?, d_bias, accumulate)?;
            }
            if let Some(d_x) = acts.d_layer_input(k) {
                b.conv1d_backward_input(d_pre, layer.weight.value, d_x, Accumulate::Overwrite)?;
            }
        }
        Ok(())
    }
}
