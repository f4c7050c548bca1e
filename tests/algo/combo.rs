//! COMBO's gradient step: the conservative term (per-state logsumexp over all 3R values) and its
//! gradient against an f64 host reference, cpu vs the software adapter, checkpoint round trip,
//! a bandit where the conservative term must push out-of-distribution Q down, and `bench combo-update`.

use relce_gpu::algo::combo::{Combo, ComboConfig};
use relce_gpu::algo::replay::{ReplayBuffer, Transitions};
use relce_gpu::bench::steps::random_transitions;
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice};
use relce_gpu::run::Snapshot;
use relce_gpu::run::checkpoint;
use relce_gpu::run::log::LogOffsets;

use super::{HostMlp, tanh_gaussian};

/// Real and model buffers of 40 random transitions each (different streams).
fn buffers(dev: &mut Device, obs: usize, act: usize) -> (ReplayBuffer, ReplayBuffer) {
    let mut real = ReplayBuffer::new(dev, "real", 40, obs, act).unwrap();
    let mut model = ReplayBuffer::new(dev, "model", 40, obs, act).unwrap();
    real.push(dev, &random_transitions(&mut HostStream::new(1, "real"), 40, (obs, act), 3)).unwrap();
    model.push(dev, &random_transitions(&mut HostStream::new(1, "model"), 40, (obs, act), 3)).unwrap();
    (real, model)
}

/// obs 3, act 2, hidden [5], 3 real + 3 model rows, R = 2 (G = 6 values per state), T = 1.5.
fn tiny_config() -> ComboConfig {
    let mut config = ComboConfig::new(3, 2);
    config.hidden = vec![5];
    config.batch = 6;
    config.num_repeat_actions = 2;
    config.cql_temperature = 1.5;
    config
}

// -------------------------------------------------------------------------------------------------
// f64 host reference
// -------------------------------------------------------------------------------------------------

fn logsumexp(values: &[f64], t: f64) -> f64 {
    let max = values.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v));
    max + t * values.iter().map(|v| ((v - max) / t).exp()).sum::<f64>().ln()
}

fn read64(dev: &mut Device, t: relce_gpu::compute::Tensor) -> Vec<f64> {
    dev.read(t).unwrap().into_iter().map(f64::from).collect()
}

fn rel_close(got: f64, want: f64, tol: f64) -> bool {
    (got - want).abs() <= tol * (1.0 + want.abs())
}

