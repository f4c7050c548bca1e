//! Recurrent SAC (SPEC §8.4): the sequence replay (sub-sequences stay inside their episode, masks
//! cover exactly the padding, the extra GRU step is the last transition's next observation, whole
//! episodes are forgotten first in, first out), the update's masked critic and actor losses against
//! an f64 host reference (embedders, GRU recurrence, heads, the shifted targets), the residual
//! action's round trip, and both jobs end to end (`rnn-sac`, `residual-rnn-sac`: step-0
//! evaluations, a resume bit-identical to an uninterrupted run, the software adapter, bad values).

use std::path::{Path, PathBuf};

use relce_gpu::algo::Dims;
use relce_gpu::algo::relce::residual::{mix_actions, record_residual_action};
use relce_gpu::algo::rnn_sac::sequence::{Episode, SequenceBatch, SequenceBuffer};
use relce_gpu::algo::rnn_sac::{History, RnnSac, RnnSacConfig};
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice, Tensor};
use relce_gpu::nn::Mlp;

use super::{HostMlp, assert_close, device_normals};
use crate::runs::{assert_exit, assert_runs_identical, bin, scratch, stderr};

fn cpu() -> Device {
    Device::new(DeviceChoice::Cpu).expect("the cpu device")
}

fn read64(dev: &mut Device, t: Tensor) -> Vec<f64> {
    dev.read(t).unwrap().into_iter().map(f64::from).collect()
}

// -------------------------------------------------------------------------------------------------
// Sequence replay
// -------------------------------------------------------------------------------------------------

/// Episode `id` of `len` steps whose values name themselves: o_t = [id, t], o_{t+1} = [id, t + 1],
/// a_t = 100·id + t, r_t = t / 10, terminated at its last step when `terminated`.
fn labelled_episode(id: usize, len: usize, terminated: bool) -> Episode {
    let mut e = Episode::default();
    for t in 0..len {
        e.obs.extend([id as f32, t as f32]);
        e.next_obs.extend([id as f32, (t + 1) as f32]);
        e.action.push((100 * id + t) as f32);
        e.reward.push(t as f32 / 10.0);
        e.terminated.push(f32::from(u8::from(terminated && t + 1 == len)));
    }
    e
}

