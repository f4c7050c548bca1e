//! nn layer stacks (MLP, ensemble MLP, Conv1d stack) with a loss on top against f64 finite
//! differences; same seed → bit-identical training steps; cpu vs software agreement, noise included.

use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Accumulate, Activation, AdamConfig, Device, DeviceChoice, Distribution, Tensor};
use relce_gpu::nn::{Activations, Adam, Conv1dStack, Init, Mlp, Param, ParamGrads};

use super::reference as refr;
use super::util::{Tolerance, assert_close, device, dot, finite_difference, random, read, stream, upload};
use crate::on_every_backend;

fn read64(dev: &mut Device, t: Tensor) -> Vec<f64> {
    read(dev, t).into_iter().map(f64::from).collect()
}

/// Compares the device's output, input gradient and every parameter gradient of a stack with the
/// f64 reference `forward(x, params)` under the loss Σ g·y.
fn check_stack(
    name: &str,
    dev: &mut Device,
    params: &[Param],
    acts: &Activations,
    x: &[f64],
    g: &[f64],
    forward: impl Fn(&[f64], &[Vec<f64>]) -> Vec<f64>,
) {
    let values: Vec<Vec<f64>> = params.iter().map(|p| read64(dev, p.value)).collect();
    assert_close(&format!("{name}: y"), &read(dev, acts.output()), &forward(x, &values), Tolerance::FORWARD);
    let d_in = acts.d_input.expect("the input gradient was requested");
    let fd = finite_difference(|v| dot(g, &forward(v, &values)), x);
    assert_close(&format!("{name}: d input"), &read(dev, d_in), &fd, Tolerance::GRADIENT);
    for (k, p) in params.iter().enumerate() {
        let fd = finite_difference(
            |v| {
                let mut ps = values.clone();
                ps[k] = v.to_vec();
                dot(g, &forward(x, &ps))
            },
            &values[k],
        );
        assert_close(&format!("{name}: d {}", p.name), &read(dev, p.grad().unwrap()), &fd, Tolerance::GRADIENT);
    }
}