#[test]
fn conservative_term_and_its_critic_gradient_match_the_f64_reference() {
    let config = tiny_config();
    let (o, a, r) = (config.obs_dim, config.act_dim, config.num_repeat_actions);
    let (n_real, m, g) = (config.real_rows(), config.model_rows(), 3 * r);
    let (w, t) = (f64::from(config.cql_weight), f64::from(config.cql_temperature));
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let (real, model) = buffers(&mut dev, o, a);
    let combo = Combo::new(&mut dev, "combo", config.clone(), &real, &model, 3).unwrap();
    // The conservative term uses the critics before their step and the actor after its step.
    let critic = HostMlp::read(&mut dev, &combo.nets.critic.online);
    let target = HostMlp::read(&mut dev, &combo.nets.critic.target);
    combo.update(&mut dev).unwrap();
    let metrics = combo.metrics(&mut dev).unwrap();
    let actor = HostMlp::read(&mut dev, &combo.nets.actor.mlp);
    let (s, s_next) = (read64(&mut dev, combo.model_batch.obs), read64(&mut dev, combo.model_batch.next_obs));
    let (real_obs, real_act) = (read64(&mut dev, combo.real_batch.obs), read64(&mut dev, combo.real_batch.action));
    let noise = read64(&mut dev, combo.cql.noise);
    let uniform = read64(&mut dev, combo.cql.uniform);
    let d_q = read64(&mut dev, combo.cql.eval.acts.d_output());
    let mix: Vec<Vec<f64>> =
        [combo.mix.obs, combo.mix.action, combo.mix.reward, combo.mix.next_obs, combo.mix.terminated]
            .into_iter()
            .map(|t| read64(&mut dev, t))
            .collect();
    let (next_noise, d_q_td) = (read64(&mut dev, combo.next.noise), read64(&mut dev, combo.q_eval.acts.d_output()));

    // values[e][state][j]: j < R from π(s), R ≤ j < 2R from π(s′), then uniform; Q always at s.
    let q = |e: usize, state: &[f64], action: &[f64]| critic.forward(e, &[state, action].concat())[0];
    let values: Vec<Vec<Vec<f64>>> = (0..2)
        .map(|e| {
            (0..m)
                .map(|i| {
                    let state = &s[i * o..(i + 1) * o];
                    let mut v = Vec::new();
                    for (b, at) in [&s, &s_next].into_iter().enumerate() {
                        for k in 0..r {
                            let row = i * 2 * r + b * r + k;
                            let head = actor.forward(0, &at[i * o..(i + 1) * o]);
                            let (action, log_prob) = tanh_gaussian(&head, &noise[row * a..(row + 1) * a]);
                            v.push(q(e, state, &action) - log_prob);
                        }
                    }
                    for k in 0..r {
                        let row = i * r + k;
                        v.push(q(e, state, &uniform[row * a..(row + 1) * a]) + a as f64 * std::f64::consts::LN_2);
                    }
                    v
                })
                .collect()
        })
        .collect();
    let lse: Vec<Vec<f64>> = values.iter().map(|ve| ve.iter().map(|v| logsumexp(v, t)).collect()).collect();
    let q_real: Vec<f64> = (0..2)
        .map(|e| {
            (0..n_real).map(|i| q(e, &real_obs[i * o..(i + 1) * o], &real_act[i * a..(i + 1) * a])).sum::<f64>()
                / n_real as f64
        })
        .collect();
    let mean_lse = lse.iter().flatten().sum::<f64>() / (2 * m) as f64;
    let conservative: f64 = (0..2).map(|e| w * lse[e].iter().sum::<f64>() / m as f64 - w * q_real[e]).sum();
    let tol = 1e-4;
    assert!(
        rel_close(f64::from(metrics.logsumexp), mean_lse, tol),
        "mean logsumexp {} vs reference {mean_lse}",
        metrics.logsumexp
    );
    assert!(
        rel_close(f64::from(metrics.q_real), (q_real[0] + q_real[1]) / 2.0, tol),
        "mean real Q {} vs {q_real:?}",
        metrics.q_real
    );
    assert!(
        rel_close(f64::from(metrics.conservative), conservative, tol),
        "conservative term {} vs reference {conservative}",
        metrics.conservative
    );

    // TD part on the mixed rows (real first): y = r + γ(1 − d)·min_e Q'_e(s', a'), a' ~ π(s') of the
    // updated actor; d/dQ_e(row) = (2/n)(Q_e − y) − β/n_real on real rows.
    let n = n_real + m;
    let (gamma, (mo, ma, mr, mn, md)) = (f64::from(config.gamma), (&mix[0], &mix[1], &mix[2], &mix[3], &mix[4]));
    let mut td = 0.0;
    for row in 0..n {
        let head = actor.forward(0, &mn[row * o..(row + 1) * o]);
        let (next_action, _) = tanh_gaussian(&head, &next_noise[row * a..(row + 1) * a]);
        let input = [&mn[row * o..(row + 1) * o], &next_action[..]].concat();
        let q_next = target.forward(0, &input)[0].min(target.forward(1, &input)[0]);
        let y = mr[row] + gamma * (1.0 - md[row]) * q_next;
        for e in 0..2 {
            let q_e = q(e, &mo[row * o..(row + 1) * o], &ma[row * a..(row + 1) * a]);
            td += (q_e - y).powi(2) / n as f64;
            let want = 2.0 / n as f64 * (q_e - y) - if row < n_real { w / n_real as f64 } else { 0.0 };
            let got = d_q_td[e * n + row];
            assert!(rel_close(got, want, tol), "dL/dQ critic {e} mixed row {row}: {got} vs reference {want}");
        }
    }
    assert!(rel_close(f64::from(metrics.td_loss), td, tol), "TD loss {} vs reference {td}", metrics.td_loss);
    assert!(md.contains(&0.0) && md.contains(&1.0), "the batch should mix terminal and bootstrapped rows");

    // The released code's version: logsumexp over (pi, next-pi, random) of each of the M·R rows.
    let buggy: f64 = (0..2)
        .map(|e| {
            let per_row: f64 = (0..m)
                .flat_map(|i| (0..r).map(move |k| (i, k)))
                .map(|(i, k)| logsumexp(&[values[e][i][k], values[e][i][r + k], values[e][i][2 * r + k]], t))
                .sum();
            w * per_row / (m * r) as f64 - w * q_real[e]
        })
        .sum();
    assert!(
        (buggy - conservative).abs() > 100.0 * tol * (1.0 + conservative.abs()),
        "the test case cannot tell the per-row-of-3 logsumexp ({buggy}) from the per-state one ({conservative})"
    );

    // d conservative_e / d Q_e(s, a_j) = β/M · softmax_j(values_e[s] / T), at critic-input row s·G + j.
    assert_eq!(d_q.len(), 2 * m * g);
    for e in 0..2 {
        for i in 0..m {
            for j in 0..g {
                let want = w / m as f64 * ((values[e][i][j] - lse[e][i]) / t).exp();
                let got = d_q[e * m * g + i * g + j];
                assert!(rel_close(got, want, tol), "dL/dQ critic {e} state {i} value {j}: {got} vs reference {want}");
            }
        }
    }
}

