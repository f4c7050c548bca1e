//! Sequence replay for recurrent SAC (SPEC §8.4): whole episodes stored on the device, a host table
//! of where each lies, and the sub-sequence batches an update gathers from them.
//!
//! Every stored step is kept twice as a GRU input row: `[a_{t−1}, r_{t−1}, o_t]` (rows `[0, cap)`,
//! with a_{−1} = r_{−1} = 0) and its shifted twin `[a_t, r_t, o_{t+1}]` (rows `[cap, 2·cap)`), so
//! that one `gather_rows` builds a sequence and its extra last step from the same index table. Its
//! transition `[a_t, r_t, terminated_t]` sits in a second tensor. The buffer is a ring of `cap`
//! rows and forgets whole episodes, oldest first (FIFO by episodes).
//!
//! Sampling ([`SequenceBuffer::sample`], host stream `rnn_sac.sequences`): each of B sequences
//! starts at a stored transition drawn uniformly, runs `seq_len` = T steps or to its episode's end
//! (L ≤ T valid steps), and is padded beyond. The GRU runs over T + 1 rows per sequence: rows
//! t < L are the valid transitions' inputs, row L the last one's shifted input (its o_{t+1}, for the
//! targets), rows past L are padding the GRU skips. The loss weights are mask_t / Σ mask over t < L.

use std::collections::VecDeque;

use crate::compute::rng::HostStream;
use crate::compute::{Device, ProgramBuilder, Tensor};
use crate::run::{Checkpoint, Snapshot};
use crate::{Error, Result};

/// One finished episode in host memory, in the agent's view: `obs` and `next_obs` are the agent's
/// observations (for the residual agent `[o, a_off(o)]`), `action` the executed actions.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Episode {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1 where the task ended the episode (no bootstrap); a time-limit truncation is 0.
    pub terminated: Vec<f32>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
}

/// Whole episodes on the device, ring of `capacity` transitions, FIFO by episodes.
#[derive(Debug)]
pub struct SequenceBuffer {
    /// (2·cap, A + 1 + O): GRU inputs `[a_{t−1}, r_{t−1}, o_t]`, then the shifted `[a_t, r_t, o_{t+1}]`.
    pub inputs: Tensor,
    /// (cap, A + 2): `[a_t, r_t, terminated_t]`.
    pub transitions: Tensor,
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    /// Next row written.
    position: usize,
    /// Rows held (Σ of the episodes' lengths).
    len: usize,
    /// (first row, length) of each stored episode, oldest first.
    episodes: VecDeque<(usize, usize)>,
}

/// One batch's index tables and weights, as drawn on the host (B·(T + 1) entries each, b-major).
#[derive(Clone, Debug, PartialEq)]
pub struct SampledSequences {
    /// Rows of `inputs` per GRU step.
    pub input_rows: Vec<u32>,
    /// Rows of `transitions` per GRU step (for t ≥ L the last valid one, never read by a loss).
    pub transition_rows: Vec<u32>,
    /// 1 for the steps the GRU runs (t ≤ L), 0 for padding.
    pub gru_mask: Vec<f32>,
    /// mask_t / Σ mask for the valid transitions (t < L), 0 elsewhere: the weights of every loss.
    pub weight: Vec<f32>,
    /// Valid transitions of each sequence (L).
    pub lengths: Vec<usize>,
}

