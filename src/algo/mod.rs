//! Algorithms built on `nn` and `compute`: one folder per method, its update and its job readable top
//! to bottom there (`sac/`, `combo/`, `relce/`, `adaptive_bc/`: TD3+BC and Adaptive BC, `pex/`: IQL and PEX,
//! `rnn_sac/`: RNN SAC and Residual RNN SAC, `pearl/`: PEARL), and
//! beside them what the methods share: replay
//! buffers (`replay`), evaluation episodes (`evaluation`), the online protocol of the offline-to-online
//! methods (`online`), device-state checkpointing (`state`) and dataset collection (`collect`).
//!
//! Each component's config type (`SacConfig`, `ComboConfig`, `DynamicsConfig`, `EncoderConfig`,
//! `ResidualConfig`) is also its TOML section: it holds the defaults (`Default`) and the section's
//! rules (`run::Validate`) once, and leaves the task's [`Dims`] to the job, which fills them in
//! when it builds the component.

pub mod adaptive_bc;
pub mod collect;
pub mod combo;
pub mod evaluation;
pub mod online;
pub mod pearl;
pub mod pex;
pub mod relce;
pub mod replay;
pub mod rnn_sac;
pub mod sac;
pub mod state;

use crate::compute::Device;
use crate::env::Task;
use crate::error::Result;
use crate::run::{Run, RunConfig, SystemInfo};

/// Opens the device the run's config names (a seed of a group takes the one its group opened),
/// prints its line and records it, with MuJoCo's version, in `meta.json`: the first thing every
/// MuJoCo job does after opening its run.
pub fn open_device<C: RunConfig>(run: &mut Run<C>) -> Result<Device> {
    let device = match run.member().and_then(|m| m.take_device()) {
        Some(device) => device,
        None => Device::new(run.config().run().device)?,
    };
    device.announce();
    let info = device.info();
    run.set_system(SystemInfo {
        backend: info.backend.clone(),
        adapter: info.adapter.clone(),
        driver: info.driver.clone(),
        mujoco_version: Some(crate::env::mujoco_version().to_string()),
        ..SystemInfo::default()
    })?;
    Ok(device)
}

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