/// Three steps from seed 4; returns every parameter and the last metrics.
fn three_steps(choice: DeviceChoice) -> (Vec<Vec<f32>>, Vec<f32>) {
    let mut config = tiny_config();
    config.hidden = vec![8, 8];
    config.batch = 10;
    config.num_repeat_actions = 3;
    let mut dev = Device::new(choice).unwrap_or_else(|e| panic!("{choice:?}: {e}"));
    let (real, model) = buffers(&mut dev, config.obs_dim, config.act_dim);
    let combo = Combo::new(&mut dev, "combo", config, &real, &model, 4).unwrap();
    for _ in 0..3 {
        combo.update(&mut dev).unwrap();
    }
    let m = combo.metrics(&mut dev).unwrap();
    let tensors: Vec<_> = combo.params().map(|p| p.value).collect();
    let params = tensors.into_iter().map(|t| dev.read(t).unwrap()).collect();
    (params, vec![m.td_loss, m.conservative, m.actor_loss, m.alpha, m.log_prob, m.q_real, m.logsumexp])
}

#[test]
fn combo_steps_agree_on_cpu_and_software() {
    let (cpu, cpu_metrics) = three_steps(DeviceChoice::Cpu);
    let (sw, sw_metrics) = three_steps(crate::wgpu_choice());
    for (k, (c, s)) in cpu.iter().zip(&sw).enumerate() {
        let worst = c.iter().zip(s).map(|(a, b)| (a - b).abs() / (1e-3 + a.abs())).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "parameter tensor {k}: software differs from cpu by {worst:.2e} (relative)");
    }
    let names = ["td_loss", "conservative", "actor_loss", "alpha", "log_prob", "q_real", "logsumexp"];
    for (name, (c, s)) in names.iter().zip(cpu_metrics.iter().zip(&sw_metrics)) {
        assert!((c - s).abs() <= 1e-3 * (1.0 + c.abs()), "{name}: cpu {c} vs software {s}");
    }
}

#[test]
fn combo_step_is_deterministic_and_moves_every_network() {
    let (a, metrics) = three_steps(DeviceChoice::Cpu);
    let (b, _) = three_steps(DeviceChoice::Cpu);
    assert_eq!(a, b, "same seed, different parameters");
    assert!(metrics.iter().all(|v| v.is_finite()), "non-finite metrics {metrics:?}");
    let mut config = tiny_config();
    config.hidden = vec![8, 8];
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let (real, model) = buffers(&mut dev, config.obs_dim, config.act_dim);
    let fresh = Combo::new(&mut dev, "combo", config, &real, &model, 4).unwrap();
    let initial: Vec<_> = fresh.params().map(|p| p.value).collect();
    for (k, (t, after)) in initial.into_iter().zip(&a).enumerate() {
        assert_ne!(&dev.read(t).unwrap(), after, "parameter tensor {k} did not change in three steps");
    }
}

