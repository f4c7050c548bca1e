//! Counter-based random numbers on the device (`shaders/random.wgsl`, word for word `rng.rs`) and
//! the counter that advances them.

use serde::Serialize;

use super::KernelOp;
use crate::Result;
use crate::compute::cpu::Worker;
use crate::compute::device::{DType, Tensor};
use crate::compute::kernel::{BufferId, Kernel};
use crate::compute::program::ProgramBuilder;
use crate::compute::rng;
use crate::compute::shaders::{Entry, Launch, Tuning, bytes, flat, optional_input, slot};

/// Which counter-based random distribution a `Random` kernel draws.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum Distribution {
    /// f32 with the given mean and standard deviation (Box–Muller on one Philox block).
    Normal { mean: f32, std: f32 },
    /// f32 uniform in [lo, hi).
    Uniform { lo: f32, hi: f32 },
    /// u32 uniform in [0, n) (multiply-high of one word by n); the output tensor is u32.
    Index { n: u32 },
}

/// Element i of y gets Philox4x32-10 block with key `key` and counter
/// `[i, counter[0], stream, 0]` turned into the distribution (see `rng.rs`). With `bound` set
/// (only for `Index`), the range is [0, bound[0]) read from that u32 tensor instead of [0, n):
/// minibatches from the filled part of a growing replay buffer (bound[0] = 0 gives 0).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Random {
    pub y: BufferId,
    pub counter: BufferId,
    pub bound: Option<BufferId>,
    pub len: u32,
    pub key: [u32; 2],
    pub stream: u32,
    pub dist: Distribution,
}

/// `counter[0] += 1` (u32, wrapping): advances RNG draws and Adam steps on the device.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Increment {
    pub counter: BufferId,
}

impl ProgramBuilder<'_> {
    /// Fills y from the named stream of `seed` at the draw given by the device counter (a one-element
    /// u32 tensor; advance it with `increment`, so each run of the program draws new numbers).
    pub fn random(&mut self, y: Tensor, counter: Tensor, seed: u64, stream: &str, dist: Distribution) -> Result<()> {
        const OP: &str = "random";
        let dtype = if matches!(dist, Distribution::Index { .. }) { DType::U32 } else { DType::F32 };
        self.check(OP, &[], &[y], dtype)?;
        self.check(OP, &[counter], &[], DType::U32)?;
        if let Distribution::Index { n: 0 } = dist {
            return Err(self.err(OP, format!("index range of {} is empty (n = 0)", self.describe(y))));
        }
        self.push(Kernel::Random(Random {
            y: y.id(),
            counter: counter.id(),
            bound: None,
            len: self.len(y) as u32,
            key: rng::key_of_seed(seed),
            stream: rng::stream_id(stream),
            dist,
        }));
        Ok(())
    }

    /// Uniform u32 indices in [0, count[0]) where `count` is a one-element u32 tensor on the device
    /// (the filled size of a replay buffer), drawn as `random` draws.
    pub fn random_index_below(
        &mut self,
        y: Tensor,
        counter: Tensor,
        count: Tensor,
        seed: u64,
        stream: &str,
    ) -> Result<()> {
        const OP: &str = "random_index_below";
        self.check(OP, &[counter, count], &[y], DType::U32)?;
        self.push(Kernel::Random(Random {
            y: y.id(),
            counter: counter.id(),
            bound: Some(count.id()),
            len: self.len(y) as u32,
            key: rng::key_of_seed(seed),
            stream: rng::stream_id(stream),
            dist: Distribution::Index { n: 0 },
        }));
        Ok(())
    }

    /// `counter[0] += 1` on a u32 tensor.
    pub fn increment(&mut self, counter: Tensor) -> Result<()> {
        self.check("increment", &[], &[counter], DType::U32)?;
        self.push(Kernel::Increment(Increment { counter: counter.id() }));
        Ok(())
    }
}

impl KernelOp for Random {
    fn execute(&self, worker: &mut Worker) {
        let Random { y, counter, bound, len, key, stream, dist } = *self;
        let draw = worker.words(counter)[0];
        let dist = match (dist, bound) {
            (Distribution::Index { .. }, Some(b)) => Distribution::Index { n: worker.words(b)[0] },
            _ => dist,
        };
        let out = &mut worker.buffers[y as usize];
        for i in 0..len {
            let block = rng::device_block(key, stream, draw, i);
            out[i as usize] = match dist {
                Distribution::Normal { mean, std } => (mean + std * rng::normal_from_block(block)).to_bits(),
                Distribution::Uniform { lo, hi } => (lo + (hi - lo) * rng::unit_f32(block[0])).to_bits(),
                Distribution::Index { n } => rng::index_from_word(block[0], n),
            };
        }
    }

    fn lower(&self, tuning: &Tuning) -> Launch {
        let Random { y, counter, bound, len, key, stream, dist } = *self;
        let (dist, p0, p1, n) = match dist {
            Distribution::Normal { mean, std } => (0, mean, std, 0),
            Distribution::Uniform { lo, hi } => (1, lo, hi, 0),
            Distribution::Index { n } if bound.is_none() => (2, 0.0, 0.0, n),
            Distribution::Index { .. } => (3, 0.0, 0.0, 0),
        };
        let params = RandomParams { len, key0: key[0], key1: key[1], stream, dist, p0, p1, n };
        flat(Entry::Random, params, vec![slot(counter), optional_input(bound), slot(y)], len, tuning)
    }
}

impl KernelOp for Increment {
    fn execute(&self, worker: &mut Worker) {
        let c = &mut worker.buffers[self.counter as usize][0];
        *c = c.wrapping_add(1);
    }

    fn lower(&self, _: &Tuning) -> Launch {
        Launch {
            entry: Entry::Increment,
            constants: Vec::new(),
            params: bytes(IncrementParams { _pad: [0; 4] }),
            slots: vec![slot(self.counter)],
            groups: [1, 1, 1],
        }
    }
}

// Params structs: field for field the WGSL structs of the same name in `shaders/random.wgsl`.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct RandomParams {
    len: u32,
    key0: u32,
    key1: u32,
    stream: u32,
    dist: u32,
    p0: f32,
    p1: f32,
    n: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct IncrementParams {
    _pad: [u32; 4],
}
