//! SAC: the device replay buffer (FIFO, sampling only its filled part), the update step against an
//! f64 reference (TD target with varying rewards, terminations, truncations and α > 0, critic loss and
//! gradients, actor loss and gradient, α, Polyak), and the update program (cpu and the software adapter
//! agree from the same seed; updates change what they should).

use relce_gpu::algo::replay::{Minibatch, ReplayBuffer, Transitions};
use relce_gpu::algo::sac::{Sac, SacConfig, SacNets, SacStep};
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice, Tensor};
use relce_gpu::nn::Mlp;

use super::{HostMlp, assert_close, device_normals, tanh_gaussian};
use crate::compute::util::finite_difference;

fn transitions(stream: &mut HostStream, rows: usize, obs: usize, act: usize, first_reward: f32) -> Transitions {
    let mut values = |n: usize| (0..n).map(|_| stream.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    Transitions {
        obs: values(rows * obs),
        action: values(rows * act),
        // Rewards number the rows, so a row's origin can be read back from it.
        reward: (0..rows).map(|i| first_reward + i as f32).collect(),
        next_obs: values(rows * obs),
        terminated: (0..rows).map(|i| if i % 7 == 0 { 1.0 } else { 0.0 }).collect(),
    }
}

#[test]
fn replay_buffer_is_a_ring_and_reports_its_fill() {
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut buffer = ReplayBuffer::new(&mut dev, "replay", 10, 3, 2).unwrap();
    let mut s = HostStream::new(1, "t");
    buffer.push(&mut dev, &transitions(&mut s, 4, 3, 2, 0.0)).unwrap();
    assert_eq!((buffer.len(), dev.read_u32(buffer.filled).unwrap()), (4, vec![4]));
    buffer.push(&mut dev, &transitions(&mut s, 9, 3, 2, 100.0)).unwrap();
    assert_eq!((buffer.len(), dev.read_u32(buffer.filled).unwrap()), (10, vec![10]));
    // 13 rows into 10 slots: rows 100..102 overwrote slots 4..6's successors; the ring wrapped.
    let rewards = dev.read(buffer.reward).unwrap();
    assert_eq!(rewards, vec![106.0, 107.0, 108.0, 3.0, 100.0, 101.0, 102.0, 103.0, 104.0, 105.0]);
}

fn small_config() -> SacConfig {
    let mut config = SacConfig::new(5, 2);
    config.hidden = vec![32, 32];
    config.batch = 37;
    config.buffer_capacity = 300;
    config
}

/// Three updates from seed 4 on a buffer of 200 random transitions; returns every parameter,
/// the α and the last update's metrics.
fn three_updates(choice: DeviceChoice) -> (Vec<Vec<f32>>, Vec<f32>) {
    let mut dev = Device::new(choice).unwrap_or_else(|e| panic!("{choice:?}: {e}"));
    let mut sac = Sac::new(&mut dev, "sac", small_config(), 4).unwrap();
    let mut s = HostStream::new(2, "transitions");
    sac.buffer.push(&mut dev, &transitions(&mut s, 200, 5, 2, 0.0)).unwrap();
    for _ in 0..3 {
        sac.update(&mut dev).unwrap();
    }
    let m = sac.metrics(&mut dev).unwrap();
    let mut tensors: Vec<_> = sac.nets.actor.mlp.params().map(|p| p.value).collect();
    tensors.extend(sac.nets.critic.online.params().map(|p| p.value));
    tensors.extend(sac.nets.critic.target.params().map(|p| p.value));
    tensors.push(sac.nets.temperature.log_alpha.value);
    let params = tensors.into_iter().map(|t| dev.read(t).unwrap()).collect();
    (params, vec![m.critic_loss, m.actor_loss, m.alpha, m.log_prob, m.q])
}

#[test]
fn sac_updates_agree_on_cpu_and_software() {
    let (cpu, cpu_metrics) = three_updates(DeviceChoice::Cpu);
    let (sw, sw_metrics) = three_updates(crate::wgpu_choice());
    for (k, (c, s)) in cpu.iter().zip(&sw).enumerate() {
        let worst = c.iter().zip(s).map(|(a, b)| (a - b).abs() / (1e-3 + a.abs())).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "parameter tensor {k}: software differs from cpu by {worst:.2e} (relative)");
    }
    for (name, (c, s)) in
        ["critic_loss", "actor_loss", "alpha", "log_prob", "q"].iter().zip(cpu_metrics.iter().zip(&sw_metrics))
    {
        assert!((c - s).abs() <= 1e-3 * (1.0 + c.abs()), "{name}: cpu {c} vs software {s}");
    }
}

