//! The ReLCE trajectory buffer (SPEC §7.4): whole episodes in host memory, FIFO by episode, and the
//! sampling of training items for the context encoder and the residual agent. An item is one
//! episode chosen uniformly among those of at least H steps, N windows of H + K rows from it and
//! one transition of the same episode.
//!
//! A window's first H rows are the context the encoder turns into the latent of the one-step,
//! consistency and residual losses, so they are always real: a window starts uniformly in [0, T − H],
//! its H context states and actions lie inside the episode, and so do its first rollout action and
//! target (row H is at most the final state T). Rollout rows after that may run past the episode's
//! end; they are zero-padded and masked (`state_mask`, `action_mask`), and the encoder leaves them
//! out of its rollout loss. An episode shorter than H has no such window and is never an item; while
//! no stored episode has H steps, [`TrajectoryBuffer::sample`] gives no batch (the job then skips its
//! updates).
//!
//! It only produces flat row-major host arrays; uploading them and every loss belong to the
//! encoder (`encoder.rs`) and the residual agent (`residual.rs`). Time-outs bootstrap: a transition
//! is terminal only when it is the last one of an episode that ended by termination (the released
//! code flags every last transition; SPEC Decisions 1).

use std::collections::VecDeque;

use crate::algo::replay::Transitions;
use crate::compute::rng::HostStream;
use crate::{Error, Result};

/// One finished episode of T steps, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// (T + 1, obs): every visited state including the final one.
    pub states: Vec<f32>,
    /// (T, act).
    pub actions: Vec<f32>,
    /// (T).
    pub rewards: Vec<f32>,
    /// True when the task ended the episode, false when the time limit cut it (it bootstraps).
    pub terminated: bool,
}

impl Episode {
    /// Steps taken (T).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// A batch of items as flat row-major arrays, ready to upload. B = items, N = windows, R = rows.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectoryBatch {
    pub items: usize,
    pub windows: usize,
    pub rows: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// (B, N, R, obs): states[start + r], zero past the episode's final state (never in the first H rows).
    pub states: Vec<f32>,
    /// (B, N, R, act): actions[start + r], zero past the episode's last action.
    pub actions: Vec<f32>,
    /// (B, N, R): 1 where the state row is real, 0 where it is padding.
    pub state_mask: Vec<f32>,
    /// (B, N, R): 1 where the action row is real (one row fewer than the states at the end).
    pub action_mask: Vec<f32>,
    /// (B, N): each window's first step in its episode.
    pub starts: Vec<usize>,
    /// (B): each item's episode, as an index into the buffer at sampling time (oldest first).
    pub episodes: Vec<usize>,
    /// (B) transitions (s, a, r, s′, terminated), one per item from the item's episode.
    pub transitions: Transitions,
}

/// Whole episodes, oldest first, at most `capacity` of them (the oldest is dropped beyond).
#[derive(Clone, Debug)]
pub struct TrajectoryBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    episodes: VecDeque<Episode>,
}

impl TrajectoryBuffer {
    /// SPEC §7.7: 1000 trajectories.
    pub const DEFAULT_CAPACITY: usize = 1000;

    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        assert!(capacity > 0, "a trajectory buffer should hold at least one episode");
        TrajectoryBuffer { obs_dim, act_dim, capacity, episodes: VecDeque::with_capacity(capacity) }
    }

    /// Episodes stored.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// The stored episodes, oldest first.
    pub fn episodes(&self) -> impl Iterator<Item = &Episode> {
        self.episodes.iter()
    }

    /// Adds a finished episode (at least one step), dropping the oldest when full.
    pub fn push(&mut self, episode: Episode) -> Result<()> {
        let t = episode.len();
        if t == 0 || episode.states.len() != (t + 1) * self.obs_dim || episode.actions.len() != t * self.act_dim {
            return Err(Error::Input(format!(
                "episode of {t} rewards with {} state and {} action values: expected T ≥ 1, (T + 1)·{} states and T·{} actions",
                episode.states.len(),
                episode.actions.len(),
                self.obs_dim,
                self.act_dim
            )));
        }
        if self.episodes.len() == self.capacity {
            self.episodes.pop_front();
        }
        self.episodes.push_back(episode);
        Ok(())
    }

    /// `items` items of `windows` windows of `context + horizon` rows each, drawn from `stream`: per item
    /// the episode (among those of at least `context` steps), then the window starts, then the
    /// transition, each uniform. `None`, drawing nothing, when no stored episode has `context` steps.
    pub fn sample(
        &self,
        stream: &mut HostStream,
        items: usize,
        windows: usize,
        (context, horizon): (usize, usize),
    ) -> Option<TrajectoryBatch> {
        let long_enough: Vec<usize> = (0..self.episodes.len()).filter(|&e| self.episodes[e].len() >= context).collect();
        if long_enough.is_empty() {
            return None;
        }
        let (o, a) = (self.obs_dim, self.act_dim);
        let rows = context + horizon;
        let w = items * windows;
        let mut batch = TrajectoryBatch {
            items,
            windows,
            rows,
            obs_dim: o,
            act_dim: a,
            states: vec![0.0; w * rows * o],
            actions: vec![0.0; w * rows * a],
            state_mask: vec![0.0; w * rows],
            action_mask: vec![0.0; w * rows],
            starts: Vec::with_capacity(w),
            episodes: Vec::with_capacity(items),
            transitions: Transitions::default(),
        };
        for item in 0..items {
            let e = long_enough[stream.choose_index(long_enough.len())];
            let ep = &self.episodes[e];
            let t = ep.len();
            batch.episodes.push(e);
            for n in 0..windows {
                let start = stream.choose_index(t + 1 - context);
                batch.starts.push(start);
                let first = (item * windows + n) * rows;
                // States run to T inclusive, actions to T − 1: the tails past them stay zero.
                let state_rows = (t + 1 - start).min(rows);
                let action_rows = (t - start).min(rows);
                batch.states[first * o..][..state_rows * o].copy_from_slice(&ep.states[start * o..][..state_rows * o]);
                batch.actions[first * a..][..action_rows * a]
                    .copy_from_slice(&ep.actions[start * a..][..action_rows * a]);
                batch.state_mask[first..][..state_rows].fill(1.0);
                batch.action_mask[first..][..action_rows].fill(1.0);
            }
            let i = stream.choose_index(t);
            let tr = &mut batch.transitions;
            tr.obs.extend_from_slice(&ep.states[i * o..][..o]);
            tr.action.extend_from_slice(&ep.actions[i * a..][..a]);
            tr.reward.push(ep.rewards[i]);
            tr.next_obs.extend_from_slice(&ep.states[(i + 1) * o..][..o]);
            tr.terminated.push(if ep.terminated && i + 1 == t { 1.0 } else { 0.0 });
        }
        Some(batch)
    }
}
