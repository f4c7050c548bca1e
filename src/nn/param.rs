//! A trainable tensor with its gradient and Adam moments, and the host-side initialisers that
//! fill it from a seeded Philox stream (so initial weights are identical on every backend).

use crate::Result;
use crate::compute::rng::{self, HostStream};
use crate::compute::{Device, Tensor};

/// How a layer's weights (and biases) are initialised.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// PyTorch's `nn.Linear`/`nn.Conv1d` default: weights and biases U(±1/√fan_in).
    UniformFanIn,
    /// The dynamics ensemble's: weights truncated normal with std 1/(2√fan_in), biases 0.
    TruncatedNormalFanIn,
}

/// One parameter tensor: value, gradient and Adam moments, all the same shape.
#[derive(Clone, Debug)]
pub struct Param {
    /// Dotted name used in checkpoints, e.g. `actor.l0.weight`.
    pub name: String,
    pub value: Tensor,
    pub grad: Tensor,
    pub m: Tensor,
    pub v: Tensor,
    pub shape: Vec<usize>,
}

impl Param {
    /// Creates the four tensors and uploads `init_values`.
    pub fn new(device: &mut Device, name: &str, shape: &[usize], init_values: &[f32]) -> Result<Param> {
        Ok(Param {
            name: name.to_string(),
            value: device.tensor_from(name, shape, init_values)?,
            grad: device.tensor(&format!("{name}.grad"), shape)?,
            m: device.tensor(&format!("{name}.adam_m"), shape)?,
            v: device.tensor(&format!("{name}.adam_v"), shape)?,
            shape: shape.to_vec(),
        })
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Initial values for a weight of `len` elements with fan-in `fan_in`.
pub fn init_weight(init: Init, stream: &mut HostStream, len: usize, fan_in: usize) -> Vec<f32> {
    match init {
        Init::UniformFanIn => rng::uniform_fan_in(stream, len, fan_in),
        Init::TruncatedNormalFanIn => rng::truncated_normal_fan_in(stream, len, fan_in),
    }
}

/// Initial values for a bias of `len` elements with fan-in `fan_in`.
pub fn init_bias(init: Init, stream: &mut HostStream, len: usize, fan_in: usize) -> Vec<f32> {
    match init {
        Init::UniformFanIn => rng::uniform_fan_in(stream, len, fan_in),
        Init::TruncatedNormalFanIn => vec![0.0; len],
    }
}
