//! PEARL (SPEC §8.3): the product-of-Gaussians posterior, z and the KL term against f64 formulas
//! and finite differences (a clamped variance included); the encoder's gradient from the full
//! update equals its gradient from the Q loss + KL alone, bit for bit; the update's losses against
//! an f64 reference; per-MDP bookkeeping (episodes land in their task's rows, an update's RL and
//! context rows of a task come from that task only); the acting posterior after k steps against the
//! host product of the k factors (with a reset); and the job `relce-gpu pearl` end to end (step-0
//! evaluation, resume bit-identical, the software adapter, bad values exit 2 naming the key).

use std::path::{Path, PathBuf};

use relce_gpu::algo::online::{Evaluable, Policy, Stepper, open_run};
use relce_gpu::algo::pearl::buffers::TaskBuffers;
use relce_gpu::algo::pearl::{PearlActing, PearlNets, PearlSection, PearlStep, Posterior, UpdateBatch};
use relce_gpu::algo::replay::{ReplayBuffer, Transitions};
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice, Tensor};
use relce_gpu::env::{Env, EnvConfig, PerturbationSpec, Task};
use relce_gpu::run::checkpoint::Choice;

use super::{HostMlp, assert_close, device_normals};
use crate::compute::util::finite_difference;
use crate::runs::{assert_exit, assert_runs_identical, bin, scratch, stderr};

const SEED: u64 = 21;

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

fn read64(dev: &mut Device, t: Tensor) -> Vec<f64> {
    f64s(&dev.read(t).unwrap())
}

fn values(s: &mut HostStream, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| s.uniform(lo, hi)).collect()
}

fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The product of the factors of `head` rows (each [μ | s]) of each group: (μ, σ²) per group, latent.
fn product(head: &[f64], groups: usize, rows: usize, latent: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut mu, mut var) = (vec![0.0; groups * latent], vec![0.0; groups * latent]);
    for g in 0..groups {
        for l in 0..latent {
            let (mut p, mut w) = (0.0, 0.0);
            for r in 0..rows {
                let row = &head[(g * rows + r) * 2 * latent..];
                let v = softplus(row[latent + l]).max(f64::from(relce_gpu::algo::pearl::MIN_VARIANCE));
                p += 1.0 / v;
                w += row[l] / v;
            }
            var[g * latent + l] = 1.0 / p;
            mu[g * latent + l] = w / p;
        }
    }
    (mu, var)
}

/// z = μ + σ·ε and λ·Σ KL(N(μ, σ²) ‖ N(0, I)).
fn z_and_kl(mu: &[f64], var: &[f64], noise: &[f64], lambda: f64) -> (Vec<f64>, f64) {
    let z = (0..mu.len()).map(|i| mu[i] + var[i].sqrt() * noise[i]).collect();
    let kl = (0..mu.len()).map(|i| 0.5 * (var[i] + mu[i] * mu[i] - 1.0 - var[i].ln())).sum::<f64>();
    (z, lambda * kl)
}