#[test]
fn sac_update_is_deterministic_and_moves_every_network() {
    let (a, metrics) = three_updates(DeviceChoice::Cpu);
    let (b, _) = three_updates(DeviceChoice::Cpu);
    assert_eq!(a, b, "same seed, different parameters");
    assert!(metrics.iter().all(|v| v.is_finite()), "non-finite metrics {metrics:?}");
    // Compare with the freshly initialised agent: actor, critic, target and log α all moved.
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let sac = Sac::new(&mut dev, "sac", small_config(), 4).unwrap();
    let mut initial: Vec<_> = sac.nets.actor.mlp.params().map(|p| p.value).collect();
    initial.extend(sac.nets.critic.online.params().map(|p| p.value));
    initial.extend(sac.nets.critic.target.params().map(|p| p.value));
    initial.push(sac.nets.temperature.log_alpha.value);
    for (k, (t, after)) in initial.into_iter().zip(&a).enumerate() {
        assert_ne!(&dev.read(t).unwrap(), after, "parameter tensor {k} did not change in three updates");
    }
    // α's gradient sign: with log π ≈ −(entropy of a wide Gaussian) above the target −|A|, α falls.
    assert!(metrics[2] < 1.0, "α rose from 1 to {}", metrics[2]);
}

#[test]
fn acting_returns_bounded_actions_and_deterministic_is_repeatable() {
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut sac = Sac::new(&mut dev, "sac", small_config(), 4).unwrap();
    let obs: Vec<f32> = (0..3 * 5).map(|i| (i as f32 * 0.37).sin()).collect();
    let a1 = sac.act(&mut dev, &obs, false).unwrap();
    let a2 = sac.act(&mut dev, &obs, false).unwrap();
    assert_eq!(a1.len(), 6);
    assert!(a1.iter().chain(&a2).all(|v| v.abs() <= 1.0), "actions outside [-1, 1]");
    assert_ne!(a1, a2, "two stochastic draws were equal");
    let d1 = sac.act(&mut dev, &obs, true).unwrap();
    let d2 = sac.act(&mut dev, &obs, true).unwrap();
    assert_eq!(d1, d2);
}

#[test]
fn tiny_sac_run_on_inverted_pendulum_improves_its_return() {
    use relce_gpu::algo::sac::online::{OnlineConfig, evaluate, train};
    use relce_gpu::env::Task;
    let mut config = OnlineConfig::new(Task::InvertedPendulum, 3, 3_000);
    config.warmup_steps = 300;
    config.eval_every = 0;
    config.sac.hidden = vec![64, 64];
    config.sac.batch = 64;
    config.sac.buffer_capacity = 3_000;
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut untrained = Sac::new(&mut dev, "sac", config.sac.clone(), config.seed).unwrap();
    let before = evaluate(&mut dev, &mut untrained, &config, 0).unwrap().mean_return;
    let mut result = train(&mut dev, &config, |_| {}).unwrap();
    let after = evaluate(&mut dev, &mut result.sac, &config, config.total_steps).unwrap().mean_return;
    assert!(
        after >= 3.0 * before && after >= 40.0,
        "deterministic return {before:.1} before training, {after:.1} after 3000 steps"
    );
}

