//! Criterion benchmarks of the kernel table (`relce_gpu::bench::kernels::cases`), the same cases as
//! `relce-gpu bench kernels`. The device comes from `RELCE_BENCH_DEVICE` (auto|gpu|software|cpu,
//! default cpu); every timed batch ends with a device sync, so queued GPU work is measured as done.
//! Bench ids carry the backend: `cpu/linear_fwd/256x256->256`.

use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use relce_gpu::bench::kernels as bench;
use relce_gpu::compute::{Device, DeviceChoice};

fn kernels(c: &mut Criterion) {
    let choice: DeviceChoice = std::env::var("RELCE_BENCH_DEVICE")
        .unwrap_or_else(|_| "cpu".into())
        .parse()
        .expect("RELCE_BENCH_DEVICE must be auto, gpu, software or cpu");
    let mut device = Device::new(choice).expect("open the benchmark device");
    let info = device.info();
    eprintln!("device: {info}");
    let mut group = c.benchmark_group(info.backend.clone());
    group.measurement_time(Duration::from_secs(2)).warm_up_time(Duration::from_millis(300)).sample_size(20);
    for case in bench::cases() {
        let prepared = bench::prepare(&mut device, &case).expect("prepare the case");
        if prepared.flops > 0.0 {
            group.throughput(Throughput::Elements(prepared.flops as u64));
        }
        group.bench_function(format!("{}/{}", case.op, case.shape), |b| {
            b.iter_custom(|iters| {
                let start = Instant::now();
                for _ in 0..iters {
                    device.run(&prepared.program).expect("run");
                }
                device.sync().expect("sync");
                start.elapsed()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
