//! PEX (SPEC §8.2): IQL's update step against an f64 reference (expectile loss on both sides of 0,
//! the Q target through the pre-step V, AWR weights clamped at 100 with rows above the clamp, the
//! Gaussian log-likelihood with a clamped state-independent log-std, Polyak, first Adam steps); PEX's
//! update (the policy set's composition: softmax of 10·[Q1, Q2] and the categorical draw, the
//! advantage of the composed actions with the updated V and targets, π1's AWR step, π0 untouched);
//! the ε-greedy evaluation choice and its repeatability; cpu vs the software adapter; and the jobs
//! `relce-gpu iql` and `relce-gpu pex` end to end (step-0 baseline, π0 bit-identical through online
//! training, a resume bit-identical to an uninterrupted run, the software adapter, bad values).

use std::path::{Path, PathBuf};

use relce_gpu::algo::pex::{GaussianPolicy, IqlConfig, IqlNets, IqlStep, PexActing, PexNets, PexStep, UpdateMetrics};
use relce_gpu::algo::replay::Minibatch;
use relce_gpu::compute::rng::{HostStream, device_block, key_of_seed, stream_id, unit_f32};
use relce_gpu::compute::{Device, DeviceChoice, Tensor};
use relce_gpu::nn::Param;
use relce_gpu::run::Checkpoint;

use super::{HostMlp, assert_close, device_normals};
use crate::compute::util::finite_difference;
use crate::runs::{assert_exit, assert_runs_identical, bin, scratch, stderr};

const SEED: u64 = 13;
const OBS: usize = 3;
const ACT: usize = 2;
const ROWS: usize = 5;
const TERMINATED: [f32; ROWS] = [0.0, 1.0, 0.0, 0.0, 1.0];
/// π's log-std: one inside the clamp [−5, 2], one above it (no gradient there; the kernel test
/// covers the lower side, whose σ = e⁻⁵ would drown the finite differences here).
const LOG_STD: [f32; ACT] = [0.3, 2.5];

fn config(beta: f32) -> IqlConfig {
    IqlConfig {
        obs_dim: OBS,
        act_dim: ACT,
        hidden: vec![7, 6],
        batch: ROWS,
        gamma: 0.9,
        target_update_rate: 0.1,
        lr: 1e-3,
        expectile: 0.7,
        beta,
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

fn read64(dev: &mut Device, t: Tensor) -> Vec<f64> {
    f64s(&dev.read(t).unwrap())
}

fn read_values<'a>(dev: &mut Device, params: impl Iterator<Item = &'a Param>) -> Vec<f64> {
    let tensors: Vec<Tensor> = params.map(|p| p.value).collect();
    tensors.into_iter().flat_map(|t| read64(dev, t)).collect()
}

fn read_grads<'a>(dev: &mut Device, params: impl Iterator<Item = &'a Param>) -> Vec<f64> {
    let tensors: Vec<Tensor> = params.map(|p| p.grad().unwrap()).collect();
    tensors.into_iter().flat_map(|t| read64(dev, t)).collect()
}

fn row(v: &[f64], i: usize, d: usize) -> Vec<f64> {
    v[i * d..(i + 1) * d].to_vec()
}

fn min_q(critic: &HostMlp, s: &[f64], a: &[f64]) -> f64 {
    let input = [s, a].concat();
    critic.forward(0, &input)[0].min(critic.forward(1, &input)[0])
}

/// The policy's mean tanh(MLP(s)).
fn mean(policy: &HostMlp, s: &[f64]) -> Vec<f64> {
    policy.forward(0, s).iter().map(|z| z.tanh()).collect()
}

/// log N(a; μ, e^{2·clamp(ls, −5, 2)}), summed over dimensions.
fn log_prob(mu: &[f64], log_std: &[f64], a: &[f64]) -> f64 {
    (0..a.len())
        .map(|j| {
            let l = log_std[j].clamp(-5.0, 2.0);
            -0.5 * ((a[j] - mu[j]) / l.exp()).powi(2) - l - 0.5 * (2.0 * std::f64::consts::PI).ln()
        })
        .sum()
}

/// The uniforms in [0, 1) a device `Random` kernel draws into `len` elements at draw `draw` of `stream`.
fn device_uniforms(seed: u64, stream: &str, draw: u32, len: usize) -> Vec<f64> {
    (0..len as u32)
        .map(|i| f64::from(unit_f32(device_block(key_of_seed(seed), stream_id(stream), draw, i)[0])))
        .collect()
}

