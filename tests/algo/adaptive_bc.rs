//! TD3+BC (REDQ ensemble) and Adaptive BC: the update programs against an f64 host reference and
//! central finite differences (the REDQ target with its seeded pair, target policy smoothing and its
//! clips, the critic loss gradient, the actor loss with the |Q̄| normalisation and the BC term), the
//! Polyak schedule, cpu vs the software adapter; the PD rule on a hand-computed episode sequence;
//! the online buffer's seeding and ring; `relce-gpu td3bc` and `relce-gpu adaptive-bc` end to end
//! with resume bit-identical, one software-adapter run, bad config values.

use std::path::{Path, PathBuf};

use relce_gpu::algo::adaptive_bc::online::{AdaptiveBcSection, draw_with_replacement};
use relce_gpu::algo::adaptive_bc::{PdAlpha, Td3Bc, Td3BcConfig, pick_pair};
use relce_gpu::algo::replay::{ReplayBuffer, Transitions};
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice};
use relce_gpu::nn::Mlp;

use super::{HostMlp, assert_close, device_normals};
use crate::runs::{assert_exit, assert_runs_identical, bin, scratch, stderr};

const SEED: u64 = 17;
const OBS: usize = 3;
const ACT: usize = 2;
const ROWS: usize = 12;

/// Batch 5, hidden [7, 6], E 5; noise σ 0.8 with clip 0.5 (so both clips bind), α 0.7, γ 0.9.
fn config() -> Td3BcConfig {
    Td3BcConfig {
        obs_dim: OBS,
        act_dim: ACT,
        hidden: vec![7, 6],
        ensemble: 5,
        batch: 5,
        gamma: 0.9,
        tau: 0.1,
        policy_noise: 0.8,
        noise_clip: 0.5,
        alpha: 0.7,
        ..Td3BcConfig::default()
    }
}

