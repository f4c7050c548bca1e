//! ReLCE's online phase: the residual agent's training minibatch against an f64 reference (the
//! reconstructed residual action, the [s, a_off, z̄] states with the encoder's pre-step latents),
//! what its update trains and what it must leave alone, acting, the context window, cpu vs the
//! software adapter, and `relce-gpu relce` end to end (step-0 baseline, evaluations, logs, an exact
//! resume from a mid-run checkpoint, a missing offline run).

use std::path::{Path, PathBuf};

use relce_gpu::algo::relce::encoder::{ContextEncoder, EncoderConfig};
use relce_gpu::algo::relce::residual::{ResidualAgent, ResidualConfig};
use relce_gpu::algo::relce::trajectory::{Episode, TrajectoryBatch, TrajectoryBuffer};
use relce_gpu::algo::relce::{Context, Interaction};
use relce_gpu::algo::sac::{Acting, SacConfig};
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice, Tensor};
use relce_gpu::env::{Env, EnvConfig, Task};
use relce_gpu::nn::Param;

use super::{HostLayer, HostMlp, assert_close};
use crate::runs::{assert_exit, assert_same_bytes, bin, scratch, stderr};

const SEED: u64 = 21;
const OBS: usize = 3;
const ACT: usize = 2;
/// w away from the default 0.75, so a hard-coded weight anywhere shows.
const W: f32 = 0.6;
const DELTA_MEAN: [f32; OBS] = [0.1, -0.2, 0.05];
const DELTA_STD: [f32; OBS] = [0.5, 1.5, 0.8];

fn device(choice: DeviceChoice) -> Device {
    Device::new(choice).unwrap_or_else(|e| panic!("cannot open {choice:?} device: {e}"))
}

/// obs 3, act 2, H 3, K 2, N 2, B 5, latent 4, token width 4, decoder [6, 5].
fn encoder_config() -> EncoderConfig {
    EncoderConfig {
        context: 3,
        horizon: 2,
        windows: 2,
        batch: 5,
        token_width: 4,
        latent_dim: 4,
        decoder_hidden: vec![6, 5],
        ..EncoderConfig::new(OBS, ACT)
    }
}

/// An offline actor of zeros (hidden [7, 6]), a fresh encoder and residual SAC (hidden [8, 8]), w = 0.6,
/// for the dimensions of `c` (the Δs statistics repeat [`DELTA_MEAN`] and [`DELTA_STD`]).
fn agent(dev: &mut Device, c: &EncoderConfig) -> ResidualAgent {
    let (o, a) = (c.obs_dim, c.act_dim);
    let mut offline_config = SacConfig::new(o, a);
    offline_config.hidden = vec![7, 6];
    let offline = ResidualAgent::offline_actor(dev, &offline_config).unwrap();
    let stats = |v: &[f32]| v.iter().cycle().take(o).copied().collect::<Vec<f32>>();
    let encoder = ContextEncoder::new(dev, "encoder", c.clone(), stats(&DELTA_MEAN), stats(&DELTA_STD), SEED).unwrap();
    let config = ResidualConfig { hidden: vec![8, 8], offline_weight: W, ..ResidualConfig::default() };
    ResidualAgent::new(dev, config, offline, encoder, SEED).unwrap()
}

fn random_episode(stream: &mut HostStream, t: usize, (o, a): (usize, usize), terminated: bool) -> Episode {
    let mut values = |n: usize| (0..n).map(|_| stream.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    Episode { states: values((t + 1) * o), actions: values(t * a), rewards: values(t), terminated }
}

/// A batch from a buffer of four random episodes, two of them H = 3 or 4 steps long and terminated
/// (so terminal transitions are likely), two longer ones.
fn trajectory_batch(c: &EncoderConfig, seed: u64) -> TrajectoryBatch {
    let mut stream = HostStream::new(seed, "test.relce.data");
    let dims = (c.obs_dim, c.act_dim);
    let mut buf = TrajectoryBuffer::new(dims.0, dims.1, 10);
    for (t, terminated) in [(3, true), (7, false), (4, true), (5, false)] {
        buf.push(random_episode(&mut stream, t, dims, terminated)).unwrap();
    }
    buf.sample(&mut stream, c.batch, c.windows, (c.context, c.horizon)).unwrap()
}

fn read64(dev: &mut Device, t: Tensor) -> Vec<f64> {
    dev.read(t).unwrap().into_iter().map(f64::from).collect()
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// Every value of `params`, tensor by tensor, bit for bit.
fn read_params<'a>(dev: &mut Device, params: impl Iterator<Item = &'a Param>) -> Vec<(String, Vec<f32>)> {
    let tensors: Vec<(String, Tensor)> = params.map(|p| (p.name.clone(), p.value)).collect();
    tensors.into_iter().map(|(name, t)| (name, dev.read(t).unwrap())).collect()
}

/// One row through an MLP's host layers: ReLU after every layer but the last.
fn forward(layers: &[HostLayer], x: &[f64]) -> Vec<f64> {
    let mut h = x.to_vec();
    for (k, (w, b, i, o)) in layers.iter().enumerate() {
        let last = k + 1 == layers.len();
        h = (0..*o)
            .map(|n| {
                let z = b[n] + (0..*i).map(|m| h[m] * w[m * o + n]).sum::<f64>();
                if last { z } else { z.max(0.0) }
            })
            .collect();
    }
    h
}

/// A tanh-Gaussian actor's deterministic action tanh(mean) (the head is [mean | log-std]).
fn mean_action(layers: &[HostLayer], x: &[f64]) -> Vec<f64> {
    let head = forward(layers, x);
    head[..head.len() / 2].iter().map(|m| m.tanh()).collect()
}

fn max_abs_diff(x: &[f64], y: &[f64]) -> f64 {
    x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max)
}

// -------------------------------------------------------------------------------------------------
// The residual agent
// -------------------------------------------------------------------------------------------------

