//! The op families, one file each beside its `shaders/<family>.wgsl`: a family's kernel payloads
//! (the structs `Kernel`'s variants carry, with their exact semantics), its `ProgramBuilder`
//! methods (the shape checks that record those kernels), its CPU execution and its WGSL lowering.
//! `KernelOp` is what every payload implements for the two backends.

pub mod conv1d;
pub mod copy;
pub mod elementwise;
pub mod gru;
pub mod losses;
pub mod matmul;
pub mod optim;
pub mod random;
pub mod reduce;

use super::cpu::Worker;
use super::shaders::{Launch, Tuning};

/// One kernel payload on both backends. `Kernel::op` hands out the payload of every variant.
pub(super) trait KernelOp {
    /// Runs the kernel on the CPU backend's buffers: the executable definition of its semantics.
    fn execute(&self, worker: &mut Worker);
    /// The WGSL launch that computes the same: entry point, params, buffers, workgroup counts.
    fn lower(&self, tuning: &Tuning) -> Launch;
}
