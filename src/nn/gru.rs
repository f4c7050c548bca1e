//! A single-layer GRU over b-major sequence tensors (PyTorch's `nn.GRU`, gate order r, z, n):
//! the input projections for every step as one `linear`, then the recurrence as one
//! `gru_sequence` kernel; the explicit backward records `gru_sequence_backward` and the weight
//! gradients as products over all B·T rows. `GruActivations` holds one batch's intermediates.
//!
//! Sequences are (B·T, width) tensors, row b·T + t; an optional mask (B·T, 0 = padded step) makes
//! a step a no-op (state kept, output 0, zero gradient). Acting steps one step at a time: B
//! environments, steps = 1, h0 = a state tensor the program refreshes from `output` after forward.

use super::activations::ParamGrads;
use super::param::Param;
use crate::compute::rng::{HostStream, orthogonal};
use crate::compute::{Accumulate, Activation, Device, ProgramBuilder, Tensor};
use crate::{Error, Result};

/// `nn.GRU(d_in, hidden)`: w_ih (d_in, 3H) and w_hh (H, 3H) in our (in, out) layout (PyTorch's
/// `weight_ih_l0` and `weight_hh_l0` transposed), b_ih and b_hh (3H); columns r | z | n.
#[derive(Clone, Debug)]
pub struct Gru {
    pub name: String,
    pub w_ih: Param,
    pub b_ih: Param,
    pub w_hh: Param,
    pub b_hh: Param,
    pub d_in: usize,
    pub hidden: usize,
}

/// One batch's tensors of a `Gru`: what forward reads and writes and what backward needs.
#[derive(Clone, Debug)]
pub struct GruActivations {
    /// (B·T, d_in).
    pub input: Tensor,
    /// B·T elements, 0 = padded step; `None`: every step valid.
    pub mask: Option<Tensor>,
    /// (B, H) initial states; `None`: zeros.
    pub h0: Option<Tensor>,
    /// (B·T, H).
    pub output: Tensor,
    /// dL/d(output), (B·T, H): the caller fills it before the backward runs.
    pub d_output: Tensor,
    /// dL/d(input), (B·T, d_in), when requested.
    pub d_input: Option<Tensor>,
    pub batch: usize,
    pub steps: usize,
    /// x·W_ih + b_ih, (B·T, 3H).
    xi: Tensor,
    /// What the backward needs: gates (B·T, 4H), h_prev (B·T, H), d_xi and d_gh (B·T, 3H).
    train: Option<Train>,
}

#[derive(Clone, Copy, Debug)]
struct Train {
    gates: Tensor,
    h_prev: Tensor,
    d_xi: Tensor,
    d_gh: Tensor,
}

impl Gru {
    /// Orthogonal weights (pomdp-baselines: `orthogonal_` on PyTorch's weight_ih (3H, d_in) and
    /// weight_hh (3H, H), gain 1; w_ih drawn first), zero biases; parameters `name.w_ih`,
    /// `name.b_ih`, `name.w_hh`, `name.b_hh`.
    pub fn new(device: &mut Device, name: &str, d_in: usize, hidden: usize, stream: &mut HostStream) -> Result<Gru> {
        let w_ih = transposed(&orthogonal(stream, 3 * hidden, d_in), 3 * hidden, d_in);
        let w_hh = transposed(&orthogonal(stream, 3 * hidden, hidden), 3 * hidden, hidden);
        let zeros = vec![0.0; 3 * hidden];
        Ok(Gru {
            name: name.to_string(),
            w_ih: Param::new(device, &format!("{name}.w_ih"), &[d_in, 3 * hidden], &w_ih)?,
            b_ih: Param::new(device, &format!("{name}.b_ih"), &[3 * hidden], &zeros)?,
            w_hh: Param::new(device, &format!("{name}.w_hh"), &[hidden, 3 * hidden], &w_hh)?,
            b_hh: Param::new(device, &format!("{name}.b_hh"), &[3 * hidden], &zeros)?,
            d_in,
            hidden,
        })
    }

    /// A GRU of frozen parameters (zeros, for the caller to fill): a Polyak target or a copy.
    pub fn frozen(device: &mut Device, name: &str, d_in: usize, hidden: usize) -> Result<Gru> {
        Ok(Gru {
            name: name.to_string(),
            w_ih: Param::frozen(device, &format!("{name}.w_ih"), &[d_in, 3 * hidden])?,
            b_ih: Param::frozen(device, &format!("{name}.b_ih"), &[3 * hidden])?,
            w_hh: Param::frozen(device, &format!("{name}.w_hh"), &[hidden, 3 * hidden])?,
            b_hh: Param::frozen(device, &format!("{name}.b_hh"), &[3 * hidden])?,
            d_in,
            hidden,
        })
    }