/// Adam's first step from zero moments: each value moves by lr·g/(|g| + ε).
fn first_adam_step(p: &[f64], g: &[f64], lr: f64) -> Vec<f64> {
    p.iter().zip(g).map(|(p, g)| p - lr * g / (g.abs() + 1e-8)).collect()
}

/// Random values in [lo, hi) from `s`.
fn values(s: &mut HostStream, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| s.uniform(lo, hi)).collect()
}

/// Moves every target-critic value by U(±0.3) (so a target read from the wrong network shows) and
/// sets the policy's log-std to [`LOG_STD`].
fn perturb(dev: &mut Device, nets: &IqlNets, s: &mut HostStream) {
    let targets: Vec<(Tensor, usize)> = nets.critic.target.params().map(|p| (p.value, p.len())).collect();
    for (t, n) in targets {
        let moved: Vec<f32> = dev.read(t).unwrap().iter().zip(values(s, n, -0.3, 0.3)).map(|(v, d)| v + d).collect();
        dev.write(t, &moved).unwrap();
    }
    dev.write(nets.policy.log_std.value, &LOG_STD).unwrap();
}

/// The hand-filled batch: (obs, action, reward, next_obs, terminated) in f64 and the device minibatch.
struct Batch {
    mb: Minibatch,
    obs: Vec<f64>,
    action: Vec<f64>,
    reward: Vec<f64>,
    next_obs: Vec<f64>,
    done: Vec<f64>,
}

fn batch(dev: &mut Device, s: &mut HostStream) -> Batch {
    let mb = Minibatch::new(dev, "mb", ROWS, OBS, ACT).unwrap();
    let (obs, action, next_obs) =
        (values(s, ROWS * OBS, -1.0, 1.0), values(s, ROWS * ACT, -1.2, 1.2), values(s, ROWS * OBS, -1.0, 1.0));
    let reward = values(s, ROWS, -2.0, 3.0);
    for (t, v) in [(mb.obs, &obs), (mb.action, &action), (mb.next_obs, &next_obs), (mb.reward, &reward)] {
        dev.write(t, v).unwrap();
    }
    dev.write(mb.terminated, &TERMINATED).unwrap();
    Batch {
        mb,
        obs: f64s(&obs),
        action: f64s(&action),
        reward: f64s(&reward),
        next_obs: f64s(&next_obs),
        done: f64s(&TERMINATED),
    }
}

/// V(s) of the host value network.
fn v(value: &HostMlp, s: &[f64]) -> f64 {
    value.forward(0, s)[0]
}

/// The V step, the Q step and Polyak of one update, checked against the f64 reference; the networks
/// before (`*0`) and after (`*1`) the step are the caller's reads.
struct Nets {
    critic: HostMlp,
    target: HostMlp,
    value: HostMlp,
}

fn read_nets(dev: &mut Device, nets: &IqlNets) -> Nets {
    Nets {
        critic: HostMlp::read(dev, &nets.critic.online),
        target: HostMlp::read(dev, &nets.critic.target),
        value: HostMlp::read(dev, &nets.value),
    }
}