#[test]
fn critic_regresses_to_the_reward_of_terminal_transitions() {
    // Every transition ends its episode with reward 2: the TD target is y = 2 exactly (no
    // bootstrap), so Q at any state-action pair must approach 2.
    let mut config = small_config();
    config.critic_lr = 1e-3;
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut sac = Sac::new(&mut dev, "sac", config, 8).unwrap();
    let mut s = HostStream::new(5, "terminal transitions");
    let mut chunk = transitions(&mut s, 200, 5, 2, 0.0);
    chunk.reward = vec![2.0; 200];
    chunk.terminated = vec![1.0; 200];
    sac.buffer.push(&mut dev, &chunk).unwrap();
    for _ in 0..400 {
        sac.update(&mut dev).unwrap();
    }
    let m = sac.metrics(&mut dev).unwrap();
    assert!((m.q - 2.0).abs() < 0.15, "mean min-Q {} after 400 updates toward a target of 2", m.q);
    assert!(m.critic_loss < 0.05, "critic loss {} after 400 updates", m.critic_loss);
}

#[test]
fn critic_bootstraps_through_non_terminal_transitions() {
    // Reward 1 and never terminal, with γ = 0.5: the fixed point is Q = 1 / (1 − 0.5) = 2 (the
    // entropy bonus is removed by fixing α ≈ 0 through log α = −20 and a zero α learning rate).
    let mut config = small_config();
    config.gamma = 0.5;
    config.tau = 0.05;
    config.critic_lr = 1e-3;
    config.init_log_alpha = -20.0;
    config.alpha_lr = 0.0;
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut sac = Sac::new(&mut dev, "sac", config, 9).unwrap();
    let mut s = HostStream::new(6, "bootstrapped transitions");
    let mut chunk = transitions(&mut s, 200, 5, 2, 0.0);
    chunk.reward = vec![1.0; 200];
    chunk.terminated = vec![0.0; 200];
    sac.buffer.push(&mut dev, &chunk).unwrap();
    for _ in 0..600 {
        sac.update(&mut dev).unwrap();
    }
    let m = sac.metrics(&mut dev).unwrap();
    assert!((m.q - 2.0).abs() < 0.2, "mean min-Q {} after 600 updates toward the fixed point 2", m.q);
}

// -------------------------------------------------------------------------------------------------
// One update step against an f64 reference
// -------------------------------------------------------------------------------------------------

const STEP_SEED: u64 = 31;
const NEXT_STREAM: &str = "test.sac.noise.next";
const PI_STREAM: &str = "test.sac.noise.pi";
/// Rows of the step's minibatch: 0, 3 and 6 end their episodes by termination; 2 and 5 are the last
/// steps of episodes the time limit cut (truncations reach the step as terminated = 0 and bootstrap).
const TERMINATED: [f32; 8] = [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0];

/// obs 3, act 2, hidden [8, 8], batch 8; γ and τ far from their defaults so both show.
fn step_config(init_log_alpha: f32, alpha_max: Option<f32>) -> SacConfig {
    let mut c = SacConfig::new(3, 2);
    c.hidden = vec![8, 8];
    c.batch = TERMINATED.len();
    c.gamma = 0.9;
    c.tau = 0.1;
    c.actor_lr = 1e-3;
    c.critic_lr = 2e-3;
    c.alpha_lr = 5e-3;
    c.init_log_alpha = init_log_alpha;
    c.alpha_max = alpha_max;
    c
}

fn read64(dev: &mut Device, t: Tensor) -> Vec<f64> {
    dev.read(t).unwrap().into_iter().map(f64::from).collect()
}

fn read_grads(dev: &mut Device, mlp: &Mlp) -> Vec<f64> {
    let tensors: Vec<Tensor> = mlp.params().map(|p| p.grad().unwrap()).collect();
    tensors.into_iter().flat_map(|t| read64(dev, t)).collect()
}

/// min over the twin critics of Q(s, a).
fn min_q(critic: &HostMlp, s: &[f64], a: &[f64]) -> f64 {
    let input = [s, a].concat();
    critic.forward(0, &input)[0].min(critic.forward(1, &input)[0])
}

