//! The compute core: tensors on a device, programs of validated ops, and two backends that run
//! them — WGSL compute shaders through wgpu (`wgpu_backend.rs`, `shaders/`) and native f32 code
//! (`cpu.rs`). Nothing here knows about layers or RL; `nn` builds layers from these ops.
//!
//! Use: open a `Device`, create tensors, record a `Program` once with `Device::program`, then
//! `run` it every step (one submission on wgpu, nothing read back) and `read` only what you log.
//! The seeds of a group get their devices from `Device::group`: on wgpu, members of one shared
//! device (`shared.rs`), whose runs meet in one submission.
//!
//! Where an op lives: `kernel.rs` is the table of every kernel (`Kernel`). `ops/<family>.rs` holds
//! a family whole, beside `shaders/<family>.wgsl`: its kernel payloads with their exact semantics,
//! the `ProgramBuilder` methods that check shapes and record them, their CPU execution
//! (`KernelOp::execute`, the executable definition) and their WGSL lowering (`KernelOp::lower`,
//! with the params structs). `program.rs`, `cpu.rs` and `shaders.rs` hold what the families share.
//!
//! ## Adding an op
//!
//! One Rust file, one WGSL file and their tests. A new kernel of an existing family, say softsign
//! `y (+)= x / (1 + |x|)` among the elementwise ops:
//!
//! 1. `ops/elementwise.rs`: the payload with its semantics, its builder method (checks, then
//!    `push`) and its `KernelOp` (the CPU code and the WGSL launch), plus a `SoftsignParams`
//!    (`#[repr(C)]`, `Pod`, 32-bit fields padded to a multiple of 16 bytes):
//!    ```text
//!    /// `y[i] (+)= x[i] / (1 + |x[i]|)` for i < len.
//!    pub struct Softsign { pub x: BufferId, pub y: BufferId, pub len: u32, pub accumulate: Accumulate }
//!
//!    impl ProgramBuilder<'_> {
//!        pub fn softsign(&mut self, x: Tensor, y: Tensor, accumulate: Accumulate) -> Result<()> {
//!            self.check("softsign", &[x], &[y], DType::F32)?;
//!            let len = self.same_len("softsign", x, y)?;
//!            self.push(Kernel::Softsign(Softsign { x: x.id(), y: y.id(), len, accumulate }));
//!            Ok(())
//!        }
//!    }
//!
//!    impl KernelOp for Softsign {
//!        fn execute(&self, worker: &mut Worker) {
//!            let Softsign { x, y, len, accumulate } = *self;
//!            worker.with_outputs([y], |w, [ys]| {
//!                let xs = w.floats(x);
//!                map2(&mut ys[..len as usize], xs, xs, accumulate, |x, _| x / (1.0 + x.abs()))
//!            });
//!        }
//!
//!        fn lower(&self, tuning: &Tuning) -> Launch {
//!            let params = SoftsignParams { len: self.len, accumulate: self.accumulate.into(), _pad: [0; 2] };
//!            flat(Entry::Softsign, params, vec![slot(self.x), slot(self.y)], self.len, tuning)
//!        }
//!    }
//!    ```
//! 2. `shaders/elementwise.wgsl`: the entry point `softsign` and its `struct SoftsignParams`, field
//!    for field the Rust one; binding 0 the params, then the inputs (`read`), then the outputs
//!    (`read_write`), as `shaders/README.md` sets out; an entry listed in `Entry::instanced` also
//!    binds the `Instances` uniform after them and offsets every access by its copy's base. A new family is a new pair
//!    `ops/<family>.rs` + `shaders/<family>.wgsl`, named in `ops/mod.rs` and in `shaders.rs`'s `FILES`.
//! 3. One line in each table: `Softsign(Softsign)` in `Kernel` and its arm in `Kernel::op`
//!    (`kernel.rs`); `Entry::Softsign`, its row in `Entry::spec` and its place in `Entry::ALL`
//!    (`shaders.rs`). A CPU pass that should share a long input with the second thread also names
//!    its size in `cpu.rs`'s `splits`.
//! 4. Tests: the op against an f64 reference, forward and every gradient (central differences), on
//!    both backends in `tests/compute/ops.rs` (`on_every_backend!`); the software adapter against
//!    the CPU on awkward shapes in both `Accumulate` modes in `tests/shaders/kernels.rs`.
//!    `tests/shaders/validate.rs` checks the new entry's bindings and params size against the WGSL
//!    by itself.

mod backend;
pub mod cpu;
pub mod device;
pub mod kernel;
mod ops;
pub mod program;
pub mod rng;
pub mod schedule;
pub mod shaders;
mod shared;
pub mod wgpu_backend;

pub use device::{BackendInfo, DType, Device, DeviceChoice, Program, Tensor, TensorInfo, announce};
pub use kernel::{Accumulate, Activation, BinaryOp, Distribution, Kernel, ReduceOp, UnaryOp};
pub use ops::optim::{AdamConfig, cosine_lr};
pub use program::ProgramBuilder;