#[test]
fn sequences_stay_in_their_episode_mask_the_padding_and_end_with_the_next_observation() {
    let mut dev = cpu();
    // 40 rows: the fourth episode forgets the first whole and wraps around the ring's end.
    let mut buffer = SequenceBuffer::new(&mut dev, "test.seq", 40, 2, 1).unwrap();
    let lengths = [12, 5, 20, 9];
    for (id, &len) in lengths.iter().enumerate() {
        buffer.push(&mut dev, &labelled_episode(id, len, id % 2 == 1)).unwrap();
    }
    assert_eq!((buffer.len(), buffer.episodes()), (34, 3), "episode 0 forgotten whole");
    assert_eq!(buffer.lengths(), [5, 20, 9]);

    let (batch, seq_len) = (64, 6);
    let steps = seq_len + 1;
    let drawn = buffer.sample(&mut HostStream::new(5, "test.seq.draws"), batch, seq_len);
    let tensors = SequenceBatch::new(&mut dev, "test.seq.batch", &buffer, batch, seq_len).unwrap();
    tensors.upload(&mut dev, &drawn).unwrap();
    let program = dev.program("test.seq.gather", |b| tensors.record_gather(b, &buffer)).unwrap();
    dev.run(&program).unwrap();
    let [obs, prev_action, prev_reward, action, reward, terminated] =
        [tensors.obs, tensors.prev_action, tensors.prev_reward, tensors.action, tensors.reward, tensors.terminated]
            .map(|t| read64(&mut dev, t));
    let total: usize = drawn.lengths.iter().sum();
    let (mut starts, mut short) = (Vec::new(), 0);
    for b in 0..batch {
        let row = |t: usize| b * steps + t;
        let (id, k) = (obs[2 * row(0)] as usize, obs[2 * row(0) + 1] as usize);
        assert!((1..=3).contains(&id), "sequence {b} from episode {id}, which was forgotten or never stored");
        let len = lengths[id];
        let valid = seq_len.min(len - k);
        assert_eq!(drawn.lengths[b], valid, "sequence {b}: runs T steps or to its episode's end");
        short += usize::from(valid < seq_len);
        starts.push((id, k));
        for t in 0..steps {
            let r = row(t);
            let o = (obs[2 * r] as usize, obs[2 * r + 1]);
            assert_eq!(drawn.gru_mask[r], f32::from(u8::from(t <= valid)), "gru mask at {b}, {t}");
            let want_weight = if t < valid { 1.0 / total as f32 } else { 0.0 };
            assert_eq!(drawn.weight[r], want_weight, "loss weight at {b}, {t}");
            if t > valid {
                continue;
            }
            // Valid steps and the extra step L read episode `id` only, at k + t: the extra step's
            // observation is the last transition's next observation [id, k + L].
            assert_eq!(o, (id, (k + t) as f64), "observation at {b}, {t}");
            let (prev_a, prev_r) =
                if k + t == 0 { (0.0, 0.0) } else { ((100 * id + k + t - 1) as f64, (k + t - 1) as f64 / 10.0) };
            assert_eq!(prev_action[r], prev_a, "previous action at {b}, {t}");
            assert!((prev_reward[r] - prev_r).abs() < 1e-6, "previous reward at {b}, {t}");
            if t < valid {
                assert_eq!(action[r], (100 * id + k + t) as f64, "action at {b}, {t}");
                assert!((reward[r] - (k + t) as f64 / 10.0).abs() < 1e-6, "reward at {b}, {t}");
                let last = id % 2 == 1 && k + t + 1 == len;
                assert_eq!(terminated[r], f64::from(u8::from(last)), "terminated at {b}, {t}");
            }
        }
    }
    assert!(short > 0 && short < batch, "{short} of {batch} sequences cut by their episode's end");
    starts.sort_unstable();
    starts.dedup();
    // 64 uniform draws over 34 stored transitions hit ≈ 29 distinct ones.
    assert!(starts.len() >= 22, "starts are spread: {} distinct of 34 stored transitions", starts.len());

    let mut empty = SequenceBuffer::new(&mut dev, "test.seq.small", 10, 2, 1).unwrap();
    let err = empty.push(&mut dev, &labelled_episode(0, 11, false)).unwrap_err().to_string();
    assert!(err.contains("buffer_capacity"), "{err}");
}

// -------------------------------------------------------------------------------------------------
// The update against an f64 reference
// -------------------------------------------------------------------------------------------------

const SEED: u64 = 17;
const OBS: usize = 3;
const ACT: usize = 2;

/// Tiny shapes: hidden 4, T 5, B 3, heads [6], every embedder (the reward's included) on.
fn tiny_config() -> RnnSacConfig {
    RnnSacConfig {
        action_embed: 3,
        reward_embed: 2,
        obs_embed: 3,
        gru_hidden: 4,
        actor_obs_embed: 3,
        critic_embed: 4,
        hidden: vec![6],
        seq_len: 5,
        batch: 3,
        buffer_capacity: 1000,
        gamma: 0.9,
        ..RnnSacConfig::default()
    }
}

fn random_episode(s: &mut HostStream, len: usize, terminated: bool) -> Episode {
    let mut values = |n: usize, scale: f32| (0..n).map(|_| s.uniform(-scale, scale)).collect::<Vec<f32>>();
    let obs = values((len + 1) * OBS, 1.0);
    Episode {
        action: values(len * ACT, 0.9),
        reward: values(len, 2.0),
        next_obs: obs[OBS..].to_vec(),
        obs: obs[..len * OBS].to_vec(),
        terminated: (0..len).map(|t| f32::from(u8::from(terminated && t + 1 == len))).collect(),
    }
}

