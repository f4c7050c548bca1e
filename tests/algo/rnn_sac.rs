//! Recurrent SAC (SPEC §8.4): the sequence replay (sub-sequences stay inside their episode, masks
//! cover exactly the padding, the extra GRU step is the last transition's next observation, whole
//! episodes are forgotten first in, first out), the update's masked critic and actor losses against
//! an f64 host reference (embedders, GRU recurrence, heads, the shifted targets), the first Adam
//! step of every actor and critic tensor against finite differences of those losses, the residual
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

/// The agent after pushing four random episodes (two terminated), before its first update.
fn tiny_agent(dev: &mut Device) -> RnnSac {
    let mut agent = RnnSac::new(dev, tiny_config(), Dims { obs_dim: OBS, act_dim: ACT }, None, SEED).unwrap();
    let mut s = HostStream::new(3, "test.rnn_sac.data");
    for (len, terminated) in [(3, true), (8, false), (2, true), (6, false)] {
        agent.buffer.push(dev, &random_episode(&mut s, len, terminated)).unwrap();
    }
    agent
}

/// One sequence of the batch as the host reference reads it.
struct HostSeq {
    rows: Vec<(Vec<f64>, f64, Vec<f64>)>,
    mask: Vec<f32>,
    weight: Vec<f64>,
    actions: Vec<Vec<f64>>,
    noise: Vec<Vec<f64>>,
    reward: Vec<f64>,
    terminated: Vec<f64>,
    valid: usize,
}

/// The batch the last update gathered, per sequence.
fn host_batch(
    dev: &mut Device,
    agent: &RnnSac,
    drawn: &relce_gpu::algo::rnn_sac::sequence::SampledSequences,
) -> Vec<HostSeq> {
    let c = &agent.config;
    let b = &agent.step.batch;
    let [prev_a, prev_r, obs, act, rew, term] =
        [b.prev_action, b.prev_reward, b.obs, b.action, b.reward, b.terminated].map(|t| read64(dev, t));
    let steps = c.seq_len + 1;
    let noise = device_normals(SEED, "rnn_sac.noise", 0, c.batch * steps * ACT);
    (0..c.batch)
        .map(|seq| {
            let range = seq * steps..(seq + 1) * steps;
            let v = |x: &[f64], r: usize, d: usize| x[r * d..(r + 1) * d].to_vec();
            HostSeq {
                rows: range.clone().map(|r| (v(&prev_a, r, ACT), prev_r[r], v(&obs, r, OBS))).collect(),
                mask: drawn.gru_mask[range.clone()].to_vec(),
                weight: drawn.weight[range.clone()].iter().map(|&w| f64::from(w)).collect(),
                actions: range.clone().map(|r| v(&act, r, ACT)).collect(),
                noise: range.clone().map(|r| v(&noise, r, ACT)).collect(),
                reward: rew[range.clone()].to_vec(),
                terminated: term[range].to_vec(),
                valid: drawn.lengths[seq],
            }
        })
        .collect()
}

/// The actor read back.
struct HostActor {
    history: HostHistory,
    embed: HostMlp,
    head: HostMlp,
}

impl HostActor {
    fn read(dev: &mut Device, agent: &RnnSac) -> Self {
        let a = &agent.nets.actor;
        HostActor {
            history: HostHistory::read(dev, &a.history),
            embed: HostMlp::read(dev, &a.obs_embed),
            head: HostMlp::read(dev, &a.head.mlp),
        }
    }

    /// (action, log π) at every step of `seq`.
    fn sample(&self, seq: &HostSeq) -> Vec<(Vec<f64>, f64)> {
        let hs = self.history.run(&seq.rows, &seq.mask);
        (0..seq.rows.len())
            .map(|t| {
                let x = [hs[t].clone(), mlp(&self.embed, 0, &seq.rows[t].2, true)].concat();
                tanh_gaussian(&self.head.forward(0, &x), &seq.noise[t])
            })
            .collect()
    }
}

/// The targets y_t of each sequence's valid steps (α = 1 before the first α step).
fn targets(batch: &[HostSeq], actor: &HostActor, target: &HostCritic, gamma: f64) -> Vec<Vec<f64>> {
    batch
        .iter()
        .map(|seq| {
            let pi = actor.sample(seq);
            let actions: Vec<Vec<f64>> = pi.iter().map(|p| p.0.clone()).collect();
            let q_next = target.min_q(&seq.rows, &seq.mask, &actions);
            (0..seq.valid)
                .map(|t| {
                    let v_next = q_next[t + 1][0].min(q_next[t + 1][1]) - pi[t + 1].1;
                    seq.reward[t] + gamma * (1.0 - seq.terminated[t]) * v_next
                })
                .collect()
        })
        .collect()
}

/// Σ_t w_t Σ_i (Q_i − y_t)².
fn critic_loss(batch: &[HostSeq], online: &HostCritic, ys: &[Vec<f64>]) -> f64 {
    let mut loss = 0.0;
    for (seq, y) in batch.iter().zip(ys) {
        let q = online.min_q(&seq.rows, &seq.mask, &seq.actions);
        for t in 0..seq.valid {
            loss += seq.weight[t] * ((q[t][0] - y[t]).powi(2) + (q[t][1] - y[t]).powi(2));
        }
    }
    loss
}

/// Σ_t w_t (α log π − min Q(a^π)) with α = 1.
fn actor_loss(batch: &[HostSeq], actor: &HostActor, critic: &HostCritic) -> f64 {
    let mut loss = 0.0;
    for seq in batch {
        let pi = actor.sample(seq);
        let actions: Vec<Vec<f64>> = pi.iter().map(|p| p.0.clone()).collect();
        let q = critic.min_q(&seq.rows, &seq.mask, &actions);
        for t in 0..seq.valid {
            loss += seq.weight[t] * (pi[t].1 - q[t][0].min(q[t][1]));
        }
    }
    loss
}