#[test]
fn restored_agent_continues_exactly() {
    let config = tiny_config();
    let (o, a) = (config.obs_dim, config.act_dim);
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let (real, model) = buffers(&mut dev, o, a);
    let mut first = Combo::new(&mut dev, "combo", config.clone(), &real, &model, 5).unwrap();
    for _ in 0..3 {
        first.update(&mut dev).unwrap();
    }
    first.act(&mut dev, &[0.1, 0.2, 0.3], false).unwrap();
    let counters = first.counters(&mut dev).unwrap();
    let mut snapshot = Snapshot::new(&counters).unwrap();
    first.snapshot_tensors(&mut dev, &mut snapshot).unwrap();
    // Checkpoints written before the Polyak targets lost their unused moments still load.
    let stale = first.nets.critic.target.layers[0].weight.clone();
    snapshot.tensor(format!("{}.adam_m", stale.name), &stale.shape, &vec![0.0; stale.len()]);
    let root = std::env::temp_dir().join(format!("relce-combo-ckpt-{}", std::process::id()));
    let offsets = LogOffsets { progress: 0, metrics: 0, eval: 0, events: None };
    let dir = checkpoint::write(&root, 3, None, &offsets, &snapshot, false, None).unwrap();
    let loaded = checkpoint::Checkpoint::load(&dir).unwrap();
    // Trained parameters carry their Adam moments; the targets, which no optimiser updates, do not.
    let names: Vec<&str> = loaded.tensor_names().collect();
    for p in first.params() {
        let trained = !p.name.contains("critic_target");
        assert_eq!(trained, p.slots.is_some(), "{}", p.name);
        for suffix in [".adam_m", ".adam_v"] {
            let saved = names.contains(&format!("{}{suffix}", p.name).as_str());
            assert_eq!(saved, trained || (p.name == stale.name && suffix == ".adam_m"), "{}{suffix}", p.name);
        }
    }
    // A fresh agent of the same seed (the seed keys the random streams, it is not state): the
    // trained weights, moments and counters must all come from the checkpoint.
    let mut second = Combo::new(&mut dev, "combo", config, &real, &model, 5).unwrap();
    second.restore(&mut dev, &loaded, &loaded.state().unwrap()).unwrap();
    std::fs::remove_dir_all(&root).unwrap();
    for _ in 0..2 {
        first.update(&mut dev).unwrap();
        second.update(&mut dev).unwrap();
    }
    let read_all = |dev: &mut Device, c: &Combo| c.params().map(|p| dev.read(p.value).unwrap()).collect::<Vec<_>>();
    assert_eq!(read_all(&mut dev, &first), read_all(&mut dev, &second), "restored agent diverged");
    let obs = [0.3, -0.2, 0.5];
    assert_eq!(first.act(&mut dev, &obs, false).unwrap(), second.act(&mut dev, &obs, false).unwrap());
    let (d1, d2) = (first.act(&mut dev, &obs, true).unwrap(), first.act(&mut dev, &obs, true).unwrap());
    assert_eq!(d1, d2, "deterministic actions differ");
    assert!(d1.iter().all(|v| v.abs() < 1.0));
}

#[test]
fn acting_in_pieces_reuses_one_program_and_gives_the_whole_batch_actions() {
    let config = tiny_config();
    let (o, a) = (config.obs_dim, config.act_dim);
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let (real, model) = buffers(&mut dev, o, a);
    let mut combo = Combo::new(&mut dev, "combo", config, &real, &model, 5).unwrap();
    let mut stream = HostStream::new(2, "obs");
    let obs: Vec<f32> = (0..7 * o).map(|_| stream.uniform(-1.0, 1.0)).collect();
    let whole = combo.act(&mut dev, &obs, true).unwrap();
    let (acting, actor) = (&mut combo.acting, &combo.nets.actor);
    let pieced = acting.act_in_pieces(&mut dev, actor, &obs, true, 3).unwrap();
    assert_eq!(pieced.len(), 7 * a, "one action per row, padding dropped");
    for (k, (p, w)) in pieced.iter().zip(&whole).enumerate() {
        assert!((p - w).abs() <= 1e-6, "value {k}: {p} in pieces, {w} whole");
    }
    // Fewer rows, as a rollout whose rows terminated: the 3-row program serves them.
    for rows in [5, 2, 3] {
        let sampled = acting.act_in_pieces(&mut dev, actor, &obs[..rows * o], false, 3).unwrap();
        assert_eq!(sampled.len(), rows * a);
        assert!(sampled.iter().all(|v| v.abs() < 1.0), "{sampled:?}");
    }
    assert_eq!(acting.built_row_counts(), vec![7, 3], "only the whole batch and one piece size built");
}

// -------------------------------------------------------------------------------------------------
// Learning: a one-step bandit with dataset actions near the optimum
// -------------------------------------------------------------------------------------------------

