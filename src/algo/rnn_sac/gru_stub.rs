//! TEMPORARY stand-in for `nn::Gru` (branch `gru`) so this module compiles before the merge.
#![allow(dead_code, unused_variables)]
use crate::Result;
use crate::compute::rng::HostStream;
use crate::compute::{Device, ProgramBuilder, Tensor};
use crate::nn::{Param, ParamGrads};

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
#[derive(Clone, Debug)]
pub struct GruActivations {
    pub input: Tensor,
    pub mask: Option<Tensor>,
    pub h0: Option<Tensor>,
    pub output: Tensor,
    pub d_output: Tensor,
    pub d_input: Option<Tensor>,
    pub batch: usize,
    pub steps: usize,
}
impl Gru {
    pub fn new(device: &mut Device, name: &str, d_in: usize, hidden: usize, stream: &mut HostStream) -> Result<Gru> {
        todo!()
    }
    pub fn frozen(device: &mut Device, name: &str, d_in: usize, hidden: usize) -> Result<Gru> {
        todo!()
    }
    pub fn params(&self) -> impl Iterator<Item = &Param> {
        [&self.w_ih, &self.b_ih, &self.w_hh, &self.b_hh].into_iter()
    }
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
        todo!()
    }
    pub fn forward(&self, b: &mut ProgramBuilder<'_>, acts: &GruActivations) -> Result<()> {
        todo!()
    }
    pub fn backward(&self, b: &mut ProgramBuilder<'_>, acts: &GruActivations, grads: ParamGrads) -> Result<()> {
        todo!()
    }
}