#[test]
fn update_minibatch_reconstructs_the_residual_action_and_uses_pre_step_mean_latents() {
    // A large encoder step, so latents before and after it are far apart.
    let c = EncoderConfig { lr: 1e-2, ..encoder_config() };
    let batch = trajectory_batch(&c, 2);
    let tr = &batch.transitions;
    assert!(
        tr.terminated.contains(&1.0) && tr.terminated.contains(&0.0),
        "the batch should mix terminal and non-terminal transitions: {:?}",
        tr.terminated
    );
    let mut dev = device(DeviceChoice::Cpu);
    let mut agent = agent(&mut dev, &c);
    let z_before = f64s(&agent.encoder.mean_latents(&mut dev, &batch).unwrap());
    let offline = super::read_layers(&mut dev, &agent.offline.mlp);
    agent.update(&mut dev, &batch).unwrap();
    let z_after = f64s(&agent.encoder.mean_latents(&mut dev, &batch).unwrap());
    assert!(max_abs_diff(&z_before, &z_after) > 1e-3, "the encoder step should move the latents");

    let mb = agent.minibatch().clone();
    let (obs, next_obs, action) =
        (read64(&mut dev, mb.obs), read64(&mut dev, mb.next_obs), read64(&mut dev, mb.action));
    let (l, w) = (c.latent_dim, f64::from(W));
    let d = OBS + ACT + l;
    assert_eq!((obs.len(), next_obs.len(), action.len()), (c.batch * d, c.batch * d, c.batch * ACT));
    for i in 0..c.batch {
        let s = f64s(&tr.obs[i * OBS..][..OBS]);
        let a = f64s(&tr.action[i * ACT..][..ACT]);
        let s_next = f64s(&tr.next_obs[i * OBS..][..OBS]);
        let z = &z_before[i * l..][..l];
        let (a_off, a_off_next) = (mean_action(&offline, &s), mean_action(&offline, &s_next));
        for (name, row, state, off) in [("state", &obs, &s, &a_off), ("next state", &next_obs, &s_next, &a_off_next)] {
            let row = &row[i * d..][..d];
            assert_eq!(&row[..OBS], &state[..], "item {i}: {name}'s s columns");
            assert_close(&format!("item {i}: {name}'s a_off columns"), &row[OBS..OBS + ACT], off, 1e-6, 1e-5);
            assert_close(&format!("item {i}: {name}'s z̄ columns (pre-step)"), &row[OBS + ACT..], z, 1e-6, 1e-5);
        }
        let a_res = &action[i * ACT..][..ACT];
        let want: Vec<f64> = (0..ACT).map(|j| (a[j] - w * a_off[j]) / (1.0 - w)).collect();
        assert_close(&format!("item {i}: a_res = (a − w·a_off)/(1 − w)"), a_res, &want, 1e-5, 1e-5);
        let mixed: Vec<f64> = (0..ACT).map(|j| w * a_off[j] + (1.0 - w) * a_res[j]).collect();
        assert_close(&format!("item {i}: w·a_off + (1 − w)·a_res = a"), &mixed, &a, 1e-5, 0.0);
    }
    assert_eq!(dev.read(mb.reward).unwrap(), tr.reward, "rewards pass through");
    assert_eq!(dev.read(mb.terminated).unwrap(), tr.terminated, "terminated flags pass through");
    let m = agent.metrics(&mut dev).unwrap();
    assert!([m.critic_loss, m.actor_loss, m.alpha, m.q].iter().all(|v| v.is_finite()), "{m:?}");
}

/// Names of the tensors whose values differ between two reads of the same parameters.
fn moved(before: &[(String, Vec<f32>)], after: &[(String, Vec<f32>)]) -> Vec<String> {
    before.iter().zip(after).filter(|(b, a)| b.1 != a.1).map(|(b, _)| b.0.clone()).collect()
}

fn names(params: &[(String, Vec<f32>)]) -> Vec<String> {
    params.iter().map(|p| p.0.clone()).collect()
}

#[test]
fn updates_never_touch_the_offline_actor_and_train_the_encoder_only_through_its_own_loss() {
    let c = encoder_config();
    let batches = [trajectory_batch(&c, 2), trajectory_batch(&c, 3), trajectory_batch(&c, 4)];
    let mut dev = device(DeviceChoice::Cpu);
    let mut a = agent(&mut dev, &c);
    let offline_before = read_params(&mut dev, a.offline.mlp.params());
    let encoder_before = read_params(&mut dev, a.encoder.params());
    let residual_before = read_params(&mut dev, a.nets.params());
    for b in &batches {
        a.update(&mut dev, b).unwrap();
    }
    assert!(read_params(&mut dev, a.offline.mlp.params()) == offline_before, "the offline actor changed");
    // Frozen: no gradient or Adam moments are allocated for it (nor for the Polyak targets).
    let targets = a.nets.critic.target.params();
    assert!(a.offline.mlp.params().chain(targets).all(|p| p.slots.is_none()), "frozen parameters with slots");
    let encoder_after = read_params(&mut dev, a.encoder.params());
    assert_eq!(moved(&encoder_before, &encoder_after), names(&encoder_before), "every encoder tensor should move");
    let residual_after = read_params(&mut dev, a.nets.params());
    assert_eq!(moved(&residual_before, &residual_after), names(&residual_before), "every residual tensor should move");

    // The encoder inside the joint program ends exactly where the encoder alone does on the same
    // batches: the residual SAC losses contribute nothing to its parameters.
    let mut alone =
        ContextEncoder::new(&mut dev, "encoder", c.clone(), DELTA_MEAN.to_vec(), DELTA_STD.to_vec(), SEED).unwrap();
    for b in &batches {
        alone.update(&mut dev, b).unwrap();
    }
    assert!(read_params(&mut dev, alone.params()) == encoder_after, "the joint update moved the encoder differently");
}