impl SequenceBuffer {
    /// A buffer of `capacity` transitions of agent observations `obs_dim` wide.
    pub fn new(device: &mut Device, name: &str, capacity: usize, obs_dim: usize, act_dim: usize) -> Result<Self> {
        Ok(SequenceBuffer {
            inputs: device.tensor(&format!("{name}.inputs"), &[2 * capacity, act_dim + 1 + obs_dim])?,
            transitions: device.tensor(&format!("{name}.transitions"), &[capacity, act_dim + 2])?,
            capacity,
            obs_dim,
            act_dim,
            position: 0,
            len: 0,
            episodes: VecDeque::new(),
        })
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Episodes held.
    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Width of a GRU input row, A + 1 + O.
    pub fn input_width(&self) -> usize {
        self.act_dim + 1 + self.obs_dim
    }

    /// Appends an episode, first forgetting the oldest ones it does not fit beside.
    pub fn push(&mut self, device: &mut Device, episode: &Episode) -> Result<()> {
        let (n, o, a) = (episode.len(), self.obs_dim, self.act_dim);
        if n == 0 || n > self.capacity {
            return Err(Error::Input(format!(
                "sequence buffer: an episode of {n} steps does not fit a buffer of {} transitions; \
                 raise rnn_sac.buffer_capacity",
                self.capacity
            )));
        }
        while self.len + n > self.capacity {
            let (_, dropped) = self.episodes.pop_front().expect("len > 0 means episodes are held");
            self.len -= dropped;
        }
        let w = self.input_width();
        let (mut inputs, mut shifted, mut transitions) =
            (Vec::with_capacity(n * w), Vec::with_capacity(n * w), Vec::with_capacity(n * (a + 2)));
        for t in 0..n {
            match t {
                0 => inputs.extend(std::iter::repeat_n(0.0, a + 1)),
                _ => {
                    inputs.extend_from_slice(&episode.action[(t - 1) * a..t * a]);
                    inputs.push(episode.reward[t - 1]);
                }
            }
            inputs.extend_from_slice(&episode.obs[t * o..(t + 1) * o]);
            shifted.extend_from_slice(&episode.action[t * a..(t + 1) * a]);
            shifted.push(episode.reward[t]);
            shifted.extend_from_slice(&episode.next_obs[t * o..(t + 1) * o]);
            transitions.extend_from_slice(&episode.action[t * a..(t + 1) * a]);
            transitions.extend_from_slice(&[episode.reward[t], episode.terminated[t]]);
        }
        self.write_rows(device, self.position, (&inputs, &shifted, &transitions))?;
        self.episodes.push_back((self.position, n));
        self.position = (self.position + n) % self.capacity;
        self.len += n;
        Ok(())
    }

    /// Writes consecutive rows from `start`, wrapping at the end of the ring.
    fn write_rows(
        &self,
        device: &mut Device,
        start: usize,
        (inputs, shifted, transitions): (&[f32], &[f32], &[f32]),
    ) -> Result<()> {
        let (w, tw) = (self.input_width(), self.act_dim + 2);
        let n = transitions.len() / tw;
        let first = n.min(self.capacity - start);
        for (from, rows, at) in [(0, first, start), (first, n - first, 0)] {
            if rows == 0 {
                continue;
            }
            device.write_at(self.inputs, at * w, &inputs[from * w..(from + rows) * w])?;
            device.write_at(self.inputs, (self.capacity + at) * w, &shifted[from * w..(from + rows) * w])?;
            device.write_at(self.transitions, at * tw, &transitions[from * tw..(from + rows) * tw])?;
        }
        Ok(())
    }

    /// Draws `batch` sub-sequences of up to `seq_len` steps from `stream` (the buffer must not be empty).
    pub fn sample(&self, stream: &mut HostStream, batch: usize, seq_len: usize) -> SampledSequences {
        let steps = seq_len + 1;
        let mut s = SampledSequences {
            input_rows: Vec::with_capacity(batch * steps),
            transition_rows: Vec::with_capacity(batch * steps),
            gru_mask: Vec::with_capacity(batch * steps),
            weight: Vec::with_capacity(batch * steps),
            lengths: Vec::with_capacity(batch),
        };
        let cap = self.capacity;
        for _ in 0..batch {
            let mut k = stream.index(self.len as u32) as usize;
            let &(start, len) = (self.episodes.iter())
                .find(|&&(_, len)| {
                    let inside = k < len;
                    if !inside {
                        k -= len;
                    }
                    inside
                })
                .expect("k < Σ lengths");
            let valid = seq_len.min(len - k);
            let row = |t: usize| ((start + k + t) % cap) as u32;
            for t in 0..steps {
                let last = row(valid - 1);
                let (input, transition) = if t < valid { (row(t), row(t)) } else { (cap as u32 + last, last) };
                s.input_rows.push(input);
                s.transition_rows.push(transition);
                s.gru_mask.push(f32::from(u8::from(t <= valid)));
                s.weight.push(f32::from(u8::from(t < valid)));
            }
            s.lengths.push(valid);
        }
        let total: f32 = s.lengths.iter().sum::<usize>() as f32;
        s.weight.iter_mut().for_each(|w| *w /= total);
        s
    }

    /// Where the ring stands, for checkpoints: each stored episode's length, oldest first.
    pub fn lengths(&self) -> Vec<usize> {
        self.episodes.iter().map(|&(_, len)| len).collect()
    }

    /// Adds the stored episodes, in order, as checkpoint buffers `<name>.inputs`, `<name>.shifted`,
    /// `<name>.transitions` (a readback).
    pub fn save(&self, device: &mut Device, snapshot: &mut Snapshot, name: &str) -> Result<()> {
        let (w, tw, cap) = (self.input_width(), self.act_dim + 2, self.capacity);
        let (inputs, transitions) = (device.read(self.inputs)?, device.read(self.transitions)?);
        let mut out = [Vec::new(), Vec::new(), Vec::new()];
        for &(start, len) in &self.episodes {
            for t in 0..len {
                let r = (start + t) % cap;
                out[0].extend_from_slice(&inputs[r * w..(r + 1) * w]);
                out[1].extend_from_slice(&inputs[(cap + r) * w..(cap + r + 1) * w]);
                out[2].extend_from_slice(&transitions[r * tw..(r + 1) * tw]);
            }
        }
        let [i, s, t] = out;
        snapshot.buffer(format!("{name}.inputs"), &[self.len, w], &i);
        snapshot.buffer(format!("{name}.shifted"), &[self.len, w], &s);
        snapshot.buffer(format!("{name}.transitions"), &[self.len, tw], &t);
        Ok(())
    }

    /// Refills an empty buffer from what [`SequenceBuffer::save`] wrote for episodes of `lengths`,
    /// laid out from row 0 (the order, and so every later sample, is the saved one's).
    pub fn restore(&mut self, device: &mut Device, ckpt: &Checkpoint, name: &str, lengths: &[usize]) -> Result<()> {
        let len: usize = lengths.iter().sum();
        if len > self.capacity || lengths.contains(&0) {
            return Err(Error::Checkpoint {
                path: ckpt.dir.clone(),
                detail: format!("sequence buffer `{name}`: {len} stored transitions do not fit {} rows", self.capacity),
            });
        }
        let (w, tw) = (self.input_width(), self.act_dim + 2);
        let inputs = ckpt.buffer(&format!("{name}.inputs"), &[len, w])?;
        let shifted = ckpt.buffer(&format!("{name}.shifted"), &[len, w])?;
        let transitions = ckpt.buffer(&format!("{name}.transitions"), &[len, tw])?;
        if len > 0 {
            self.write_rows(device, 0, (inputs, shifted, transitions))?;
        }
        self.episodes.clear();
        let mut start = 0;
        for &n in lengths {
            self.episodes.push_back((start, n));
            start += n;
        }
        (self.position, self.len) = (len % self.capacity, len);
        Ok(())
    }
}

/// The device side of one batch: the uploaded tables and weights, the gathered rows, and their
/// columns split out as the networks read them. Rows are B·(T + 1), b-major.
#[derive(Clone, Debug)]
pub struct SequenceBatch {
    pub rows: usize,
    pub steps: usize,
    pub input_rows: Tensor,
    pub transition_rows: Tensor,
    /// (rows): 1 where the GRU runs.
    pub gru_mask: Tensor,
    /// (rows, 1): the loss weights.
    pub weight: Tensor,
    /// (rows, A + 1 + O) and (rows, A + 2) as gathered.
    pub inputs: Tensor,
    pub transitions: Tensor,
    pub prev_action: Tensor,
    pub prev_reward: Tensor,
    /// (rows, O): o_t (at row L: o_{L}, the last transition's next observation).
    pub obs: Tensor,
    pub action: Tensor,
    pub reward: Tensor,
    pub terminated: Tensor,
}

impl SequenceBatch {
    /// Tensors for `batch` sequences of `seq_len` transitions (+ 1 shifted step) from `buffer`.
    pub fn new(device: &mut Device, name: &str, buffer: &SequenceBuffer, batch: usize, seq_len: usize) -> Result<Self> {
        let (steps, o, a) = (seq_len + 1, buffer.obs_dim, buffer.act_dim);
        let rows = batch * steps;
        let mut t = |field: &str, cols: usize| device.tensor(&format!("{name}.{field}"), &[rows, cols]);
        let (inputs, transitions) = (t("inputs", a + 1 + o)?, t("transitions", a + 2)?);
        let (prev_action, prev_reward, obs) = (t("prev_action", a)?, t("prev_reward", 1)?, t("obs", o)?);
        let (action, reward, terminated) = (t("action", a)?, t("reward", 1)?, t("terminated", 1)?);
        let weight = t("weight", 1)?;
        Ok(SequenceBatch {
            rows,
            steps,
            input_rows: device.tensor_u32(&format!("{name}.input_rows"), &[rows])?,
            transition_rows: device.tensor_u32(&format!("{name}.transition_rows"), &[rows])?,
            gru_mask: device.tensor(&format!("{name}.gru_mask"), &[rows])?,
            weight,
            inputs,
            transitions,
            prev_action,
            prev_reward,
            obs,
            action,
            reward,
            terminated,
        })
    }

