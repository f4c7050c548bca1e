//! A parameter tensor with, when something trains it, its gradient and Adam moments, and the
//! host-side initialisers that fill it from a seeded Philox stream (so initial weights are
//! identical on every backend).

use crate::compute::rng::{self, HostStream};
use crate::compute::{Device, Tensor};
use crate::{Error, Result};

/// How a layer's weights (and biases) are initialised.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// PyTorch's `nn.Linear`/`nn.Conv1d` default: weights and biases U(±1/√fan_in).
    UniformFanIn,
    /// The dynamics ensemble's: weights truncated normal with std 1/(2√fan_in), biases 0.
    TruncatedNormalFanIn,
    /// `xavier_uniform_(gain = 1)` weights U(±√(6/(fan_in + fan_out))), biases 0 (IQL's and PEX's
    /// policies).
    XavierUniform,
}

/// One parameter tensor: its value and, when it is trained, its gradient and Adam moments.
#[derive(Clone, Debug)]
pub struct Param {
    /// Dotted name used in checkpoints, e.g. `actor.l0.weight`.
    pub name: String,
    pub value: Tensor,
    /// `None` for a parameter no optimiser updates (a Polyak target, a frozen or copied network):
    /// it has no gradient buffers on the device and checkpoints its value only.
    pub slots: Option<Slots>,
    pub shape: Vec<usize>,
}

/// A trained parameter's gradient and Adam moments, each of the value's shape.
#[derive(Clone, Copy, Debug)]
pub struct Slots {
    pub grad: Tensor,
    pub m: Tensor,
    pub v: Tensor,
}

impl Param {
    /// A trained parameter: creates its value (uploading `init_values`), gradient and moments.
    pub fn new(device: &mut Device, name: &str, shape: &[usize], init_values: &[f32]) -> Result<Param> {
        let mut p = Param::frozen(device, name, shape)?;
        device.write(p.value, init_values)?;
        p.slots = Some(Slots {
            grad: device.tensor(&format!("{name}.grad"), shape)?,
            m: device.tensor(&format!("{name}.adam_m"), shape)?,
            v: device.tensor(&format!("{name}.adam_v"), shape)?,
        });
        Ok(p)
    }

    /// A parameter nothing trains: its value only, zeros until loaded or copied into.
    pub fn frozen(device: &mut Device, name: &str, shape: &[usize]) -> Result<Param> {
        Ok(Param { name: name.to_string(), value: device.tensor(name, shape)?, slots: None, shape: shape.to_vec() })
    }

    /// The gradient and moments; an error for a frozen parameter.
    pub fn slots(&self) -> Result<Slots> {
        self.slots.ok_or_else(|| Error::Input(format!("parameter `{}` is frozen: it has no gradient", self.name)))
    }

    /// The gradient tensor; an error for a frozen parameter.
    pub fn grad(&self) -> Result<Tensor> {
        self.slots().map(|s| s.grad)
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Initial values for one weight matrix of `len` elements with fan-in `fan_in` (its fan-out, which
/// Xavier's bound needs, is `len / fan_in`: one member of a linear layer).
pub fn init_weight(init: Init, stream: &mut HostStream, len: usize, fan_in: usize) -> Vec<f32> {
    match init {
        Init::UniformFanIn => rng::uniform_fan_in(stream, len, fan_in),
        Init::TruncatedNormalFanIn => rng::truncated_normal_fan_in(stream, len, fan_in),
        Init::XavierUniform => rng::xavier_uniform(stream, len, fan_in, len / fan_in.max(1)),
    }
}

/// Initial values for a bias of `len` elements with fan-in `fan_in`.
pub fn init_bias(init: Init, stream: &mut HostStream, len: usize, fan_in: usize) -> Vec<f32> {
    match init {
        Init::UniformFanIn => rng::uniform_fan_in(stream, len, fan_in),
        Init::TruncatedNormalFanIn | Init::XavierUniform => vec![0.0; len],
    }
}