fn check_value_and_critic(
    dev: &mut Device,
    nets: &IqlNets,
    c: &IqlConfig,
    b: &Batch,
    (n0, n1): (&Nets, &Nets),
    m: &UpdateMetrics,
) {
    let (o, a) = (OBS, ACT);
    let tau = f64::from(c.expectile);
    let q_t: Vec<f64> = (0..ROWS).map(|i| min_q(&n0.target, &row(&b.obs, i, o), &row(&b.action, i, a))).collect();
    let v_loss = |p: &[f64]| {
        let value = n0.value.with_flat(p);
        (0..ROWS)
            .map(|i| {
                let diff = q_t[i] - v(&value, &row(&b.obs, i, o));
                (if diff > 0.0 { tau } else { 1.0 - tau }) * diff * diff
            })
            .sum::<f64>()
            / ROWS as f64
    };
    let psi0 = n0.value.flat();
    assert_close("V loss", &[f64::from(m.value_loss)], &[v_loss(&psi0)], 1e-6, 1e-5);
    let v_grad = read_grads(dev, nets.value.params());
    assert_close("V gradient", &v_grad, &finite_difference(v_loss, &psi0), 1e-5, 1e-4);
    let lr = f64::from(c.lr);
    assert_close("V after its Adam step", &n1.value.flat(), &first_adam_step(&psi0, &v_grad, lr), 1e-6, 1e-5);
    let q_mean = q_t.iter().sum::<f64>() / ROWS as f64;
    assert_close("mean min Q'(s, a)", &[f64::from(m.q)], &[q_mean], 1e-6, 1e-5);

    // Q on y = r + γ(1 − d)·V(s′) with V before its step; the loss averages both critics' MSE.
    let gamma = f64::from(c.gamma);
    let y: Vec<f64> =
        (0..ROWS).map(|i| b.reward[i] + gamma * (1.0 - b.done[i]) * v(&n0.value, &row(&b.next_obs, i, o))).collect();
    let q_loss = |p: &[f64]| {
        let critic = n0.critic.with_flat(p);
        (0..2)
            .map(|e| {
                (0..ROWS)
                    .map(|i| (critic.forward(e, &[row(&b.obs, i, o), row(&b.action, i, a)].concat())[0] - y[i]).powi(2))
                    .sum::<f64>()
                    / ROWS as f64
            })
            .sum::<f64>()
            / 2.0
    };
    let phi0 = n0.critic.flat();
    assert_close("Q loss", &[f64::from(m.critic_loss)], &[q_loss(&phi0)], 1e-6, 1e-5);
    let q_grad = read_grads(dev, nets.critic.online.params());
    assert_close("Q gradient", &q_grad, &finite_difference(q_loss, &phi0), 1e-5, 1e-4);
    assert_close("Q after its Adam step", &n1.critic.flat(), &first_adam_step(&phi0, &q_grad, lr), 1e-6, 1e-5);
    let t = f64::from(c.target_update_rate);
    let polyak: Vec<f64> = n0.target.flat().iter().zip(n1.critic.flat()).map(|(x, y)| (1.0 - t) * x + t * y).collect();
    assert_close("Polyak targets", &n1.target.flat(), &polyak, 1e-7, 1e-6);
}

/// The AWR loss mean(min(exp(β·adv), 100)·(−log π(target|s))) as a function of the policy's values
/// (MLP values, then log-std), and its value at `theta`.
fn awr_loss(policy0: &HostMlp, obs: &[f64], targets: &[f64], weights: &[f64]) -> impl Fn(&[f64]) -> f64 {
    let n = policy0.flat().len();
    move |p: &[f64]| {
        let policy = policy0.with_flat(&p[..n]);
        (0..ROWS)
            .map(|i| -weights[i] * log_prob(&mean(&policy, &row(obs, i, OBS)), &p[n..], &row(targets, i, ACT)))
            .sum::<f64>()
            / ROWS as f64
    }
}

fn awr_weights(adv: &[f64], beta: f64) -> Vec<f64> {
    adv.iter().map(|a| (beta * a).exp().min(100.0)).collect()
}

