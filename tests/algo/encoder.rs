//! The context encoder's update: total loss and every parameter gradient against an f64 reference
//! of SPEC §7.3 (with the Decisions) and its central differences, padded rollout targets masked
//! out, the consistency term of identical windows, the Adam step, latents, cpu vs the software
//! adapter for one update, and that training makes the latent encode the dynamics (a linear probe of
//! the pendulum's mass ratio).

use super::assert_close;
use crate::compute::util::finite_difference;
use relce_gpu::algo::combo::dynamics::Scaler;
use relce_gpu::algo::relce::encoder::{ContextEncoder, EncoderConfig};
use relce_gpu::algo::relce::trajectory::{Episode, TrajectoryBatch, TrajectoryBuffer};
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Activation, Device, DeviceChoice};
use relce_gpu::env::{Env, EnvConfig, PerturbationSpec, Ratio, Task};

const SEED: u64 = 11;

fn device(choice: DeviceChoice) -> Device {
    Device::new(choice).unwrap_or_else(|e| panic!("cannot open {choice:?} device: {e}"))
}

/// obs 3, act 2, H 3, K 2, N 2, B 3, latent 4, width 4, decoder [6, 5]; ω and γ away from 1 so both matter.
fn tiny_config() -> EncoderConfig {
    EncoderConfig {
        context: 3,
        horizon: 2,
        windows: 2,
        batch: 3,
        token_width: 4,
        latent_dim: 4,
        decoder_hidden: vec![6, 5],
        consistency_weight: 0.3,
        rollout_discount: 0.7,
        ..EncoderConfig::new(3, 2)
    }
}

const DELTA_MEAN: [f32; 3] = [0.1, -0.2, 0.05];
const DELTA_STD: [f32; 3] = [0.5, 1.5, 0.8];

fn encoder(dev: &mut Device, config: EncoderConfig) -> ContextEncoder {
    ContextEncoder::new(dev, "enc", config, DELTA_MEAN.to_vec(), DELTA_STD.to_vec(), SEED).unwrap()
}

fn random_episode(stream: &mut HostStream, t: usize, c: &EncoderConfig, terminated: bool) -> Episode {
    let mut values = |n: usize| (0..n).map(|_| stream.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    Episode { states: values((t + 1) * c.obs_dim), actions: values(t * c.act_dim), rewards: values(t), terminated }
}

/// A batch from a buffer with an H-step episode (its rollout targets run past the end) and longer ones.
fn tiny_batch(c: &EncoderConfig, seed: u64) -> TrajectoryBatch {
    let mut stream = HostStream::new(seed, "test.encoder.data");
    let mut buf = TrajectoryBuffer::new(c.obs_dim, c.act_dim, 10);
    for (t, terminated) in [(3, true), (9, false), (4, true)] {
        buf.push(random_episode(&mut stream, t, c, terminated)).unwrap();
    }
    buf.sample(&mut stream, c.batch, c.windows, (c.context, c.horizon)).unwrap()
}

// -------------------------------------------------------------------------------------------------
// f64 reference of the loss, written from SPEC §7.1–§7.3 and the Decisions
// -------------------------------------------------------------------------------------------------

/// Layer shapes of the encoder (c_in, c_out, kernel, relu) and decoder (d_in, d_out, relu), read
/// from the model; the parameters come as one flat vector in `ContextEncoder::params` order.
struct Shapes {
    conv: Vec<(usize, usize, usize, bool)>,
    dense: Vec<(usize, usize, bool)>,
}

fn shapes(enc: &ContextEncoder) -> Shapes {
    Shapes {
        conv: enc.encoder.layers.iter().map(|l| (l.c_in, l.c_out, l.kernel, l.act == Activation::Relu)).collect(),
        dense: enc.decoder.layers.iter().map(|l| (l.d_in, l.d_out, l.act == Activation::Relu)).collect(),
    }
}

fn read_params(dev: &mut Device, enc: &ContextEncoder, grads: bool) -> Vec<f64> {
    let tensors: Vec<_> = enc.params().map(|p| if grads { p.grad().unwrap() } else { p.value }).collect();
    tensors.into_iter().flat_map(|t| dev.read(t).unwrap()).map(f64::from).collect()
}

/// A dense layer's (weight (I, O), bias (O)).
type Dense<'a> = (&'a [f64], &'a [f64]);

/// Splits the flat parameters: conv weights (C_out, C_in, K), then the dense layers.
fn split<'a>(s: &Shapes, mut p: &'a [f64]) -> (Vec<&'a [f64]>, Vec<Dense<'a>>) {
    let mut take = |n: usize| {
        let (head, rest) = p.split_at(n);
        p = rest;
        head
    };
    let conv = s.conv.iter().map(|&(ci, co, k, _)| take(co * ci * k)).collect();
    let dense = s.dense.iter().map(|&(i, o, _)| (take(i * o), take(o))).collect();
    (conv, dense)
}

