//! Algorithm benchmarks: whole update steps on a device at given shapes, timed with a sync before
//! the clock stops (`relce-gpu bench sac-update`, `relce-gpu bench combo-update`), the dynamics
//! ensemble's training epoch and model rollout (part of `bench combo-update`), and whole ReLCE online
//! steps (`relce-gpu bench relce-step`).

use std::time::{Duration, Instant};

use serde::Serialize;

use super::groups::Window;
use crate::algo::combo::dynamics::{DynamicsConfig, EnsembleDynamics};
use crate::algo::combo::rollout::UniformActions;
use crate::algo::combo::{Combo, ComboConfig};
use crate::algo::relce::Interaction;
use crate::algo::relce::encoder::{ContextEncoder, EncoderConfig};
use crate::algo::relce::residual::{ResidualAgent, ResidualConfig};
use crate::algo::relce::trajectory::{Episode, TrajectoryBuffer};
use crate::algo::replay::{ReplayBuffer, Transitions};
use crate::algo::sac::{Acting, Sac, SacConfig};
use crate::compute::Device;
use crate::compute::rng::HostStream;
use crate::env::{Env, EnvConfig, PerturbationSpec, Task};
use crate::{Error, Result};

/// One measured update benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct UpdateRecord {
    pub bench: String,
    pub backend: String,
    pub adapter: String,
    pub batch: usize,
    pub obs: usize,
    pub act: usize,
    pub hidden: Vec<usize>,
    pub updates_per_s: f64,
    pub us_per_update: f64,
    pub updates: usize,
}