#[test]
fn iql_step_matches_the_f64_reference_on_both_sides_of_the_expectile_and_the_clamp() {
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let nets = IqlNets::new(&mut dev, &config(1.0), SEED, "iql.policy", None).unwrap();
    let mut s = HostStream::new(SEED, "test.pex.iql");
    perturb(&mut dev, &nets, &mut s);
    let b = batch(&mut dev, &mut s);
    // V's output bias moved to the median advantage, so that advantages fall on both sides of 0.
    let n0 = read_nets(&mut dev, &nets);
    let adv_of = |n: &Nets| -> Vec<f64> {
        (0..ROWS)
            .map(|i| {
                min_q(&n.target, &row(&b.obs, i, OBS), &row(&b.action, i, ACT)) - v(&n.value, &row(&b.obs, i, OBS))
            })
            .collect()
    };
    let mut sorted = adv_of(&n0);
    sorted.sort_by(f64::total_cmp);
    let bias = nets.value.layers.last().unwrap().bias.as_ref().unwrap().value;
    let moved = dev.read(bias).unwrap()[0] + sorted[ROWS / 2] as f32 + 0.01;
    dev.write(bias, &[moved]).unwrap();
    let n0 = read_nets(&mut dev, &nets);
    let adv0 = adv_of(&n0);
    assert!(
        adv0.iter().filter(|&&a| a > 0.0).count() >= 2 && adv0.iter().filter(|&&a| a < 0.0).count() >= 2,
        "{adv0:?}"
    );
    // β puts the largest advantage's weight at 100·e: above the clamp; the negative ones below 1.
    let max_adv = adv0.iter().copied().fold(f64::MIN, f64::max);
    let beta = ((100f64.ln() + 1.0) / max_adv) as f32;
    let c = config(beta);
    let weights = awr_weights(&adv0, f64::from(beta));
    assert!(adv0.iter().any(|a| (f64::from(beta) * a).exp() > 100.0), "a row above the clamp");
    assert!(weights.iter().any(|&w| w < 1.0), "rows below the clamp");

    let step = IqlStep::new(&mut dev, "step", &nets, &c, &b.mb).unwrap();
    let program = dev.program("step", |p| step.record(p, &nets, &b.mb)).unwrap();
    let policy0 = HostMlp::read(&mut dev, &nets.policy.mlp);
    let theta0 = [policy0.flat(), f64s(&LOG_STD)].concat();
    dev.run(&program).unwrap();
    let m = step.metrics(&mut dev).unwrap();
    let n1 = read_nets(&mut dev, &nets);
    check_value_and_critic(&mut dev, &nets, &c, &b, (&n0, &n1), &m);

    // The policy step on the batch's actions, weighted with the advantage of the pre-step V.
    let loss = awr_loss(&policy0, &b.obs, &b.action, &weights);
    assert_close("policy loss", &[f64::from(m.policy_loss)], &[loss(&theta0)], 1e-6, 1e-5);
    let grad = read_grads(&mut dev, nets.policy.params());
    let fd = finite_difference(&loss, &theta0);
    assert_eq!(fd[fd.len() - 1], 0.0, "the reference is flat above the log-std clamp");
    assert_close("policy gradient (MLP and log-std)", &grad, &fd, 1e-5, 1e-4);
    let theta1 = read_values(&mut dev, nets.policy.params());
    assert_close("policy after its Adam step", &theta1, &first_adam_step(&theta0, &grad, f64::from(c.lr)), 1e-6, 1e-5);
    assert_eq!(theta1[theta1.len() - 1], f64::from(LOG_STD[1]), "a log-std above the clamp stays put");
}

/// π0 (frozen) with random values in ±0.5, log-std [0.1, −0.4].
fn fill_offline(dev: &mut Device, pi0: &GaussianPolicy, s: &mut HostStream) {
    let tensors: Vec<(Tensor, usize)> = pi0.mlp.params().map(|p| (p.value, p.len())).collect();
    for (t, n) in tensors {
        dev.write(t, &values(s, n, -0.5, 0.5)).unwrap();
    }
    dev.write(pi0.log_std.value, &[0.1, -0.4]).unwrap();
}

fn pex_nets(dev: &mut Device, c: &IqlConfig, s: &mut HostStream) -> PexNets {
    let nets = PexNets {
        iql: IqlNets::new(dev, c, SEED, "pex.policy", None).unwrap(),
        offline: GaussianPolicy::frozen(dev, "iql.policy", c).unwrap(),
    };
    fill_offline(dev, &nets.offline, s);
    perturb(dev, &nets.iql, s);
    nets
}