/// An embedder or MLP head on one row; `relu_out` for the embedders (ReLU after their one layer).
fn mlp(m: &HostMlp, e: usize, x: &[f64], relu_out: bool) -> Vec<f64> {
    let y = m.forward(e, x);
    if relu_out { y.iter().map(|v| v.max(0.0)).collect() } else { y }
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// A history encoder read back: embedders and GRU (W_ih (d_in, 3H), W_hh (H, 3H), gates r, z, n).
struct HostHistory {
    action: HostMlp,
    reward: Option<HostMlp>,
    obs: HostMlp,
    w_ih: Vec<f64>,
    b_ih: Vec<f64>,
    w_hh: Vec<f64>,
    b_hh: Vec<f64>,
    d_in: usize,
    h: usize,
}

impl HostHistory {
    fn read(dev: &mut Device, h: &History) -> Self {
        let g = &h.gru;
        HostHistory {
            action: HostMlp::read(dev, &h.action),
            reward: h.reward.as_ref().map(|r| HostMlp::read(dev, r)),
            obs: HostMlp::read(dev, &h.obs),
            w_ih: read64(dev, g.w_ih.value),
            b_ih: read64(dev, g.b_ih.value),
            w_hh: read64(dev, g.w_hh.value),
            b_hh: read64(dev, g.b_hh.value),
            d_in: g.d_in,
            h: g.hidden,
        }
    }

    /// GRU outputs over one sequence of rows (prev action, prev reward, obs); masked rows give 0
    /// and keep the state.
    fn run(&self, rows: &[(Vec<f64>, f64, Vec<f64>)], mask: &[f32]) -> Vec<Vec<f64>> {
        let h = self.h;
        let mut s = vec![0.0; h];
        let mut out = Vec::new();
        for ((pa, pr, o), &m) in rows.iter().zip(mask) {
            if m == 0.0 {
                out.push(vec![0.0; h]);
                continue;
            }
            let mut x = mlp(&self.action, 0, pa, true);
            if let Some(r) = &self.reward {
                x.extend(mlp(r, 0, &[*pr], true));
            }
            x.extend(mlp(&self.obs, 0, o, true));
            assert_eq!(x.len(), self.d_in);
            let lin = |w: &[f64], b: &[f64], v: &[f64], j: usize| {
                b[j] + (0..v.len()).map(|i| v[i] * w[i * 3 * h + j]).sum::<f64>()
            };
            let next: Vec<f64> = (0..h)
                .map(|j| {
                    let r = sigmoid(lin(&self.w_ih, &self.b_ih, &x, j) + lin(&self.w_hh, &self.b_hh, &s, j));
                    let z = sigmoid(lin(&self.w_ih, &self.b_ih, &x, h + j) + lin(&self.w_hh, &self.b_hh, &s, h + j));
                    let n = (lin(&self.w_ih, &self.b_ih, &x, 2 * h + j)
                        + r * lin(&self.w_hh, &self.b_hh, &s, 2 * h + j))
                    .tanh();
                    (1.0 - z) * n + z * s[j]
                })
                .collect();
            s = next;
            out.push(s.clone());
        }
        out
    }
}

/// tanh-Gaussian (action, log π) with the recurrent actor's log-std clamp [−20, 2].
fn tanh_gaussian(head: &[f64], noise: &[f64]) -> (Vec<f64>, f64) {
    let a = noise.len();
    let mut log_prob = 0.0;
    let action = (0..a)
        .map(|j| {
            let ls = head[a + j].clamp(-20.0, 2.0);
            let t = (head[j] + ls.exp() * noise[j]).tanh();
            log_prob +=
                -0.5 * noise[j] * noise[j] - ls - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - t * t + 1e-6).ln();
            t
        })
        .collect();
    (action, log_prob)
}

/// A critic read back: history, (o, a) embedding, twin heads.
struct HostCritic {
    history: HostHistory,
    embed: HostMlp,
    heads: HostMlp,
}

impl HostCritic {
    /// min over both heads at each row of a sequence.
    fn min_q(&self, rows: &[(Vec<f64>, f64, Vec<f64>)], mask: &[f32], actions: &[Vec<f64>]) -> Vec<[f64; 2]> {
        let hs = self.history.run(rows, mask);
        hs.iter()
            .zip(rows)
            .zip(actions)
            .map(|((h, (_, _, o)), a)| {
                let e = mlp(&self.embed, 0, &[o.clone(), a.clone()].concat(), true);
                let x = [h.clone(), e].concat();
                [self.heads.forward(0, &x)[0], self.heads.forward(1, &x)[0]]
            })
            .collect()
    }
}

fn read_critic(dev: &mut Device, history: &History, embed: &Mlp, heads: &Mlp) -> HostCritic {
    HostCritic {
        history: HostHistory::read(dev, history),
        embed: HostMlp::read(dev, embed),
        heads: HostMlp::read(dev, heads),
    }
}

