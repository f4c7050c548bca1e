//! The toy job (`relce-gpu toy`, hidden): a small deterministic host-side computation (momentum
//! gradient descent of a weight vector towards a target, with seeded noise) that uses the run
//! machinery exactly as an algorithm does: typed config with its own section, metrics declared once,
//! evaluation rows, checkpoints holding tensors, an optional large buffer and an RNG state, resume and
//! signals. The tests drive it to check atomic checkpoints and bit-identical resume; it is also the
//! shortest example of how a job plugs into `run`.

use serde::{Deserialize, Serialize};

use crate::compute::BackendInfo;
use crate::error::Result;
use crate::run::names::{TOY_LOSS, TOY_SCORE};
use crate::run::{
    Checkpoint, Checkpointable, EvalEpisode, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, SystemInfo,
    Validate, Validator,
};

/// The toy job's config: `[run]` plus `[toy]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToyConfig {
    /// The common run section.
    pub run: RunSection,
    /// The toy job's own settings.
    #[serde(default)]
    pub toy: ToySection,
}

/// `[toy]`: the toy job's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ToySection {
    /// Number of steps (steps, ≥ 1).
    pub steps: u64,
    /// Length of the weight vector (elements, 1..=1048576).
    pub dim: usize,
    /// Learning rate (unitless, in (0, 100]; above ~2 the job diverges, which tests use).
    pub lr: f64,
    /// Scale of the uniform gradient noise (unitless, in [0, 10]).
    pub noise: f64,
    /// Steps between evaluations (steps, ≥ 1).
    pub eval_interval: u64,
    /// Episodes per evaluation (count, 1..=1000).
    pub eval_episodes: u64,
    /// Length of the large buffer checkpointed with `run.checkpoint_buffers` (f32 elements, ≤ 2^28).
    pub buffer_len: usize,
    /// Sleep after each step, to give tests time to send signals (milliseconds).
    pub step_sleep_ms: u64,
}

impl Default for ToySection {
    fn default() -> Self {
        Self {
            steps: 200,
            dim: 8,
            lr: 0.1,
            noise: 0.1,
            eval_interval: 50,
            eval_episodes: 2,
            buffer_len: 0,
            step_sleep_ms: 0,
        }
    }
}

impl Validate for ToySection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        v.rule("steps", self.steps >= 1, "expected ≥ 1 step");
        v.in_range("dim", self.dim, 1, 1 << 20);
        v.in_range_open_low("lr", self.lr, 0.0, 100.0);
        v.in_range("noise", self.noise, 0.0, 10.0);
        v.rule("eval_interval", self.eval_interval >= 1, "expected ≥ 1 step");
        v.in_range("eval_episodes", self.eval_episodes, 1, 1000);
        v.in_range("buffer_len", self.buffer_len, 0, 1 << 28);
    }
}

impl RunConfig for ToyConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        v.section("toy", &self.toy);
    }
}

/// SplitMix64: a tiny seeded generator whose whole state is one serialisable integer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SplitMix64 {
    /// The state.
    pub state: u64,
}

impl SplitMix64 {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1).
    pub fn symmetric(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// The toy job's JSON state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct ToyState {
    step: u64,
    rng: SplitMix64,
}

struct Toy {
    state: ToyState,
    weight: Vec<f32>,
    velocity: Vec<f32>,
    target: Vec<f32>,
    buffer: Vec<f32>,
}

impl Toy {
    fn new(config: &ToyConfig) -> Self {
        let mut rng = SplitMix64 { state: config.run.seed };
        let dim = config.toy.dim;
        let target = (0..dim).map(|_| rng.symmetric()).collect();
        let weight = (0..dim).map(|_| 3.0 * rng.symmetric()).collect();
        let buffer = (0..config.toy.buffer_len).map(|_| rng.symmetric()).collect();
        Self { state: ToyState { step: 0, rng }, weight, velocity: vec![0.0; dim], target, buffer }
    }