#[test]
fn pex_step_composes_actions_from_the_softmax_and_trains_pi1_only() {
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let c = config(3.0);
    let mut s = HostStream::new(SEED, "test.pex.step");
    let nets = pex_nets(&mut dev, &c, &mut s);
    let b = batch(&mut dev, &mut s);
    let step = PexStep::new(&mut dev, "pex.update", &nets, &c, &b.mb, (SEED, 10.0)).unwrap();
    let program = dev.program("step", |p| step.record(p, &nets, &b.mb)).unwrap();
    let pi0_before = read_values(&mut dev, nets.offline.params());
    let pi0 = HostMlp::read(&mut dev, &nets.offline.mlp);
    let pi1 = HostMlp::read(&mut dev, &nets.iql.policy.mlp);
    let theta0 = [pi1.flat(), f64s(&LOG_STD)].concat();
    dev.run(&program).unwrap();
    let m = step.metrics(&mut dev).unwrap();
    let n1 = read_nets(&mut dev, &nets.iql);

    // The composition at the batch states with the stepped critics: a1 = π0's mean, a2 = π1's
    // sample, P(a2) = softmax(10·[Q1, Q2])[1], a2 where the uniform draw is below it.
    let (o, a) = (OBS, ACT);
    let noise = device_normals(SEED, "pex.update.compose.noise", 0, ROWS * a);
    let u = device_uniforms(SEED, "pex.update.compose.choice", 0, ROWS);
    let (mut want_p2, mut want_choice, mut want_action) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..ROWS {
        let st = row(&b.obs, i, o);
        let a1 = mean(&pi0, &st);
        let a2: Vec<f64> = (0..a)
            .map(|j| mean(&pi1, &st)[j] + f64::from(LOG_STD[j]).clamp(-5.0, 2.0).exp() * noise[i * a + j])
            .collect();
        let (q1, q2) = (10.0 * min_q(&n1.critic, &st, &a1), 10.0 * min_q(&n1.critic, &st, &a2));
        let p2 = q2.exp() / (q1.exp() + q2.exp());
        want_p2.push(p2);
        want_choice.push(if p2 > u[i] { 1.0 } else { 0.0 });
        want_action.extend(if p2 > u[i] { a2 } else { a1 });
    }
    let compose = step.composed();
    assert_close("P(a2) = softmax(10·[Q1, Q2])[1]", &read64(&mut dev, compose.p2), &want_p2, 1e-6, 1e-4);
    assert_eq!(read64(&mut dev, compose.choice), want_choice, "the categorical draw");
    assert!(want_choice.contains(&0.0) && want_choice.contains(&1.0), "both members chosen: {want_choice:?}");
    let action = read64(&mut dev, compose.action);
    assert_close("composed actions", &action, &want_action, 1e-6, 1e-5);

    // adv = min Q'(s, a_c) − V(s) with the stepped targets and V; π1's AWR step towards a_c.
    let adv: Vec<f64> = (0..ROWS)
        .map(|i| min_q(&n1.target, &row(&b.obs, i, o), &row(&action, i, a)) - v(&n1.value, &row(&b.obs, i, o)))
        .collect();
    assert_close("advantage of the composed actions", &read64(&mut dev, step.composed_adv()), &adv, 1e-6, 1e-5);
    let weights = awr_weights(&adv, f64::from(c.beta));
    let loss = awr_loss(&pi1, &b.obs, &action, &weights);
    assert_close("π1 loss", &[f64::from(m.policy_loss)], &[loss(&theta0)], 1e-6, 1e-5);
    let grad = read_grads(&mut dev, nets.iql.policy.params());
    assert_close("π1 gradient", &grad, &finite_difference(&loss, &theta0), 1e-5, 1e-4);
    assert_eq!(read_values(&mut dev, nets.offline.params()), pi0_before, "π0 must not change");
}

#[test]
fn evaluation_choice_is_epsilon_greedy_and_repeats_once_its_counter_is_reset() {
    let rows = 37;
    let eps = 0.3;
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let c = IqlConfig { batch: 2, ..config(3.0) };
    let mut s = HostStream::new(SEED, "test.pex.eval");
    let nets = pex_nets(&mut dev, &c, &mut s);
    let mut acting = PexActing::new(&mut dev, SEED, 10.0, eps).unwrap();
    let obs = values(&mut s, rows * OBS, -1.0, 1.0);
    let got = acting.act(&mut dev, &nets, &obs, true).unwrap();

    let (pi0, pi1) = (HostMlp::read(&mut dev, &nets.offline.mlp), HostMlp::read(&mut dev, &nets.iql.policy.mlp));
    let critic = HostMlp::read(&mut dev, &nets.iql.critic.online);
    let obs64 = f64s(&obs);
    let draw = |name: &str, n: usize| device_uniforms(SEED, &format!("pex.eval{rows}.{name}"), 0, n);
    let noise = device_normals(SEED, &format!("pex.eval{rows}.noise"), 0, rows * ACT);
    let (u_gate, u_choice, u_explore) = (draw("gate", rows), draw("choice", rows), draw("explore", rows));
    let (mut want, mut explored, mut sampled) = (Vec::new(), 0, 0);
    for i in 0..rows {
        let st = row(&obs64, i, OBS);
        let a1 = mean(&pi0, &st);
        let gate = if f64::from(eps) > u_gate[i] { 1.0 } else { 0.0 };
        sampled += gate as usize;
        let a2: Vec<f64> = (0..ACT)
            .map(|j| mean(&pi1, &st)[j] + gate * f64::from(LOG_STD[j]).clamp(-5.0, 2.0).exp() * noise[i * ACT + j])
            .collect();
        let (q1, q2) = (min_q(&critic, &st, &a1), min_q(&critic, &st, &a2));
        let p2 = 1.0 / (1.0 + (-10.0 * (q2 - q1)).exp());
        let explore = f64::from(eps) > u_explore[i];
        explored += usize::from(explore);
        let take_a2 = if explore { p2 > u_choice[i] } else { q2 > q1 };
        want.extend(if take_a2 { a2 } else { a1 });
    }
    assert!(explored > 0 && explored < rows && sampled > 0 && sampled < rows, "{explored} explored, {sampled} sampled");
    assert_close("ε-greedy composed actions", &f64s(&got), &want, 1e-6, 1e-5);
    // The next call draws anew; with the counter back at 0 the same actions, bit for bit.
    let again = acting.act(&mut dev, &nets, &obs, true).unwrap();
    assert_ne!(again, got, "a second draw repeated the first");
    dev.write_u32(acting.eval_counter, &[0]).unwrap();
    assert_eq!(acting.act(&mut dev, &nets, &obs, true).unwrap(), got, "an evaluation repeats from counter 0");
}