fn data() -> Transitions {
    let mut s = HostStream::new(3, "test.td3bc.data");
    let mut v = |n: usize| (0..n).map(|_| s.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    Transitions {
        obs: v(ROWS * OBS),
        action: v(ROWS * ACT),
        reward: v(ROWS),
        next_obs: v(ROWS * OBS),
        terminated: (0..ROWS).map(|i| f32::from(u8::from(i % 3 == 0))).collect(),
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

fn read_grads(dev: &mut Device, mlp: &Mlp) -> Vec<f64> {
    let grads: Vec<_> = mlp.params().map(|p| p.grad().unwrap()).collect();
    grads.into_iter().flat_map(|g| f64s(&dev.read(g).unwrap())).collect()
}

/// Central finite differences of `f` at `x`.
fn finite_differences(x: &[f64], f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let h = 1e-6;
    (0..x.len())
        .map(|i| {
            let (mut p, mut m) = (x.to_vec(), x.to_vec());
            p[i] += h;
            m[i] -= h;
            (f(&p) - f(&m)) / (2.0 * h)
        })
        .collect()
}

/// The minibatch rows an update used, read back from its index tensor.
struct Batch {
    obs: Vec<Vec<f64>>,
    action: Vec<Vec<f64>>,
    reward: Vec<f64>,
    next_obs: Vec<Vec<f64>>,
    terminated: Vec<f64>,
}

fn batch(dev: &mut Device, agent: &Td3Bc, d: &Transitions) -> Batch {
    let index = dev.read_u32(agent.step.batch.index).unwrap();
    let rows = |v: &[f32], w: usize| index.iter().map(|&i| f64s(&v[i as usize * w..(i as usize + 1) * w])).collect();
    Batch {
        obs: rows(&d.obs, OBS),
        action: rows(&d.action, ACT),
        reward: index.iter().map(|&i| f64::from(d.reward[i as usize])).collect(),
        next_obs: rows(&d.next_obs, OBS),
        terminated: index.iter().map(|&i| f64::from(d.terminated[i as usize])).collect(),
    }
}

fn actor_forward(actor: &HostMlp, s: &[f64]) -> Vec<f64> {
    actor.forward(0, s).iter().map(|z| z.tanh()).collect()
}

fn cat(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().chain(b).copied().collect()
}

/// The REDQ target of every row with the pair `pair` of `target`, the smoothing noise `eps`
/// (standard normals, row-major) and the config's σ, clip, γ; also how often each clip bound.
fn host_targets(
    c: &Td3BcConfig,
    actor_target: &HostMlp,
    target: &HostMlp,
    pair: [usize; 2],
    b: &Batch,
    eps: &[f64],
) -> (Vec<f64>, usize, usize) {
    let (sigma, clip) = (f64::from(c.policy_noise), f64::from(c.noise_clip));
    let (mut noise_clips, mut action_clips) = (0, 0);
    let y = (0..c.batch)
        .map(|r| {
            let pi = actor_forward(actor_target, &b.next_obs[r]);
            let a: Vec<f64> = (0..ACT)
                .map(|j| {
                    let n = (sigma * eps[r * ACT + j] as f32 as f64).clamp(-clip, clip);
                    noise_clips += usize::from(n.abs() == clip);
                    let sum = pi[j] + n;
                    action_clips += usize::from(sum.abs() > 1.0);
                    sum.clamp(-1.0, 1.0)
                })
                .collect();
            let x = cat(&b.next_obs[r], &a);
            let q = target.forward(pair[0], &x)[0].min(target.forward(pair[1], &x)[0]);
            b.reward[r] + f64::from(c.gamma) * (1.0 - b.terminated[r]) * q
        })
        .collect();
    (y, noise_clips, action_clips)
}

/// mean over members and rows of (Q_e(s, a) − y)².
fn host_critic_loss(c: &Td3BcConfig, critic: &HostMlp, b: &Batch, y: &[f64]) -> f64 {
    let mut sum = 0.0;
    for e in 0..c.ensemble {
        for (r, target) in y.iter().enumerate() {
            let q = critic.forward(e, &cat(&b.obs[r], &b.action[r]))[0];
            sum += (q - target).powi(2);
        }
    }
    sum / (c.ensemble * c.batch) as f64
}

/// Q̄ at (s, π(s)) of every row.
fn host_q_bar(c: &Td3BcConfig, actor: &HostMlp, critic: &HostMlp, b: &Batch) -> Vec<f64> {
    (0..c.batch)
        .map(|r| {
            let x = cat(&b.obs[r], &actor_forward(actor, &b.obs[r]));
            (0..c.ensemble).map(|e| critic.forward(e, &x)[0]).sum::<f64>() / c.ensemble as f64
        })
        .collect()
}

/// −mean Q̄ / λ + α·mean (π − a)² with λ given (detached).
fn host_actor_loss(c: &Td3BcConfig, actor: &HostMlp, critic: &HostMlp, b: &Batch, lambda: f64) -> f64 {
    let q = host_q_bar(c, actor, critic, b);
    let mean_q = q.iter().sum::<f64>() / c.batch as f64;
    let bc: f64 = (0..c.batch)
        .map(|r| actor_forward(actor, &b.obs[r]).iter().zip(&b.action[r]).map(|(p, a)| (p - a).powi(2)).sum::<f64>())
        .sum::<f64>()
        / (c.batch * ACT) as f64;
    -mean_q / lambda + f64::from(c.alpha) * bc
}

/// Two updates (critic only, then critic + actor) checked against the host reference; returns
/// every parameter after them, for the backend comparison.
fn check_two_updates(choice: DeviceChoice) -> Vec<Vec<f32>> {
    let c = config();
    let d = data();
    let mut dev = Device::new(choice).unwrap_or_else(|e| panic!("cannot open {choice:?}: {e}"));
    let mut buffer = ReplayBuffer::new(&mut dev, "test.buffer", ROWS, OBS, ACT).unwrap();
    buffer.push(&mut dev, &d).unwrap();
    let mut agent = Td3Bc::new(&mut dev, c.clone(), &buffer, SEED).unwrap();
    // The critics' biases start at 0, which puts a row whose layer input is all zeros (every unit
    // before it inactive) exactly at a ReLU kink, where finite differences are meaningless: move them.
    let mut biases = HostStream::new(4, "test.td3bc.biases");
    let nets = &agent.nets;
    let layers = nets.critic.layers.iter().zip(&nets.critic_target.layers);
    let pairs: Vec<_> =
        layers.map(|(l, t)| (l.bias.as_ref().unwrap().clone(), t.bias.as_ref().unwrap().clone())).collect();
    for (online, target) in pairs {
        let values: Vec<f32> = (0..online.len()).map(|_| biases.uniform(-0.1, 0.1)).collect();
        dev.write(online.value, &values).unwrap();
        dev.write(target.value, &values).unwrap();
    }
    // A target actor near the action bounds, so that π'(s') + noise leaves [−1, 1] at times.
    let head = agent.nets.actor_target.layers.last().unwrap().bias.as_ref().unwrap().value;
    dev.write(head, &[1.2, -1.0]).unwrap();
    let mut picks = HostStream::new(SEED, "td3bc.redq_pick");
    let (mut noise_clips, mut action_clips) = (0, 0);
    for update in 0..2u32 {
        let actor = HostMlp::read(&mut dev, &agent.nets.actor);
        let actor_target = HostMlp::read(&mut dev, &agent.nets.actor_target);
        let critic = HostMlp::read(&mut dev, &agent.nets.critic);
        let target = HostMlp::read(&mut dev, &agent.nets.critic_target);
        let with_actor = agent.next_is_actor_step();
        assert_eq!(with_actor, update == 1, "policy_freq 2: the second update is the actor step");
        agent.update(&mut dev).unwrap();
        let b = batch(&mut dev, &agent, &d);
        let pair = pick_pair(&mut picks, c.ensemble);
        assert_ne!(pair[0], pair[1]);
        let eps = device_normals(SEED, "td3bc.noise.target", update, c.batch * ACT);
        let (y, nc, ac) = host_targets(&c, &actor_target, &target, pair, &b, &eps);
        (noise_clips, action_clips) = (noise_clips + nc, action_clips + ac);
        let got_y = f64s(&dev.read(agent.step.y).unwrap());
        assert_close("REDQ target y", &got_y, &y, 1e-5, 1e-4);
        let loss = f64s(&dev.read(agent.step.critic_loss).unwrap());
        assert_close("critic loss", &loss, &[host_critic_loss(&c, &critic, &b, &y)], 1e-5, 1e-4);
        let fd = finite_differences(&critic.flat(), |p| host_critic_loss(&c, &critic.with_flat(p), &b, &y));
        assert!(fd.iter().any(|g| g.abs() > 1e-3), "a critic gradient that is not all zeros");
        assert_close("critic gradient", &read_grads(&mut dev, &agent.nets.critic), &fd, 1e-4, 1e-3);

        let actor_target_after = HostMlp::read(&mut dev, &agent.nets.actor_target).flat();
        if !with_actor {
            assert_eq!(actor_target_after, actor_target.flat(), "targets move on actor steps only");
            assert_eq!(HostMlp::read(&mut dev, &agent.nets.critic_target).flat(), target.flat());
            continue;
        }
        // The actor step runs through the updated critics (the actor step leaves them alone).
        let critic_now = HostMlp::read(&mut dev, &agent.nets.critic);
        let q = host_q_bar(&c, &actor, &critic_now, &b);
        let lambda = q.iter().map(|v| v.abs()).sum::<f64>() / c.batch as f64;
        let got = f64s(&dev.read(agent.step.lambda).unwrap());
        assert_close("λ = mean |Q̄|", &got, &[lambda], 1e-5, 1e-4);
        let want = host_actor_loss(&c, &actor, &critic_now, &b, lambda);
        assert_close("actor loss", &f64s(&dev.read(agent.step.actor_loss).unwrap()), &[want], 1e-5, 1e-4);
        let fd =
            finite_differences(&actor.flat(), |p| host_actor_loss(&c, &actor.with_flat(p), &critic_now, &b, lambda));
        assert_close("actor gradient", &read_grads(&mut dev, &agent.nets.actor), &fd, 1e-4, 1e-3);
        let actor_now = HostMlp::read(&mut dev, &agent.nets.actor).flat();
        let polyak: Vec<f64> = (actor_target.flat().iter().zip(&actor_now))
            .map(|(t, s)| (1.0 - f64::from(c.tau)) * t + f64::from(c.tau) * s)
            .collect();
        assert_close("Polyak actor target", &actor_target_after, &polyak, 1e-6, 1e-5);
    }
    assert!(noise_clips > 0 && action_clips > 0, "both clips should bind: {noise_clips}, {action_clips}");
    let params: Vec<_> = agent.nets.params().map(|p| p.value).collect();
    params.into_iter().map(|t| dev.read(t).unwrap()).collect()
}

#[test]
fn td3bc_updates_match_the_f64_reference_and_finite_differences_on_cpu_and_software() {
    let cpu = check_two_updates(DeviceChoice::Cpu);
    let software = check_two_updates(DeviceChoice::Software);
    for (k, (a, b)) in cpu.iter().zip(&software).enumerate() {
        assert_close(&format!("parameter {k}, cpu vs software"), &f64s(b), &f64s(a), 1e-5, 1e-4);
    }
}

#[test]
fn pd_rule_follows_a_hand_computed_episode_sequence() {
    let mut pd = PdAlpha { alpha: 0.4, last_return: 0.5, kp: 3e-5, kd: 1e-4, target_return: 1.05, alpha_max: 0.4 };
    // 100·(−3e-5·0.55 + 1e-4·0.2) = +3.5e-4 → clipped at 0.4; R̄ = 0.05·0.3 + 0.95·0.5 = 0.49.
    assert!((pd.episode(100, 0.3) - 0.4).abs() < 1e-12);
    assert!((pd.last_return - 0.49).abs() < 1e-12);
    // 1000·(−3e-5·0.56 + 0) = −0.0168 → 0.3832; R̄ = 0.045 + 0.4655 = 0.5105.
    assert!((pd.episode(1000, 0.9) - 0.3832).abs() < 1e-12);
    assert!((pd.last_return - 0.5105).abs() < 1e-12);
    // 200·(−3e-5·0.5395 + 1e-4·0.3105) = +2.973e-3 → 0.386173; R̄ = 0.01 + 0.484975.
    assert!((pd.episode(200, 0.2) - 0.386173).abs() < 1e-12);
    assert!((pd.last_return - 0.494975).abs() < 1e-12);
    // A long good episode drives α to the lower clip 0.
    assert_eq!(pd.episode(100_000, 1.0), 0.0);
}

#[test]
fn the_online_buffer_is_seeded_with_max_of_the_share_and_the_floor_and_overwrites_the_oldest() {
    let defaults = AdaptiveBcSection::default();
    assert_eq!(defaults.seed_count(2_000_000), 100_000, "5 % of a large dataset");
    assert_eq!(defaults.seed_count(10_000), 50_000, "the 50k floor");
    let small = AdaptiveBcSection { seed_fraction: 0.25, seed_min: 10, ..defaults };
    assert_eq!((small.seed_count(101), small.seed_count(20)), (26, 10));

    let d = data();
    let mut stream = HostStream::new(1, "test.seed_rows");
    let drawn = draw_with_replacement(&d, 40, &mut stream);
    assert_eq!((drawn.len(), drawn.obs.len(), drawn.action.len()), (40, 40 * OBS, 40 * ACT));
    // Every drawn row is a dataset row, whole; 40 draws from 12 rows repeat some.
    let source = |i: usize| (0..ROWS).find(|&k| d.obs[k * OBS..(k + 1) * OBS] == drawn.obs[i * OBS..(i + 1) * OBS]);
    let rows: Vec<usize> = (0..40).map(|i| source(i).expect("a dataset row")).collect();
    for (i, &k) in rows.iter().enumerate() {
        assert_eq!(drawn.next_obs[i * OBS..(i + 1) * OBS], d.next_obs[k * OBS..(k + 1) * OBS]);
        assert_eq!((drawn.reward[i], drawn.terminated[i]), (d.reward[k], d.terminated[k]));
    }
    let mut distinct = rows.clone();
    distinct.sort();
    distinct.dedup();
    assert!(distinct.len() > 1 && distinct.len() < 40, "{} distinct rows", distinct.len());

    // A ring of 4: six single pushes leave rows 4, 5, 2, 3 in place.
    let mut dev = Device::new(DeviceChoice::Cpu).unwrap();
    let mut ring = ReplayBuffer::new(&mut dev, "test.ring", 4, OBS, ACT).unwrap();
    for i in 0..6 {
        let one = draw_with_replacement(&d, 1, &mut HostStream::new(i, "one"));
        let mut row = one.clone();
        row.reward = vec![i as f32];
        ring.push(&mut dev, &row).unwrap();
    }
    assert_eq!(ring.ring(), (2, 4));
    assert_eq!(dev.read(ring.reward).unwrap(), [4.0, 5.0, 2.0, 3.0]);
}

// -------------------------------------------------------------------------------------------------
// The jobs
// -------------------------------------------------------------------------------------------------

const OFFLINE_STEPS: u64 = 300;
const ONLINE_STEPS: u64 = 400;

/// TD3+BC on the 3000-transition random pendulum dataset: hidden [16, 16], E 3, batch 32.
fn td3bc_config(dir: &Path) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"td3bc\"\nseed = 6\ndevice = \"cpu\"\n\
         data_dir = \"{}\"\nlog_interval = 25\ncheckpoint_interval = 100\nkeep_last = 10\n\n\
         [dataset]\nenv = \"invertedpendulum\"\nfiles = [\"missing-v2.hdf5\", \"invertedpendulum-random.hdf5\"]\n\n\
         [td3bc]\nhidden = [16, 16]\nensemble = 3\nbatch = 32\n\n\
         [train]\nsteps = {OFFLINE_STEPS}\neval_every = 100\neval_episodes = 2\n",
        dir.join("data").display()
    );
    let path = dir.join("td3bc.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Adaptive BC: 400 steps, UTD 2, seeding max(5 %, 100) rows, evaluations of 2 episodes every 200.
fn adaptive_config(dir: &Path, offline_run: &Path) -> PathBuf {
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"adaptive-bc\"\nseed = 8\ndevice = \"cpu\"\n\
         log_interval = 20\ncheckpoint_interval = 100\nkeep_last = 100\n\n\
         [offline]\nrun_dir = \"{}\"\n\n\
         [online]\ntotal_steps = {ONLINE_STEPS}\neval_every = 200\neval_episodes = 2\n\n\
         [adaptive_bc]\nutd = 2\nbuffer_capacity = 1000\nseed_min = 100\n",
        offline_run.display()
    );
    let path = dir.join("adaptive-bc.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn job(command: &str, config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg(command).arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

fn checkpoint_steps(run_dir: &Path) -> Vec<u64> {
    let mut steps: Vec<u64> = std::fs::read_dir(run_dir.join("ckpt"))
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_string_lossy().strip_prefix("step_").and_then(|s| s.parse().ok()))
        .collect();
    steps.sort();
    steps
}

/// Copies the finished run aside, resumes it in place from `step`'s checkpoint and compares.
fn assert_resume_identical(command: &str, run: &Path, step: u64, final_step: u64) {
    let reference = run.with_extension("reference");
    let copied = std::process::Command::new("cp").arg("-r").arg(run).arg(&reference).status().unwrap();
    assert!(copied.success());
    let out = bin().arg(command).arg("--resume").arg(run.join(format!("ckpt/step_{step:010}"))).output().unwrap();
    assert_exit(&out, 0);
    assert_runs_identical(&reference, run, final_step);
}

fn column(path: &Path, name: &str) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no `{name}` in {header:?}"));
    lines.map(|l| l.split(',').nth(k).unwrap_or("").to_string()).collect()
}

/// The online job's agent holds the offline run's final networks, Adam moments and counters; its
/// ring holds max(5 % of 3000, 100) = 150 seeding transitions.
fn check_the_online_agent_starts_from_the_offline_checkpoint(cfg: &Path, offline_run: &Path) {
    use relce_gpu::algo::adaptive_bc::online::{AdaptiveBc, AdaptiveBcConfig};
    use relce_gpu::run::Checkpoint;
    let src = relce_gpu::run::config::ConfigSource::read(cfg).unwrap();
    let config: AdaptiveBcConfig = relce_gpu::run::config::resolve(&src).unwrap();
    let mut job = AdaptiveBc::new(&config, Device::new(DeviceChoice::Cpu).unwrap(), None).unwrap();
    let ckpt = Checkpoint::load(&offline_run.join(format!("ckpt/step_{OFFLINE_STEPS:010}"))).unwrap();
    let params: Vec<_> = job.agent.nets.params().cloned().collect();
    assert_eq!(params.len(), 4 * 3 * 2, "actor, critics and both targets, 3 layers each");
    for p in &params {
        assert_eq!(job.device.read(p.value).unwrap(), ckpt.tensor(&p.name, &p.shape).unwrap(), "{}", p.name);
        if let Some(slots) = p.slots {
            let m = ckpt.tensor(&format!("{}.adam_m", p.name), &p.shape).unwrap();
            assert_eq!(job.device.read(slots.m).unwrap(), m, "{} Adam m", p.name);
        }
    }
    let state: relce_gpu::algo::adaptive_bc::Td3BcState = ckpt.state().unwrap();
    assert_eq!(job.agent.state(&mut job.device).unwrap(), state, "counters, pick stream, updates");
    assert_eq!(state.updates, OFFLINE_STEPS);
    assert_eq!(job.buffer.len(), 150, "max(5 % of 3000, seed_min 100)");
}

#[test]
fn td3bc_and_adaptive_bc_run_end_to_end_and_resume_exactly() {
    let dir = scratch("adaptive-bc");
    super::offline::dataset(&dir);
    let cfg = td3bc_config(&dir);
    let offline_run = dir.join("td3bc");
    assert_exit(&job("td3bc", &cfg, &offline_run, &[]), 0);
    let eval_steps = column(&offline_run.join("eval.csv"), "step");
    assert_eq!(eval_steps, ["100", "100", "200", "200", "300", "300"], "nominal evaluations every 100 steps");
    let critic: Vec<f64> =
        column(&offline_run.join("progress.csv"), "losses/critic").iter().filter_map(|v| v.parse().ok()).collect();
    assert!(critic.len() >= 10 && critic.iter().all(|v| v.is_finite() && *v > 0.0), "{critic:?}");
    assert_resume_identical("td3bc", &offline_run, 100, OFFLINE_STEPS);

    let cfg = adaptive_config(&dir, &offline_run);
    check_the_online_agent_starts_from_the_offline_checkpoint(&cfg, &offline_run);
    let run = dir.join("abc");
    let out = job("adaptive-bc", &cfg, &run, &[]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("pre-trained policy under `random`"), "{}", stderr(&out));
    let steps = column(&run.join("eval.csv"), "step");
    assert_eq!(steps, ["0", "0", "200", "200", "400", "400"], "step 0, every 200 steps and the last");
    // α: 0.4 at step 0, then one value per training episode, each in [0, 0.4], not all 0.4 (the
    // pendulum's short random-data episodes are far below the target return, so α falls).
    let alphas: Vec<f64> =
        column(&run.join("progress.csv"), "values/bc_alpha").iter().filter_map(|v| v.parse().ok()).collect();
    let returns = column(&run.join("progress.csv"), "charts/episodic_return").iter().filter(|v| !v.is_empty()).count();
    assert_eq!(alphas.len(), returns + 1, "α at step 0 and after every training episode");
    assert_eq!(alphas[0], 0.4);
    assert!(alphas.iter().all(|a| (0.0..=0.4).contains(a)), "{alphas:?}");
    assert!(alphas.iter().any(|&a| a < 0.4), "α never moved: {alphas:?}");
    let mid =
        checkpoint_steps(&run).into_iter().filter(|&s| s > 0 && s < ONLINE_STEPS).nth(1).expect("mid-run checkpoints");
    assert_resume_identical("adaptive-bc", &run, mid, ONLINE_STEPS);

    // The software adapter runs the same job.
    let soft = dir.join("abc-software");
    let out = job("adaptive-bc", &cfg, &soft, &["--device", "software", "--set", "online.total_steps=60"]);
    assert_exit(&out, 0);
    assert_eq!(column(&soft.join("eval.csv"), "step").len(), 4, "step 0 and the last");

    // Bad values name their key.
    for (command, cfg, set, key) in [
        ("td3bc", td3bc_config(&dir), "td3bc.ensemble=1", "td3bc.ensemble"),
        ("td3bc", td3bc_config(&dir), "train.eval_every=0", "train.eval_every"),
        ("adaptive-bc", cfg.clone(), "adaptive_bc.initial_alpha=0.9", "adaptive_bc.initial_alpha"),
        ("adaptive-bc", cfg.clone(), "adaptive_bc.utd=0", "adaptive_bc.utd"),
    ] {
        let out = job(command, &cfg, &dir.join("bad"), &["--set", set]);
        assert_exit(&out, 2);
        assert!(stderr(&out).contains(key), "{set}: {}", stderr(&out));
    }
}

#[test]
fn bench_adaptive_bc_step_prints_a_json_record_with_the_products_counted() {
    let out = bin()
        .args(["bench", "adaptive-bc-step", "--device", "cpu", "--task", "invertedpendulum"])
        .args(["--seconds", "0.01", "--json"])
        .output()
        .unwrap();
    assert_exit(&out, 0);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (r["bench"].as_str(), r["batch"].as_u64(), r["ensemble"].as_u64(), r["utd"].as_u64()),
        (Some("adaptive-bc-step"), Some(256), Some(10), Some(10))
    );
    // Pendulum (obs 4, act 1), B 256, E 10, [256, 256]; 2·B·members·Σ in·out per pass. A critic
    // update: target actor 34 209 792 + pair 68 681 728 + ensemble forward and weight gradients
    // 2 × 343 408 640 + input gradients from layer 1 336 855 040 = 1 126 563 840. An actor step: actor
    // forward and weight gradients 2 × 34 209 792 + ensemble forward and input gradients 2 × 343 408 640
    // + actor input gradients from layer 1 33 685 504 = 788 922 368. 10 updates, 5 actor steps, acting
    // 133 632: 15 210 383 872.
    let gflop = r["gflop_per_env_step"].as_f64().unwrap();
    assert!((gflop - 15.210383872).abs() < 1e-9, "{r}");
    let (steps, rate) = (r["env_steps"].as_u64().unwrap(), r["env_steps_per_s"].as_f64().unwrap());
    assert!(steps >= 5 && rate > 0.0 && (r["updates_per_s"].as_f64().unwrap() - 10.0 * rate).abs() < 1e-9, "{r}");
}

#[test]
fn adaptive_bc_stopped_by_sigterm_after_a_checkpoint_resumes_to_the_uninterrupted_bytes() {
    let dir = scratch("adaptive-bc-stop");
    super::offline::dataset(&dir);
    let offline_run = dir.join("td3bc");
    assert_exit(&job("td3bc", &td3bc_config(&dir), &offline_run, &["--set", "train.steps=100"]), 0);
    let cfg = adaptive_config(&dir, &offline_run);
    let longer = ["--set", "online.total_steps=1500"];
    let run = dir.join("abc");
    assert_exit(&job("adaptive-bc", &cfg, &run, &longer), 0);
    let reference = dir.join("abc-reference");
    std::fs::rename(&run, &reference).unwrap();

    let mut child = bin()
        .arg("adaptive-bc")
        .arg("--config")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&run)
        .args(longer)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let written = |d: std::fs::ReadDir| d.flatten().any(|e| e.file_name().to_string_lossy().starts_with("step_"));
    while !std::fs::read_dir(run.join("ckpt")).is_ok_and(written) {
        assert!(child.try_wait().unwrap().is_none(), "the job ended before its first checkpoint");
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    let kill = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    assert_exit(&out, 3);
    let resume = [longer[0], longer[1], "--resume", "auto"];
    assert_exit(&job("adaptive-bc", &cfg, &run, &resume), 0);
    assert_runs_identical(&reference, &run, 1500);
}
