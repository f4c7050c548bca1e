//! Linear layers and MLPs over an ensemble dimension E (E = 1: a plain MLP; E = 7: the dynamics
//! ensemble; E = 2: twin critics in one dispatch per layer). Forward and explicit backward are
//! recorded into a program; the per-batch intermediates live in `Activations`.

use super::activations::{Activations, ParamGrads};
use super::param::{Init, Param, init_bias, init_weight};
use crate::Result;
use crate::compute::rng::HostStream;
use crate::compute::{Accumulate, Activation, Device, ProgramBuilder, Tensor};

/// y[e] = act(x[e]·W[e] + b[e]) with W (E, I, O) and b (E, O).
#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: Param,
    pub bias: Option<Param>,
    pub members: usize,
    pub d_in: usize,
    pub d_out: usize,
    pub act: Activation,
}

impl Linear {
    /// A layer named `name` (its parameters are `name.weight`, `name.bias`), initialised from `stream`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        device: &mut Device,
        name: &str,
        members: usize,
        d_in: usize,
        d_out: usize,
        bias: bool,
        act: Activation,
        init: Init,
        stream: &mut HostStream,
    ) -> Result<Linear> {
        // Member by member (the same draws in the same order as one call for all members).
        let w: Vec<f32> = (0..members).flat_map(|_| init_weight(init, stream, d_in * d_out, d_in)).collect();
        let weight = Param::new(device, &format!("{name}.weight"), &[members, d_in, d_out], &w)?;
        let bias = if bias {
            let b = init_bias(init, stream, members * d_out, d_in);
            Some(Param::new(device, &format!("{name}.bias"), &[members, d_out], &b)?)
        } else {
            None
        };
        Ok(Linear { weight, bias, members, d_in, d_out, act })
    }

    /// A layer of frozen parameters (zeros, for the caller to fill).
    pub fn frozen(
        device: &mut Device,
        name: &str,
        members: usize,
        d_in: usize,
        d_out: usize,
        bias: bool,
        act: Activation,
    ) -> Result<Linear> {
        let weight = Param::frozen(device, &format!("{name}.weight"), &[members, d_in, d_out])?;
        let bias = if bias { Some(Param::frozen(device, &format!("{name}.bias"), &[members, d_out])?) } else { None };
        Ok(Linear { weight, bias, members, d_in, d_out, act })
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        std::iter::once(&self.weight).chain(self.bias.as_ref())
    }
}

