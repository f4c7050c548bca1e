//! Replay buffers shared by the methods: host chunks of transitions (`Transitions`), a device ring
//! of them (`ReplayBuffer`) and the minibatch a program gathers from it by random index
//! (`Minibatch`). SAC, COMBO (dataset and model buffers) and the residual agent sample from these.

use crate::Result;
use crate::compute::{Device, ProgramBuilder, Tensor};
use crate::run::{Checkpoint, Snapshot};

/// Transitions (s, a, r, s', terminated) in device tensors, a ring of `capacity` rows. New rows are
/// uploaded in chunks; `filled` (u32 on the device) bounds minibatch indices.
#[derive(Debug)]
pub struct ReplayBuffer {
    pub obs: Tensor,
    pub action: Tensor,
    pub reward: Tensor,
    pub next_obs: Tensor,
    /// 1 where the task ended (no bootstrap); time-limit truncations are 0.
    pub terminated: Tensor,
    pub filled: Tensor,
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    position: usize,
    len: usize,
}

/// A chunk of transitions in host memory, row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Transitions {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<f32>,
}

impl Transitions {
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    pub fn clear(&mut self) {
        self.obs.clear();
        self.action.clear();
        self.reward.clear();
        self.next_obs.clear();
        self.terminated.clear();
    }
}

impl ReplayBuffer {
    pub fn new(device: &mut Device, name: &str, capacity: usize, obs_dim: usize, act_dim: usize) -> Result<Self> {
        Ok(ReplayBuffer {
            obs: device.tensor(&format!("{name}.obs"), &[capacity, obs_dim])?,
            action: device.tensor(&format!("{name}.action"), &[capacity, act_dim])?,
            reward: device.tensor(&format!("{name}.reward"), &[capacity, 1])?,
            next_obs: device.tensor(&format!("{name}.next_obs"), &[capacity, obs_dim])?,
            terminated: device.tensor(&format!("{name}.terminated"), &[capacity, 1])?,
            filled: device.tensor_u32(&format!("{name}.filled"), &[1])?,
            capacity,
            obs_dim,
            act_dim,
            position: 0,
            len: 0,
        })
    }

    /// How many transitions are stored.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Where the ring stands: (next row written, rows filled), for checkpoints.
    pub fn ring(&self) -> (usize, usize) {
        (self.position, self.len)
    }

    /// Adds the filled rows as checkpoint buffers `<name>.obs`, `<name>.action`, … (a readback).
    pub fn save(&self, device: &mut Device, snapshot: &mut Snapshot, name: &str) -> Result<()> {
        for (field, t, cols) in self.columns() {
            let data = device.read(t)?;
            snapshot.buffer(format!("{name}.{field}"), &[self.len, cols], &data[..self.len * cols]);
        }
        Ok(())
    }

    /// Refills the buffer from what [`ReplayBuffer::save`] wrote, with the ring at `ring`.
    pub fn restore(&mut self, device: &mut Device, ckpt: &Checkpoint, name: &str, ring: (usize, usize)) -> Result<()> {
        let (position, len) = ring;
        if len > self.capacity || position >= self.capacity.max(1) {
            return Err(crate::Error::Checkpoint {
                path: ckpt.dir.clone(),
                detail: format!(
                    "replay `{name}`: ring at {position} with {len} rows does not fit {} rows",
                    self.capacity
                ),
            });
        }
        for (field, t, cols) in self.columns() {
            device.write_at(t, 0, ckpt.buffer(&format!("{name}.{field}"), &[len, cols])?)?;
        }
        (self.position, self.len) = (position, len);
        device.write_u32(self.filled, &[len as u32])
    }

    fn columns(&self) -> [(&'static str, Tensor, usize); 5] {
        let (o, a) = (self.obs_dim, self.act_dim);
        [
            ("obs", self.obs, o),
            ("action", self.action, a),
            ("reward", self.reward, 1),
            ("next_obs", self.next_obs, o),
            ("terminated", self.terminated, 1),
        ]
    }

    /// Appends a chunk, overwriting the oldest rows once full.
    pub fn push(&mut self, device: &mut Device, chunk: &Transitions) -> Result<()> {
        let n = chunk.len();
        let mut done = 0;
        while done < n {
            let rows = (n - done).min(self.capacity - self.position);
            let (o, a) = (self.obs_dim, self.act_dim);
            device.write_at(self.obs, self.position * o, &chunk.obs[done * o..(done + rows) * o])?;
            device.write_at(self.action, self.position * a, &chunk.action[done * a..(done + rows) * a])?;
            device.write_at(self.reward, self.position, &chunk.reward[done..done + rows])?;
            device.write_at(self.next_obs, self.position * o, &chunk.next_obs[done * o..(done + rows) * o])?;
            device.write_at(self.terminated, self.position, &chunk.terminated[done..done + rows])?;
            self.position = (self.position + rows) % self.capacity;
            done += rows;
        }
        self.len = (self.len + n).min(self.capacity);
        device.write_u32(self.filled, &[self.len as u32])
    }
}

/// The minibatch tensors gathered from a replay buffer by index.
#[derive(Clone, Debug)]
pub struct Minibatch {
    pub index: Tensor,
    pub obs: Tensor,
    pub action: Tensor,
    pub reward: Tensor,
    pub next_obs: Tensor,
    pub terminated: Tensor,
}

impl Minibatch {
    pub fn new(device: &mut Device, name: &str, rows: usize, obs_dim: usize, act_dim: usize) -> Result<Self> {
        Ok(Minibatch {
            index: device.tensor_u32(&format!("{name}.index"), &[rows])?,
            obs: device.tensor(&format!("{name}.obs"), &[rows, obs_dim])?,
            action: device.tensor(&format!("{name}.action"), &[rows, act_dim])?,
            reward: device.tensor(&format!("{name}.reward"), &[rows, 1])?,
            next_obs: device.tensor(&format!("{name}.next_obs"), &[rows, obs_dim])?,
            terminated: device.tensor(&format!("{name}.terminated"), &[rows, 1])?,
        })
    }

    /// Records uniform sampling of the filled part of `buffer` (indices from `stream`) and the row
    /// gathers. Minibatches drawn in one program need distinct streams, else their indices coincide.
    pub fn record_sample(
        &self,
        b: &mut ProgramBuilder<'_>,
        buffer: &ReplayBuffer,
        counter: Tensor,
        seed: u64,
        stream: &str,
    ) -> Result<()> {
        b.random_index_below(self.index, counter, buffer.filled, seed, stream)?;
        b.gather_rows(buffer.obs, self.index, self.obs)?;
        b.gather_rows(buffer.action, self.index, self.action)?;
        b.gather_rows(buffer.reward, self.index, self.reward)?;
        b.gather_rows(buffer.next_obs, self.index, self.next_obs)?;
        b.gather_rows(buffer.terminated, self.index, self.terminated)
    }
}