#[test]
fn with_an_encoder_lr_of_0_the_encoder_stays_put_while_the_residual_nets_move() {
    let c = EncoderConfig { lr: 0.0, ..encoder_config() };
    let mut dev = device(DeviceChoice::Cpu);
    let mut a = agent(&mut dev, &c);
    let encoder_before = read_params(&mut dev, a.encoder.params());
    let residual_before = read_params(&mut dev, a.nets.params());
    for seed in [2, 3, 4] {
        a.update(&mut dev, &trajectory_batch(&c, seed)).unwrap();
    }
    assert!(read_params(&mut dev, a.encoder.params()) == encoder_before, "an encoder lr of 0 still changed it");
    let residual_after = read_params(&mut dev, a.nets.params());
    assert_eq!(moved(&residual_before, &residual_after), names(&residual_before), "every residual tensor should move");
}

/// Three rows of observations and their contexts (3 × H states and actions), all different.
fn acting_inputs(c: &EncoderConfig) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut s = HostStream::new(8, "test.relce.act");
    let mut values = |n: usize| (0..n).map(|_| s.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    let rows = 3;
    (values(rows * OBS), values(rows * c.context * OBS), values(rows * c.context * ACT))
}

#[test]
fn acting_returns_the_offline_action_and_the_mix_with_the_residual_one() {
    let c = encoder_config();
    let mut dev = device(DeviceChoice::Cpu);
    let mut agent = agent(&mut dev, &c);
    // Move the residual actor off its initial values first.
    agent.update(&mut dev, &trajectory_batch(&c, 5)).unwrap();
    let (obs, states, actions) = acting_inputs(&c);
    let rows = obs.len() / OBS;
    let out = f64s(&agent.act(&mut dev, &obs, (&states, &actions), true).unwrap());
    assert_eq!(out.len(), rows * 2 * ACT);

    let z = f64s(&agent.encoder.latents(&mut dev, &states, &actions, 1).unwrap());
    let l = c.latent_dim;
    assert!(max_abs_diff(&z[..l], &z[l..2 * l]) > 1e-3, "different contexts should give different latents");
    let offline = super::read_layers(&mut dev, &agent.offline.mlp);
    let residual = super::read_layers(&mut dev, &agent.nets.actor.mlp);
    let w = f64::from(W);
    for r in 0..rows {
        let s = f64s(&obs[r * OBS..][..OBS]);
        let a_off = mean_action(&offline, &s);
        let state: Vec<f64> = s.iter().chain(&a_off).chain(&z[r * l..][..l]).copied().collect();
        let a_res = mean_action(&residual, &state);
        let mixed: Vec<f64> = (0..ACT).map(|j| w * a_off[j] + (1.0 - w) * a_res[j]).collect();
        let row = &out[r * 2 * ACT..][..2 * ACT];
        assert_close(&format!("row {r}: a_off"), &row[..ACT], &a_off, 1e-6, 1e-5);
        assert_close(&format!("row {r}: w·a_off + (1 − w)·tanh(mean)"), &row[ACT..], &mixed, 1e-6, 1e-5);
    }

    // Stochastic acting: a draw per call from the counter, repeatable when the counter is reset.
    let det = agent.act(&mut dev, &obs, (&states, &actions), true).unwrap();
    let counter = dev.read_u32(agent.act_counter).unwrap();
    let first = agent.act(&mut dev, &obs, (&states, &actions), false).unwrap();
    assert_eq!(dev.read_u32(agent.act_counter).unwrap(), vec![counter[0] + 1], "one draw per call");
    let second = agent.act(&mut dev, &obs, (&states, &actions), false).unwrap();
    dev.write_u32(agent.act_counter, &counter).unwrap();
    let again = agent.act(&mut dev, &obs, (&states, &actions), false).unwrap();
    assert_eq!(first, again, "the same counter should give the same draw");
    assert_ne!(first, second, "consecutive draws should differ");
    for (r, (stoch, det)) in first.chunks(2 * ACT).zip(det.chunks(2 * ACT)).enumerate() {
        assert_eq!(stoch[..ACT], det[..ACT], "row {r}: the offline action does not depend on the noise");
        assert!(stoch[ACT..] != det[ACT..], "row {r}: the stochastic mix equals the deterministic one");
        for j in 0..ACT {
            // a_res ∈ [−1, 1] ⇒ |a − w·a_off| ≤ 1 − w.
            let residual_part = f64::from(stoch[ACT + j]) - w * f64::from(stoch[j]);
            assert!(residual_part.abs() <= 1.0 - w + 1e-6, "row {r}: residual part {residual_part} out of range");
        }
    }
    assert!(
        agent.act(&mut dev, &obs, (&states[1..], &actions), true).is_err(),
        "short context states should be rejected"
    );
    assert!(
        agent.act(&mut dev, &obs, (&states, &actions[1..]), true).is_err(),
        "short context actions should be rejected"
    );
}

#[test]
fn context_keeps_the_last_h_pairs_oldest_first_zero_filled_before_h_steps() {
    let dims = (2, 1);
    let mut c = Context::new(3);
    let window = |c: &Context| {
        let (mut s, mut a) = (Vec::new(), Vec::new());
        c.extend_into(dims, &mut s, &mut a);
        (s, a)
    };
    assert!(c.is_empty());
    assert_eq!(window(&c), (vec![0.0; 6], vec![0.0; 3]));
    c.push(&[1.0, 2.0], &[10.0]);
    assert_eq!(window(&c), (vec![0.0, 0.0, 0.0, 0.0, 1.0, 2.0], vec![0.0, 0.0, 10.0]));
    c.push(&[3.0, 4.0], &[20.0]);
    c.push(&[5.0, 6.0], &[30.0]);
    assert_eq!((c.len(), window(&c)), (3, (vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], vec![10.0, 20.0, 30.0])));
    c.push(&[7.0, 8.0], &[40.0]);
    assert_eq!((c.len(), window(&c)), (3, (vec![3.0, 4.0, 5.0, 6.0, 7.0, 8.0], vec![20.0, 30.0, 40.0])));
    // It appends to what the buffers hold (one window per environment, row after row).
    let (mut s, mut a) = (vec![9.0], vec![9.0]);
    c.extend_into(dims, &mut s, &mut a);
    assert_eq!((s.len(), a.len(), s[0], s[1]), (7, 4, 9.0, 3.0));
    c.clear();
    assert!(c.is_empty());
    assert_eq!(window(&c), (vec![0.0; 6], vec![0.0; 3]));
}