fn latent(s: &Shapes, conv: &[&[f64]], c: &EncoderConfig, states: &[f64], actions: &[f64]) -> Vec<f64> {
    let (o, a, h) = (c.obs_dim, c.act_dim, c.context);
    // Tokens s_0, a_0, s_1, a_1, … each embedded by its own bias-free linear map.
    let mut x: Vec<Vec<f64>> = vec![vec![0.0; 2 * h]; o + a]; // [channel][position]
    for t in 0..h {
        for j in 0..o {
            x[j][2 * t] = states[t * o + j];
        }
        for j in 0..a {
            x[o + j][2 * t + 1] = actions[t * a + j];
        }
    }
    for (&(ci, co, k, relu), w) in s.conv.iter().zip(conv) {
        let len = x[0].len() - k + 1;
        x = (0..co)
            .map(|oc| {
                (0..len)
                    .map(|l| {
                        let v: f64 = (0..ci)
                            .flat_map(|i| (0..k).map(move |kk| (i, kk)))
                            .map(|(i, kk)| x[i][l + kk] * w[(oc * ci + i) * k + kk])
                            .sum();
                        if relu { v.max(0.0) } else { v }
                    })
                    .collect()
            })
            .collect();
    }
    x.into_iter().map(|channel| channel[0]).collect()
}