#[test]
fn update_losses_match_an_f64_reference_of_the_masked_recurrent_forward() {
    let mut dev = cpu();
    let c = tiny_config();
    let mut agent = RnnSac::new(&mut dev, c.clone(), Dims { obs_dim: OBS, act_dim: ACT }, None, SEED).unwrap();
    let mut s = HostStream::new(3, "test.rnn_sac.data");
    for (len, terminated) in [(3, true), (8, false), (2, true), (6, false)] {
        agent.buffer.push(&mut dev, &random_episode(&mut s, len, terminated)).unwrap();
    }
    let nets = &agent.nets;
    let actor_history = HostHistory::read(&mut dev, &nets.actor.history);
    let actor_embed = HostMlp::read(&mut dev, &nets.actor.obs_embed);
    let actor_head = HostMlp::read(&mut dev, &nets.actor.head.mlp);
    let cr = &nets.critic;
    let target = read_critic(&mut dev, &cr.target_history, &cr.target_embed, &cr.heads.target);
    let online = read_critic(&mut dev, &cr.history, &cr.embed, &cr.heads.online);
    let drawn = agent.buffer.sample(&mut agent.sequences.clone(), c.batch, c.seq_len);
    assert!(drawn.lengths.iter().any(|&l| l < c.seq_len), "some sequence is padded: {:?}", drawn.lengths);
    agent.update(&mut dev).unwrap();
    let m = agent.metrics(&mut dev).unwrap();
    let cr = &agent.nets.critic;
    let updated = read_critic(&mut dev, &cr.history, &cr.embed, &cr.heads.online);

    let b = &agent.step.batch;
    let [prev_a, prev_r, obs, act, rew, term] =
        [b.prev_action, b.prev_reward, b.obs, b.action, b.reward, b.terminated].map(|t| read64(&mut dev, t));
    let steps = c.seq_len + 1;
    let noise = device_normals(SEED, "rnn_sac.noise", 0, c.batch * steps * ACT);
    let (gamma, alpha) = (f64::from(c.gamma), 1.0);
    let (mut critic_loss, mut actor_loss) = (0.0, 0.0);
    for seq in 0..c.batch {
        let idx = |t: usize| seq * steps + t;
        let rows: Vec<(Vec<f64>, f64, Vec<f64>)> = (0..steps)
            .map(|t| {
                let r = idx(t);
                (prev_a[r * ACT..(r + 1) * ACT].to_vec(), prev_r[r], obs[r * OBS..(r + 1) * OBS].to_vec())
            })
            .collect();
        let mask = &drawn.gru_mask[idx(0)..idx(steps)];
        let hs = actor_history.run(&rows, mask);
        let pi: Vec<(Vec<f64>, f64)> = (0..steps)
            .map(|t| {
                let x = [hs[t].clone(), mlp(&actor_embed, 0, &rows[t].2, true)].concat();
                tanh_gaussian(&actor_head.forward(0, &x), &noise[idx(t) * ACT..(idx(t) + 1) * ACT])
            })
            .collect();
        let pi_actions: Vec<Vec<f64>> = pi.iter().map(|p| p.0.clone()).collect();
        let q_next = target.min_q(&rows, mask, &pi_actions);
        let replayed: Vec<Vec<f64>> = (0..steps).map(|t| act[idx(t) * ACT..(idx(t) + 1) * ACT].to_vec()).collect();
        let q = online.min_q(&rows, mask, &replayed);
        let q_pi = updated.min_q(&rows, mask, &pi_actions);
        for t in 0..drawn.lengths[seq] {
            let w = f64::from(drawn.weight[idx(t)]);
            let v_next = q_next[t + 1][0].min(q_next[t + 1][1]) - alpha * pi[t + 1].1;
            let y = rew[idx(t)] + gamma * (1.0 - term[idx(t)]) * v_next;
            critic_loss += w * ((q[t][0] - y).powi(2) + (q[t][1] - y).powi(2));
            actor_loss += w * (alpha * pi[t].1 - q_pi[t][0].min(q_pi[t][1]));
        }
    }
    assert_close("critic loss", &[f64::from(m.critic_loss)], &[critic_loss], 1e-5, 1e-4);
    assert_close("actor loss", &[f64::from(m.actor_loss)], &[actor_loss], 1e-5, 1e-4);
    assert!(critic_loss > 1e-3, "a loss that could hide errors: {critic_loss}");
}