/// One [`SacStep`] on a hand-filled minibatch, checked term by term against the f64 reference of
/// CleanRL's order: y = r + γ(1 − d)(min Q_targ(s′, a′) − α log π(a′|s′)) with a′ ~ π(s′); the critic
/// loss Σ_i mean (Q_i(s, a) − y)², its gradient and first Adam step; the actor loss
/// mean(α log π(ã|s) − min Q(s, ã)) through the stepped critics and its gradient; the α gradient
/// −(mean log π + target entropy) (α as it was before the step); Polyak targets.
fn check_step_against_the_reference(config: &SacConfig) {
    let (o, a, rows) = (config.obs_dim, config.act_dim, config.batch);
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let nets = SacNets::new(&mut dev, "sac", config, STEP_SEED).unwrap();
    let mut s = HostStream::new(STEP_SEED, "test.sac.step");
    let mut values = |n: usize, lo: f32, hi: f32| (0..n).map(|_| s.uniform(lo, hi)).collect::<Vec<f32>>();
    // Targets away from the online critics, so a target read from the wrong network shows.
    let targets: Vec<(Tensor, usize)> = nets.critic.target.params().map(|p| (p.value, p.len())).collect();
    for (t, n) in targets {
        let moved: Vec<f32> = dev.read(t).unwrap().iter().zip(values(n, -0.3, 0.3)).map(|(v, d)| v + d).collect();
        dev.write(t, &moved).unwrap();
    }
    let batch = Minibatch::new(&mut dev, "mb", rows, o, a).unwrap();
    let (obs, action, next_obs) =
        (values(rows * o, -1.0, 1.0), values(rows * a, -0.9, 0.9), values(rows * o, -1.0, 1.0));
    let reward = values(rows, -2.0, 3.0);
    for (t, v) in [(batch.obs, &obs), (batch.action, &action), (batch.next_obs, &next_obs), (batch.reward, &reward)] {
        dev.write(t, v).unwrap();
    }
    dev.write(batch.terminated, &TERMINATED).unwrap();
    let step = SacStep::new(&mut dev, "step", &nets, config, &batch, (STEP_SEED, [NEXT_STREAM, PI_STREAM])).unwrap();
    let program = dev.program("step", |b| step.record(b, &nets, &batch)).unwrap();

    let actor0 = HostMlp::read(&mut dev, &nets.actor.mlp);
    let critic0 = HostMlp::read(&mut dev, &nets.critic.online);
    let target0 = HostMlp::read(&mut dev, &nets.critic.target);
    let log_alpha0 = read64(&mut dev, nets.temperature.log_alpha.value)[0];
    dev.run(&program).unwrap();
    let m = step.metrics(&mut dev, &nets).unwrap();
    let critic1 = HostMlp::read(&mut dev, &nets.critic.online);
    let target1 = HostMlp::read(&mut dev, &nets.critic.target);
    let log_alpha1 = read64(&mut dev, nets.temperature.log_alpha.value)[0];
    let (critic_grad, actor_grad) = (read_grads(&mut dev, &nets.critic.online), read_grads(&mut dev, &nets.actor.mlp));
    let alpha_grad = read64(&mut dev, nets.temperature.log_alpha.grad().unwrap())[0];

    let f = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>();
    let (obs, action, next_obs, reward, done) = (f(&obs), f(&action), f(&next_obs), f(&reward), f(&TERMINATED));
    let row = |v: &[f64], i: usize, d: usize| v[i * d..(i + 1) * d].to_vec();
    // Both policy samples draw at the step's first counter value, from their own streams.
    let (next_noise, pi_noise) =
        (device_normals(STEP_SEED, NEXT_STREAM, 0, rows * a), device_normals(STEP_SEED, PI_STREAM, 0, rows * a));
    let alpha = log_alpha0.exp().min(config.alpha_max.map_or(f64::INFINITY, f64::from));
    let gamma = f64::from(config.gamma);

    // TD target.
    let mut entropy_terms = 0.0;
    let y: Vec<f64> = (0..rows)
        .map(|i| {
            let (a_next, log_prob) = tanh_gaussian(&actor0.forward(0, &row(&next_obs, i, o)), &row(&next_noise, i, a));
            entropy_terms += (alpha * log_prob).abs();
            reward[i] + gamma * (1.0 - done[i]) * (min_q(&target0, &row(&next_obs, i, o), &a_next) - alpha * log_prob)
        })
        .collect();
    assert!(entropy_terms > 0.1 * rows as f64, "the entropy term should weigh in the target: {entropy_terms}");
    let critic_loss = |p: &[f64]| {
        let critic = critic0.with_flat(p);
        (0..2)
            .map(|e| {
                (0..rows)
                    .map(|i| (critic.forward(e, &[row(&obs, i, o), row(&action, i, a)].concat())[0] - y[i]).powi(2))
                    .sum::<f64>()
                    / rows as f64
            })
            .sum::<f64>()
    };
    let phi0 = critic0.flat();
    assert_close("critic loss", &[f64::from(m.critic_loss)], &[critic_loss(&phi0)], 1e-6, 1e-5);
    assert_close("critic gradient", &critic_grad, &finite_difference(critic_loss, &phi0), 1e-5, 1e-4);
    // Adam's first step: m̂ = g, v̂ = g², so each value moves by lr·g/(|g| + ε).
    let lr = f64::from(config.critic_lr);
    let stepped: Vec<f64> = phi0.iter().zip(&critic_grad).map(|(p, g)| p - lr * g / (g.abs() + 1e-8)).collect();
    assert_close("critic after its Adam step", &critic1.flat(), &stepped, 1e-6, 1e-5);

    // Actor and α through the stepped critics, with α as it was before the step.
    let sample = |actor: &HostMlp, i: usize| tanh_gaussian(&actor.forward(0, &row(&obs, i, o)), &row(&pi_noise, i, a));
    let actor_loss = |p: &[f64]| {
        let actor = actor0.with_flat(p);
        (0..rows)
            .map(|i| {
                let (a_pi, log_prob) = sample(&actor, i);
                alpha * log_prob - min_q(&critic1, &row(&obs, i, o), &a_pi)
            })
            .sum::<f64>()
            / rows as f64
    };
    let theta0 = actor0.flat();
    assert_close("actor loss", &[f64::from(m.actor_loss)], &[actor_loss(&theta0)], 1e-5, 1e-5);
    assert_close("actor gradient", &actor_grad, &finite_difference(actor_loss, &theta0), 1e-5, 1e-4);
    let mean_log_prob = (0..rows).map(|i| sample(&actor0, i).1).sum::<f64>() / rows as f64;
    let mean_q = (0..rows).map(|i| min_q(&critic1, &row(&obs, i, o), &sample(&actor0, i).0)).sum::<f64>() / rows as f64;
    assert_close("α, log π, Q", &f(&[m.alpha, m.log_prob, m.q]), &[alpha, mean_log_prob, mean_q], 1e-6, 1e-5);
    let want_alpha_grad = -(mean_log_prob + f64::from(config.target_entropy()));
    assert_close("α loss gradient", &[alpha_grad], &[want_alpha_grad], 1e-6, 1e-5);
    let alpha_step = f64::from(config.alpha_lr) * want_alpha_grad.signum();
    assert_close("log α after its Adam step", &[log_alpha1], &[log_alpha0 - alpha_step], 1e-6, 1e-5);

    // Polyak: θ′ ← (1 − τ)θ′ + τθ with the stepped online critics.
    let tau = f64::from(config.tau);
    let polyak: Vec<f64> = target0.flat().iter().zip(critic1.flat()).map(|(t, c)| (1.0 - tau) * t + tau * c).collect();
    assert_close("Polyak targets", &target1.flat(), &polyak, 1e-7, 1e-6);
}

#[test]
fn update_step_matches_the_f64_reference_with_terminations_truncations_and_entropy() {
    // α = e^0.3 ≈ 1.35, unclamped (SAC's own agent).
    check_step_against_the_reference(&step_config(0.3, None));
    // α = e^0.4 clamped to α_max = 1, as the residual agent configures the same step.
    check_step_against_the_reference(&step_config(0.4, Some(1.0)));
}