fn mlp_stack(choice: DeviceChoice, members: usize, x_members: usize, hidden: Activation, out: Activation) {
    let name = format!("mlp E={members} Ex={x_members} {hidden:?}/{out:?}");
    let sizes = [7usize, 13, 11, 3];
    let bsz = 37;
    let mut dev = device(choice);
    let mut init = HostStream::new(1, "init");
    let mlp = Mlp::new(&mut dev, "mlp", members, &sizes, hidden, out, true, Init::UniformFanIn, &mut init).unwrap();
    let mut s = stream(&name);
    let x = random(&mut s, x_members * bsz * sizes[0], -1.0, 1.0);
    let g = random(&mut s, members * bsz * 3, -1.0, 1.0);
    let xt = upload(&mut dev, "x", &[x_members, bsz, sizes[0]], &x);
    let acts = mlp.activations(&mut dev, "mlp.b37", xt, bsz, true).unwrap();
    dev.write(acts.d_output(), &g.iter().map(|&v| v as f32).collect::<Vec<_>>()).unwrap();
    let program = dev
        .program("mlp", |p| {
            mlp.forward(p, &acts)?;
            mlp.backward(p, &acts, ParamGrads::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let params: Vec<Param> = mlp.params().cloned().collect();
    check_stack(&name, &mut dev, &params, &acts, &x, &g, |x, params| {
        let mut h = x.to_vec();
        let mut h_members = x_members;
        for (k, layer) in mlp.layers.iter().enumerate() {
            let (w, b) = (&params[2 * k], &params[2 * k + 1]);
            h = refr::linear(&h, h_members, w, Some(b), members, bsz, layer.d_in, layer.d_out, layer.act).0;
            h_members = members;
        }
        h
    });
}

fn mlp_relu_tanh(choice: DeviceChoice) {
    mlp_stack(choice, 1, 1, Activation::Relu, Activation::Tanh);
}

fn ensemble_mlp_swish(choice: DeviceChoice) {
    mlp_stack(choice, 7, 7, Activation::Swish, Activation::Identity);
    mlp_stack(choice, 2, 1, Activation::Relu, Activation::Identity);
}

fn conv1d_stack(choice: DeviceChoice) {
    for bias in [false, true] {
        let name = format!("conv stack bias={bias}");
        let (batch, channels, kernels, len) = (3usize, [4usize, 6, 5, 3], [4usize, 2, 1], 20usize);
        let mut dev = device(choice);
        let mut init = HostStream::new(2, "init");
        let stack = Conv1dStack::new(
            &mut dev,
            "enc",
            &channels,
            &kernels,
            Activation::Relu,
            bias,
            Init::UniformFanIn,
            &mut init,
        )
        .unwrap();
        let out_len = stack.output_len(len);
        let mut s = stream(&name);
        let x = random(&mut s, batch * channels[0] * len, -1.0, 1.0);
        let g = random(&mut s, batch * 3 * out_len, -1.0, 1.0);
        let xt = upload(&mut dev, "x", &[batch, channels[0], len], &x);
        let acts = stack.activations(&mut dev, "enc.b3", xt, true).unwrap();
        dev.write(acts.d_output(), &g.iter().map(|&v| v as f32).collect::<Vec<_>>()).unwrap();
        let program = dev
            .program("conv_stack", |p| {
                stack.forward(p, &acts)?;
                stack.backward(p, &acts, ParamGrads::Overwrite)
            })
            .unwrap();
        dev.run(&program).unwrap();
        let params: Vec<Param> = stack.params().cloned().collect();
        let per_layer = if bias { 2 } else { 1 };
        check_stack(&name, &mut dev, &params, &acts, &x, &g, |x, params| {
            let mut h = x.to_vec();
            let mut l = len;
            for (k, layer) in stack.layers.iter().enumerate() {
                let b = bias.then(|| params[per_layer * k + 1].as_slice());
                h = refr::conv1d(
                    &h,
                    &params[per_layer * k],
                    b,
                    batch,
                    layer.c_in,
                    layer.c_out,
                    l,
                    layer.kernel,
                    layer.act,
                );
                l = l + 1 - layer.kernel;
            }
            h
        });
    }
}

/// A small noisy regression step: y = mlp(x + noise), loss = mean((y − t)²), Adam. Returns the
/// parameters after `steps` runs and the last noise draw.
fn noisy_training(choice: DeviceChoice, seed: u64, steps: usize) -> (Vec<Vec<f32>>, Vec<f32>) {
    let mut dev = device(choice);
    let mut init = HostStream::new(seed, "init");
    let (bsz, d_in) = (37, 5);
    let mlp = Mlp::new(
        &mut dev,
        "net",
        1,
        &[d_in, 16, 2],
        Activation::Swish,
        Activation::Identity,
        true,
        Init::UniformFanIn,
        &mut init,
    )
    .unwrap();
    let mut s = stream("training data");
    let x = upload(&mut dev, "x", &[bsz, d_in], &random(&mut s, bsz * d_in, -1.0, 1.0));
    let target = upload(&mut dev, "target", &[bsz, 2], &random(&mut s, bsz * 2, -1.0, 1.0));
    let noise = dev.tensor("noise", &[bsz, d_in]).unwrap();
    let noisy = dev.tensor("noisy_x", &[bsz, d_in]).unwrap();
    let counter = dev.tensor_u32("rng_counter", &[1]).unwrap();
    let acts = mlp.activations(&mut dev, "net.b37", noisy, bsz, false).unwrap();
    let mut adam = Adam::new(&mut dev, "net.adam").unwrap();
    adam.add(mlp.params(), AdamConfig::new(1e-2));
    let program = dev
        .program("train_step", |p| {
            p.random(noise, counter, seed, "input_noise", Distribution::Normal { mean: 0.0, std: 0.1 })?;
            p.increment(counter)?;
            p.binary(x, noise, noisy, relce_gpu::compute::BinaryOp::Add, 1.0, Accumulate::Overwrite)?;
            mlp.forward(p, &acts)?;
            p.binary(
                acts.output(),
                target,
                acts.d_output(),
                relce_gpu::compute::BinaryOp::Sub,
                2.0 / (bsz * 2) as f32,
                Accumulate::Overwrite,
            )?;
            mlp.backward(p, &acts, ParamGrads::Overwrite)?;
            adam.record_step(p)
        })
        .unwrap();
    for _ in 0..steps {
        dev.run(&program).unwrap();
    }
    let params = mlp.params().map(|p| p.value).collect::<Vec<_>>().into_iter().map(|t| read(&mut dev, t)).collect();
    (params, read(&mut dev, noise))
}

fn same_seed_is_bit_identical(choice: DeviceChoice) {
    let (a, noise_a) = noisy_training(choice, 5, 4);
    let (b, noise_b) = noisy_training(choice, 5, 4);
    assert_eq!(a, b, "two runs with the same seed gave different parameters");
    assert_eq!(noise_a, noise_b, "two runs with the same seed drew different noise");
    let (c, noise_c) = noisy_training(choice, 6, 4);
    assert_ne!(a, c, "a different seed gave the same parameters");
    assert_ne!(noise_a, noise_c);
}

on_every_backend!(mlp_relu_tanh, ensemble_mlp_swish, conv1d_stack, same_seed_is_bit_identical);

#[test]
fn cpu_and_software_agree_noise_included() {
    let (cpu, noise_cpu) = noisy_training(DeviceChoice::Cpu, 9, 4);
    let (sw, noise_sw) = noisy_training(crate::wgpu_choice(), 9, 4);
    let want: Vec<f64> = noise_cpu.iter().map(|&v| f64::from(v)).collect();
    assert_close("input noise, software vs cpu", &noise_sw, &want, Tolerance::TRANSCENDENTAL);
    for (k, (c, s)) in cpu.iter().zip(&sw).enumerate() {
        let want: Vec<f64> = c.iter().map(|&v| f64::from(v)).collect();
        assert_close(
            &format!("parameter {k} after 4 Adam steps, software vs cpu"),
            s,
            &want,
            Tolerance { abs: 1e-4, rel: 1e-3 },
        );
    }
}

#[test]
fn minibatch_indices_are_bit_identical_across_backends() {
    let draw = |choice| {
        let mut dev = device(choice);
        let counter = dev.tensor_u32("counter", &[1]).unwrap();
        dev.write_u32(counter, &[41]).unwrap();
        let idx = dev.tensor_u32("idx", &[4099]).unwrap();
        let program = dev
            .program("indices", |p| p.random(idx, counter, 3, "minibatch", Distribution::Index { n: 1_000_003 }))
            .unwrap();
        dev.run(&program).unwrap();
        dev.read_u32(idx).unwrap()
    };
    assert_eq!(draw(DeviceChoice::Cpu), draw(crate::wgpu_choice()));
}