    /// w_ih, b_ih, w_hh, b_hh.
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        [&self.w_ih, &self.b_ih, &self.w_hh, &self.b_hh].into_iter()
    }

    /// The tensors for `input` (B·T, d_in) of `steps`-long sequences. `train` allocates what the
    /// backward needs (false: inference, e.g. a target critic or acting); `input_grad` the input
    /// gradient (with `train` only).
    #[allow(clippy::too_many_arguments)]
    pub fn activations(
        &self,
        device: &mut Device,
        label: &str,
        input: Tensor,
        steps: usize,
        mask: Option<Tensor>,
        h0: Option<Tensor>,
        train: bool,
        input_grad: bool,
    ) -> Result<GruActivations> {
        let info = device.tensor_info(input);
        let rows = match *info.shape {
            [rows, width] if width == self.d_in && steps > 0 && rows % steps == 0 && rows > 0 => rows,
            _ => {
                return Err(Error::Shape {
                    op: format!("{label}/gru"),
                    detail: format!(
                        "input `{}` {:?} must be (B·T, d_in) with d_in = {} and B·T a positive multiple of steps = {steps} (row b·T + t)",
                        info.label, info.shape, self.d_in
                    ),
                });
            }
        };
        let h3 = 3 * self.hidden;
        let xi = device.tensor(&format!("{label}.xi"), &[rows, h3])?;
        let output = device.tensor(&format!("{label}.out"), &[rows, self.hidden])?;
        let d_output = device.tensor(&format!("{label}.d_out"), &[rows, self.hidden])?;
        let train = if train {
            Some(Train {
                gates: device.tensor(&format!("{label}.gates"), &[rows, 4 * self.hidden])?,
                h_prev: device.tensor(&format!("{label}.h_prev"), &[rows, self.hidden])?,
                d_xi: device.tensor(&format!("{label}.d_xi"), &[rows, h3])?,
                d_gh: device.tensor(&format!("{label}.d_gh"), &[rows, h3])?,
            })
        } else {
            None
        };
        let d_input = if input_grad && train.is_some() {
            Some(device.tensor(&format!("{label}.d_in"), &[rows, self.d_in])?)
        } else {
            None
        };
        Ok(GruActivations { input, mask, h0, output, d_output, d_input, batch: rows / steps, steps, xi, train })
    }

    /// Records the forward pass: xi = x·W_ih + b_ih, then the recurrence (saving the gates when
    /// the activations were made for training).
    pub fn forward(&self, b: &mut ProgramBuilder<'_>, acts: &GruActivations) -> Result<()> {
        b.linear(acts.input, self.w_ih.value, Some(self.b_ih.value), acts.xi, None, Activation::Identity)?;
        b.gru_sequence(
            acts.xi,
            self.w_hh.value,
            self.b_hh.value,
            acts.h0,
            acts.mask,
            acts.output,
            acts.train.map(|t| (t.gates, t.h_prev)),
            acts.steps,
        )
    }

    /// Records the backward pass from `acts.d_output`: the parameter gradients as `grads` says and,
    /// when allocated, the input gradient (overwritten). The initial state gets no gradient.
    pub fn backward(&self, b: &mut ProgramBuilder<'_>, acts: &GruActivations, grads: ParamGrads) -> Result<()> {
        let Some(t) = acts.train else {
            return Err(Error::Input(format!(
                "GRU `{}`: backward over activations made for inference; make them with train = true",
                self.name
            )));
        };
        b.gru_sequence_backward(
            acts.d_output,
            self.w_hh.value,
            (t.gates, t.h_prev),
            acts.mask,
            t.d_xi,
            t.d_gh,
            acts.steps,
        )?;
        if let Some(accumulate) = grads.mode() {
            b.linear_backward_weight(t.h_prev, t.d_gh, self.w_hh.grad()?, accumulate)?;
            b.bias_backward(t.d_gh, self.b_hh.grad()?, accumulate)?;
            b.linear_backward_weight(acts.input, t.d_xi, self.w_ih.grad()?, accumulate)?;
            b.bias_backward(t.d_xi, self.b_ih.grad()?, accumulate)?;
        }
        if let Some(d_x) = acts.d_input {
            b.linear_backward_input(t.d_xi, self.w_ih.value, d_x, Accumulate::Overwrite)?;
        }
        Ok(())
    }
}

/// The (cols, rows) transpose of a row-major (rows, cols) matrix.
fn transposed(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..cols).flat_map(|c| (0..rows).map(move |r| m[r * cols + c])).collect()
}
