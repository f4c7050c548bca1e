//! Algorithm benchmarks: whole update steps on a device at given shapes, timed with a sync before
//! the clock stops (`relce-gpu bench sac-update`).

use std::time::{Duration, Instant};

use serde::Serialize;

use super::sac::{Sac, SacConfig, Transitions};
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

/// SAC updates per second at `config`'s shapes over a buffer of 10k random transitions.
pub fn sac_update(device: &mut Device, mut config: SacConfig, budget: Duration) -> Result<UpdateRecord> {
    config.buffer_capacity = 10_000;
    let (obs, act) = (config.obs_dim, config.act_dim);
    let mut sac = Sac::new(device, "bench.sac", config.clone(), 0)?;
    let mut stream = HostStream::new(0, "bench.transitions");
    sac.buffer.push(device, &random_transitions(&mut stream, 10_000, obs, act))?;
    for _ in 0..3 {
        sac.update(device)?;
    }
    device.sync()?;
    let start = Instant::now();
    let mut updates = 0;
    while updates < 5 || start.elapsed() < budget {
        sac.update(device)?;
        updates += 1;
        if updates % 8 == 0 {
            device.sync()?;
        }
    }
    device.sync()?;
    let seconds = start.elapsed().as_secs_f64();
    let info = device.info();
    Ok(UpdateRecord {
        bench: "sac-update".into(),
        backend: info.backend,
        adapter: info.adapter,
        batch: config.batch,
        obs,
        act,
        hidden: config.hidden,
        updates_per_s: updates as f64 / seconds,
        us_per_update: seconds * 1e6 / updates as f64,
        updates,
    })
}