#[test]
fn product_of_gaussians_and_kl_match_f64_with_gradients_through_a_clamped_variance() {
    // 3 tasks × 7 context rows × latent 2: no dimension is a power of two or equal to another.
    let (groups, rows, latent, lambda) = (3, 7, 2, 0.3);
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let posterior = Posterior::new(&mut dev, "pog", (groups, rows, latent), lambda).unwrap();
    let head_t = dev.tensor("pog.head", &[groups * rows, 2 * latent]).unwrap();
    let d_head = dev.tensor("pog.d_head_out", &[groups * rows, 2 * latent]).unwrap();
    let counter = dev.tensor_u32("pog.counter", &[1]).unwrap();
    let mut s = HostStream::new(SEED, "test.pog");
    let mut head = values(&mut s, groups * rows * 2 * latent, -2.0, 2.0);
    // Row 0 of task 1: σ² of dimension 1 below the clamp (softplus(−20) ≈ 2e-9 < 1e-7).
    head[(rows * 2 * latent) + latent + 1] = -20.0;
    let w = values(&mut s, groups * latent, -1.0, 1.0);
    dev.write(head_t, &head).unwrap();
    dev.write(posterior.d_z, &w).unwrap();
    let program = dev
        .program("pog", |b| {
            posterior.record_forward(b, head_t, counter, (SEED, "test.noise"))?;
            posterior.record_backward(b, d_head)
        })
        .unwrap();
    dev.run(&program).unwrap();

    let head64 = f64s(&head);
    let noise = device_normals(SEED, "test.noise", 0, groups * latent);
    let (mu, var) = product(&head64, groups, rows, latent);
    let (z, kl) = z_and_kl(&mu, &var, &noise, f64::from(lambda));
    assert_close("μ", &read64(&mut dev, posterior.mu), &mu, 1e-6, 1e-5);
    assert_close("σ²", &read64(&mut dev, posterior.var), &var, 1e-12, 1e-5);
    assert!((var[latent + 1] - 1e-7).abs() < 1e-9, "the clamped factor dominates: σ² {}", var[latent + 1]);
    assert_close("z", &read64(&mut dev, posterior.z), &z, 1e-6, 1e-5);
    assert_close("KL", &read64(&mut dev, posterior.kl), &[kl], 1e-6, 1e-5);

    // d(Σ w·z + KL)/d head by central differences of the f64 formulas.
    let w64 = f64s(&w);
    let loss = |h: &[f64]| {
        let (mu, var) = product(h, groups, rows, latent);
        let (z, kl) = z_and_kl(&mu, &var, &noise, f64::from(lambda));
        z.iter().zip(&w64).map(|(z, w)| z * w).sum::<f64>() + kl
    };
    let want = finite_difference(loss, &head64);
    let got = read64(&mut dev, d_head);
    assert_close("d head", &got, &want, 1e-4, 2e-3);
    let clamped = rows * 2 * latent + latent + 1;
    assert_eq!(got[clamped], 0.0, "no gradient below the variance clamp");
    assert!(got.iter().filter(|g| g.abs() > 1e-3).count() > got.len() / 2, "gradients are not trivially 0");
}

fn small_config() -> PearlSection {
    PearlSection {
        latent: 3,
        encoder_hidden: vec![7, 6],
        hidden: vec![9, 5],
        meta_batch: 3,
        batch: 4,
        context_batch: 5,
        kl_lambda: 0.2,
        initial_steps: 0,
        ..PearlSection::default()
    }
}

const OBS: usize = 3;
const ACT: usize = 2;

/// A buffer of `n` random transitions (a third of them terminated).
fn random_buffer(dev: &mut Device, n: usize, s: &mut HostStream) -> (ReplayBuffer, Transitions) {
    let mut buffer = ReplayBuffer::new(dev, "test.buffer", n, OBS, ACT).unwrap();
    let t = Transitions {
        obs: values(s, n * OBS, -1.0, 1.0),
        action: values(s, n * ACT, -0.9, 0.9),
        reward: values(s, n, -1.0, 1.0),
        next_obs: values(s, n * OBS, -1.0, 1.0),
        terminated: (0..n).map(|i| f32::from(u8::from(i % 3 == 0))).collect(),
    };
    buffer.push(dev, &t).unwrap();
    (buffer, t)
}

fn grads(dev: &mut Device, nets: &relce_gpu::nn::Mlp) -> Vec<f32> {
    let tensors: Vec<Tensor> = nets.params().map(|p| p.grad().unwrap()).collect();
    tensors.into_iter().flat_map(|t| dev.read(t).unwrap()).collect()
}

