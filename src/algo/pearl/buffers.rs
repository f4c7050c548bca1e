//! PEARL's per-MDP transitions: one device [`ReplayBuffer`] holding every transition collected,
//! and per task (an MDP of the training grid) the list of its rows. One buffer with row lists
//! rather than a buffer per MDP: 25 buffers sized for the whole budget would hold 25× the memory,
//! and a row list lets the host draw a task's RL and context rows and upload them as one index
//! table per update. The buffer holds the whole budget (`online.total_steps` rows), as PEARL's
//! per-task buffers of 10⁶ never fill in 250k steps, so no row is ever overwritten.

use crate::Result;
use crate::algo::replay::{ReplayBuffer, Transitions};
use crate::compute::Device;
use crate::compute::rng::HostStream;
use crate::env::{Perturbation, PerturbationSpec};
use crate::error::Error;
use crate::run::{Checkpoint, Snapshot};

const TASK_COLUMN: &str = "pearl.transitions.task";

/// Every collected transition and the task each belongs to.
pub struct TaskBuffers {
    pub buffer: ReplayBuffer,
    /// The grid: mass ratios × damping ratios, task id = mass index · |damping| + damping index.
    mass: Vec<f64>,
    damping: Vec<f64>,
    /// Per task, its rows of `buffer` in the order they were stored.
    rows: Vec<Vec<u32>>,
    capacity: usize,
}

/// One update's draw: the tasks (with replacement) and, task after task, their RL rows and
/// context rows.
#[derive(Clone, Debug, PartialEq)]
pub struct Draw {
    pub tasks: Vec<usize>,
    pub rl: Vec<u32>,
    pub context: Vec<u32>,
}

impl TaskBuffers {
    /// Room for `capacity` transitions; tasks are the mass × damping grid of `spec`.
    pub fn new(
        device: &mut Device,
        spec: &PerturbationSpec,
        capacity: usize,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self> {
        let buffer = ReplayBuffer::new(device, "pearl.transitions", capacity, obs_dim, act_dim)?;
        let (mass, damping) = (spec.mass.values().to_vec(), spec.damping.values().to_vec());
        let rows = vec![Vec::new(); mass.len() * damping.len()];
        Ok(TaskBuffers { buffer, mass, damping, rows, capacity })
    }

    /// How many tasks (MDPs) the grid has.
    pub fn tasks(&self) -> usize {
        self.rows.len()
    }

    /// The task id of an episode's dynamics: the index of its ratios in the grid.
    pub fn task_of(&self, p: &Perturbation) -> Result<usize> {
        let mass = self.mass.iter().position(|&m| m == p.mass);
        let damping = self.damping.iter().position(|&d| d == p.damping);
        match (mass, damping) {
            (Some(m), Some(d)) => Ok(m * self.damping.len() + d),
            _ => Err(Error::Input(format!(
                "PEARL: an episode ran with mass {} and damping {}, outside the task grid",
                p.mass, p.damping
            ))),
        }
    }

    /// The rows of `task`.
    pub fn rows(&self, task: usize) -> &[u32] {
        &self.rows[task]
    }

    /// Transitions stored in all.
    pub fn len(&self) -> usize {
        self.buffer.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buffer.is_empty()
    }

    /// Stores an episode's transitions as rows of `task`.
    pub fn push_episode(&mut self, device: &mut Device, task: usize, episode: &Transitions) -> Result<()> {
        let start = self.buffer.len();
        if start + episode.len() > self.capacity {
            return Err(Error::Input(format!(
                "PEARL: {} transitions do not fit the buffer of {} (online.total_steps)",
                start + episode.len(),
                self.capacity
            )));
        }
        self.buffer.push(device, episode)?;
        self.rows[task].extend((start..start + episode.len()).map(|r| r as u32));
        Ok(())
    }

    /// The tasks holding at least `min` transitions.
    pub fn eligible(&self, min: usize) -> Vec<usize> {
        (0..self.tasks()).filter(|&t| self.rows[t].len() >= min).collect()
    }

    /// Draws `meta_batch` tasks among `eligible` with replacement, then per task `batch` RL rows
    /// and `context_batch` context rows, uniformly with replacement from that task's rows.
    pub fn draw(
        &self,
        stream: &mut HostStream,
        eligible: &[usize],
        (meta_batch, batch, context_batch): (usize, usize, usize),
    ) -> Draw {
        let tasks: Vec<usize> = (0..meta_batch).map(|_| eligible[stream.choose_index(eligible.len())]).collect();
        let mut pick = |task: usize, n: usize| -> Vec<u32> {
            let rows = &self.rows[task];
            (0..n).map(|_| rows[stream.choose_index(rows.len())]).collect()
        };
        let mut draw = Draw { tasks: tasks.clone(), rl: Vec::new(), context: Vec::new() };
        for &task in &tasks {
            let rl = pick(task, batch);
            draw.rl.extend(rl);
            let context = pick(task, context_batch);
            draw.context.extend(context);
        }
        draw
    }

    /// Adds the transitions and each row's task to a checkpoint (a readback).
    pub fn save(&self, device: &mut Device, snapshot: &mut Snapshot) -> Result<()> {
        self.buffer.save(device, snapshot, "pearl.transitions")?;
        let mut task = vec![0.0_f32; self.buffer.len()];
        for (t, rows) in self.rows.iter().enumerate() {
            for &r in rows {
                task[r as usize] = t as f32;
            }
        }
        snapshot.buffer(TASK_COLUMN, &[task.len(), 1], &task);
        Ok(())
    }

    /// Refills what [`TaskBuffers::save`] wrote, with `len` transitions.
    pub fn restore(&mut self, device: &mut Device, ckpt: &Checkpoint, len: usize) -> Result<()> {
        self.buffer.restore(device, ckpt, "pearl.transitions", (len % self.capacity, len))?;
        let tasks = ckpt.buffer(TASK_COLUMN, &[len, 1])?;
        self.rows.iter_mut().for_each(Vec::clear);
        for (r, &t) in tasks.iter().enumerate() {
            let t = t as usize;
            if t >= self.rows.len() {
                return Err(Error::Checkpoint {
                    path: ckpt.dir.clone(),
                    detail: format!("PEARL: row {r} belongs to task {t}, the grid has {}", self.rows.len()),
                });
            }
            self.rows[t].push(r as u32);
        }
        Ok(())
    }
}