#[test]
fn residual_agent_agrees_on_cpu_and_software() {
    let c = encoder_config();
    let batches = [trajectory_batch(&c, 6), trajectory_batch(&c, 7)];
    let (obs, states, actions) = acting_inputs(&c);
    let run = |choice| {
        let mut dev = device(choice);
        let mut a = agent(&mut dev, &c);
        for b in &batches {
            a.update(&mut dev, b).unwrap();
        }
        let e = a.encoder.metrics(&mut dev).unwrap();
        let m = a.metrics(&mut dev).unwrap();
        let metrics = f64s(&[e.one_step, e.rollout, e.consistency, e.total, m.critic_loss, m.actor_loss, m.alpha, m.q]);
        let mb = a.minibatch().clone();
        let batch: Vec<f64> = [mb.obs, mb.action, mb.next_obs].into_iter().flat_map(|t| read64(&mut dev, t)).collect();
        let params: Vec<f64> = read_params(&mut dev, a.params()).into_iter().flat_map(|(_, v)| f64s(&v)).collect();
        let mut acts = a.act(&mut dev, &obs, (&states, &actions), true).unwrap();
        acts.extend(a.act(&mut dev, &obs, (&states, &actions), false).unwrap());
        (metrics, batch, params, f64s(&acts))
    };
    let (cpu_m, cpu_b, cpu_p, cpu_a) = run(DeviceChoice::Cpu);
    let (sw_m, sw_b, sw_p, sw_a) = run(crate::wgpu_choice());
    // The encoder test's tolerances (the observed differences are about 100 times smaller).
    assert_close("metrics", &sw_m, &cpu_m, 1e-5, 1e-4);
    assert_close("minibatch", &sw_b, &cpu_b, 1e-6, 1e-5);
    assert_close("params", &sw_p, &cpu_p, 1e-6, 1e-5);
    assert_close("actions", &sw_a, &cpu_a, 1e-6, 1e-5);
}

/// One episode of `interaction` (at most `cap` steps), stepped as warm-up or not.
fn one_episode(
    dev: &mut Device,
    interaction: &mut Interaction,
    (agent, offline_acting): (&mut ResidualAgent, &mut Acting),
    warmup: bool,
    cap: usize,
) -> Episode {
    interaction.reset();
    for _ in 0..cap {
        let info = interaction.step(dev, agent, offline_acting, warmup).unwrap();
        if info.terminated || info.truncated {
            break;
        }
    }
    interaction.finish()
}

#[test]
fn acting_in_the_job_samples_the_offline_policy_in_warm_up_then_acts_offline_for_h_steps_then_mixes() {
    // The pendulum (obs 4, act 1) under a random offline actor, H = 3.
    let task = Task::InvertedPendulum;
    let c = EncoderConfig { obs_dim: task.obs_dim(), act_dim: task.act_dim(), ..encoder_config() };
    let (o, a, h, l, w) = (c.obs_dim, c.act_dim, c.context, c.latent_dim, f64::from(W));
    let mut dev = device(DeviceChoice::Cpu);
    let mut agent = agent(&mut dev, &c);
    let mut s = HostStream::new(SEED, "test.relce.offline_actor");
    let offline_params: Vec<(Tensor, usize)> = agent.offline.mlp.params().map(|p| (p.value, p.len())).collect();
    for (t, n) in offline_params {
        dev.write(t, &(0..n).map(|_| s.uniform(-0.3, 0.3)).collect::<Vec<f32>>()).unwrap();
    }
    // Move the residual actor off its initial values.
    agent.update(&mut dev, &trajectory_batch(&c, 5)).unwrap();
    let offline = super::read_layers(&mut dev, &agent.offline.mlp);
    let offline_host = HostMlp { layers: offline.clone() };
    let mut offline_acting = Acting::new(&mut dev, "offline.act", SEED, "relce.noise.warmup").unwrap();
    let mut interaction = Interaction::new(Env::new(task, &EnvConfig::default(), SEED, 0).unwrap(), h);
    let state = |e: &Episode, t: usize| f64s(&e.states[t * o..][..o]);
    let action = |e: &Episode, t: usize| f64s(&e.actions[t * a..][..a]);

    // Warm-up: every action is a sample of the offline policy, from its own stream, one draw per step.
    let mut draw = dev.read_u32(offline_acting.counter).unwrap()[0];
    let (mut warm_steps, mut away_from_the_mean) = (0, 0.0f64);
    for _ in 0..4 {
        let warm = one_episode(&mut dev, &mut interaction, (&mut agent, &mut offline_acting), true, 50);
        for t in 0..warm.len() {
            let noise = super::device_normals(SEED, "relce.noise.warmup", draw, a);
            let (want, _) = super::tanh_gaussian(&offline_host.forward(0, &state(&warm, t)), &noise);
            assert_close(&format!("warm-up step {t}: a sample of π_off"), &action(&warm, t), &want, 1e-6, 1e-5);
            let mean = mean_action(&offline, &state(&warm, t));
            away_from_the_mean = away_from_the_mean.max(max_abs_diff(&want, &mean));
            draw += 1;
        }
        warm_steps += warm.len();
    }
    assert!(warm_steps >= 10, "only {warm_steps} warm-up steps");
    assert!(away_from_the_mean > 1e-2, "warm-up actions should be stochastic, not tanh(mean)");

    // Afterwards: episodes long enough to pass H steps; the offline action alone for the first H,
    // then w·a_off + (1 − w)·a_res with a_res sampled at [s, a_off, z(the last H real steps)].
    let mut mixed_steps = 0;
    for _ in 0..20 {
        let draw = dev.read_u32(agent.act_counter).unwrap()[0];
        let e = one_episode(&mut dev, &mut interaction, (&mut agent, &mut offline_acting), false, 50);
        let residual = HostMlp::read(&mut dev, &agent.nets.actor.mlp);
        for t in 0..e.len() {
            let (st, a_off) = (state(&e, t), mean_action(&offline, &state(&e, t)));
            if t < h {
                assert_close(&format!("step {t} < H: the offline action"), &action(&e, t), &a_off, 1e-6, 1e-5);
                continue;
            }
            let z = f64s(
                &agent
                    .encoder
                    .latents(&mut dev, &e.states[(t - h) * o..t * o], &e.actions[(t - h) * a..t * a], 1)
                    .unwrap(),
            );
            let input: Vec<f64> = st.iter().chain(&a_off).chain(&z[..l]).copied().collect();
            // Acting draws once per step, the first H steps included.
            let noise = super::device_normals(SEED, "residual.noise.act", draw + t as u32, a);
            let (a_res, _) = super::tanh_gaussian(&residual.forward(0, &input), &noise);
            let want: Vec<f64> = (0..a).map(|j| w * a_off[j] + (1.0 - w) * a_res[j]).collect();
            assert_close(&format!("step {t} ≥ H: w·a_off + (1 − w)·a_res"), &action(&e, t), &want, 1e-6, 1e-5);
            mixed_steps += 1;
        }
    }
    assert!(mixed_steps >= 10, "only {mixed_steps} steps past H in 20 episodes");
}