#[test]
fn the_encoder_gradient_of_the_full_update_is_that_of_the_q_loss_and_kl_alone() {
    let config = small_config();
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut s = HostStream::new(SEED, "test.isolation");
    let nets = PearlNets::new(&mut dev, &config, OBS, ACT, SEED).unwrap();
    let (buffer, _) = random_buffer(&mut dev, 40, &mut s);
    let batch = UpdateBatch::new(&mut dev, "u", &nets, &config).unwrap();
    let step = PearlStep::new(&mut dev, "u", &nets, &config, &batch, SEED).unwrap();
    let rl: Vec<u32> = (0..12).map(|_| s.index(40)).collect();
    let context: Vec<u32> = (0..15).map(|_| s.index(40)).collect();
    dev.write_u32(batch.rl.index, &rl).unwrap();
    dev.write_u32(batch.context.index, &context).unwrap();
    let q_and_kl = dev
        .program("q_and_kl", |b| {
            batch.record(b, &buffer)?;
            step.record_q_and_encoder(b, &nets, &batch)
        })
        .unwrap();
    let full = dev
        .program("full", |b| {
            batch.record(b, &buffer)?;
            step.record(b, &nets, &batch)
        })
        .unwrap();
    let encoder_before: Vec<Vec<f32>> = nets.encoder.params().map(|p| dev.read(p.value).unwrap()).collect();
    dev.run(&q_and_kl).unwrap();
    let alone = grads(&mut dev, &nets.encoder);
    let policy_before = grads(&mut dev, &nets.actor.mlp);
    dev.run(&full).unwrap();
    let in_update = grads(&mut dev, &nets.encoder);
    assert!(alone.iter().filter(|g| **g != 0.0).count() > alone.len() / 2, "the encoder gets a gradient");
    assert_eq!(in_update, alone, "the policy or V loss reached the encoder");
    // The full update did train the policy (its gradient changed) and stepped the encoder.
    assert_ne!(grads(&mut dev, &nets.actor.mlp), policy_before, "the policy got no gradient");
    let encoder_after: Vec<Vec<f32>> = nets.encoder.params().map(|p| dev.read(p.value).unwrap()).collect();
    assert_ne!(encoder_after, encoder_before, "the encoder was not stepped");
}

/// [s, z] or [s, a, z] rows.
fn cat(parts: &[&[f64]]) -> Vec<f64> {
    parts.iter().flat_map(|p| p.iter().copied()).collect()
}