fn read_all(dev: &mut Device, params: &[relce_gpu::nn::Param]) -> Vec<Vec<f32>> {
    params.iter().map(|p| dev.read(p.value).unwrap()).collect()
}

#[test]
fn update_losses_match_an_f64_reference_of_the_masked_recurrent_forward() {
    let mut dev = cpu();
    let mut agent = tiny_agent(&mut dev);
    let c = agent.config.clone();
    let actor = HostActor::read(&mut dev, &agent);
    let cr = &agent.nets.critic;
    let target = read_critic(&mut dev, &cr.target_history, &cr.target_embed, &cr.heads.target);
    let online = read_critic(&mut dev, &cr.history, &cr.embed, &cr.heads.online);
    let drawn = agent.buffer.sample(&mut agent.sequences.clone(), c.batch, c.seq_len);
    assert!(drawn.lengths.iter().any(|&l| l < c.seq_len), "some sequence is padded: {:?}", drawn.lengths);
    agent.update(&mut dev).unwrap();
    let m = agent.metrics(&mut dev).unwrap();
    let cr = &agent.nets.critic;
    let updated = read_critic(&mut dev, &cr.history, &cr.embed, &cr.heads.online);
    let batch = host_batch(&mut dev, &agent, &drawn);
    let ys = targets(&batch, &actor, &target, f64::from(c.gamma));
    let critic = critic_loss(&batch, &online, &ys);
    assert_close("critic loss", &[f64::from(m.critic_loss)], &[critic], 1e-5, 1e-4);
    let actor_value = actor_loss(&batch, &actor, &updated);
    assert_close("actor loss", &[f64::from(m.actor_loss)], &[actor_value], 1e-5, 1e-4);
    assert!(critic > 1e-3, "a loss that could hide errors: {critic}");
}

/// Adam's first step moves each parameter by −lr·g/(|g| + ε): the sign of every clearly nonzero
/// gradient shows. Against central differences of the host losses, for every tensor of the critic
/// (GRU, embedders, heads) and of the actor.
#[test]
fn first_update_steps_every_parameter_down_its_finite_difference_gradient() {
    let mut dev = cpu();
    let mut agent = tiny_agent(&mut dev);
    let c = agent.config.clone();
    let critic_params: Vec<_> = agent.nets.critic.online_params().cloned().collect();
    let actor_params: Vec<_> = agent.nets.actor.params().cloned().collect();
    let (critic_before, actor_before) = (read_all(&mut dev, &critic_params), read_all(&mut dev, &actor_params));
    let actor = HostActor::read(&mut dev, &agent);
    let cr = &agent.nets.critic;
    let target = read_critic(&mut dev, &cr.target_history, &cr.target_embed, &cr.heads.target);
    let drawn = agent.buffer.sample(&mut agent.sequences.clone(), c.batch, c.seq_len);
    agent.update(&mut dev).unwrap();
    let (critic_after, actor_after) = (read_all(&mut dev, &critic_params), read_all(&mut dev, &actor_params));
    let batch = host_batch(&mut dev, &agent, &drawn);
    let ys = targets(&batch, &actor, &target, f64::from(c.gamma));
    // The actor's loss is taken through the updated critic: read it before the critic goes back.
    let cr = &agent.nets.critic;
    let updated = read_critic(&mut dev, &cr.history, &cr.embed, &cr.heads.online);
    let check = |dev: &mut Device,
                 params: &[relce_gpu::nn::Param],
                 before: &[Vec<f32>],
                 after: &[Vec<f32>],
                 lr: f32,
                 loss: &dyn Fn(&mut Device) -> f64| {
        for (p, v) in params.iter().zip(before) {
            dev.write(p.value, v).unwrap();
        }
        let mut checked = 0;
        for ((p, v0), v1) in params.iter().zip(before).zip(after) {
            let mut tensor_checked = 0;
            for i in (0..v0.len()).step_by((v0.len() / 6).max(1)) {
                let h = 1e-3;
                let mut v = v0.clone();
                v[i] = v0[i] + h as f32;
                dev.write(p.value, &v).unwrap();
                let up = loss(dev);
                v[i] = v0[i] - h as f32;
                dev.write(p.value, &v).unwrap();
                let down = loss(dev);
                dev.write(p.value, v0).unwrap();
                let g = (up - down) / (2.0 * h);
                let step = f64::from(v1[i] - v0[i]) / f64::from(lr);
                if g.abs() > 1e-4 {
                    assert!(
                        step * g < 0.0 && (step.abs() - 1.0).abs() < 0.05,
                        "{}[{i}]: gradient {g}, Adam step {step}·lr",
                        p.name
                    );
                    tensor_checked += 1;
                }
            }
            checked += usize::from(tensor_checked > 0);
        }
        checked
    };
    let actor_loss_now = |dev: &mut Device| actor_loss(&batch, &HostActor::read(dev, &agent), &updated);
    let checked = check(&mut dev, &actor_params, &actor_before, &actor_after, c.actor_lr, &actor_loss_now);
    assert!(
        checked >= actor_params.len() - 4,
        "actor: {checked} of {} tensors had a clear gradient",
        actor_params.len()
    );
    let critic_loss_now = |dev: &mut Device| {
        let cr = &agent.nets.critic;
        critic_loss(&batch, &read_critic(dev, &cr.history, &cr.embed, &cr.heads.online), &ys)
    };
    let checked = check(&mut dev, &critic_params, &critic_before, &critic_after, c.critic_lr, &critic_loss_now);
    assert!(
        checked >= critic_params.len() - 4,
        "critic: {checked} of {} tensors had a clear gradient",
        critic_params.len()
    );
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