// -------------------------------------------------------------------------------------------------
// The job end to end
// -------------------------------------------------------------------------------------------------

/// The pendulum's training mass ratios (SPEC Decisions 4).
const PENDULUM_MASS_RATIOS: [f64; 8] = [0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0];
const TOTAL_STEPS: u64 = 2500;
/// `run.seed` of [`relce_config`].
const RUN_SEED: u64 = 5;

/// Seed 5, H 3 (the pendulum under this offline policy falls within about 6 steps: a longer context
/// would leave the residual idle), B 16, hidden widths 16, 2500 steps, one warm-up episode,
/// evaluations of two episodes every 1000 steps, a checkpoint at the first episode end after every
/// 300 steps, all kept.
pub(super) fn relce_config(dir: &Path, offline_run: &Path) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"relce\"\nseed = {RUN_SEED}\ndevice = \"cpu\"\n\
         log_interval = 100\ncheckpoint_interval = 300\nkeep_last = 100\n\n\
         [offline]\nrun_dir = \"{}\"\n\n\
         [encoder]\ncontext = 3\nhorizon = 2\nkernels = [2, 1]\nbatch = 16\ntoken_width = 4\nlatent_dim = 4\n\
         decoder_hidden = [16]\n\n\
         [residual]\nhidden = [16, 16]\n\n\
         [online]\ntotal_steps = {TOTAL_STEPS}\nwarmup_episodes = 1\neval_every = 1000\neval_episodes = 2\n\
         perturbation = \"random\"\n",
        offline_run.display()
    );
    let path = dir.join("relce.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn relce(config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg("relce").arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

/// The steps of a run's checkpoints, ascending.
fn checkpoint_steps(run_dir: &Path) -> Vec<u64> {
    let mut steps: Vec<u64> = std::fs::read_dir(run_dir.join("ckpt"))
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_string_lossy().strip_prefix("step_").and_then(|s| s.parse().ok()))
        .collect();
    steps.sort();
    steps
}

fn ckpt_dir(run_dir: &Path, step: u64) -> PathBuf {
    run_dir.join(format!("ckpt/step_{step:010}"))
}

/// A CSV file's header and rows, split at commas.
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines().map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>());
    (lines.next().expect("a header"), lines.collect())
}

fn column(header: &[String], name: &str) -> usize {
    header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no `{name}` column in {header:?}"))
}

