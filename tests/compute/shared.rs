//! The device a group's seeds share on wgpu (`Device::group`): each member's tensors are its own
//! copies and its runs meet the others' at one submission, so every member computes exactly what
//! it computes on a device alone, whatever the others run, and however many times.

use relce_gpu::compute::{Accumulate, Activation, AdamConfig, BinaryOp, Device, DeviceChoice, Distribution, ReduceOp};

/// A few Adam steps of a small two-layer net (a relu layer with bias, then an ensemble of 2 heads)
/// on fresh noise drawn from `seed`'s stream, then rows gathered, a conv and its gradients, a tanh
/// Gaussian head, a max, an L2 normalisation, a log-sum-exp, a soft clamp, a Gaussian NLL and a
/// Gaussian log-probability, each with its gradient: every instanced entry. Returns the
/// parameters, a Polyak target and the last outputs after `runs` runs, as bits. With `probe`, also
/// a second program (a sum) run after each step, which the other members do not have.
fn train(device: &mut Device, seed: u64, runs: usize, probe: bool) -> Vec<Vec<u32>> {
    let values = |n: usize, k: usize| -> Vec<f32> {
        (0..n).map(|i| ((i * 7919 + k * 31 + seed as usize) % 97) as f32 / 97.0 - 0.5).collect()
    };
    let t = |device: &mut Device, label: &str, shape: &[usize], k: usize| {
        let n = shape.iter().product();
        device.tensor_from(label, shape, &values(n, k)).unwrap()
    };
    let (w1, b1) = (t(device, "w1", &[13, 29], 1), t(device, "b1", &[29], 2));
    let (w2, target) = (t(device, "w2", &[2, 29, 5], 3), t(device, "target", &[13, 29], 4));
    let zeros = |device: &mut Device, label: &str, shape: &[usize]| device.tensor(label, shape).unwrap();
    let (m1, v1, dw1, db1) = (
        zeros(device, "m1", &[13, 29]),
        zeros(device, "v1", &[13, 29]),
        zeros(device, "dw1", &[13, 29]),
        zeros(device, "db1", &[29]),
    );
    let (m2, v2, dw2) =
        (zeros(device, "m2", &[2, 29, 5]), zeros(device, "v2", &[2, 29, 5]), zeros(device, "dw2", &[2, 29, 5]));
    let (noise, left) = (zeros(device, "noise", &[37, 13]), zeros(device, "left", &[37, 4]));
    let (pre, h, dh) = (zeros(device, "pre", &[37, 29]), zeros(device, "h", &[37, 29]), zeros(device, "dh", &[37, 29]));
    let (out, dout, ones) =
        (zeros(device, "out", &[2, 37, 5]), zeros(device, "dout", &[2, 37, 5]), zeros(device, "ones", &[2, 37, 5]));
    let (loss, sum) = (zeros(device, "loss", &[1]), zeros(device, "sum", &[1]));
    let (idx, step) = (device.tensor_u32("idx", &[6]).unwrap(), device.tensor_u32("step", &[1]).unwrap());
    let rows = zeros(device, "rows", &[6, 13]);
    let (cw, cb) = (t(device, "cw", &[4, 2, 3], 5), t(device, "cb", &[4], 6));
    let conv_x = zeros(device, "conv_x", &[3, 2, 7]);
    let (cy, cpre, cdx) =
        (zeros(device, "cy", &[3, 4, 5]), zeros(device, "cpre", &[3, 4, 5]), zeros(device, "cdx", &[3, 2, 7]));
    let (cdw, cdb) = (zeros(device, "cdw", &[4, 2, 3]), zeros(device, "cdb", &[4]));
    let (head, eps, action, log_prob, d_head) = (
        zeros(device, "head", &[6, 6]),
        zeros(device, "eps", &[6, 3]),
        zeros(device, "action", &[6, 3]),
        zeros(device, "log_prob", &[6]),
        zeros(device, "d_head", &[6, 6]),
    );
    let (unit, rows_grad, d_unit) =
        (zeros(device, "unit", &[6, 13]), t(device, "rows_grad", &[6, 13], 7), zeros(device, "d_unit", &[6, 13]));
    let (lo, hi) = (t(device, "lo", &[13], 8), t(device, "hi", &[13], 9));
    let (lse, glp) = (zeros(device, "lse", &[6]), zeros(device, "glp", &[6]));
    let rows_like: Vec<_> = ["d_lse", "clamped", "d_clamp", "nll", "d_nll_mean", "d_logvar", "d_glp_mean"]
        .iter()
        .map(|label| zeros(device, label, &[6, 13]))
        .collect();
    let [d_lse, clamped, d_clamp, nll, d_nll_mean, d_logvar, d_glp_mean] = rows_like[..] else { unreachable!() };
    let (d_lo, d_hi, d_log_std) =
        (zeros(device, "d_lo", &[13]), zeros(device, "d_hi", &[13]), zeros(device, "d_log_std", &[13]));
    let (h_max, dh_max) = (zeros(device, "h_max", &[29]), zeros(device, "dh_max", &[37, 29]));
    let program = device
        .program("step", |p| {
            p.increment(step)?;
            p.random(noise, step, seed, "noise", Distribution::Normal { mean: 0.0, std: 1.0 })?;
            p.copy_columns(noise, 3, left, 0, 4, Accumulate::Overwrite)?;
            p.linear(noise, w1, Some(b1), h, Some(pre), Activation::Relu)?;
            p.linear(h, w2, None, out, None, Activation::Identity)?;
            p.reduce_all(out, loss, ReduceOp::Mean, Accumulate::Overwrite)?;
            p.fill(ones, 1.0)?;
            p.binary(out, ones, dout, BinaryOp::Sub, 0.5, Accumulate::Overwrite)?;
            p.binary(loss, ones, dout, BinaryOp::Mul, 1.0, Accumulate::Add)?;
            p.linear_backward_weight(h, dout, dw2, Accumulate::Overwrite)?;
            p.fill(dh, 0.0)?;
            p.linear_backward_input(dout, w2, dh, Accumulate::Add)?;
            p.activation_backward(dh, h, pre, Activation::Relu, Accumulate::Overwrite)?;
            p.bias_backward(pre, db1, Accumulate::Overwrite)?;
            p.linear_backward_weight(noise, pre, dw1, Accumulate::Overwrite)?;
            p.affine(db1, 0.1, 0.0, b1, Accumulate::Add)?;
            p.adam(w1, dw1, m1, v1, step, AdamConfig::new(0.01))?;
            p.adam(w2, dw2, m2, v2, step, AdamConfig::new(0.01))?;
            p.polyak(target, w1, 0.05)?;
            p.random(idx, step, seed, "rows", Distribution::Index { n: 37 })?;
            p.gather_rows(noise, idx, rows)?;
            p.random(conv_x, step, seed, "conv", Distribution::Normal { mean: 0.0, std: 1.0 })?;
            p.conv1d(conv_x, cw, Some(cb), cy, Some(cpre), Activation::Relu)?;
            p.conv1d_backward_input(cy, cw, cdx, Accumulate::Overwrite)?;
            p.conv1d_backward_weight(cy, conv_x, cdw, Some(cdb), Accumulate::Overwrite)?;
            p.copy_columns(rows, 2, head, 0, 6, Accumulate::Overwrite)?;
            p.random(eps, step, seed, "eps", Distribution::Normal { mean: 0.0, std: 1.0 })?;
            p.tanh_gaussian(head, eps, action, log_prob, -5.0, 2.0)?;
            p.tanh_gaussian_backward(
                head,
                eps,
                action,
                log_prob,
                Some(action),
                Some(log_prob),
                d_head,
                -5.0,
                2.0,
                Accumulate::Overwrite,
            )?;
            p.reduce(h, 0, h_max, ReduceOp::Max, Accumulate::Overwrite)?;
            p.reduce_backward(h, 0, h_max, b1, dh_max, ReduceOp::Max, Accumulate::Overwrite)?;
            p.l2_normalize(rows, unit)?;
            p.l2_normalize_backward(rows, unit, rows_grad, d_unit, Accumulate::Overwrite)?;
            p.logsumexp(rows, lse, 0.7)?;
            p.logsumexp_backward(rows, lse, log_prob, d_lse, 0.7, Accumulate::Overwrite)?;
            p.soft_clamp(rows, lo, hi, clamped)?;
            p.soft_clamp_backward(rows, lo, hi, rows_grad, d_clamp, d_lo, d_hi, Accumulate::Overwrite)?;
            p.gaussian_nll(rows, unit, rows_grad, nll)?;
            p.gaussian_nll_backward(rows, unit, rows_grad, nll, d_nll_mean, d_logvar, Accumulate::Overwrite)?;
            p.gaussian_log_prob(rows, lo, rows_grad, glp, (-0.3, 0.3))?;
            p.gaussian_log_prob_backward(
                rows,
                lo,
                rows_grad,
                glp,
                d_glp_mean,
                d_log_std,
                (-0.3, 0.3),
                Accumulate::Overwrite,
            )
        })
        .unwrap();
    let probe =
        probe.then(|| device.program("probe", |p| p.reduce_all(h, sum, ReduceOp::Sum, Accumulate::Add)).unwrap());
    for _ in 0..runs {
        device.run(&program).unwrap();
        if let Some(probe) = &probe {
            device.run(probe).unwrap();
        }
    }
    [w1, b1, w2, target, out, left, pre, sum, rows, cdx, cdw, cdb, d_head, log_prob, dh_max, unit, d_unit]
        .into_iter()
        .chain([lse, d_lse, clamped, d_clamp, d_lo, d_hi, nll, d_nll_mean, d_logvar, glp, d_glp_mean, d_log_std])
        .map(|t| device.read(t).unwrap().iter().map(|x| x.to_bits()).collect())
        .collect()
}