#[test]
fn residual_action_round_trips_through_the_mix() {
    let mut dev = cpu();
    let w = 0.6;
    let mut s = HostStream::new(9, "test.rnn_sac.residual");
    let n = 40;
    let a_off: Vec<f32> = (0..n).map(|_| s.uniform(-1.0, 1.0)).collect();
    let a_res: Vec<f32> = (0..n).map(|_| s.uniform(-1.0, 1.0)).collect();
    let executed = mix_actions(&a_off, &a_res, w);
    for ((&e, &off), &res) in executed.iter().zip(&a_off).zip(&a_res) {
        assert!((e - (w * off + (1.0 - w) * res)).abs() < 1e-6 && e.abs() <= 1.0);
    }
    let mut t = |name: &str| dev.tensor(name, &[n / 2, 2]).unwrap();
    let (ta, toff, scaled, out) = (t("executed"), t("a_off"), t("scaled"), t("a_res"));
    dev.write(ta, &executed).unwrap();
    dev.write(toff, &a_off).unwrap();
    let p = dev.program("test.unmix", |b| record_residual_action(b, (ta, toff), w, scaled, out)).unwrap();
    dev.run(&p).unwrap();
    let back = dev.read(out).unwrap();
    for (got, want) in back.iter().zip(&a_res) {
        assert!((got - want).abs() < 1e-5, "a_res {want} came back as {got}");
    }
}

// -------------------------------------------------------------------------------------------------
// The jobs
// -------------------------------------------------------------------------------------------------

const STEPS: u64 = 600;

/// The tiny agent and schedule both job tests run: 3 random episodes, T 8, B 4, GRU 8, heads [16, 16].
fn rnn_section() -> String {
    "[rnn_sac]\naction_embed = 4\nobs_embed = 4\ngru_hidden = 8\nactor_obs_embed = 4\ncritic_embed = 6\n\
     hidden = [16, 16]\nseq_len = 8\nbatch = 4\nbuffer_capacity = 2000\ninitial_episodes = 3\n"
        .to_string()
}

fn run_section(algo: &str, device: &str, task: &str) -> String {
    format!(
        "[run]\ntask = \"{task}\"\nalgo = \"{algo}\"\nseed = 6\ndevice = \"{device}\"\n\
         log_interval = 50\ncheckpoint_interval = 100\nkeep_last = 100\n\n\
         [online]\ntotal_steps = {STEPS}\neval_every = 250\neval_episodes = 2\nperturbation = \"random\"\n\n"
    )
}

fn rnn_config(dir: &Path, device: &str) -> PathBuf {
    let path = dir.join(format!("rnn-sac-{device}.toml"));
    std::fs::write(&path, run_section("rnn-sac", device, "invertedpendulum") + &rnn_section()).unwrap();
    path
}

fn residual_config(dir: &Path, combo_run: &Path, device: &str) -> PathBuf {
    let text = run_section("residual-rnn-sac", device, "invertedpendulum-random")
        + &format!("[offline]\nrun_dir = \"{}\"\n\n", combo_run.display())
        + &rnn_section()
        + "\n[residual]\noffline_weight = 0.7\n";
    let path = dir.join(format!("residual-rnn-sac-{device}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn job(command: &str, config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    bin().arg(command).arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra).output().unwrap()
}

fn eval_steps(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    text.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect()
}

/// A run, then a second made the same way resumed from a mid-run checkpoint: the same future.
fn check_resume(command: &str, cfg: &Path, dir: &Path) {
    let run = dir.join(format!("{command}-run"));
    let out = job(command, cfg, &run, &[]);
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("starting policy"), "{}", stderr(&out));
    assert_eq!(eval_steps(&run), [0, 0, 250, 250, 500, 500, 600, 600], "{command} evaluations");
    let progress = std::fs::read_to_string(run.join("progress.csv")).unwrap();
    let header: Vec<&str> = progress.lines().next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == "losses/critic").expect("a critic loss column");
    let losses: Vec<f64> = progress.lines().skip(1).filter_map(|l| l.split(',').nth(k)?.parse().ok()).collect();
    assert!(losses.len() >= 3 && losses.iter().all(|v| v.is_finite()), "{command} critic losses {losses:?}");

    let reference = dir.join(format!("{command}-reference"));
    std::fs::rename(&run, &reference).unwrap();
    assert_exit(&job(command, cfg, &run, &[]), 0);
    let mid = relce_gpu::run::checkpoint::list(&run.join("ckpt"))
        .unwrap()
        .into_iter()
        .find(|(step, _)| (300..STEPS - 50).contains(step))
        .expect("a checkpoint after updates began");
    assert_exit(&bin().arg(command).arg("--resume").arg(&mid.1).output().unwrap(), 0);
    assert_runs_identical(&reference, &run, STEPS);
}