/// Two IQL updates and one PEX update on the same batch; every parameter after them.
fn updates_on(choice: DeviceChoice) -> Vec<f64> {
    let mut dev = Device::new(choice).unwrap_or_else(|e| panic!("{choice:?}: {e}"));
    let c = config(3.0);
    let mut s = HostStream::new(SEED, "test.pex.backends");
    let nets = pex_nets(&mut dev, &c, &mut s);
    let b = batch(&mut dev, &mut s);
    let iql = IqlStep::new(&mut dev, "iql", &nets.iql, &c, &b.mb).unwrap();
    let pex = PexStep::new(&mut dev, "pex", &nets, &c, &b.mb, (SEED, 10.0)).unwrap();
    let iql_program = dev.program("iql", |p| iql.record(p, &nets.iql, &b.mb)).unwrap();
    let pex_program = dev.program("pex", |p| pex.record(p, &nets, &b.mb)).unwrap();
    for program in [&iql_program, &iql_program, &pex_program] {
        dev.run(program).unwrap();
    }
    read_values(&mut dev, nets.iql.params())
}

#[test]
fn iql_and_pex_updates_agree_on_cpu_and_software() {
    let (cpu, software) = (updates_on(DeviceChoice::Cpu), updates_on(crate::wgpu_choice()));
    assert_close("parameters after the updates, software vs cpu", &software, &cpu, 1e-5, 1e-4);
}

// -------------------------------------------------------------------------------------------------
// The jobs
// -------------------------------------------------------------------------------------------------

const IQL_STEPS: u64 = 300;
const PEX_STEPS: u64 = 1200;