#[test]
fn relce_job_evaluates_the_offline_policy_first_logs_and_resumes_exactly() {
    let dir = scratch("relce");
    super::offline::dataset(&dir);
    let offline_run = dir.join("combo");
    assert_exit(&super::offline::offline(&super::offline::config(&dir), &offline_run, &[]), 0);

    let cfg = relce_config(&dir, &offline_run);
    let run = dir.join("relce");
    let out = relce(&cfg, &run, &[]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("offline policy alone"), "{}", stderr(&out));

    // eval.csv: two episodes at step 0 (the offline policy alone), at every 1000 steps and at the end,
    // each under a mass ratio of the pendulum's training set.
    let (header, rows) = csv(&run.join("eval.csv"));
    let (step, mass, ret) = (column(&header, "step"), column(&header, "mass_ratio"), column(&header, "return"));
    let steps: Vec<u64> = rows.iter().map(|r| r[step].parse().unwrap()).collect();
    assert_eq!(steps, [0, 0, 1000, 1000, 2000, 2000, 2500, 2500], "eval.csv steps");
    for r in &rows {
        let m: f64 = r[mass].parse().unwrap();
        assert!(PENDULUM_MASS_RATIOS.contains(&m), "mass ratio {m} is not a training ratio");
        assert!(r[ret].parse::<f64>().unwrap().is_finite());
    }
    // Every evaluation runs its own environments: the seed of (run seed, step), named in every row.
    let seed = column(&header, "seed");
    let seeds: Vec<u64> = rows.iter().map(|r| r[seed].parse().expect("a seed in every eval.csv row")).collect();
    let want: Vec<u64> = steps.iter().map(|&s| relce_gpu::algo::online::eval_seed_at(RUN_SEED, s)).collect();
    assert_eq!(seeds, want, "eval.csv seeds");

    // progress.csv: the encoder and residual losses, logged with finite values.
    let (header, rows) = csv(&run.join("progress.csv"));
    let logged = |name: &str| -> Vec<f64> {
        let k = column(&header, name);
        rows.iter().filter(|r| !r[k].is_empty()).map(|r| r[k].parse().unwrap()).collect()
    };
    for name in [
        "losses/encoder",
        "losses/encoder_one_step",
        "losses/encoder_rollout",
        "losses/consistency",
        "losses/critic",
        "losses/actor",
    ] {
        let values = logged(name);
        assert!(values.len() >= 20, "{name}: {} logged values", values.len());
        assert!(values.iter().all(|v| v.is_finite()) && values.iter().any(|&v| v != 0.0), "{name}: {values:?}");
    }
    // Each training episode's row names the dynamics it ran under: a mass ratio of the pendulum's
    // set (not always the same one) and nominal damping.
    let (returns, masses) = (logged("charts/episodic_return"), logged("charts/episode_mass_ratio"));
    assert!(returns.len() >= 3, "{} training episodes", returns.len());
    assert_eq!(masses.len(), returns.len(), "one mass ratio per training episode");
    assert!(masses.iter().all(|m| PENDULUM_MASS_RATIOS.contains(m)), "training mass ratios {masses:?}");
    assert!(masses.iter().any(|&m| m != masses[0]), "every training episode had mass ratio {}", masses[0]);
    assert_eq!(logged("charts/episode_damping_ratio"), vec![1.0; returns.len()], "damping ratios");

    // best/: the state at ReLCE's best evaluation (ties: the earliest), its score, and no buffers.
    let (best_step, best_score) = best_evaluation(&run);
    let best = run.join(format!("best/step_{best_step:010}"));
    assert_eq!(std::fs::read_dir(run.join("best")).unwrap().count(), 1, "best/ holds one checkpoint");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(best.join("state.json")).unwrap()).unwrap();
    assert_eq!((state["eval_score"].as_f64(), state["has_buffers"].as_bool()), (Some(best_score), Some(false)));

    // Resume from a checkpoint written mid-run (after the first evaluation if there is one): the
    // same final networks and the same log rows (fixed clock).
    let ckpts = checkpoint_steps(&run);
    assert_eq!(ckpts.last(), Some(&TOTAL_STEPS), "a final checkpoint: {ckpts:?}");
    let mid = ckpts.iter().copied().filter(|&s| s < TOTAL_STEPS).collect::<Vec<_>>();
    let resume_at =
        *mid.iter().find(|&&s| s > 1000).or(mid.last()).unwrap_or_else(|| panic!("no mid-run checkpoint: {ckpts:?}"));
    // The first run's final checkpoint and logs, kept aside: the resumed run rewrites them in place.
    let reference = dir.join("reference");
    std::fs::create_dir_all(&reference).unwrap();
    let files = ["model.safetensors", "buffers.safetensors", "state.json"];
    for f in files {
        std::fs::copy(ckpt_dir(&run, TOTAL_STEPS).join(f), reference.join(f)).unwrap();
    }
    let logs = ["metrics.jsonl", "eval.csv", "progress.csv"];
    for f in logs {
        std::fs::copy(run.join(f), reference.join(f)).unwrap();
    }
    let best_files = ["model.safetensors", "state.json"];
    for f in best_files {
        std::fs::copy(best.join(f), reference.join(format!("best-{f}"))).unwrap();
    }
    let out = relce(&cfg, &run, &["--resume", ckpt_dir(&run, resume_at).to_str().unwrap()]);
    assert_exit(&out, 0);
    for f in files {
        assert_same_bytes(&reference.join(f), &ckpt_dir(&run, TOTAL_STEPS).join(f));
    }
    for f in logs {
        assert_same_bytes(&reference.join(f), &run.join(f));
    }
    for f in best_files {
        assert_same_bytes(&reference.join(format!("best-{f}")), &best.join(f));
    }
    check_eval(&run);
    check_eval_of_the_best(&run, best_step);
    check_updates_wait_for_an_episode_as_long_as_the_context(&cfg, &dir.join("relce-long-context"));
}

/// A context longer than any episode (the pendulum falls within a few steps, and no episode reaches
/// 1001): the job acts, evaluates and finishes, says why it does not learn, and never updates, since
/// no window of real context rows exists.
fn check_updates_wait_for_an_episode_as_long_as_the_context(cfg: &Path, run: &Path) {
    let out = relce(cfg, run, &["--set", "encoder.context=1001", "--set", "online.total_steps=300"]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("updates wait for an episode of at least H = 1001 steps"), "{}", stderr(&out));
    let (header, rows) = csv(&run.join("progress.csv"));
    let logged = |name: &str| {
        header.iter().position(|h| h == name).map_or(0, |k| rows.iter().filter(|r| !r[k].is_empty()).count())
    };
    assert_eq!((logged("losses/encoder"), logged("losses/critic")), (0, 0), "updates without a real context");
    assert!(logged("charts/episodic_return") >= 3, "training episodes are still logged");
}

/// The step and mean normalised score of ReLCE's best evaluation in `eval.csv` (after step 0; ties:
/// the earliest).
fn best_evaluation(run: &Path) -> (u64, f64) {
    let (header, rows) = csv(&run.join("eval.csv"));
    let (step, normalized) = (column(&header, "step"), column(&header, "normalized"));
    let mut evaluations: Vec<(u64, Vec<f64>)> = Vec::new();
    for r in &rows {
        let (s, v): (u64, f64) = (r[step].parse().unwrap(), r[normalized].parse().unwrap());
        match evaluations.last_mut() {
            Some((last, values)) if *last == s => values.push(v),
            _ => evaluations.push((s, vec![v])),
        }
    }
    let mut best: Option<(u64, f64)> = None;
    for (s, values) in evaluations.into_iter().filter(|(s, _)| *s > 0) {
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        if best.is_none_or(|(_, b)| mean > b) {
            best = Some((s, mean));
        }
    }
    best.expect("ReLCE evaluated after step 0")
}