fn decode(s: &Shapes, dense: &[Dense<'_>], input: &[f64]) -> Vec<f64> {
    let mut x = input.to_vec();
    for (&(i, o, relu), (w, b)) in s.dense.iter().zip(dense) {
        x = (0..o)
            .map(|j| {
                let v = b[j] + (0..i).map(|k| x[k] * w[k * o + j]).sum::<f64>();
                if relu { v.max(0.0) } else { v }
            })
            .collect();
    }
    x
}

/// (one-step, rollout, consistency, total) at parameters `p` with n* = `window`.
fn reference_loss(s: &Shapes, p: &[f64], c: &EncoderConfig, batch: &TrajectoryBatch, window: usize) -> [f64; 4] {
    let (conv, dense) = split(s, p);
    let (o, a, h, rows, n) = (c.obs_dim, c.act_dim, c.context, c.window_rows(), c.windows);
    let f = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
    let (states, actions, mask) = (f(&batch.states), f(&batch.actions), f(&batch.state_mask));
    let (mu, sigma) = (f(&DELTA_MEAN), f(&DELTA_STD));
    let windows = c.batch * n;
    let z: Vec<Vec<f64>> = (0..windows)
        .map(|w| latent(s, &conv, c, &states[w * rows * o..][..h * o], &actions[w * rows * a..][..h * a]))
        .collect();
    let normalised = |s0: &[f64], s1: &[f64]| (0..o).map(|j| (s1[j] - s0[j] - mu[j]) / sigma[j]).collect::<Vec<_>>();
    let mse = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| (p - q) * (p - q)).sum::<f64>() / o as f64;

    let tr = &batch.transitions;
    let one_step = (0..c.batch)
        .map(|i| {
            let (st, next) = (f(&tr.obs[i * o..][..o]), f(&tr.next_obs[i * o..][..o]));
            let input: Vec<f64> =
                st.iter().copied().chain(f(&tr.action[i * a..][..a])).chain(z[i * n + window].clone()).collect();
            mse(&decode(s, &dense, &input), &normalised(&st, &next))
        })
        .sum::<f64>()
        / c.batch as f64;

    // Step k's error counts only where its target row H + k is real, averaged over those windows.
    let mut step_err = vec![vec![0.0; windows]; c.horizon];
    for (w, zw) in z.iter().enumerate() {
        let row = |r: usize| &states[(w * rows + r) * o..][..o];
        let mut s_hat = row(h - 1).to_vec();
        for (k, err) in step_err.iter_mut().enumerate() {
            let act = &actions[(w * rows + h - 1 + k) * a..][..a];
            let input: Vec<f64> = s_hat.iter().chain(act).chain(zw).copied().collect();
            let pred = decode(s, &dense, &input);
            err[w] = mse(&pred, &normalised(row(h - 1 + k), row(h + k)));
            s_hat = (0..o).map(|j| sigma[j] * pred[j] + mu[j] + s_hat[j]).collect();
        }
    }
    let rollout: f64 = step_err
        .iter()
        .enumerate()
        .map(|(k, err)| {
            let m: Vec<f64> = (0..windows).map(|w| mask[w * rows + h + k]).collect();
            let real = m.iter().sum::<f64>();
            let masked: f64 = err.iter().zip(&m).map(|(e, m)| e * m).sum();
            f64::from(c.rollout_discount).powi(k as i32) * if real > 0.0 { masked / real } else { 0.0 }
        })
        .sum();

    let consistency = -(0..c.batch)
        .map(|b| {
            let unit: Vec<Vec<f64>> = (0..n)
                .map(|i| {
                    let zi = &z[b * n + i];
                    let norm = zi.iter().map(|v| v * v).sum::<f64>().sqrt();
                    zi.iter().map(|v| v / norm).collect()
                })
                .collect();
            (0..n)
                .flat_map(|i| (0..n).map(move |j| (i, j)))
                .filter(|(i, j)| i != j)
                .map(|(i, j)| unit[i].iter().zip(&unit[j]).map(|(x, y)| x * y).sum::<f64>())
                .sum::<f64>()
        })
        .sum::<f64>()
        / ((n - 1) as f64 * c.batch as f64);
    let total = one_step + rollout + f64::from(c.consistency_weight) * consistency;
    [one_step, rollout, consistency, total]
}

fn metrics_vec(dev: &mut Device, enc: &ContextEncoder) -> Vec<f64> {
    let m = enc.metrics(dev).unwrap();
    [m.one_step, m.rollout, m.consistency, m.total].into_iter().map(f64::from).collect()
}

// -------------------------------------------------------------------------------------------------
// Tests
// -------------------------------------------------------------------------------------------------

#[test]
fn update_loss_and_gradients_match_the_f64_reference_and_its_central_differences() {
    let c = tiny_config();
    let batch = tiny_batch(&c, 1);
    let rows = c.window_rows();
    let padded = (0..c.batch * c.windows).filter(|w| batch.state_mask[w * rows + c.context + c.horizon - 1] == 0.0);
    assert!(padded.count() > 0, "the batch should have windows whose rollout targets run past the episode");

    let mut dev = device(DeviceChoice::Cpu);
    let mut enc = encoder(&mut dev, c.clone());
    let s = shapes(&enc);
    let window = enc.window_stream.clone().choose_index(c.windows);
    let before = read_params(&mut dev, &enc, false);
    enc.update(&mut dev, &batch).unwrap();

    let want = reference_loss(&s, &before, &c, &batch, window);
    assert_close("loss terms", &metrics_vec(&mut dev, &enc), &want, 2e-5, 2e-4);
    let fd = finite_difference(|p| reference_loss(&s, p, &c, &batch, window)[3], &before);
    let grads = read_params(&mut dev, &enc, true);
    assert_close("gradients", &grads, &fd, 1e-4, 1e-3);
    // Every parameter tensor gets a gradient (nothing is cut off the graph).
    let mut offset = 0;
    for p in enc.params() {
        let part = &grads[offset..offset + p.len()];
        assert!(part.iter().any(|&g| g != 0.0), "{} has an all-zero gradient", p.name);
        offset += p.len();
    }

    // Adam's first step moves each parameter by about lr against its gradient's sign.
    let after = read_params(&mut dev, &enc, false);
    for ((b, a), g) in before.iter().zip(&after).zip(&grads) {
        if g.abs() > 1e-6 {
            let moved = (a - b) * -g.signum();
            assert!((moved - f64::from(c.lr)).abs() < 0.02 * f64::from(c.lr), "Adam step {moved} for gradient {g}");
        }
    }
}

