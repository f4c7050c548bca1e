//! Benchmarks, timed with a device sync before the clock stops: the kernel table at RL shapes
//! ([`kernels`], `relce-gpu bench kernels` and criterion), whole algorithm steps ([`steps`]: SAC and
//! COMBO updates, the dynamics ensemble, ReLCE online steps) and environment steps/s ([`env`]).
//! The command line (`cli::bench`) parses the flags and prints the records.

pub mod env;
pub mod groups;
pub mod kernels;
pub mod steps;

use crate::Result;
use crate::algo::combo::ComboConfig;
use crate::algo::relce::encoder::EncoderConfig;
use crate::algo::relce::residual::ResidualConfig;
use crate::algo::sac::SacConfig;
use crate::compute::Device;
use crate::env::Task;
use groups::Window;
use steps::UpdateRecord;

/// The network shapes of an update benchmark.
#[derive(Debug, Clone)]
pub struct Shapes {
    /// Minibatch rows.
    pub batch: usize,
    pub obs: usize,
    pub act: usize,
    /// Hidden widths.
    pub hidden: Vec<usize>,
}

/// SAC updates at `shapes` over `window`.
pub fn sac_update(device: &mut Device, shapes: Shapes, window: &Window<'_>) -> Result<UpdateRecord> {
    let mut config = SacConfig::new(shapes.obs, shapes.act);
    config.batch = shapes.batch;
    config.hidden = shapes.hidden;
    steps::sac_update(device, config, window)
}

/// COMBO gradient steps at `shapes` with `repeat` actions per state and source, over `window`.
pub fn combo_update(device: &mut Device, shapes: Shapes, repeat: usize, window: &Window<'_>) -> Result<UpdateRecord> {
    let mut config = ComboConfig::new(shapes.obs, shapes.act);
    config.batch = shapes.batch;
    config.hidden = shapes.hidden;
    config.num_repeat_actions = repeat;
    steps::combo_update(device, config, window)
}

/// ReLCE online steps on `task` at SPEC's sizes, over `window`.
pub fn relce_step(device: &mut Device, task: Task, window: &Window<'_>) -> Result<UpdateRecord> {
    let (o, a) = (task.obs_dim(), task.act_dim());
    let encoder = EncoderConfig::new(o, a);
    let residual = ResidualConfig::default();
    let offline_hidden = ComboConfig::new(o, a).hidden;
    steps::relce_step(device, task, (encoder, residual, offline_hidden), window)
}
