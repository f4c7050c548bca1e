//! Algorithms built on `nn` and `compute`: one folder per method, its update and its job readable top
//! to bottom there (`sac/`, `combo/`, `relce/`), and beside them what the methods share: replay
//! buffers (`replay`), evaluation episodes (`evaluation`), device-state checkpointing (`state`) and
//! dataset collection (`collect`).
//!
//! Each component's config type (`SacConfig`, `ComboConfig`, `DynamicsConfig`, `EncoderConfig`,
//! `ResidualConfig`) is also its TOML section: it holds the defaults (`Default`) and the section's
//! rules (`run::Validate`) once, and leaves the task's [`Dims`] to the job, which fills them in
//! when it builds the component.

pub mod collect;
pub mod combo;
pub mod evaluation;
pub mod relce;
pub mod replay;
pub mod sac;
pub mod state;

use crate::env::Task;

/// The task's dimensions: what a component's config does not read from its TOML section
/// (`#[serde(skip)]`) but takes from the job's task when the component is built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Observation size (values).
    pub obs_dim: usize,
    /// Action size (values).
    pub act_dim: usize,
}

impl Dims {
    /// The dimensions of `task`.
    pub fn of(task: Task) -> Self {
        Dims { obs_dim: task.obs_dim(), act_dim: task.act_dim() }
    }
}