/// Mean over both critics of Q(s, a) at each (state, action) pair.
fn q_at(dev: &mut Device, combo: &Combo, obs: &[f32], actions: &[f32]) -> Vec<f32> {
    let rows = actions.len();
    let eval = combo.nets.critic.eval_tensors(dev, "probe", &combo.nets.critic.online, rows, false).unwrap();
    let s = dev.tensor_from("probe.s", &[rows, 1], obs).unwrap();
    let a = dev.tensor_from("probe.a", &[rows, 1], actions).unwrap();
    let program =
        dev.program("probe", |b| combo.nets.critic.record_eval(b, &combo.nets.critic.online, &eval, s, a)).unwrap();
    dev.run(&program).unwrap();
    let q = dev.read(eval.acts.output()).unwrap();
    (0..rows).map(|i| 0.5 * (q[i] + q[rows + i])).collect()
}

/// Trains on reward −(a − 0.5)², a ~ U(0.3, 0.7), every transition terminal; returns the mean Q
/// at dataset actions and at out-of-distribution actions (a ≤ −0.5).
fn bandit(cql_weight: f32) -> (f32, f32) {
    let mut config = ComboConfig::new(1, 1);
    config.hidden = vec![32, 32];
    config.batch = 64;
    config.critic_lr = 1e-3;
    config.cql_weight = cql_weight;
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut s = HostStream::new(11, "bandit");
    let rows = 500;
    let obs: Vec<f32> = (0..rows).map(|_| s.uniform(-1.0, 1.0)).collect();
    let action: Vec<f32> = (0..rows).map(|_| s.uniform(0.3, 0.7)).collect();
    let data = Transitions {
        reward: action.iter().map(|a| -(a - 0.5) * (a - 0.5)).collect(),
        next_obs: obs.clone(),
        terminated: vec![1.0; rows],
        obs,
        action,
    };
    let mut real = ReplayBuffer::new(&mut dev, "real", rows, 1, 1).unwrap();
    let mut model = ReplayBuffer::new(&mut dev, "model", rows, 1, 1).unwrap();
    real.push(&mut dev, &data).unwrap();
    model.push(&mut dev, &data).unwrap();
    let combo = Combo::new(&mut dev, "combo", config, &real, &model, 12).unwrap();
    for _ in 0..400 {
        combo.update(&mut dev).unwrap();
    }
    let states: Vec<f32> = (0..8).map(|i| -0.875 + 0.25 * i as f32).collect();
    let probe = |dev: &mut Device, acts: &[f32]| {
        let (o, a): (Vec<f32>, Vec<f32>) = states.iter().flat_map(|&s| acts.iter().map(move |&a| (s, a))).unzip();
        let q = q_at(dev, &combo, &o, &a);
        q.iter().sum::<f32>() / q.len() as f32
    };
    (probe(&mut dev, &[0.35, 0.5, 0.65]), probe(&mut dev, &[-0.9, -0.7, -0.5]))
}

#[test]
fn conservative_term_pushes_out_of_distribution_q_down() {
    let (data_plain, ood_plain) = bandit(0.0);
    let (data_cql, ood_cql) = bandit(5.0);
    eprintln!("β=0: Q(data) {data_plain:.3} Q(ood) {ood_plain:.3}; β=5: Q(data) {data_cql:.3} Q(ood) {ood_cql:.3}");
    // Without the term, Q fits the dataset rewards (≈ −0.01).
    assert!(data_plain.abs() < 0.1, "plain critic Q at dataset actions {data_plain}, rewards are in [−0.04, 0]");
    assert!(data_cql > ood_cql + 0.5, "β=5: Q at dataset actions {data_cql} not above out-of-distribution {ood_cql}");
    assert!(ood_cql < ood_plain - 0.5, "β=5 left out-of-distribution Q at {ood_cql} (β=0: {ood_plain})");
}

#[test]
fn bench_combo_update_prints_a_json_record() {
    let out = crate::runs::bin()
        .args(["bench", "combo-update", "--device", "cpu", "--batch", "8", "--hidden", "8", "--repeat", "2"])
        .args(["--seconds", "0.01", "--json"])
        .output()
        .expect("should run relce-gpu");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (r["bench"].as_str(), r["batch"].as_u64(), r["obs"].as_u64()),
        (Some("combo-update"), Some(8), Some(11))
    );
    assert!(r["updates_per_s"].as_f64().is_some_and(|v| v > 0.0), "{r}");
}