/// Random transitions to sample minibatches from (the values do not change the work done); every
/// `terminal_every`-th row is terminal.
pub fn random_transitions(
    stream: &mut HostStream,
    rows: usize,
    (obs, act): (usize, usize),
    terminal_every: usize,
) -> Transitions {
    let mut values = |n: usize| (0..n).map(|_| stream.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    Transitions {
        obs: values(rows * obs),
        action: values(rows * act),
        reward: values(rows),
        next_obs: values(rows * obs),
        terminated: (0..rows).map(|i| if i % terminal_every == 0 { 1.0 } else { 0.0 }).collect(),
    }
}

/// SAC updates per second at `config`'s shapes over a buffer of 10k random transitions.
pub fn sac_update(device: &mut Device, mut config: SacConfig, window: &Window<'_>) -> Result<UpdateRecord> {
    config.buffer_capacity = 10_000;
    let (obs, act) = (config.obs_dim, config.act_dim);
    let mut sac = Sac::new(device, "bench.sac", config.clone(), 0)?;
    let mut stream = HostStream::new(0, "bench.transitions");
    sac.buffer.push(device, &random_transitions(&mut stream, 10_000, (obs, act), 50))?;
    let (updates, seconds) = window.time(device, |device| sac.update(device))?;
    Ok(record(device, "sac-update", config.batch, obs, act, config.hidden, updates, seconds))
}

/// COMBO gradient steps per second at `config`'s shapes, real and model buffers of 10k random
/// transitions each.
pub fn combo_update(device: &mut Device, config: ComboConfig, window: &Window<'_>) -> Result<UpdateRecord> {
    let (obs, act) = (config.obs_dim, config.act_dim);
    let mut stream = HostStream::new(0, "bench.transitions");
    let mut buffer = |device: &mut Device, name: &str| -> Result<ReplayBuffer> {
        let mut buffer = ReplayBuffer::new(device, name, 10_000, obs, act)?;
        buffer.push(device, &random_transitions(&mut stream, 10_000, (obs, act), 50))?;
        Ok(buffer)
    };
    let (real, model) = (buffer(device, "bench.real")?, buffer(device, "bench.model")?);
    let combo = Combo::new(device, "bench.combo", config.clone(), &real, &model, 0)?;
    let (steps, seconds) = window.time(device, |device| combo.update(device))?;
    Ok(record(device, "combo-update", config.batch, obs, act, config.hidden, steps, seconds))
}

/// ReLCE online steps per second in `task` (training perturbations): the ReLCE action (one acting
/// program, one readback), one environment step, the sampling of B items on the host, and the
/// encoder + residual update (one program). The offline actor (`offline_hidden`) is freshly
/// initialised and the trajectory buffer holds 20 random episodes of 200 steps: the work per step
/// does not depend on the values.
pub fn relce_step(
    device: &mut Device,
    task: Task,
    (encoder, residual, offline_hidden): (EncoderConfig, ResidualConfig, Vec<usize>),
    window: &Window<'_>,
) -> Result<UpdateRecord> {
    let (obs, act) = (task.obs_dim(), task.act_dim());
    let offline_config = SacConfig { hidden: offline_hidden, ..SacConfig::new(obs, act) };
    let offline = ResidualAgent::offline_actor(device, &offline_config)?;
    let (batch, hidden) = (encoder.batch, residual.hidden.clone());
    let c = encoder.clone();
    let encoder = ContextEncoder::new(device, "bench.encoder", encoder, vec![0.0; obs], vec![1.0; obs], 0)?;
    let mut agent = ResidualAgent::new(device, residual, offline, encoder, 0)?;
    let mut acting = Acting::new(device, "bench.offline.act", 0, "bench.noise")?;
    let mut stream = HostStream::new(0, "bench.episodes");
    let mut trajectories = TrajectoryBuffer::new(obs, act, TrajectoryBuffer::DEFAULT_CAPACITY);
    for _ in 0..20 {
        let t = 200;
        let mut values = |n: usize| (0..n).map(|_| stream.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
        let (states, actions, rewards) = (values((t + 1) * obs), values(t * act), values(t));
        trajectories.push(Episode { states, actions, rewards, terminated: false })?;
    }
    let env_config = EnvConfig { perturbation: PerturbationSpec::training(task), ..EnvConfig::default() };
    let mut interaction = Interaction::new(Env::new(task, &env_config, 0, 0)?, c.context);
    interaction.reset();
    let mut items = HostStream::new(0, "bench.items");
    let (steps, seconds) = window.time(device, |device| {
        let info = interaction.step(device, &mut agent, &mut acting, false)?;
        if info.terminated || info.truncated {
            interaction.finish();
            interaction.reset();
        }
        let batch = trajectories.sample(&mut items, c.batch, c.windows, (c.context, c.horizon)).ok_or_else(|| {
            Error::Input(format!("bench relce-step: context H = {} is longer than its 200-step episodes", c.context))
        })?;
        agent.update(device, &batch)
    })?;
    Ok(record(device, "relce-step", batch, obs, act, hidden, steps, seconds))
}

#[allow(clippy::too_many_arguments)]
fn record(
    device: &Device,
    bench: &str,
    batch: usize,
    obs: usize,
    act: usize,
    hidden: Vec<usize>,
    updates: usize,
    seconds: f64,
) -> UpdateRecord {
    let info = device.info();
    UpdateRecord {
        bench: bench.into(),
        backend: info.backend,
        adapter: info.adapter,
        batch,
        obs,
        act,
        hidden,
        updates_per_s: updates as f64 / seconds,
        us_per_update: seconds * 1e6 / updates as f64,
        updates,
    }
}

/// One timed piece of dynamics work.
#[derive(Clone, Debug, Serialize)]
pub struct DynamicsRecord {
    pub bench: String,
    pub backend: String,
    pub adapter: String,
    pub obs: usize,
    pub act: usize,
    pub members: usize,
    pub hidden: Vec<usize>,
    /// Transitions trained on, or rollout start rows.
    pub rows: usize,
    /// Gradient steps of the epoch, or rollout steps run.
    pub steps: usize,
    pub seconds: f64,
}

fn dynamics_record(
    device: &Device,
    bench: &str,
    config: &DynamicsConfig,
    rows: usize,
    steps: usize,
    seconds: f64,
) -> DynamicsRecord {
    let info = device.info();
    DynamicsRecord {
        bench: bench.into(),
        backend: info.backend,
        adapter: info.adapter,
        obs: config.obs_dim,
        act: config.act_dim,
        members: config.members,
        hidden: config.hidden.clone(),
        rows,
        steps,
        seconds,
    }
}

/// One training epoch of `config`'s ensemble on `rows` random transitions (the values do not change
/// the work done). The time includes the one-time setup of `train_on`: split, scaler, uploads and
/// program compilation, which is small next to an epoch of a real dataset.
pub fn dynamics_epoch(device: &mut Device, mut config: DynamicsConfig, rows: usize) -> Result<DynamicsRecord> {
    config.max_epochs = Some(1);
    let (i, d) = (config.in_dim(), config.out_dim());
    let mut stream = HostStream::new(0, "bench.dynamics.data");
    let inputs: Vec<f32> = (0..rows * i).map(|_| stream.uniform(-1.0, 1.0)).collect();
    let targets: Vec<f32> = (0..rows * d).map(|_| stream.uniform(-0.1, 0.1)).collect();
    let mut model = EnsembleDynamics::new(device, "bench.dynamics", config.clone(), 0)?;
    device.sync()?;
    let start = Instant::now();
    let report = model.train_on(device, &inputs, &targets)?;
    device.sync()?;
    let seconds = start.elapsed().as_secs_f64();
    let steps = report.train_rows.div_ceil(config.batch);
    Ok(dynamics_record(device, "dynamics-epoch", &config, rows, steps, seconds))
}

/// One uniform-action rollout of `rows` start states for `horizon` steps at hopper's rule. The model
/// is untrained but "still" (output layer zeroed, max log-variance −6: Δ ≈ 0, std ≈ 0.05), so rows
/// survive and every step does the full work; an untrained model would end most rows at step one.
pub fn dynamics_rollout(
    device: &mut Device,
    mut config: DynamicsConfig,
    rows: usize,
    horizon: usize,
) -> Result<DynamicsRecord> {
    let task = Task::Hopper;
    (config.obs_dim, config.act_dim) = (task.obs_dim(), task.act_dim());
    let mut model = EnsembleDynamics::new(device, "bench.dynamics", config.clone(), 0)?;
    let out = model.mlp.layers.last().expect("at least one layer");
    device.write(out.weight.value, &vec![0.0; out.weight.len()])?;
    if let Some(bias) = &out.bias {
        device.write(bias.value, &vec![0.0; bias.len()])?;
    }
    device.write(model.max_logvar.value, &vec![-6.0; config.out_dim()])?;
    let mut healthy = vec![0.0; task.obs_dim()];
    healthy[0] = 1.25;
    let mut actions = UniformActions::new(0, "bench.dynamics.actions", task.act_dim());
    // Warm-up: builds the imagination program outside the timed region.
    model.step(device, task, &healthy, &vec![0.0; task.act_dim()])?;
    device.sync()?;
    let start = Instant::now();
    let (_, stats) = model.rollout(device, task, &healthy, rows, horizon, &mut actions)?;
    device.sync()?;
    let seconds = start.elapsed().as_secs_f64();
    Ok(dynamics_record(device, "dynamics-rollout", &config, rows, stats.rows_per_step.len(), seconds))
}

/// One measured `bench adaptive-bc-step`.
#[derive(Clone, Debug, Serialize)]
pub struct AdaptiveBcStepRecord {
    pub bench: String,
    pub backend: String,
    pub adapter: String,
    pub task: String,
    pub batch: usize,
    pub ensemble: usize,
    pub hidden: Vec<usize>,
    /// Agent updates per environment step (Adaptive BC: 10), every `policy_freq`-th with the actor.
    pub utd: usize,
    pub env_steps: usize,
    pub env_steps_per_s: f64,
    pub updates_per_s: f64,
    /// Matrix-product GFLOP of one environment step (2 per multiply-add; forward, backward, acting).
    pub gflop_per_env_step: f64,
    /// What the products achieved: GFLOP per step × steps/s.
    pub product_gflops: f64,
}

/// 2·rows·members·Σ in·out over `sizes`' layers from layer `from` on: one pass of products.
fn mlp_flops(rows: usize, members: usize, sizes: &[usize], from: usize) -> f64 {
    let macs: usize = sizes.windows(2).skip(from).map(|w| w[0] * w[1]).sum();
    2.0 * (rows * members * macs) as f64
}

/// Matrix-product FLOP of one Adaptive BC environment step at `config`'s shapes with `utd` updates.
pub fn adaptive_bc_flops(config: &crate::algo::adaptive_bc::Td3BcConfig, utd: usize) -> f64 {
    let (b, e, o, a) = (config.batch, config.ensemble, config.obs_dim, config.act_dim);
    let hidden = config.hidden.iter().copied();
    let actor: Vec<usize> = std::iter::once(o).chain(hidden.clone()).chain([a]).collect();
    let critic: Vec<usize> = std::iter::once(o + a).chain(hidden).chain([1]).collect();
    // Target actor, the pair, the ensemble forward, its weight and input (from layer 1) gradients.
    let critic_update = mlp_flops(b, 1, &actor, 0)
        + mlp_flops(b, 2, &critic, 0)
        + 2.0 * mlp_flops(b, e, &critic, 0)
        + mlp_flops(b, e, &critic, 1);
    // Actor forward, the ensemble at π(s) with its input gradient, the actor's weight and input gradients.
    let actor_step = 2.0 * mlp_flops(b, 1, &actor, 0) + 2.0 * mlp_flops(b, e, &critic, 0) + mlp_flops(b, 1, &actor, 1);
    let actor_steps = (utd as u64 / config.policy_freq) as f64;
    utd as f64 * critic_update + actor_steps * actor_step + mlp_flops(1, 1, &actor, 0)
}

/// Adaptive BC environment steps per second in `task` (training perturbations): the acting program
/// (π(s), one readback) with host exploration noise, one environment step, the transition pushed into
/// a 250k ring seeded with 50k random transitions, then `utd` REDQ updates (each one program).
pub fn adaptive_bc_step(
    device: &mut Device,
    task: Task,
    config: crate::algo::adaptive_bc::Td3BcConfig,
    utd: usize,
    budget: Duration,
) -> Result<AdaptiveBcStepRecord> {
    use crate::algo::adaptive_bc::{Td3Bc, online::explore_step};
    let (obs, act) = (task.obs_dim(), task.act_dim());
    let config = config.with_dims(crate::algo::Dims::of(task));
    let mut buffer = ReplayBuffer::new(device, "bench.ring", 250_000, obs, act)?;
    let mut stream = HostStream::new(0, "bench.transitions");
    buffer.push(device, &random_transitions(&mut stream, 50_000, (obs, act), 1000))?;
    let mut agent = Td3Bc::new(device, config.clone(), &buffer, 0)?;
    let env_config = EnvConfig { perturbation: PerturbationSpec::training(task), ..EnvConfig::default() };
    let mut stepper = crate::algo::online::Stepper::new(Env::new(task, &env_config, 0, 0)?);
    stepper.reset();
    let mut explore = HostStream::new(0, "bench.explore");
    let (steps, seconds) = Window::Alone(budget).time(device, |device| {
        let info = explore_step(device, &mut agent, &mut buffer, &mut stepper, (&mut explore, 0.1), utd)?;
        if info.terminated || info.truncated {
            stepper.finish();
            stepper.reset();
        }
        Ok(())
    })?;
    let info = device.info();
    let gflop = adaptive_bc_flops(&config, utd) / 1e9;
    let env_steps_per_s = steps as f64 / seconds;
    Ok(AdaptiveBcStepRecord {
        bench: "adaptive-bc-step".into(),
        backend: info.backend,
        adapter: info.adapter,
        task: task.name().into(),
        batch: config.batch,
        ensemble: config.ensemble,
        hidden: config.hidden.clone(),
        utd,
        env_steps: steps,
        env_steps_per_s,
        updates_per_s: env_steps_per_s * utd as f64,
        gflop_per_env_step: gflop,
        product_gflops: gflop * env_steps_per_s,
    })
}

/// One measured `bench pex-step`: the timing and the products' work per update.
#[derive(Clone, Debug, Serialize)]
pub struct PexStepRecord {
    #[serde(flatten)]
    pub timing: UpdateRecord,
    /// Multiply-adds × 2 of the update program's products (GFLOP per update; acting's one-row
    /// products add under 0.1 %).
    pub gflop_per_update: f64,
    /// Those GFLOP per second of whole steps (acting and update).
    pub gflops: f64,
}

/// PEX online steps per second at `config`'s shapes (obs, act, hidden, batch): the composed
/// training action at one state (one acting program, one readback) and one PEX update (half the
/// batch from each of two buffers of 10k random transitions; V, Q, Polyak, π1's AWR step at
/// composed actions: one program). No environment step: `bench env` times those.
pub fn pex_step(device: &mut Device, config: crate::algo::pex::IqlConfig, budget: Duration) -> Result<PexStepRecord> {
    use crate::algo::pex::online::PexUpdate;
    use crate::algo::pex::{GaussianPolicy, IqlNets, PexActing, PexNets};
    let (obs, act) = (config.obs_dim, config.act_dim);
    let nets = PexNets {
        iql: IqlNets::new(device, &config, 0, "pex.policy", None)?,
        offline: GaussianPolicy::new(device, "iql.policy", &config, &mut HostStream::new(0, "bench.pi0"))?,
    };
    let mut stream = HostStream::new(0, "bench.transitions");
    let mut buffer = |device: &mut Device, name: &str| -> Result<ReplayBuffer> {
        let mut buffer = ReplayBuffer::new(device, name, 10_000, obs, act)?;
        buffer.push(device, &random_transitions(&mut stream, 10_000, (obs, act), 50))?;
        Ok(buffer)
    };
    let (dataset, online) = (buffer(device, "bench.dataset")?, buffer(device, "bench.online")?);
    let parts = PexUpdate::new(device, &nets, &config, (0, 10.0))?;
    let mut builder = device.builder("bench.pex.update");
    parts.record(&mut builder, &nets, (&dataset, &online))?;
    let kernels = builder.finish();
    let flops: f64 = kernels
        .iter()
        .map(|k| match k {
            crate::compute::Kernel::Matmul(m) => {
                2.0 * f64::from(m.batch) * f64::from(m.rows) * f64::from(m.cols) * f64::from(m.depth)
            }
            _ => 0.0,
        })
        .sum();
    let update = device.compile("bench.pex.update", kernels)?;
    let mut acting = PexActing::new(device, 0, 10.0, 0.1)?;
    let state = vec![0.1; obs];
    let (steps, seconds) = Window::Alone(budget).time(device, |device| {
        acting.act(device, &nets, &state, false)?;
        device.run(&update)
    })?;
    let timing = record(device, "pex-step", config.batch, obs, act, config.hidden, steps, seconds);
    let gflop_per_update = flops / 1e9;
    Ok(PexStepRecord { gflops: gflop_per_update * timing.updates_per_s, gflop_per_update, timing })
}

/// One measured `bench rnn-sac-update`: the timing and the update's work.
#[derive(Clone, Debug, Serialize)]
pub struct RnnSacUpdateRecord {
    #[serde(flatten)]
    pub timing: UpdateRecord,
    /// Sub-sequence length T (the GRU runs T + 1 steps).
    pub seq_len: usize,
    pub gru_hidden: usize,
    /// Multiply-adds × 2 of the update program's products and GRU recurrences (GFLOP per update).
    pub gflop_per_update: f64,
    /// Of which the GRU recurrences (the `gru_sequence` kernels' state products, forward and backward).
    pub gru_gflop_per_update: f64,
    /// GFLOP per update × updates/s.
    pub gflops: f64,
}

/// Recurrent SAC updates per second at `config`'s shapes (`batch` sequences of `seq_len`) for
/// observations `obs` and actions `act`: a buffer of 100 random 1000-step episodes, then each update
/// draws its sub-sequences on the host, uploads the tables and runs the update program.
pub fn rnn_sac_update(
    device: &mut Device,
    config: crate::algo::rnn_sac::RnnSacConfig,
    (obs, act): (usize, usize),
    budget: Duration,
) -> Result<RnnSacUpdateRecord> {
    use crate::algo::rnn_sac::RnnSac;
    use crate::algo::rnn_sac::sequence::Episode;
    let dims = crate::algo::Dims { obs_dim: obs, act_dim: act };
    let mut agent = RnnSac::new(device, config.clone(), dims, None, 0)?;
    let mut stream = HostStream::new(0, "bench.transitions");
    for _ in 0..100 {
        let t = random_transitions(&mut stream, 1000, (obs, act), 1000);
        let episode =
            Episode { obs: t.obs, action: t.action, reward: t.reward, next_obs: t.next_obs, terminated: t.terminated };
        agent.buffer.push(device, &episode)?;
    }
    let mut builder = device.builder("bench.rnn_sac.update");
    agent.step.record(&mut builder, &agent.nets, &agent.buffer)?;
    let (mut flops, mut gru_flops) = (0.0, 0.0);
    for k in builder.finish() {
        match k {
            crate::compute::Kernel::Matmul(m) => {
                flops += 2.0 * f64::from(m.batch) * f64::from(m.rows) * f64::from(m.cols) * f64::from(m.depth);
            }
            k => gru_flops += gru_kernel_flops(&k),
        }
    }
    let (steps, seconds) = Window::Alone(budget).time(device, |device| agent.update(device))?;
    let timing = record(device, "rnn-sac-update", config.batch, obs, act, config.hidden.clone(), steps, seconds);
    let gflop_per_update = (flops + gru_flops) / 1e9;
    Ok(RnnSacUpdateRecord {
        seq_len: config.seq_len,
        gru_hidden: config.gru_hidden,
        gflop_per_update,
        gru_gflop_per_update: gru_flops / 1e9,
        gflops: gflop_per_update * timing.updates_per_s,
        timing,
    })
}

/// 2 × multiply-adds of a GRU kernel's recurrent product: per step, s·W_hh forward (B·H·3H) or
/// d_gh·W_hhᵀ backward (B·3H·H); the gate math is not counted.
fn gru_kernel_flops(kernel: &crate::compute::Kernel) -> f64 {
    let product =
        |batch: u32, steps: u32, hidden: u32| 2.0 * f64::from(batch * steps) * 3.0 * f64::from(hidden).powi(2);
    match kernel {
        crate::compute::Kernel::GruSequence(g) => product(g.batch, g.steps, g.hidden),
        crate::compute::Kernel::GruSequenceBackward(g) => product(g.batch, g.steps, g.hidden),
        _ => 0.0,
    }
}

/// One measured `bench pearl-update`: the timing, the products' work per update and the encoder's
/// share of it.
#[derive(Clone, Debug, Serialize)]
pub struct PearlUpdateRecord {
    #[serde(flatten)]
    pub timing: UpdateRecord,
    pub meta_batch: usize,
    pub context_batch: usize,
    pub latent: usize,
    /// Multiply-adds × 2 of the update program's products (GFLOP per update).
    pub gflop_per_update: f64,
    /// The share of those in the encoder's products (forward and backward).
    pub encoder_share: f64,
    /// Those GFLOP per second of whole updates.
    pub gflops: f64,
}

/// PEARL updates per second at `config`'s shapes: per update the host draws the index tables
/// (tasks uniform over 25, rows uniform over each task's 400 of 10k random transitions) and
/// uploads them, then one program (gathers, encoder and posterior, Q, V, policy, Polyak).
pub fn pearl_update(
    device: &mut Device,
    config: crate::algo::pearl::PearlSection,
    (obs, act): (usize, usize),
    budget: Duration,
) -> Result<PearlUpdateRecord> {
    use crate::algo::pearl::{PearlNets, PearlStep, UpdateBatch};
    use crate::compute::Kernel;
    let nets = PearlNets::new(device, &config, obs, act, 0)?;
    let mut buffer = ReplayBuffer::new(device, "bench.pearl.transitions", 10_000, obs, act)?;
    buffer.push(device, &random_transitions(&mut HostStream::new(0, "bench.transitions"), 10_000, (obs, act), 50))?;
    let batch = UpdateBatch::new(device, "bench.pearl.update", &nets, &config)?;
    let step = PearlStep::new(device, "bench.pearl.update", &nets, &config, &batch, 0)?;
    let mut builder = device.builder("bench.pearl.update");
    batch.record(&mut builder, &buffer)?;
    step.record(&mut builder, &nets, &batch)?;
    let kernels = builder.finish();
    let encoder: Vec<_> =
        nets.encoder.params().flat_map(|p| [Some(p.value.id()), p.grad().ok().map(|g| g.id())]).flatten().collect();
    let (mut flops, mut encoder_flops) = (0.0, 0.0);
    for k in &kernels {
        if let Kernel::Matmul(m) = k {
            let f = 2.0 * f64::from(m.batch) * f64::from(m.rows) * f64::from(m.cols) * f64::from(m.depth);
            flops += f;
            if [m.a, m.b, m.c].iter().any(|id| encoder.contains(id)) {
                encoder_flops += f;
            }
        }
    }
    let update = device.compile("bench.pearl.update", kernels)?;
    let mut draws = HostStream::new(0, "bench.pearl.draws");
    let (t, b, c) = (config.meta_batch, config.batch, config.context_batch);
    let rows = |n: usize, draws: &mut HostStream| -> Vec<u32> {
        let task = draws.index(25);
        (0..n).map(|_| task * 400 + draws.index(400)).collect()
    };
    let (steps, seconds) = Window::Alone(budget).time(device, |device| {
        let (mut rl, mut context) = (Vec::with_capacity(t * b), Vec::with_capacity(t * c));
        for _ in 0..t {
            rl.extend(rows(b, &mut draws));
            context.extend(rows(c, &mut draws));
        }
        device.write_u32(batch.rl.index, &rl)?;
        device.write_u32(batch.context.index, &context)?;
        device.run(&update)
    })?;
    let timing = record(device, "pearl-update", t * b, obs, act, config.hidden.clone(), steps, seconds);
    let gflop_per_update = flops / 1e9;
    Ok(PearlUpdateRecord {
        gflops: gflop_per_update * timing.updates_per_s,
        gflop_per_update,
        encoder_share: encoder_flops / flops,
        meta_batch: t,
        context_batch: c,
        latent: config.latent,
        timing,
    })
}
