//! The device a group's seeds share on wgpu (`Device::group`): each member's tensors are its own
//! copies and its runs meet the others' at one submission, so every member computes exactly what
//! it computes on a device alone, whatever the others run, and however many times.

use relce_gpu::compute::{Activation, AdamConfig, Device, DeviceChoice, Distribution};

/// A few Adam steps of a tanh layer on fresh noise drawn from `seed`'s stream: the layer's weights
/// and last outputs after `runs` runs, as bits. With `probe`, also a second program (a sum) run
/// after each step, which the other members do not have.
fn train(device: &mut Device, seed: u64, runs: usize, probe: bool) -> Vec<Vec<u32>> {
    let w0: Vec<f32> = (0..13 * 29).map(|i| ((i * 7919 + seed as usize) % 97) as f32 / 97.0 - 0.5).collect();
    let w = device.tensor_from("w", &[13, 29], &w0).unwrap();
    let (m, v, dw) = (
        device.tensor("m", &[13, 29]).unwrap(),
        device.tensor("v", &[13, 29]).unwrap(),
        device.tensor("dw", &[13, 29]).unwrap(),
    );
    let noise = device.tensor("noise", &[37, 13]).unwrap();
    let y = device.tensor("y", &[37, 29]).unwrap();
    let sum = device.tensor("sum", &[1]).unwrap();
    let step = device.tensor_u32("step", &[1]).unwrap();
    let program = device
        .program("step", |p| {
            p.increment(step)?;
            p.random(noise, step, seed, "noise", Distribution::Normal { mean: 0.0, std: 1.0 })?;
            p.linear(noise, w, None, y, None, Activation::Tanh)?;
            p.linear_backward_weight(noise, y, dw, relce_gpu::compute::Accumulate::Overwrite)?;
            p.adam(w, dw, m, v, step, AdamConfig::new(0.01))
        })
        .unwrap();
    let probe = probe.then(|| {
        device
            .program("probe", |p| {
                p.reduce_all(y, sum, relce_gpu::compute::ReduceOp::Sum, relce_gpu::compute::Accumulate::Add)
            })
            .unwrap()
    });
    for _ in 0..runs {
        device.run(&program).unwrap();
        if let Some(probe) = &probe {
            device.run(probe).unwrap();
        }
    }
    [w, y, sum].iter().map(|&t| device.read(t).unwrap().iter().map(|x| x.to_bits()).collect()).collect()
}

#[test]
fn seeds_on_a_shared_device_compute_what_each_computes_alone() {
    // (seed, runs, probe): one member never runs (it leaves once its programs are built), one runs a
    // program the others lack, and one drops its device before creating anything.
    let members = [(3, 5, false), (7, 0, false), (11, 4, true)];
    let mut devices = Device::group(DeviceChoice::Software, members.len() + 1).unwrap();
    assert!(devices.iter().all(Device::is_shared));
    drop(devices.pop());
    let together: Vec<Vec<Vec<u32>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = devices
            .into_iter()
            .zip(members)
            .map(|(mut device, (seed, runs, probe))| scope.spawn(move || train(&mut device, seed, runs, probe)))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for ((seed, runs, probe), got) in members.into_iter().zip(together) {
        let mut alone = Device::new(DeviceChoice::Software).unwrap();
        assert_eq!(got, train(&mut alone, seed, runs, probe), "seed {seed} ({runs} runs) differs from alone");
    }
}

#[test]
fn seeds_that_build_different_tensors_cannot_share_a_device() {
    let mut devices = Device::group(DeviceChoice::Software, 2).unwrap();
    devices[0].tensor("obs", &[3, 4]).unwrap();
    let err = devices[1].tensor("obs", &[4, 3]).unwrap_err().to_string();
    assert!(err.contains("must create the same tensors") && err.contains("[3, 4]"), "{err}");
}

#[test]
fn on_the_cpu_backend_each_seed_keeps_a_device_of_its_own() {
    let devices = Device::group(DeviceChoice::Cpu, 3).unwrap();
    assert_eq!(devices.len(), 3);
    assert!(devices.iter().all(|d| !d.is_shared()));
}