/// IQL on the 3000-transition random pendulum dataset: hidden [16, 16], batch 32, 300 steps, a
/// checkpoint every 100 steps (all kept), evaluations of two episodes every 150 steps.
fn iql_config(dir: &Path, device: &str) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"iql\"\nseed = 3\ndevice = \"{device}\"\n\
         data_dir = \"{}\"\nlog_interval = 50\ncheckpoint_interval = 100\nkeep_last = 10\n\n\
         [dataset]\nenv = \"invertedpendulum\"\nfiles = [\"invertedpendulum-random.hdf5\"]\n\n\
         [iql]\nhidden = [16, 16]\nbatch = 32\n\n\
         [train]\nsteps = {IQL_STEPS}\neval_every = 150\neval_episodes = 2\n",
        dir.join("data").display()
    );
    let path = dir.join(format!("iql-{device}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// PEX from that run: 1200 steps, updates after 200 online transitions, evaluations of two episodes
/// every 500 steps, a checkpoint at the first episode end after every 200 steps, all kept.
fn pex_config(dir: &Path, iql_run: &Path, device: &str) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"pex\"\nseed = 8\ndevice = \"{device}\"\n\
         log_interval = 100\ncheckpoint_interval = 200\nkeep_last = 100\n\n\
         [offline]\nrun_dir = \"{}\"\n\n\
         [online]\ntotal_steps = {PEX_STEPS}\neval_every = 500\neval_episodes = 2\nperturbation = \"random\"\n\n\
         [pex]\ninitial_steps = 200\nbuffer_capacity = 5000\n",
        iql_run.display()
    );
    let path = dir.join(format!("pex-{device}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn job(command: &str, config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg(command).arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

/// The steps of a run's `eval.csv` rows.
fn eval_steps(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    text.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect()
}

fn last_checkpoint(run: &Path) -> Checkpoint {
    let newest = relce_gpu::run::checkpoint::latest(&run.join("ckpt")).unwrap().expect("a checkpoint");
    Checkpoint::load(&newest).unwrap()
}

/// The tensors of `ckpt` whose names start with `prefix`, by name.
fn tensors(ckpt: &Checkpoint, prefix: &str, shapes: &[(String, Vec<usize>)]) -> Vec<(String, Vec<f32>)> {
    shapes
        .iter()
        .filter(|(n, _)| n.starts_with(prefix) && !n.contains(".adam_"))
        .map(|(n, shape)| (n.clone(), ckpt.tensor(n, shape).unwrap().to_vec()))
        .collect()
}

fn policy_shapes() -> Vec<(String, Vec<usize>)> {
    let (o, a, h) = (4, 1, 16);
    [("l0.weight", vec![1, o, h]), ("l0.bias", vec![1, h]), ("l1.weight", vec![1, h, h]), ("l1.bias", vec![1, h])]
        .into_iter()
        .chain([("l2.weight", vec![1, h, a]), ("l2.bias", vec![1, a]), ("log_std", vec![a])])
        .map(|(n, s)| (format!("iql.policy.{n}"), s))
        .collect()
}

#[test]
fn iql_then_pex_run_end_to_end_keep_pi0_and_resume_bit_identically() {
    let dir = scratch("pex");
    super::offline::dataset(&dir);
    let iql_run = dir.join("iql");
    let out = job("iql", &iql_config(&dir, "cpu"), &iql_run, &[]);
    assert_exit(&out, 0);
    assert_eq!(eval_steps(&iql_run), [150, 150, 300, 300], "IQL evaluations");
    let progress = std::fs::read_to_string(iql_run.join("progress.csv")).unwrap();
    assert!(progress.lines().next().unwrap().contains("losses/value"), "{progress}");
    // IQL resumed from its step-100 checkpoint (the cosine rate follows the restored Adam step)
    // rewrites the same future as an uninterrupted run.
    let iql_reference = dir.join("iql-reference");
    std::fs::rename(&iql_run, &iql_reference).unwrap();
    assert_exit(&job("iql", &iql_config(&dir, "cpu"), &iql_run, &[]), 0);
    let out = bin().arg("iql").arg("--resume").arg(iql_run.join("ckpt/step_0000000100")).output().unwrap();
    assert_exit(&out, 0);
    assert_runs_identical(&iql_reference, &iql_run, IQL_STEPS);

    let cfg = pex_config(&dir, &iql_run, "cpu");
    let run = dir.join("run");
    let out = job("pex", &cfg, &run, &[]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("offline policy alone"), "{}", stderr(&out));
    assert_eq!(eval_steps(&run), [0, 0, 500, 500, 1000, 1000, 1200, 1200], "PEX evaluations");
    let progress = std::fs::read_to_string(run.join("progress.csv")).unwrap();
    let header: Vec<&str> = progress.lines().next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == "losses/actor").expect("an actor loss column");
    let losses: Vec<f64> = progress.lines().skip(1).filter_map(|l| l.split(',').nth(k)?.parse().ok()).collect();
    assert!(losses.len() >= 5 && losses.iter().all(|v| v.is_finite()), "π1 losses {losses:?}");

    // π0 is the IQL policy, bit for bit, after 1000 online updates.
    let shapes = policy_shapes();
    let offline = tensors(&last_checkpoint(&iql_run), "iql.policy.", &shapes);
    assert_eq!(offline.len(), 7);
    assert_eq!(tensors(&last_checkpoint(&run), "iql.policy.", &shapes), offline, "π0 changed online");

    // A second run made the same way, resumed from a mid-run checkpoint, rewrites the same future.
    let reference = dir.join("reference");
    std::fs::rename(&run, &reference).unwrap();
    assert_exit(&job("pex", &cfg, &run, &[]), 0);
    let mid = relce_gpu::run::checkpoint::list(&run.join("ckpt"))
        .unwrap()
        .into_iter()
        .find(|(step, _)| (400..PEX_STEPS).contains(step))
        .expect("a checkpoint between 400 and the end");
    let out = bin().arg("pex").arg("--resume").arg(&mid.1).output().unwrap();
    assert_exit(&out, 0);
    assert_runs_identical(&reference, &run, PEX_STEPS);
}

#[test]
fn pex_runs_on_the_software_adapter() {
    let dir = scratch("pex-software");
    super::offline::dataset(&dir);
    let iql_run = dir.join("iql");
    let iql = iql_config(&dir, "software");
    assert_exit(&job("iql", &iql, &iql_run, &["--set", "train.steps=100", "--set", "train.eval_every=100"]), 0);
    let cfg = pex_config(&dir, &iql_run, "software");
    let run = dir.join("pex");
    let out = job("pex", &cfg, &run, &["--set", "online.total_steps=300", "--set", "pex.initial_steps=100"]);
    assert_exit(&out, 0);
    assert_eq!(eval_steps(&run), [0, 0, 300, 300]);
}

#[test]
fn bad_values_exit_2_naming_the_key() {
    let dir = scratch("pex-bad");
    let iql = iql_config(&dir, "cpu");
    for (key, value) in [("iql.expectile", "1.5"), ("iql.beta", "0"), ("train.steps", "0"), ("iql.batch", "1")] {
        let out = job("iql", &iql, &dir.join("iql"), &["--set", &format!("{key}={value}")]);
        assert_exit(&out, 2);
        assert!(stderr(&out).contains(key), "{key}: {}", stderr(&out));
    }
    let pex = pex_config(&dir, &dir.join("no-such-run"), "cpu");
    for (key, value) in [("pex.epsilon", "2"), ("pex.inv_temperature", "-1"), ("online.eval_episodes", "0")] {
        let out = job("pex", &pex, &dir.join("pex"), &["--set", &format!("{key}={value}")]);
        assert_exit(&out, 2);
        assert!(stderr(&out).contains(key), "{key}: {}", stderr(&out));
    }
    let out = job("pex", &pex, &dir.join("pex"), &[]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("offline.run_dir"), "{}", stderr(&out));
}

#[test]
fn bench_pex_step_reports_steps_and_gflop_per_update() {
    let out = bin()
        .args(["bench", "pex-step", "--device", "cpu", "--batch", "10", "--obs", "3", "--act", "2"])
        .args(["--hidden", "8,4", "--seconds", "0.05", "--json"])
        .output()
        .unwrap();
    assert_exit(&out, 0);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((r["bench"].as_str(), r["batch"].as_u64()), (Some("pex-step"), Some(10)));
    assert!(r["updates_per_s"].as_f64().is_some_and(|v| v > 0.0) && r["updates"].as_u64() >= Some(5), "{r}");
    // The products of one update, counted by hand: forward layers (rows·in·out each) of V at s and s',
    // twin Q and target Q at (s, a), π1 at s, then the composition (π0, two Q evaluations), the
    // target Q and V at a_c; backward passes of V, Q and π1 (two products per layer, the first
    // layer's input gradient skipped).
    let (b, o, a) = (10.0, 3.0, 2.0);
    let mlp = |sizes: &[f64]| sizes.windows(2).map(|w| b * w[0] * w[1]).sum::<f64>();
    let (v, q, pi) = (mlp(&[o, 8.0, 4.0, 1.0]), 2.0 * mlp(&[o + a, 8.0, 4.0, 1.0]), mlp(&[o, 8.0, 4.0, a]));
    let backward = |sizes: &[f64], e: f64| e * (2.0 * mlp(sizes) - b * sizes[0] * sizes[1]);
    let forward = 2.0 * v + 2.0 * q + pi + pi + 2.0 * q + q + v;
    let back =
        backward(&[o, 8.0, 4.0, 1.0], 1.0) + backward(&[o + a, 8.0, 4.0, 1.0], 2.0) + backward(&[o, 8.0, 4.0, a], 1.0);
    let want = 2.0 * (forward + back) / 1e9;
    let got = r["gflop_per_update"].as_f64().unwrap();
    assert!((got - want).abs() < 1e-12, "GFLOP per update {got}, expected {want}");
    let out = bin().args(["bench", "pex-step", "--device", "cpu", "--batch", "1"]).output().unwrap();
    assert_exit(&out, 2);
}