#[test]
fn padded_rollout_targets_do_not_change_the_loss_and_real_ones_do() {
    let c = tiny_config();
    let batch = tiny_batch(&c, 1);
    let (rows, o, a, h) = (c.window_rows(), c.obs_dim, c.act_dim, c.context);
    let loss = |batch: &TrajectoryBatch| {
        let mut dev = device(DeviceChoice::Cpu);
        let mut enc = encoder(&mut dev, c.clone());
        enc.update(&mut dev, batch).unwrap();
        enc.metrics(&mut dev).unwrap()
    };
    let base = loss(&batch);
    // Rows past the context that are padding: overwrite them with junk (the context itself is the
    // encoder's input, which ignores masks by design).
    let mut junk = batch.clone();
    let mut changed = 0;
    for w in 0..c.batch * c.windows {
        for r in h..rows {
            if batch.state_mask[w * rows + r] == 0.0 {
                junk.states[(w * rows + r) * o..][..o].fill(7.5);
                changed += 1;
            }
            if batch.action_mask[w * rows + r] == 0.0 {
                junk.actions[(w * rows + r) * a..][..a].fill(-3.0);
            }
        }
    }
    assert!(changed > 0, "the batch should have padded rollout targets");
    assert_eq!(loss(&junk), base, "padding entered the loss");
    // A real rollout target does count.
    let real = (0..c.batch * c.windows).find(|w| batch.state_mask[w * rows + h] == 1.0).expect("a real target");
    let mut moved = batch.clone();
    moved.states[(real * rows + h) * o] += 0.5;
    assert_ne!(loss(&moved).rollout, base.rollout, "a real target should change the rollout loss");
}

#[test]
fn identical_windows_give_consistency_minus_n() {
    // Episodes of exactly H steps: every window starts at 0, so an item's N windows (and latents) coincide.
    let c = EncoderConfig { windows: 3, ..tiny_config() };
    let mut stream = HostStream::new(5, "test.encoder.same");
    let mut buf = TrajectoryBuffer::new(c.obs_dim, c.act_dim, 10);
    for _ in 0..4 {
        buf.push(random_episode(&mut stream, c.context, &c, false)).unwrap();
    }
    let batch = buf.sample(&mut stream, c.batch, c.windows, (c.context, c.horizon)).unwrap();
    assert!(batch.starts.iter().all(|&s| s == 0), "starts {:?}", batch.starts);
    let mut dev = device(DeviceChoice::Cpu);
    let mut enc = encoder(&mut dev, c.clone());
    enc.update(&mut dev, &batch).unwrap();
    let m = enc.metrics(&mut dev).unwrap();
    assert!((m.consistency + c.windows as f32).abs() < 1e-5, "consistency {} for N = {}", m.consistency, c.windows);
}

