//! The wgpu backend (being written): adapter selection, buffers, pipelines, one submission per run.

use super::device::{Backend, BackendInfo, TensorInfo};
use super::kernel::{BufferId, Kernel};
use crate::{Error, Result};

pub(crate) struct WgpuBackend;

impl WgpuBackend {
    pub(crate) fn new(_software: bool) -> Result<Self> {
        Err(Error::Device("the wgpu backend is not built yet".into()))
    }
}

impl Backend for WgpuBackend {
    fn info(&self) -> BackendInfo {
        unreachable!()
    }
    fn create(&mut self, _id: BufferId, _info: &TensorInfo) -> Result<()> {
        unreachable!()
    }
    fn write(&mut self, _id: BufferId, _offset: usize, _words: &[u32]) -> Result<()> {
        unreachable!()
    }
    fn read(&mut self, _id: BufferId) -> Result<Vec<u32>> {
        unreachable!()
    }
    fn compile(&mut self, _label: &str, _kernels: &[Kernel], _tensors: &[TensorInfo]) -> Result<usize> {
        unreachable!()
    }
    fn run(&mut self, _program: usize) -> Result<()> {
        unreachable!()
    }
    fn sync(&mut self) -> Result<()> {
        unreachable!()
    }
}
