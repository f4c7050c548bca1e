//! The interface a backend (`cpu.rs`, `wgpu_backend.rs`) implements for the device front end
//! (`device.rs`): storage for tensors by id, host reads and writes, and programs of lowered
//! `Kernel`s, which the front end has validated.

use super::device::{BackendInfo, KernelTime, TensorInfo};
use super::kernel::{BufferId, Kernel};
use crate::Result;

/// The interface both backends implement. Ids are dense and assigned by the front end.
pub(crate) trait Backend {
    fn info(&self) -> BackendInfo;
    /// Creates storage for tensor `id` (ids arrive in order 0, 1, 2, …), zero-filled.
    fn create(&mut self, id: BufferId, info: &TensorInfo) -> Result<()>;
    /// Writes 32-bit words at a word offset.
    fn write(&mut self, id: BufferId, offset: usize, words: &[u32]) -> Result<()>;
    /// Reads the whole tensor back as 32-bit words (waits for queued work).
    fn read(&mut self, id: BufferId) -> Result<Vec<u32>>;
    /// Prepares a program once; returns its index for `run`.
    fn compile(&mut self, label: &str, kernels: &[Kernel], tensors: &[TensorInfo]) -> Result<usize>;
    /// Queues one run of a program (one submission on wgpu; executed at once on cpu).
    fn run(&mut self, program: usize) -> Result<()>;
    /// Waits until all queued work has finished (benchmarks only).
    fn sync(&mut self) -> Result<()>;
    /// Starts timing every kernel of every run from now on (`bench … --profile`): by the clock on
    /// the cpu backend, by timestamp queries on wgpu (an adapter without them answers with an error).
    fn start_profile(&mut self) -> Result<()>;
    /// Time per kernel since `start_profile`, in program and kernel order.
    fn profile(&self) -> Vec<KernelTime>;
}