#[test]
fn latents_are_per_window_and_their_group_means() {
    let c = tiny_config();
    let batch = tiny_batch(&c, 2);
    let mut dev = device(DeviceChoice::Cpu);
    let mut enc = encoder(&mut dev, c.clone());
    let s = shapes(&enc);
    let p = read_params(&mut dev, &enc, false);
    let (conv, _) = split(&s, &p);
    let (h, o, a, rows) = (c.context, c.obs_dim, c.act_dim, c.window_rows());
    let f = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
    let windows = c.batch * c.windows;
    let want: Vec<Vec<f64>> = (0..windows)
        .map(|w| {
            latent(
                &s,
                &conv,
                &c,
                &f(&batch.states[w * rows * o..][..h * o]),
                &f(&batch.actions[w * rows * a..][..h * a]),
            )
        })
        .collect();
    let means: Vec<f64> = (0..c.batch)
        .flat_map(|b| {
            let want = &want;
            (0..c.latent_dim)
                .map(move |j| (0..c.windows).map(|n| want[b * c.windows + n][j]).sum::<f64>() / c.windows as f64)
        })
        .collect();
    let got = enc.mean_latents(&mut dev, &batch).unwrap();
    assert_close("mean latents", &f(&got), &means, 2e-5, 2e-4);
    // One window at a time, as when acting.
    let states = &batch.states[rows * o..][..h * o];
    let actions = &batch.actions[rows * a..][..h * a];
    let one = enc.latents(&mut dev, states, actions, 1).unwrap();
    assert_close("window latent", &f(&one), &want[1], 2e-5, 2e-4);
    assert!(enc.latents(&mut dev, states, &actions[1..], 1).is_err(), "mismatched windows should be rejected");
}

#[test]
fn encoder_update_agrees_on_cpu_and_software() {
    let c = tiny_config();
    let batch = tiny_batch(&c, 3);
    let run = |choice| {
        let mut dev = device(choice);
        let mut enc = encoder(&mut dev, c.clone());
        enc.update(&mut dev, &batch).unwrap();
        enc.update(&mut dev, &batch).unwrap();
        (metrics_vec(&mut dev, &enc), read_params(&mut dev, &enc, false), read_params(&mut dev, &enc, true))
    };
    let (cpu_m, cpu_p, cpu_g) = run(DeviceChoice::Cpu);
    let (sw_m, sw_p, sw_g) = run(crate::wgpu_choice());
    assert_close("metrics", &sw_m, &cpu_m, 1e-5, 1e-4);
    assert_close("params", &sw_p, &cpu_p, 1e-6, 1e-5);
    assert_close("gradients", &sw_g, &cpu_g, 1e-5, 1e-3);
}

#[test]
fn malformed_inputs_are_rejected() {
    let c = tiny_config();
    let mut dev = device(DeviceChoice::Cpu);
    assert!(ContextEncoder::new(&mut dev, "bad", c.clone(), vec![0.0; 2], vec![1.0; 3], 0).is_err());
    assert!(ContextEncoder::new(&mut dev, "bad", c.clone(), vec![0.0; 3], vec![1.0, 0.0, 1.0], 0).is_err());
    assert!(
        ContextEncoder::new(&mut dev, "bad", EncoderConfig { windows: 1, ..c.clone() }, vec![0.0; 3], vec![1.0; 3], 0)
            .is_err()
    );
    let mut enc = encoder(&mut dev, c.clone());
    let other = tiny_batch(&EncoderConfig { batch: 2, ..c }, 1);
    let stream = enc.window_stream.clone();
    assert!(enc.update(&mut dev, &other).is_err(), "a batch of the wrong size should be rejected");
    assert_eq!(enc.window_stream, stream, "a rejected batch should not draw n*");
}

#[test]
fn default_sizes_update_on_hopper_dimensions() {
    // SPEC sizes: H 10, K 5, N 4, B 64, width 16, kernels 4, 2, 1 (head spans 16 positions), latent 8.
    let c = EncoderConfig::new(11, 3);
    let mut stream = HostStream::new(9, "test.encoder.default");
    let mut buf = TrajectoryBuffer::new(c.obs_dim, c.act_dim, TrajectoryBuffer::DEFAULT_CAPACITY);
    for t in [12, 40, 100] {
        buf.push(random_episode(&mut stream, t, &c, t == 12)).unwrap();
    }
    let batch = buf.sample(&mut stream, c.batch, c.windows, (c.context, c.horizon)).unwrap();
    let mut dev = device(DeviceChoice::Cpu);
    let mut enc = ContextEncoder::new(&mut dev, "enc", c.clone(), vec![0.0; 11], vec![1.0; 11], SEED).unwrap();
    let head = enc.encoder.layers.last().unwrap();
    assert_eq!((head.c_in, head.c_out, head.kernel), (16, 8, 16), "Linear(256 → 8) on the flatten");
    let latents = enc.mean_latents(&mut dev, &batch).unwrap();
    assert_eq!(latents.len(), c.batch * c.latent_dim);
    enc.update(&mut dev, &batch).unwrap();
    let m = enc.metrics(&mut dev).unwrap();
    assert!([m.one_step, m.rollout, m.consistency, m.total].iter().all(|v| v.is_finite()), "{m:?}");
    assert!(
        m.consistency >= -(c.windows as f32) - 1e-4
            && m.consistency <= c.windows as f32 / (c.windows as f32 - 1.0) + 1e-4
    );
}