/// A stack of linear layers: `hidden_act` after every layer but the last, `out_act` after it.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub name: String,
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// `sizes` = [d_in, hidden…, d_out]; parameters are named `name.l<k>.weight|bias`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        device: &mut Device,
        name: &str,
        members: usize,
        sizes: &[usize],
        hidden_act: Activation,
        out_act: Activation,
        bias: bool,
        init: Init,
        stream: &mut HostStream,
    ) -> Result<Mlp> {
        Mlp::build(name, sizes, hidden_act, out_act, |layer, d_in, d_out, act| {
            Linear::new(device, layer, members, d_in, d_out, bias, act, init, stream)
        })
    }

    /// An MLP shaped as [`Mlp::new`] makes it, of frozen parameters (zeros, for the caller to fill):
    /// a network that is loaded or copied, never trained.
    pub fn frozen(
        device: &mut Device,
        name: &str,
        members: usize,
        sizes: &[usize],
        hidden_act: Activation,
        out_act: Activation,
        bias: bool,
    ) -> Result<Mlp> {
        Mlp::build(name, sizes, hidden_act, out_act, |layer, d_in, d_out, act| {
            Linear::frozen(device, layer, members, d_in, d_out, bias, act)
        })
    }

    /// Layer k of `sizes` ([d_in, hidden…, d_out]) from `layer(name.l<k>, d_in, d_out, act)`:
    /// `hidden_act` after every layer but the last, `out_act` after it.
    fn build(
        name: &str,
        sizes: &[usize],
        hidden_act: Activation,
        out_act: Activation,
        mut layer: impl FnMut(&str, usize, usize, Activation) -> Result<Linear>,
    ) -> Result<Mlp> {
        assert!(sizes.len() >= 2, "an MLP needs an input and an output size");
        let last = sizes.len() - 2;
        let layers = (sizes.windows(2).enumerate())
            .map(|(k, pair)| {
                let act = if k == last { out_act } else { hidden_act };
                layer(&format!("{name}.l{k}"), pair[0], pair[1], act)
            })
            .collect::<Result<_>>()?;
        Ok(Mlp { name: name.to_string(), layers })
    }

    pub fn members(&self) -> usize {
        self.layers[0].members
    }

    pub fn d_in(&self) -> usize {
        self.layers[0].d_in
    }

    pub fn d_out(&self) -> usize {
        self.layers.last().expect("at least one layer").d_out
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.layers.iter().flat_map(Linear::params)
    }

    /// A new MLP named `name` shaped like this one with `count` members, of frozen parameters
    /// (zeros), for [`Mlp::record_copy_members`] to fill.
    pub fn members_like(&self, device: &mut Device, name: &str, count: usize) -> Result<Mlp> {
        let layers = (self.layers.iter().enumerate())
            .map(|(k, l)| {
                Linear::frozen(device, &format!("{name}.l{k}"), count, l.d_in, l.d_out, l.bias.is_some(), l.act)
            })
            .collect::<Result<_>>()?;
        Ok(Mlp { name: name.to_string(), layers })
    }

    /// A frozen copy of this MLP named `name` (a Polyak target's starting point).
    pub fn frozen_copy(&self, device: &mut Device, name: &str) -> Result<Mlp> {
        let copy = self.members_like(device, name, self.members())?;
        for (dst, src) in copy.params().zip(self.params()) {
            let values = device.read(src.value)?;
            device.write(dst.value, &values)?;
        }
        Ok(copy)
    }

    /// For each parameter, the rows (of its (E·rows, last axis) view) that hold `members`, in order:
    /// what [`Mlp::record_copy_members`] gathers.
    pub fn member_rows(&self, members: &[usize]) -> Vec<Vec<u32>> {
        self.params()
            .map(|p| {
                let per_member = p.len() / p.shape.last().expect("parameters have rank ≥ 1") / self.members();
                members.iter().flat_map(|&m| (m * per_member..(m + 1) * per_member).map(|r| r as u32)).collect()
            })
            .collect()
    }

    /// Records copying members of this MLP into `dst` (made by [`Mlp::members_like`]): parameter k's
    /// rows `rows[k]` (u32 tensors holding [`Mlp::member_rows`]) become dst's parameter k.
    pub fn record_copy_members(&self, b: &mut ProgramBuilder<'_>, rows: &[Tensor], dst: &Mlp) -> Result<()> {
        for ((src, dst), &index) in self.params().zip(dst.params()).zip(rows) {
            b.gather_rows(src.value, index, dst.value)?;
        }
        Ok(())
    }

    /// Allocates the intermediates for `input` ((E or 1, batch, d_in)).
    pub fn activations(
        &self,
        device: &mut Device,
        label: &str,
        input: Tensor,
        batch: usize,
        input_grad: bool,
    ) -> Result<Activations> {
        let mut acts = Activations::new(device, label, input, input_grad)?;
        for (k, layer) in self.layers.iter().enumerate() {
            acts.push_layer(device, &format!("{label}.l{k}"), &[self.members(), batch, layer.d_out], layer.act)?;
        }
        Ok(acts)
    }

    /// Forward-only intermediates for `input` ((E or 1, batch, d_in)): no gradient tensors, and
    /// layers of equal shape share two alternating outputs and one pre-activation, since a forward
    /// pass reads only the previous layer's output. What a 50k-row rollout step needs to fit in memory.
    pub fn inference_activations(
        &self,
        device: &mut Device,
        label: &str,
        input: Tensor,
        batch: usize,
    ) -> Result<Activations> {
        let mut acts = Activations::new(device, label, input, false)?;
        // Per output width: the tensors allocated so far, and the shared pre-activation.
        let mut pool: Vec<(usize, Vec<Tensor>, Option<Tensor>)> = Vec::new();
        for (k, layer) in self.layers.iter().enumerate() {
            let shape = [self.members(), batch, layer.d_out];
            let previous = acts.outputs.last().copied();
            let slot = match pool.iter().position(|(width, ..)| *width == layer.d_out) {
                Some(i) => i,
                None => {
                    pool.push((layer.d_out, Vec::new(), None));
                    pool.len() - 1
                }
            };
            let (_, outs, pre) = &mut pool[slot];
            let out = match outs.iter().copied().find(|t| Some(*t) != previous) {
                Some(t) => t,
                None => {
                    let t = device.tensor(&format!("{label}.l{k}.out"), &shape)?;
                    outs.push(t);
                    t
                }
            };
            let layer_pre = if layer.act.backward_needs_pre() {
                if pre.is_none() {
                    *pre = Some(device.tensor(&format!("{label}.l{k}.pre"), &shape)?);
                }
                *pre
            } else {
                None
            };
            acts.outputs.push(out);
            acts.pres.push(layer_pre);
        }
        Ok(acts)
    }

    /// Records the forward pass.
    pub fn forward(&self, b: &mut ProgramBuilder<'_>, acts: &Activations) -> Result<()> {
        let mut x = acts.input;
        for (k, layer) in self.layers.iter().enumerate() {
            b.linear(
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

    /// Records the backward pass from `acts.d_output()`: parameter gradients as `grads` says and,
    /// when allocated, the input gradient (overwritten).
    pub fn backward(&self, b: &mut ProgramBuilder<'_>, acts: &Activations, grads: ParamGrads) -> Result<()> {
        for (k, layer) in self.layers.iter().enumerate().rev() {
            let d_pre = acts.record_d_pre(b, k, layer.act)?;
            if let Some(accumulate) = grads.mode() {
                b.linear_backward_weight(acts.layer_input(k), d_pre, layer.weight.grad()?, accumulate)?;
                if let Some(bias) = &layer.bias {
                    b.bias_backward(d_pre, bias.grad()?, accumulate)?;
                }
            }
            if let Some(d_x) = acts.d_layer_input(k) {
                b.linear_backward_input(d_pre, layer.weight.value, d_x, Accumulate::Overwrite)?;
            }
        }
        Ok(())
    }
}