    /// Uploads a drawn batch's tables (a few KB; before the update program runs).
    pub fn upload(&self, device: &mut Device, s: &SampledSequences) -> Result<()> {
        device.write_u32(self.input_rows, &s.input_rows)?;
        device.write_u32(self.transition_rows, &s.transition_rows)?;
        device.write(self.gru_mask, &s.gru_mask)?;
        device.write(self.weight, &s.weight)
    }

    /// Records the gathers from `buffer` and the column splits.
    pub fn record_gather(&self, b: &mut ProgramBuilder<'_>, buffer: &SequenceBuffer) -> Result<()> {
        use crate::compute::Accumulate::Overwrite;
        let (o, a) = (buffer.obs_dim, buffer.act_dim);
        b.gather_rows(buffer.inputs, self.input_rows, self.inputs)?;
        b.gather_rows(buffer.transitions, self.transition_rows, self.transitions)?;
        b.copy_columns(self.inputs, 0, self.prev_action, 0, a, Overwrite)?;
        b.copy_columns(self.inputs, a, self.prev_reward, 0, 1, Overwrite)?;
        b.copy_columns(self.inputs, a + 1, self.obs, 0, o, Overwrite)?;
        b.copy_columns(self.transitions, 0, self.action, 0, a, Overwrite)?;
        b.copy_columns(self.transitions, a, self.reward, 0, 1, Overwrite)?;
        b.copy_columns(self.transitions, a + 1, self.terminated, 0, 1, Overwrite)
    }
}