    fn restore(config: &ToyConfig, ckpt: &Checkpoint) -> Result<Self> {
        let dim = [config.toy.dim];
        let buffer = if ckpt.has_buffers() {
            ckpt.buffer("toy.buffer", &[config.toy.buffer_len])?.to_vec()
        } else {
            vec![0.0; config.toy.buffer_len]
        };
        Ok(Self {
            state: ckpt.state()?,
            weight: ckpt.tensor("toy.weight", &dim)?.to_vec(),
            velocity: ckpt.tensor("toy.weight.momentum", &dim)?.to_vec(),
            target: ckpt.tensor("toy.target", &dim)?.to_vec(),
            buffer,
        })
    }

    /// One momentum step; returns the loss after it.
    fn step(&mut self, config: &ToySection) -> f64 {
        let lr = config.lr as f32;
        let noise = config.noise as f32;
        for i in 0..self.weight.len() {
            let grad = (self.weight[i] - self.target[i]) + noise * self.state.rng.symmetric();
            self.velocity[i] = 0.9 * self.velocity[i] + grad;
            self.weight[i] -= lr * self.velocity[i];
        }
        if !self.buffer.is_empty() {
            let i = (self.state.step as usize) % self.buffer.len();
            self.buffer[i] = self.state.rng.symmetric();
        }
        self.state.step += 1;
        self.loss()
    }

    fn loss(&self) -> f64 {
        let sq: f64 = self.weight.iter().zip(&self.target).map(|(w, t)| f64::from(w - t).powi(2)).sum();
        sq / self.weight.len() as f64
    }

    fn evaluate(&self, config: &ToyConfig) -> Vec<EvalEpisode> {
        let loss = self.loss();
        (0..config.toy.eval_episodes)
            .map(|e| EvalEpisode {
                episode: e,
                ret: -loss - 0.01 * e as f64,
                length: config.toy.dim as u64,
                normalized: Some(100.0 * (-loss).exp()),
                mass_ratio: Some(1.0),
                damping_ratio: Some(1.0),
                seed: Some(config.run.seed.wrapping_add(e)),
            })
            .collect()
    }
}

impl Checkpointable for Toy {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let mut s = Snapshot::new(&self.state)?;
        let dim = [self.weight.len()];
        s.tensor("toy.weight", &dim, &self.weight);
        s.tensor("toy.weight.momentum", &dim, &self.velocity);
        s.tensor("toy.target", &dim, &self.target);
        if with_buffers && !self.buffer.is_empty() {
            s.buffer("toy.buffer", &[self.buffer.len()], &self.buffer);
        }
        Ok(s)
    }
}

/// Runs the toy job to completion (or until a signal or divergence stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    let host = BackendInfo {
        backend: "host".into(),
        adapter: "none (toy job)".into(),
        api: String::new(),
        driver: String::new(),
        software: false,
    };
    let system = SystemInfo { backend: host.backend.clone(), adapter: host.adapter.clone(), ..SystemInfo::default() };
    let (mut run, ckpt) = Run::<ToyConfig>::open(args, system, &[TOY_LOSS, TOY_SCORE])?;
    crate::compute::announce(&host, None);
    let config = run.config().clone();
    let mut toy = match &ckpt {
        Some(c) => Toy::restore(&config, c)?,
        None => Toy::new(&config),
    };
    let total = config.toy.steps;
    run.begin(total);
    for step in run.start_step() + 1..=total {
        // ALGO LOGIC: one update, then logging, evaluation and checkpointing through the run.
        let loss = toy.step(&config.toy);
        run.check_finite(step, TOY_LOSS.name, loss)?;
        let mut values = vec![(TOY_LOSS, loss)];
        if step % config.toy.eval_interval == 0 {
            let summary = run.log_eval(step, &toy.evaluate(&config))?;
            values.push((TOY_SCORE, summary.score()));
        }
        if run.is_log_step(step) {
            run.log(step, &values)?;
        }
        if config.toy.step_sleep_ms > 0 {
            std::thread::sleep(std::time::Duration::from_millis(config.toy.step_sleep_ms));
        }
        run.end_step(step, &mut toy)?;
    }
    run.finish(total, &mut toy)?;
    Ok(())
}
