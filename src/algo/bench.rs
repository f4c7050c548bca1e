//! Algorithm benchmarks: whole update steps on a device at given shapes, timed with a sync before
//! the clock stops (`relce-gpu bench sac-update`, `relce-gpu bench combo-update`).

use std::time::{Duration, Instant};

use serde::Serialize;

use super::combo::{Combo, ComboConfig};
use super::sac::{ReplayBuffer, Sac, SacConfig, Transitions};
use crate::Result;
use crate::compute::Device;
use crate::compute::rng::HostStream;

/// One measured update benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct UpdateRecord {
    pub bench: String,
    pub backend: String,
    pub adapter: String,
    pub batch: usize,
    pub obs: usize,
    pub act: usize,
    pub hidden: Vec<usize>,
    pub updates_per_s: f64,
    pub us_per_update: f64,
    pub updates: usize,
}

/// Random transitions to sample minibatches from (the values do not change the work done).
fn random_transitions(stream: &mut HostStream, rows: usize, obs: usize, act: usize) -> Transitions {
    let mut values = |n: usize| (0..n).map(|_| stream.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    Transitions {
        obs: values(rows * obs),
        action: values(rows * act),
        reward: values(rows),
        next_obs: values(rows * obs),
        terminated: (0..rows).map(|i| if i % 50 == 0 { 1.0 } else { 0.0 }).collect(),
    }
}

/// Runs `step` for at least 5 times and `budget` after 3 warm-up runs, syncing every 8 runs (so
/// the queue stays short) and before the clock stops; returns the runs and the seconds they took.
fn time_steps(device: &mut Device, budget: Duration, step: impl Fn(&mut Device) -> Result<()>) -> Result<(usize, f64)> {
    for _ in 0..3 {
        step(device)?;
    }
    device.sync()?;
    let start = Instant::now();
    let mut steps = 0;
    while steps < 5 || start.elapsed() < budget {
        step(device)?;
        steps += 1;
        if steps % 8 == 0 {
            device.sync()?;
        }
    }
    device.sync()?;
    Ok((steps, start.elapsed().as_secs_f64()))
}

/// SAC updates per second at `config`'s shapes over a buffer of 10k random transitions.
pub fn sac_update(device: &mut Device, mut config: SacConfig, budget: Duration) -> Result<UpdateRecord> {
    config.buffer_capacity = 10_000;
    let (obs, act) = (config.obs_dim, config.act_dim);
    let mut sac = Sac::new(device, "bench.sac", config.clone(), 0)?;
    let mut stream = HostStream::new(0, "bench.transitions");
    sac.buffer.push(device, &random_transitions(&mut stream, 10_000, obs, act))?;
    let (updates, seconds) = time_steps(device, budget, |device| sac.update(device))?;
    Ok(record(device, "sac-update", config.batch, obs, act, config.hidden, updates, seconds))
}

/// COMBO gradient steps per second at `config`'s shapes, real and model buffers of 10k random
/// transitions each.
pub fn combo_update(device: &mut Device, config: ComboConfig, budget: Duration) -> Result<UpdateRecord> {
    let (obs, act) = (config.obs_dim, config.act_dim);
    let mut stream = HostStream::new(0, "bench.transitions");
    let mut buffer = |device: &mut Device, name: &str| -> Result<ReplayBuffer> {
        let mut buffer = ReplayBuffer::new(device, name, 10_000, obs, act)?;
        buffer.push(device, &random_transitions(&mut stream, 10_000, obs, act))?;
        Ok(buffer)
    };
    let (real, model) = (buffer(device, "bench.real")?, buffer(device, "bench.model")?);
    let combo = Combo::new(device, "bench.combo", config.clone(), &real, &model, 0)?;
    let (steps, seconds) = time_steps(device, budget, |device| combo.update(device))?;
    Ok(record(device, "combo-update", config.batch, obs, act, config.hidden, steps, seconds))
}

#[allow(clippy::too_many_arguments)]
fn record(
    device: &Device,
    bench: &str,
    batch: usize,
    obs: usize,
    act: usize,
    hidden: Vec<usize>,
    updates: usize,
    seconds: f64,
) -> UpdateRecord {
    let info = device.info();
    UpdateRecord {
        bench: bench.into(),
        backend: info.backend,
        adapter: info.adapter,
        batch,
        obs,
        act,
        hidden,
        updates_per_s: updates as f64 / seconds,
        us_per_update: seconds * 1e6 / updates as f64,
        updates,
    }
}