// -------------------------------------------------------------------------------------------------
// Learning: the latent comes to encode the pendulum's mass
// -------------------------------------------------------------------------------------------------

/// Mass ratios of the probe's episodes, evenly spaced in log.
const PROBE_MASSES: [f64; 5] = [0.25, 0.5, 1.0, 2.0, 4.0];

/// `episodes` pendulum episodes of at most 60 steps, each under a mass ratio drawn from
/// [`PROBE_MASSES`], with that ratio. The policy balances the pole (a PD rule on its angle) with
/// uniform noise on top, so episodes last and the actions vary: how the cart answers them shows the mass.
fn pendulum_episodes(seed: u64, episodes: usize) -> Vec<(Episode, f64)> {
    let task = Task::InvertedPendulum;
    let perturbation = PerturbationSpec { mass: Ratio::Choice(PROBE_MASSES.to_vec()), ..PerturbationSpec::nominal() };
    let mut env = Env::new(task, &EnvConfig { perturbation, ..EnvConfig::default() }, seed, 0).unwrap();
    let mut noise = HostStream::new(seed, "test.encoder.probe.policy");
    let mut next = vec![0.0; task.obs_dim()];
    (0..episodes)
        .map(|_| {
            let mut obs = env.reset().to_vec();
            let mut e = Episode { states: f32s(&obs), actions: Vec::new(), rewards: Vec::new(), terminated: false };
            for _ in 0..60 {
                let action = (3.0 * obs[1] + 0.5 * obs[3] + f64::from(noise.uniform(-1.0, 1.0))).clamp(-1.0, 1.0);
                let info = env.step_into(&[action], &mut next).unwrap();
                e.actions.push(action as f32);
                e.rewards.push(info.reward as f32);
                e.states.extend(f32s(&next));
                obs.copy_from_slice(&next);
                if info.terminated || info.truncated {
                    e.terminated = info.terminated;
                    break;
                }
            }
            (e, env.perturbation().mass)
        })
        .collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// R² on the rows not in `fit` of the least-squares line (with intercept) fitted on the rows in `fit`.
fn linear_probe_r2(x: &[Vec<f64>], y: &[f64], fit: &[bool]) -> f64 {
    let d = x[0].len() + 1;
    let features = |i: usize| std::iter::once(1.0).chain(x[i].iter().copied()).collect::<Vec<f64>>();
    // Normal equations (with a 1e-9 ridge against collinear latents), by Gauss-Jordan elimination.
    let (mut a, mut b) = (vec![vec![0.0; d]; d], vec![0.0; d]);
    for i in (0..x.len()).filter(|&i| fit[i]) {
        let f = features(i);
        for p in 0..d {
            b[p] += f[p] * y[i];
            for q in 0..d {
                a[p][q] += f[p] * f[q];
            }
        }
    }
    for (p, row) in a.iter_mut().enumerate().skip(1) {
        row[p] += 1e-9;
    }
    for c in 0..d {
        let pivot = (c..d).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs())).expect("rows left");
        a.swap(c, pivot);
        b.swap(c, pivot);
        for r in (0..d).filter(|&r| r != c) {
            let m = a[r][c] / a[c][c];
            let pivot_row = a[c].clone();
            a[r].iter_mut().zip(&pivot_row).for_each(|(v, p)| *v -= m * p);
            b[r] -= m * b[c];
        }
    }
    let beta: Vec<f64> = (0..d).map(|i| b[i] / a[i][i]).collect();
    let held: Vec<usize> = (0..x.len()).filter(|&i| !fit[i]).collect();
    let mean = held.iter().map(|&i| y[i]).sum::<f64>() / held.len() as f64;
    let predict = |i: usize| features(i).iter().zip(&beta).map(|(f, w)| f * w).sum::<f64>();
    let residual: f64 = held.iter().map(|&i| (y[i] - predict(i)).powi(2)).sum();
    let total: f64 = held.iter().map(|&i| (y[i] - mean).powi(2)).sum();
    1.0 - residual / total
}