#[test]
fn seeds_on_a_shared_device_compute_what_each_computes_alone() {
    // (seed, runs, probe): the first runs a program the others lack after each step, so the two after
    // it run theirs together (copies 1 and 2) once it has finished, and all three together (copies 0
    // to 2, the step's kernels but its draw as one dispatch each) before; one member never runs (it
    // leaves once its programs are built); one drops its device before creating anything.
    let members = [(5, 3, true), (3, 6, false), (11, 6, false), (7, 0, false)];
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

#[test]
fn copies_too_large_for_one_binding_are_dispatched_one_by_one() {
    // Three copies of a 48 MB table exceed lavapipe's 128 MiB storage binding: the gather from it
    // runs once per copy, and still reads each seed's own table.
    let rows = 3 << 20;
    let gather = |device: &mut Device, seed: u32| {
        let table: Vec<f32> = (0..rows * 4).map(|i| (i as u32 ^ seed) as f32).collect();
        let x = device.tensor_from("table", &[rows, 4], &table).unwrap();
        let index = device.tensor_u32("index", &[5]).unwrap();
        device.write_u32(index, &[0, 7, rows as u32 - 1, 12_345 + seed, 3]).unwrap();
        let y = device.tensor("y", &[5, 4]).unwrap();
        let program = device.program("gather", |p| p.gather_rows(x, index, y)).unwrap();
        device.run(&program).unwrap();
        device.read(y).unwrap()
    };
    let devices = Device::group(DeviceChoice::Software, 3).unwrap();
    let together: Vec<Vec<f32>> = std::thread::scope(|scope| {
        let handles: Vec<_> = devices
            .into_iter()
            .zip(1u32..)
            .map(|(mut device, seed)| scope.spawn(move || gather(&mut device, seed)))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (seed, got) in (1u32..).zip(together) {
        assert_eq!(got, gather(&mut Device::new(DeviceChoice::Software).unwrap(), seed), "seed {seed}");
    }
}