/// `eval --checkpoint best` loads the networks of the best evaluation: its episodes, re-run on the
/// run's evaluation seed, have exactly that evaluation's returns.
fn check_eval_of_the_best(run: &Path, best_step: u64) {
    let out = eval(run, &["--episodes", "2", "--checkpoint", "best"]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains(&format!("checkpoint at step {best_step}")), "{}", stderr(&out));
    let (header, rows) = csv(&run.join(format!("perturbed_step{best_step}.csv")));
    let (policy, ret) = (column(&header, "policy"), column(&header, "return"));
    let rerun: Vec<f64> = rows.iter().filter(|r| r[policy] == "relce").map(|r| r[ret].parse().unwrap()).collect();
    let (header, rows) = csv(&run.join("eval.csv"));
    let (step, ret) = (column(&header, "step"), column(&header, "return"));
    let logged: Vec<f64> =
        rows.iter().filter(|r| r[step] == best_step.to_string()).map(|r| r[ret].parse().unwrap()).collect();
    assert_eq!(rerun, logged, "ReLCE's returns from best/ against eval.csv at step {best_step}");
}

fn eval(run: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg("eval").arg("--run").arg(run).args(extra).output().unwrap()
}

/// `relce-gpu eval` on the finished run: the sweep's CSV (every value × both policies × episodes) and
/// its two box plots, the decoder predictions along one episode, both policies under the run's own
/// perturbations, and the errors for a factor the task lacks.
fn check_eval(run: &Path) {
    let out = eval(run, &["--sweep", "mass", "--episodes", "2"]);
    assert_exit(&out, 0);
    let (header, rows) = csv(&run.join("ood_mass.csv"));
    assert_eq!(header, ["factor", "value", "policy", "episode", "return", "normalized", "length"]);
    assert_eq!(rows.len(), 11 * 2 * 2, "11 mass values × 2 policies × 2 episodes");
    let values: Vec<f64> = rows.iter().map(|r| r[1].parse().unwrap()).collect();
    assert_eq!((values[0], values[values.len() - 1]), (0.5, 1.5));
    assert!(rows.iter().any(|r| r[2] == "relce") && rows.iter().any(|r| r[2] == "offline"));
    for stem in ["ood_mass_relce", "ood_mass_offline"] {
        for ext in ["svg", "png"] {
            assert!(run.join(format!("{stem}.{ext}")).is_file(), "{stem}.{ext} missing");
        }
    }
    let svg = std::fs::read_to_string(run.join("ood_mass_relce.svg")).unwrap();
    assert!(svg.contains("in-distribution range") && svg.contains("mass scale"), "the training range is marked");
    assert!(stderr(&out).contains("inside the range the run trained under (0.25–5)"), "{}", stderr(&out));

    // The user's values, sorted and without repeats: one below the training range, one above.
    let out = eval(run, &["--sweep", "mass", "--values", "10,0.1,10", "--episodes", "1"]);
    assert_exit(&out, 0);
    let (_, rows) = csv(&run.join("ood_mass.csv"));
    let values: Vec<&str> = rows.iter().map(|r| r[1].as_str()).collect();
    assert_eq!(values, ["0.1", "0.1", "10", "10"], "2 values × 2 policies × 1 episode");
    assert!(!stderr(&out).contains("inside the range"), "{}", stderr(&out));
    let svg = std::fs::read_to_string(run.join("ood_mass_relce.svg")).unwrap();
    assert!(svg.contains("0.10") && svg.contains("10.00"), "both values label a box");
    for bad in [&["--sweep", "mass", "--values", "0.5,-1"][..], &["--values", "0.5"][..]] {
        let out = eval(run, bad);
        assert_exit(&out, 2);
        assert!(stderr(&out).contains("--values") || stderr(&out).contains("--sweep"), "{}", stderr(&out));
    }

    let out = eval(run, &["--predict"]);
    assert_exit(&out, 0);
    let (header, rows) = csv(&run.join("predictions.csv"));
    assert_eq!(header, ["start", "step", "dim", "true", "predicted"]);
    assert!(!rows.is_empty() && rows.iter().all(|r| r[4].parse::<f64>().unwrap().is_finite()));
    for r in &rows {
        let (start, step): (usize, usize) = (r[0].parse().unwrap(), r[1].parse().unwrap());
        assert!(step > start && step <= start + 10 && start >= 3, "a prediction {step} of a segment at {start}");
    }
    assert!(run.join("predictions.svg").is_file() && run.join("predictions.png").is_file());

    let out = eval(run, &["--episodes", "3"]);
    assert_exit(&out, 0);
    let (_, rows) = csv(&run.join("perturbed.csv"));
    assert_eq!(rows.len(), 2 * 3, "both policies, 3 episodes each");
    assert!(stderr(&out).contains("offline") && stderr(&out).contains("ReLCE"), "{}", stderr(&out));

    let out = eval(run, &["--sweep", "foot", "--episodes", "1"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("no foot"), "{}", stderr(&out));
    check_eval_of_an_older_checkpoint(run);
}

/// `eval --checkpoint STEP` evaluates that checkpoint (as a run whose newest checkpoint it is would)
/// into files named by its step, leaving the newest checkpoint's files as they were.
fn check_eval_of_an_older_checkpoint(run: &Path) {
    let older = checkpoint_steps(run)[0];
    let newest_files = ["perturbed.csv", "ood_mass.csv", "ood_mass_relce.svg"].map(|f| run.join(f));
    let before = newest_files.clone().map(|p| std::fs::read(p).unwrap());
    let step = older.to_string();
    let out = eval(run, &["--episodes", "3", "--checkpoint", &step]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains(&format!("checkpoint at step {older}")), "{}", stderr(&out));
    let out = eval(run, &["--sweep", "mass", "--values", "0.5", "--episodes", "1", "--checkpoint", &step]);
    assert_exit(&out, 0);
    let (_, rows) = csv(&run.join(format!("ood_mass_step{older}.csv")));
    assert_eq!(rows.len(), 2, "1 value × 2 policies × 1 episode");
    for stem in ["ood_mass_relce", "ood_mass_offline"] {
        for ext in ["svg", "png"] {
            assert!(run.join(format!("{stem}_step{older}.{ext}")).is_file(), "{stem}_step{older}.{ext} missing");
        }
    }
    let svg = std::fs::read_to_string(run.join(format!("ood_mass_relce_step{older}.svg"))).unwrap();
    assert!(svg.contains(&format!("ReLCE at step {older}")), "the legend names the checkpoint's step");
    for (path, bytes) in newest_files.iter().zip(before) {
        assert_eq!(std::fs::read(path).unwrap(), bytes, "{} was rewritten", path.display());
    }

    // A run whose newest checkpoint is `older`, evaluated without --checkpoint, writes the same rows.
    let alone = run.with_file_name("older-alone");
    let ckpt = alone.join(format!("ckpt/step_{older:010}"));
    std::fs::create_dir_all(&ckpt).unwrap();
    std::fs::copy(run.join("config.toml"), alone.join("config.toml")).unwrap();
    for entry in std::fs::read_dir(ckpt_dir(run, older)).unwrap().flatten() {
        std::fs::copy(entry.path(), ckpt.join(entry.file_name())).unwrap();
    }
    assert_exit(&eval(&alone, &["--episodes", "3"]), 0);
    assert_same_bytes(&alone.join("perturbed.csv"), &run.join(format!("perturbed_step{older}.csv")));
    // That copy has no best/.
    let out = eval(&alone, &["--episodes", "1", "--checkpoint", "best"]);
    assert_exit(&out, 2);
    assert!(
        stderr(&out).contains("--checkpoint best: ") && stderr(&out).contains("holds no evaluated"),
        "{}",
        stderr(&out)
    );
    let out = eval(run, &["--episodes", "1", "--checkpoint", "soon"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("`soon`: expected a step"), "{}", stderr(&out));

    let out = eval(run, &["--episodes", "1", "--checkpoint", "7"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("--checkpoint 7") && stderr(&out).contains(&step), "{}", stderr(&out));
    let out = eval(run, &["--checkpoint", &step]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("--checkpoint needs"), "{}", stderr(&out));
}

#[test]
fn a_missing_offline_run_names_offline_run_dir() {
    let dir = scratch("relce-missing");
    let out = relce(&relce_config(&dir, &dir.join("no-such-run")), &dir.join("run"), &[]);
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains("offline.run_dir") && err.contains("no-such-run"), "{err}");
}

#[test]
fn bench_relce_step_prints_a_json_record_at_the_task_shapes() {
    let out = bin()
        .args(["bench", "relce-step", "--device", "cpu", "--task", "invertedpendulum"])
        .args(["--seconds", "0.05", "--json"])
        .output()
        .unwrap();
    assert_exit(&out, 0);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (r["bench"].as_str(), r["batch"].as_u64(), r["obs"].as_u64(), r["act"].as_u64()),
        (Some("relce-step"), Some(64), Some(4), Some(1))
    );
    assert!(r["updates_per_s"].as_f64().is_some_and(|v| v > 0.0) && r["updates"].as_u64() >= Some(5), "{r}");
    let out = bin().args(["bench", "relce-step", "--device", "cpu", "--task", "pendulum"]).output().unwrap();
    assert_exit(&out, 2);
}

#[test]
fn bench_profile_times_every_kernel_on_cpu_and_software() {
    let profile = |device: &str| -> Vec<serde_json::Value> {
        let out = bin()
            .args(["bench", "relce-step", "--device", device, "--task", "invertedpendulum"])
            .args(["--seconds", "0.05", "--json", "--profile"])
            .output()
            .unwrap();
        assert_exit(&out, 0);
        let text = String::from_utf8_lossy(&out.stdout);
        let rows: Vec<serde_json::Value> = text.lines().skip(1).map(|l| serde_json::from_str(l).unwrap()).collect();
        let shares: f64 = rows.iter().map(|r| r["share"].as_f64().unwrap()).sum();
        assert!((shares - 1.0).abs() < 1e-9, "{device}: shares sum to {shares}");
        let seconds: Vec<f64> = rows.iter().map(|r| r["seconds"].as_f64().unwrap()).collect();
        assert!(seconds.windows(2).all(|w| w[0] >= w[1]), "{device}: largest first: {seconds:?}");
        assert!(seconds.iter().all(|&s| s >= 0.0) && seconds[0] > 0.0, "{device}: {seconds:?}");
        rows
    };
    let (cpu, software) = (profile("cpu"), profile("software"));
    // The decoder's middle layer over B·N = 256 rows is one of the update's products.
    assert!(cpu.iter().any(|r| r["name"] == "Matmul (256·256→256) Relu"), "{cpu:?}");
    // lavapipe spends its time in the products (0.5 GFLOP/s; elementwise kernels are cheap).
    assert!(software[0]["name"].as_str().unwrap().starts_with("Matmul"), "largest on software: {}", software[0]);
    // The same programs on both backends: the same kinds of kernel, each as often (timestamps on
    // the software adapter).
    let kinds = |rows: &[serde_json::Value]| {
        let mut k: Vec<(String, u64)> =
            rows.iter().map(|r| (r["name"].as_str().unwrap().to_string(), r["calls"].as_u64().unwrap())).collect();
        k.sort();
        k
    };
    let runs = |rows: &[serde_json::Value], name: &str| {
        rows.iter().find(|r| r["name"] == name).map(|r| r["calls"].as_u64().unwrap()).unwrap()
    };
    let (kc, ks) = (kinds(&cpu), kinds(&software));
    assert_eq!(kc.len(), ks.len(), "kinds of kernel: cpu {kc:?}\nsoftware {ks:?}");
    let name = "Matmul (256·256→256) Relu";
    let (rc, rs) = (runs(&cpu, name), runs(&software, name));
    for ((nc, cc), (ns, cs)) in kc.iter().zip(&ks) {
        assert_eq!(nc, ns);
        assert_eq!(cc * rs, cs * rc, "{nc}: {cc} calls in {rc} runs on cpu, {cs} in {rs} on software");
    }
}
