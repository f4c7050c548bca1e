//! SAC: the device replay buffer (FIFO, sampling only its filled part) and the update program
//! (cpu and the software adapter agree from the same seed; updates change what they should).

use relce_gpu::algo::replay::{ReplayBuffer, Transitions};
use relce_gpu::algo::sac::{Sac, SacConfig};
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice};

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
