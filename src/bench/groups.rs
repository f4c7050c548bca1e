//! Seed-group benchmarks (`bench relce-step --seeds 1,2,4,8,16`, also `sac-update`, `combo-update`):
//! E copies of one benchmark at once, on the devices a seed group's seeds get (`Device::group`: on
//! wgpu one shared device, on the cpu backend a device each), run as a seed group runs its seeds
//! (`run::group::run_concurrently`: the same thread pools and compute slots), timed over one
//! common window, so that the total is the group's throughput in seed-steps per second.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use serde::Serialize;

use super::steps::UpdateRecord;
use crate::compute::Device;
use crate::run::group::{Member, run_concurrently};
use crate::{Error, Result};

/// When a benchmark's timed steps run.
pub enum Window<'a> {
    /// For `budget`, after 3 warm-up steps.
    Alone(Duration),
    /// As one seed of a measured group: from when every seed has warmed up until the group's clock
    /// stops, handing the seed's compute slot on at its steps.
    Group(&'a GroupClock, &'a Member),
}

/// The common window of a measured group.
#[derive(Default)]
pub struct GroupClock {
    /// Seeds past their warm-up (or ended).
    ready: AtomicUsize,
    started: AtomicBool,
    stopped: AtomicBool,
}

impl Window<'_> {
    /// Runs `step` as this window says; returns the timed steps and their seconds (a group's
    /// seconds are the group clock's, 0 here).
    pub fn time(&self, device: &mut Device, mut step: impl FnMut(&mut Device) -> Result<()>) -> Result<(usize, f64)> {
        for _ in 0..3 {
            step(device)?;
        }
        device.sync()?;
        match *self {
            Window::Alone(budget) => {
                let start = Instant::now();
                let mut steps = 0;
                while steps < 5 || start.elapsed() < budget {
                    step(device)?;
                    steps += 1;
                    // A short queue on wgpu: the clock stops after the work it timed.
                    if steps % 8 == 0 {
                        device.sync()?;
                    }
                }
                device.sync()?;
                Ok((steps, start.elapsed().as_secs_f64()))
            }
            Window::Group(clock, member) => {
                clock.ready.fetch_add(1, Ordering::SeqCst);
                let (mut counted, mut since, mut n) = (0, Instant::now(), 0usize);
                while !clock.stopped.load(Ordering::SeqCst) {
                    let timed = clock.started.load(Ordering::SeqCst);
                    step(device)?;
                    n += 1;
                    if n.is_multiple_of(8) {
                        device.sync()?;
                    }
                    counted += usize::from(timed);
                    member.step_boundary(&mut since);
                }
                device.sync()?;
                Ok((counted, 0.0))
            }
        }
    }
}

/// One group size measured.
#[derive(Clone, Debug, Serialize)]
pub struct GroupRecord {
    pub bench: String,
    pub backend: String,
    pub adapter: String,
    /// E: the benchmark's copies (seeds) at once.
    pub seeds: usize,
    /// All seeds' steps per second together.
    pub steps_per_s: f64,
    /// `steps_per_s / seeds`.
    pub per_seed_steps_per_s: f64,
    /// `steps_per_s` over that of E = 1, when E = 1 was measured first.
    pub vs_one_seed: Option<f64>,
    pub steps: usize,
    pub seconds: f64,
}

/// Measures each group size in `sizes`: `bench(device, window)` E times at once, each on one of the
/// E devices `open(E)` gives, over one common window of `budget`.
pub fn seed_groups(
    sizes: &[usize],
    budget: Duration,
    open: impl Fn(usize) -> Result<Vec<Device>>,
    bench: impl Fn(&mut Device, &Window<'_>) -> Result<UpdateRecord> + Sync,
) -> Result<Vec<GroupRecord>> {
    let mut records: Vec<GroupRecord> = Vec::new();
    for &e in sizes {
        if e == 0 {
            return Err(Error::Input("--seeds: group sizes must be positive".into()));
        }
        let clock = GroupClock::default();
        let labels: Vec<String> = (0..e).map(|i| format!("s{i}")).collect();
        let devices = open(e)?;
        let (results, seconds) = std::thread::scope(|scope| {
            let timer = scope.spawn(|| {
                while clock.ready.load(Ordering::SeqCst) < e {
                    std::thread::sleep(Duration::from_millis(1));
                }
                clock.started.store(true, Ordering::SeqCst);
                let start = Instant::now();
                std::thread::sleep(budget);
                clock.stopped.store(true, Ordering::SeqCst);
                start.elapsed().as_secs_f64()
            });
            let results = run_concurrently(&labels, devices, |_, member| {
                let mut device = member.take_device().expect("one device per seed");
                let result = bench(&mut device, &Window::Group(&clock, member));
                drop(device);
                if result.is_err() {
                    // The timer must not wait for a seed that will never be ready.
                    clock.ready.fetch_add(e, Ordering::SeqCst);
                    clock.stopped.store(true, Ordering::SeqCst);
                }
                result
            });
            (results, timer.join().expect("the group timer does not panic"))
        });
        let runs = results.into_iter().collect::<Result<Vec<UpdateRecord>>>()?;
        let steps: usize = runs.iter().map(|r| r.updates).sum();
        let steps_per_s = steps as f64 / seconds;
        let one = records.iter().find(|r| r.seeds == 1).map(|r| r.steps_per_s);
        records.push(GroupRecord {
            bench: runs[0].bench.clone(),
            backend: runs[0].backend.clone(),
            adapter: runs[0].adapter.clone(),
            seeds: e,
            steps_per_s,
            per_seed_steps_per_s: steps_per_s / e as f64,
            vs_one_seed: one.map(|one| steps_per_s / one),
            steps,
            seconds,
        });
    }
    Ok(records)
}