#[test]
fn update_losses_match_the_f64_reference() {
    let config = small_config();
    let (t, bsz, l) = (config.meta_batch, config.batch, config.latent);
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut s = HostStream::new(SEED, "test.losses");
    let nets = PearlNets::new(&mut dev, &config, OBS, ACT, SEED).unwrap();
    let (buffer, data) = random_buffer(&mut dev, 40, &mut s);
    let batch = UpdateBatch::new(&mut dev, "u", &nets, &config).unwrap();
    let step = PearlStep::new(&mut dev, "u", &nets, &config, &batch, SEED).unwrap();
    let rl: Vec<u32> = (0..t * bsz).map(|_| s.index(40)).collect();
    let context: Vec<u32> = (0..t * config.context_batch).map(|_| s.index(40)).collect();
    dev.write_u32(batch.rl.index, &rl).unwrap();
    dev.write_u32(batch.context.index, &context).unwrap();
    let (enc, policy, q, v, v_target) = (
        HostMlp::read(&mut dev, &nets.encoder),
        HostMlp::read(&mut dev, &nets.actor.mlp),
        HostMlp::read(&mut dev, &nets.q),
        HostMlp::read(&mut dev, &nets.v),
        HostMlp::read(&mut dev, &nets.v_target),
    );
    let program = dev
        .program("full", |b| {
            batch.record(b, &buffer)?;
            step.record(b, &nets, &batch)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let m = step.metrics(&mut dev).unwrap();

    let d = f64s;
    let (obs, act, rew, next, term) =
        (d(&data.obs), d(&data.action), d(&data.reward), d(&data.next_obs), d(&data.terminated));
    let row = |v: &[f64], i: u32, w: usize| v[i as usize * w..(i as usize + 1) * w].to_vec();
    let heads: Vec<f64> = context
        .iter()
        .flat_map(|&i| {
            enc.forward(0, &cat(&[&row(&obs, i, OBS), &row(&act, i, ACT), &[rew[i as usize]], &row(&next, i, OBS)]))
        })
        .collect();
    let (mu, var) = product(&heads, t, config.context_batch, l);
    let noise_z = device_normals(SEED, "pearl.noise.z", 0, t * l);
    let (z, kl) = z_and_kl(&mu, &var, &noise_z, f64::from(config.kl_lambda));
    assert_close("KL", &[f64::from(m.kl)], &[kl], 1e-6, 1e-4);
    let noise_pi = device_normals(SEED, "pearl.noise.pi", 0, t * bsz * ACT);
    let (mut q_loss, mut policy_terms, mut q_pis, mut v_terms) = (0.0, Vec::new(), Vec::new(), Vec::new());
    let n = (t * bsz) as f64;
    for (r, &i) in rl.iter().enumerate() {
        let zr = &z[(r / bsz) * l..(r / bsz + 1) * l];
        let (s_i, a_i) = (row(&obs, i, OBS), row(&act, i, ACT));
        let y = 5.0 * rew[i as usize]
            + 0.99 * (1.0 - term[i as usize]) * v_target.forward(0, &cat(&[&row(&next, i, OBS), zr]))[0];
        for e in 0..2 {
            q_loss += (q.forward(e, &cat(&[&s_i, &a_i, zr]))[0] - y).powi(2) / n;
        }
        // The policy's sample at [s, z] (log-std bounds −20, 2 reach beyond the helper's −5).
        let head = policy.forward(0, &cat(&[&s_i, zr]));
        let (mut log_pi, mut action) = (0.0, Vec::new());
        for j in 0..ACT {
            let ls = head[ACT + j].clamp(-20.0, 2.0);
            let e = noise_pi[r * ACT + j];
            let a = (head[j] + ls.exp() * e).tanh();
            log_pi += -0.5 * e * e - ls - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - a * a + 1e-6).ln();
            action.push(a);
        }
        q_pis.push((s_i, action, zr.to_vec(), log_pi));
        v_terms.push(v.forward(0, &cat(&[&row(&obs, i, OBS), zr]))[0]);
        policy_terms.push(log_pi);
    }
    assert_close("Q loss", &[f64::from(m.q_loss)], &[q_loss], 1e-6, 1e-4);
    // V and policy losses use min Q of the critics after their step: read the stepped Q back.
    let q_after = HostMlp::read(&mut dev, &nets.q);
    let (mut v_loss, mut policy_loss, mut q_mean) = (0.0, 0.0, 0.0);
    for ((s_i, a, zr, log_pi), v_pred) in q_pis.iter().zip(&v_terms) {
        let x = cat(&[s_i, a, zr]);
        let min_q = q_after.forward(0, &x)[0].min(q_after.forward(1, &x)[0]);
        v_loss += (v_pred - (min_q - log_pi)).powi(2) / n;
        policy_loss += (log_pi - min_q) / n;
        q_mean += min_q / n;
    }
    assert_close("V loss", &[f64::from(m.v_loss)], &[v_loss], 1e-6, 1e-4);
    assert_close("policy loss", &[f64::from(m.policy_loss)], &[policy_loss], 1e-6, 1e-4);
    assert_close("mean min Q", &[f64::from(m.q)], &[q_mean], 1e-6, 1e-4);
}

#[test]
fn episodes_land_in_their_task_and_an_update_reads_each_task_from_its_own_rows() {
    let task = Task::InvertedPendulum;
    let spec = PerturbationSpec::training(task);
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut buffers = TaskBuffers::new(&mut dev, &spec, 3000, task.obs_dim(), task.act_dim()).unwrap();
    assert_eq!(buffers.tasks(), 8, "the pendulum's 8 mass ratios");
    let env_config = EnvConfig { perturbation: spec, ..EnvConfig::default() };
    let mut stepper = Stepper::new(Env::new(task, &env_config, SEED, 0).unwrap());
    let mut s = HostStream::new(SEED, "test.actions");
    let mut by_task: Vec<Vec<f32>> = vec![Vec::new(); 8];
    let mut masses = Vec::new();
    for _ in 0..40 {
        stepper.reset();
        let p = stepper.env.perturbation();
        let id = buffers.task_of(&p).unwrap();
        assert_eq!(task.training_mass_ratios()[id], p.mass, "task id = index of the ratio in the grid");
        masses.push(p.mass);
        loop {
            let info = stepper.step(&[s.uniform(-1.0, 1.0)]).unwrap();
            if info.terminated || info.truncated {
                break;
            }
        }
        let (_, episode) = stepper.finish();
        by_task[id].extend_from_slice(&episode.obs);
        buffers.push_episode(&mut dev, id, &episode).unwrap();
    }
    masses.dedup();
    assert!(masses.len() > 5, "episodes drew several MDPs: {masses:?}");
    let o = task.obs_dim();
    let stored = dev.read(buffers.buffer.obs).unwrap();
    for (id, want) in by_task.iter().enumerate() {
        let got: Vec<f32> =
            buffers.rows(id).iter().flat_map(|&r| stored[r as usize * o..(r as usize + 1) * o].to_vec()).collect();
        assert_eq!(&got, want, "task {id}: its rows are its episodes' transitions, in order");
    }

    let config = PearlSection { meta_batch: 6, batch: 5, context_batch: 4, ..small_config() };
    let nets = PearlNets::new(&mut dev, &config, o, task.act_dim(), SEED).unwrap();
    let batch = UpdateBatch::new(&mut dev, "u", &nets, &config).unwrap();
    let eligible = buffers.eligible(config.context_batch);
    assert!(eligible.len() > 3 && eligible.iter().all(|&t| buffers.rows(t).len() >= 4));
    let draw = buffers.draw(&mut HostStream::new(SEED, "test.draw"), &eligible, (6, 5, 4));
    dev.write_u32(batch.rl.index, &draw.rl).unwrap();
    dev.write_u32(batch.context.index, &draw.context).unwrap();
    let program = dev.program("gather", |b| batch.record(b, &buffers.buffer)).unwrap();
    dev.run(&program).unwrap();
    let (rl_obs, context) = (dev.read(batch.rl.obs).unwrap(), dev.read(batch.context_input).unwrap());
    let width = PearlSection::context_dim(o, task.act_dim());
    let of_task = |id: usize, x: &[f32]| by_task[id].chunks(o).any(|r| r == x);
    for (j, &id) in draw.tasks.iter().enumerate() {
        assert!(eligible.contains(&id));
        for r in 0..5 {
            let x = &rl_obs[(j * 5 + r) * o..(j * 5 + r + 1) * o];
            assert!(of_task(id, x), "RL row {r} of slot {j} is not from task {id}");
        }
        for r in 0..4 {
            let c = &context[(j * 4 + r) * width..(j * 4 + r + 1) * width];
            assert!(of_task(id, &c[..o]), "context row {r} of slot {j} is not from task {id}");
        }
    }
    // A context row is [s, a, r, s'] of its transition.
    let (i, c) = (draw.context[0] as usize, &context[..width]);
    let buffer = &buffers.buffer;
    let cell = |dev: &mut Device, t: Tensor, w: usize| dev.read(t).unwrap()[i * w..(i + 1) * w].to_vec();
    let want = [
        cell(&mut dev, buffer.obs, o),
        cell(&mut dev, buffer.action, 1),
        cell(&mut dev, buffer.reward, 1),
        cell(&mut dev, buffer.next_obs, o),
    ]
    .concat();
    assert_eq!(c, &want[..]);
}

#[test]
fn the_acting_posterior_after_k_steps_is_the_product_of_their_factors() {
    let config = small_config();
    let (l, width) = (config.latent, PearlSection::context_dim(OBS, ACT));
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let nets = PearlNets::new(&mut dev, &config, OBS, ACT, SEED).unwrap();
    let enc = HostMlp::read(&mut dev, &nets.encoder);
    let mut acting = PearlActing::new(&mut dev, SEED).unwrap();
    let mut s = HostStream::new(SEED, "test.acting");
    // Two environments; the second restarts its episode at step 3.
    let flags = [[0.0, 0.0], [1.0, 1.0], [1.0, 1.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.0]];
    let mut factors: Vec<Vec<f64>> = vec![Vec::new(); 2];
    for (k, flag) in flags.iter().enumerate() {
        let obs = values(&mut s, 2 * OBS, -1.0, 1.0);
        let context = values(&mut s, 2 * width, -1.0, 1.0);
        for e in 0..2 {
            if flag[e] == 0.0 {
                factors[e].clear();
            } else {
                factors[e].extend(enc.forward(0, &f64s(&context[e * width..(e + 1) * width])));
            }
        }
        for evaluate in [true, false] {
            let actions = acting.act(&mut dev, &nets, (&obs, &context, flag), evaluate).unwrap();
            assert!(actions.iter().all(|a| a.abs() <= 1.0));
        }
        for evaluate in [true, false] {
            let (mu_t, var_t) = acting.posterior(2, evaluate).unwrap();
            let (mu, var) = (read64(&mut dev, mu_t), read64(&mut dev, var_t));
            for e in 0..2 {
                let n = factors[e].len() / (2 * l);
                let (want_mu, want_var) =
                    if n == 0 { (vec![0.0; l], vec![1.0; l]) } else { product(&factors[e], 1, n, l) };
                let name = format!("step {k}, env {e}, evaluate {evaluate}");
                assert_close(&format!("μ at {name}"), &mu[e * l..(e + 1) * l], &want_mu, 1e-6, 1e-4);
                assert_close(&format!("σ² at {name}"), &var[e * l..(e + 1) * l], &want_var, 1e-9, 1e-4);
            }
        }
    }
    assert_eq!(factors[0].len(), 5 * 2 * l, "env 0 took in five transitions");
}

// -------------------------------------------------------------------------------------------------
// The job
// -------------------------------------------------------------------------------------------------

const STEPS: u64 = 900;

/// PEARL on the perturbed pendulum: small networks, updates after 150 steps at 0.5 per step,
/// evaluations of two episodes every 300 steps, a checkpoint at the first episode end after every
/// 150 steps, all kept.
fn config(dir: &Path, device: &str) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum-replay\"\nalgo = \"pearl\"\nseed = 5\ndevice = \"{device}\"\n\
         log_interval = 100\ncheckpoint_interval = 150\nkeep_last = 100\n\n\
         [online]\ntotal_steps = {STEPS}\neval_every = 300\neval_episodes = 2\nperturbation = \"random\"\n\n\
         [pearl]\nencoder_hidden = [16]\nhidden = [16, 16]\nmeta_batch = 4\nbatch = 16\ncontext_batch = 8\n\
         initial_steps = 150\nupdates_per_step = 0.5\n"
    );
    let path = dir.join(format!("pearl-{device}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn job(config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg("pearl").arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

fn eval_steps(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    text.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect()
}

#[test]
fn pearl_runs_end_to_end_and_resumes_bit_identically() {
    let dir = scratch("pearl");
    let cfg = config(&dir, "cpu");
    let run = dir.join("run");
    let out = job(&cfg, &run, &[]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("untrained policy"), "{}", stderr(&out));
    assert_eq!(eval_steps(&run), [0, 0, 300, 300, 600, 600, 900, 900]);
    let progress = std::fs::read_to_string(run.join("progress.csv")).unwrap();
    let header: Vec<&str> = progress.lines().next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == "losses/kl").expect("a KL column");
    let kls: Vec<f64> = progress.lines().skip(1).filter_map(|l| l.split(',').nth(k)?.parse().ok()).collect();
    assert!(kls.len() >= 5 && kls.iter().all(|v| v.is_finite() && *v > 0.0), "KL terms {kls:?}");

    // `relce-gpu eval`'s view of the run: the online policy evaluates deterministically (twice the
    // same episodes), and there is no offline policy.
    let (_, mut pearl, step) =
        open_run(&run, Some(DeviceChoice::Cpu), Choice::Newest, relce_gpu::algo::pearl::online::Pearl::new).unwrap();
    assert_eq!(step, STEPS);
    let env_config =
        EnvConfig { perturbation: PerturbationSpec::training(Task::InvertedPendulum), ..EnvConfig::default() };
    let returns = |p: &mut relce_gpu::algo::pearl::online::Pearl| -> Vec<f64> {
        p.evaluate_in(Policy::Online, &env_config, 77, 3).unwrap().iter().map(|e| e.episode_return).collect()
    };
    assert_eq!(returns(&mut pearl), returns(&mut pearl));
    let err = pearl.evaluate_in(Policy::Offline, &env_config, 77, 1).expect_err("no offline policy").to_string();
    assert!(err.contains("no offline policy"), "{err}");

    let reference = dir.join("reference");
    std::fs::rename(&run, &reference).unwrap();
    assert_exit(&job(&cfg, &run, &[]), 0);
    let mid = relce_gpu::run::checkpoint::list(&run.join("ckpt"))
        .unwrap()
        .into_iter()
        .find(|(step, _)| (400..STEPS).contains(step))
        .expect("a checkpoint between 400 and the end");
    let out = bin().arg("pearl").arg("--resume").arg(&mid.1).output().unwrap();
    assert_exit(&out, 0);
    assert_runs_identical(&reference, &run, STEPS);
}

#[test]
fn pearl_runs_on_the_software_adapter() {
    let dir = scratch("pearl-software");
    let run = dir.join("run");
    let out = job(&config(&dir, "software"), &run, &["--set", "online.total_steps=300"]);
    assert_exit(&out, 0);
    assert_eq!(eval_steps(&run), [0, 0, 300, 300]);
}

#[test]
fn bad_values_exit_2_naming_the_key() {
    let dir = scratch("pearl-bad");
    let cfg = config(&dir, "cpu");
    for (key, value) in [
        ("pearl.latent", "0"),
        ("pearl.updates_per_step", "0"),
        ("pearl.kl_lambda", "-1"),
        ("pearl.hidden", "[]"),
        ("online.eval_episodes", "0"),
        ("run.task", "\"ant\""),
        ("online.total_steps", "20000000"),
    ] {
        let out = job(&cfg, &dir.join("run"), &["--set", &format!("{key}={value}")]);
        assert_exit(&out, 2);
        assert!(stderr(&out).contains(key), "{key}: {}", stderr(&out));
    }
}

#[test]
fn bench_pearl_update_counts_the_encoder_share_of_the_products() {
    let out = bin()
        .args(["bench", "pearl-update", "--device", "cpu", "--meta-batch", "3", "--batch", "10"])
        .args(["--context-batch", "5", "--hidden", "8,4", "--encoder-hidden", "6", "--seconds", "0.05", "--json"])
        .output()
        .unwrap();
    assert_exit(&out, 0);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["bench"], "pearl-update");
    assert!(r["updates_per_s"].as_f64().unwrap() > 0.0);
    // Encoder on 3·5 rows, [2·11 + 3 + 1 = 26] → 6 → 2·5: forward and weight gradients of both
    // layers, the input gradient of the second only.
    let encoder = 2.0 * 15.0 * (2.0 * (26.0 * 6.0 + 6.0 * 10.0) + 6.0 * 10.0);
    let total = r["gflop_per_update"].as_f64().unwrap() * 1e9;
    let share = r["encoder_share"].as_f64().unwrap();
    assert!((share * total - encoder).abs() < 1e-6 * encoder, "encoder {} of {total}, want {encoder}", share * total);
    assert!(share < 0.5, "the SAC networks on 30 rows do more than the encoder on 15: {share}");
    let bad = bin().args(["bench", "pearl-update", "--device", "cpu", "--context-batch", "0"]).output().unwrap();
    assert_exit(&bad, 2);
    assert!(stderr(&bad).contains("--context-batch"), "{}", stderr(&bad));
}
