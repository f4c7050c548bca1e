//! The compute core: tensors on a device, programs of validated ops, and two backends that run
//! them — WGSL compute shaders through wgpu (`wgpu_backend.rs`, `shaders/`) and native f32 code
//! (`cpu.rs`). Nothing here knows about layers or RL; `nn` builds layers from these ops.
//!
//! Use: open a `Device`, create tensors, record a `Program` once with `Device::program`, then
//! `run` it every step (one submission on wgpu, nothing read back) and `read` only what you log.

mod backend;
pub mod bench;
pub mod cpu;
pub mod device;
pub mod kernel;
mod ops;
pub mod program;
pub mod rng;
pub mod schedule;
pub mod shaders;
pub mod wgpu_backend;

pub use device::{BackendInfo, DType, Device, DeviceChoice, Program, Tensor, TensorInfo};
pub use kernel::{Activation, BinaryOp, Distribution, Kernel, ReduceOp, UnaryOp};
pub use ops::optim::AdamConfig;
pub use program::ProgramBuilder;