/// (untrained, trained) R² of a linear probe of the log mass ratio on the latents of held-out windows:
/// an encoder (H 8, K 3, B 32, decoder [64, 64], lr 1e-3) trained for 2000 updates on 120 episodes,
/// probed on the windows (every other start) of 40 other episodes, fitted on half of those episodes'
/// windows and scored on the other half's.
fn mass_probe(seed: u64) -> (f64, f64) {
    let c = EncoderConfig {
        context: 8,
        horizon: 3,
        batch: 32,
        decoder_hidden: vec![64, 64],
        lr: 1e-3,
        ..EncoderConfig::new(4, 1)
    };
    let (o, h) = (c.obs_dim, c.context);
    let mut buf = TrajectoryBuffer::new(o, c.act_dim, TrajectoryBuffer::DEFAULT_CAPACITY);
    let mut deltas = Vec::new();
    for (e, _) in pendulum_episodes(seed, 120) {
        deltas.extend(e.states.windows(2 * o).step_by(o).flat_map(|pair| (0..o).map(move |j| pair[o + j] - pair[j])));
        buf.push(e).unwrap();
    }
    let stats = Scaler::fit_unbiased(&deltas, o);
    let (mut states, mut actions, mut log_mass, mut fit) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (k, (e, mass)) in pendulum_episodes(seed + 1, 40).iter().enumerate().filter(|(_, (e, _))| e.len() >= h) {
        for start in (0..=e.len() - h).step_by(2) {
            states.extend_from_slice(&e.states[start * o..(start + h) * o]);
            actions.extend_from_slice(&e.actions[start..start + h]);
            log_mass.push(mass.ln());
            fit.push(k % 2 == 0);
        }
    }
    let mut dev = device(DeviceChoice::Cpu);
    let mut enc = ContextEncoder::new(&mut dev, "enc", c.clone(), stats.mean, stats.std, seed).unwrap();
    let probe = |enc: &mut ContextEncoder, dev: &mut Device| {
        let z = enc.latents(dev, &states, &actions, 1).unwrap();
        let x: Vec<Vec<f64>> = z.chunks(c.latent_dim).map(|r| r.iter().map(|&v| f64::from(v)).collect()).collect();
        linear_probe_r2(&x, &log_mass, &fit)
    };
    let untrained = probe(&mut enc, &mut dev);
    let mut items = HostStream::new(seed, "test.encoder.probe.items");
    for _ in 0..2000 {
        let batch = buf.sample(&mut items, c.batch, c.windows, (c.context, c.horizon)).expect("long episodes");
        enc.update(&mut dev, &batch).unwrap();
    }
    (untrained, probe(&mut enc, &mut dev))
}

#[test]
fn training_makes_the_latent_predict_the_mass_ratio_which_an_untrained_one_does_far_less() {
    // Seeds 0–11 gave R² 0.60–0.92 trained and −0.21–0.55 untrained, the trained one higher by 0.25–0.97
    // (seed 0: 0.771 and 0.291).
    let (untrained, trained) = mass_probe(0);
    assert!(trained >= 0.45, "trained encoder: probe R² {trained:.3} (untrained {untrained:.3})");
    assert!(trained - untrained >= 0.15, "trained R² {trained:.3} should clearly beat the untrained {untrained:.3}");
}