#[test]
fn rnn_sac_job_evaluates_the_untrained_policy_first_and_resumes_bit_identically() {
    let dir = scratch("rnn-sac");
    check_resume("rnn-sac", &rnn_config(&dir, "cpu"), &dir);
}

#[test]
fn residual_rnn_sac_job_starts_from_combo_and_resumes_bit_identically() {
    let dir = scratch("residual-rnn-sac");
    super::offline::dataset(&dir);
    let combo_run = dir.join("combo");
    assert_exit(&super::offline::offline(&super::offline::config(&dir), &combo_run, &[]), 0);
    check_resume("residual-rnn-sac", &residual_config(&dir, &combo_run, "cpu"), &dir);
}

#[test]
fn both_jobs_run_on_the_software_adapter() {
    let dir = scratch("rnn-sac-software");
    let short =
        ["--set", "online.total_steps=150", "--set", "online.eval_every=150", "--set", "rnn_sac.initial_episodes=2"];
    let run = dir.join("rnn");
    assert_exit(&job("rnn-sac", &rnn_config(&dir, "software"), &run, &short), 0);
    assert_eq!(eval_steps(&run), [0, 0, 150, 150]);
    super::offline::dataset(&dir);
    let combo_run = dir.join("combo");
    assert_exit(&super::offline::offline(&super::offline::config(&dir), &combo_run, &[]), 0);
    let run = dir.join("residual");
    assert_exit(&job("residual-rnn-sac", &residual_config(&dir, &combo_run, "software"), &run, &short), 0);
    assert_eq!(eval_steps(&run), [0, 0, 150, 150]);
}

#[test]
fn bad_values_exit_2_naming_the_key() {
    let dir = scratch("rnn-sac-bad");
    let cfg = rnn_config(&dir, "cpu");
    for (key, value) in [
        ("rnn_sac.seq_len", "0"),
        ("rnn_sac.gru_hidden", "0"),
        ("rnn_sac.updates_per_step", "0"),
        ("rnn_sac.buffer_capacity", "10"),
        ("run.task", "\"cartpole\""),
    ] {
        let out = job("rnn-sac", &cfg, &dir.join("run"), &["--set", &format!("{key}={value}")]);
        assert_exit(&out, 2);
        assert!(stderr(&out).contains(key), "{key}: {}", stderr(&out));
    }
    let residual = residual_config(&dir, &dir.join("no-such-run"), "cpu");
    let out = job("residual-rnn-sac", &residual, &dir.join("residual"), &["--set", "residual.offline_weight=1"]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("residual.offline_weight"), "{}", stderr(&out));
    let out = job("residual-rnn-sac", &residual, &dir.join("residual"), &[]);
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("offline.run_dir"), "{}", stderr(&out));
}

#[test]
fn bench_rnn_sac_update_reports_updates_and_gflop_per_update() {
    let out = bin()
        .args(["bench", "rnn-sac-update", "--device", "cpu", "--batch", "3", "--seq-len", "5", "--gru-hidden", "4"])
        .args(["--obs", "3", "--act", "2", "--hidden", "8", "--seconds", "0.05", "--json"])
        .output()
        .unwrap();
    assert_exit(&out, 0);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((r["bench"].as_str(), r["batch"].as_u64()), (Some("rnn-sac-update"), Some(3)));
    assert!(r["updates_per_s"].as_f64().is_some_and(|v| v > 0.0) && r["updates"].as_u64() >= Some(5), "{r}");
    // GRU recurrences: four forward passes (actor, target critic, critic, critic at π's actions) and
    // two backward passes (critic, actor), each B·(T + 1) steps of an (H, 3H) product.
    let (rows, h) = (3.0 * 6.0, 4.0);
    let want = 6.0 * 2.0 * rows * h * 3.0 * h / 1e9;
    let gru = r["gru_gflop_per_update"].as_f64().unwrap();
    assert!((gru - want).abs() < 1e-15, "GRU GFLOP per update {gru}, expected {want}");
    assert!(r["gflop_per_update"].as_f64().unwrap() > 10.0 * gru, "{r}");
    let out = bin().args(["bench", "rnn-sac-update", "--device", "cpu", "--seq-len", "0"]).output().unwrap();
    assert_exit(&out, 2);
}
