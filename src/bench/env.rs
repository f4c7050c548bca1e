//! `relce-gpu bench env`'s measurements: environment steps/s of one environment and of a vectorised
//! set, next to a bare `mj_step` loop on one thread and on every thread.

use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;

use crate::Result;
use crate::env::{
    EnvConfig, HostStream, Integrator, POLICY_STREAM, PerturbationSpec, Simulation, Task, VecEnv, load_task_model,
};

/// What to measure.
#[derive(Debug, Clone)]
pub struct EnvBench {
    pub task: Task,
    /// Environments in the vectorised run.
    pub envs: usize,
    /// Threads of the vectorised run (`None`: min(envs, available cores)).
    pub threads: Option<usize>,
    /// Env steps per environment per measurement.
    pub steps: usize,
    /// Measurements of each kind; the best is reported.
    pub repeat: usize,
    /// Directory with the MJCF models (`None`: the default).
    pub models_dir: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub task: &'static str,
    pub frame_skip: usize,
    pub integrator: Integrator,
    pub timestep: f64,
    pub steps_per_env: usize,
    pub repeat: usize,
    pub envs: usize,
    pub threads: usize,
    pub available_cores: usize,
    /// Best of `repeat`, env steps per second (bare: mj_step calls / frame_skip).
    pub bare_env_steps_per_s: f64,
    /// The bare loop on `threads` threads at once (no synchronisation): the machine's ceiling.
    pub bare_parallel_env_steps_per_s: f64,
    pub single_env_steps_per_s: f64,
    pub vec_env_steps_per_s: f64,
    /// single / bare.
    pub single_vs_bare: f64,
    /// vectorised / single.
    pub vec_speedup: f64,
    /// bare parallel / bare: what `threads` threads can give on this machine now.
    pub bare_parallel_speedup: f64,
    /// Every measurement, env steps/s.
    pub runs: Runs,
}

#[derive(Debug, Serialize)]
pub struct Runs {
    pub bare: Vec<f64>,
    pub bare_parallel: Vec<f64>,
    pub single: Vec<f64>,
    pub vectorised: Vec<f64>,
}

/// Runs the measurements.
pub fn run(bench: &EnvBench) -> Result<BenchReport> {
    let task = bench.task;
    if bench.envs == 0 || bench.steps == 0 || bench.repeat == 0 {
        return Err(crate::Error::Input("--envs, --steps and --repeat must be at least 1".into()));
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = bench.threads.unwrap_or(bench.envs.min(cores));
    let config = EnvConfig {
        models_dir: bench.models_dir.clone(),
        perturbation: PerturbationSpec::nominal(),
        per_env: Vec::new(),
    };
    let model = load_task_model(task, &config, 1.0)?;
    let (frame_skip, act_dim) = (task.frame_skip(), task.act_dim());

    // The same random actions for every kind of run, generated outside the timed regions.
    let mut rng = HostStream::with_id(1, POLICY_STREAM);
    let actions: Vec<f64> = (0..bench.steps * act_dim).map(|_| rng.uniform_f64(-1.0, 1.0)).collect();

    let mut runs = Runs { bare: vec![], bare_parallel: vec![], single: vec![], vectorised: vec![] };
    for _ in 0..bench.repeat {
        // single environment, auto-reset on episode end; episode lengths are replayed by the bare loop
        let mut env = crate::env::Env::from_model(task, model.try_clone()?, PerturbationSpec::nominal(), 0, 0)?;
        env.reset();
        let mut obs = vec![0.0; task.obs_dim()];
        let mut resets_after = Vec::new();
        let start = Instant::now();
        for (t, a) in actions.chunks(act_dim).enumerate() {
            let info = env.step_into(a, &mut obs)?;
            if info.terminated || info.truncated {
                env.reset();
                resets_after.push(t);
            }
        }
        runs.single.push(bench.steps as f64 / start.elapsed().as_secs_f64());

        // bare loop: same model, same controls, a state reset + mj_forward where the env reset
        let mut sim = Simulation::new(model.try_clone()?)?;
        let start = Instant::now();
        bare_loop(&mut sim, &actions, act_dim, frame_skip, &resets_after);
        runs.bare.push(bench.steps as f64 / start.elapsed().as_secs_f64());

        // the same bare loop on every thread at once, each on its own data, no synchronisation:
        // what this machine's cores give right now (the ceiling for the vectorised run)
        let mut sims = (0..threads).map(|_| Simulation::new(model.try_clone()?)).collect::<Result<Vec<_>>>()?;
        let start = Instant::now();
        std::thread::scope(|scope| {
            for sim in &mut sims {
                let (actions, resets_after) = (&actions, &resets_after);
                scope.spawn(move || bare_loop(sim, actions, act_dim, frame_skip, resets_after));
            }
        });
        runs.bare_parallel.push((bench.steps * threads) as f64 / start.elapsed().as_secs_f64());

        // vectorised: every environment gets the same action sequence, offset per env
        let mut venv = VecEnv::new(task, &config, 0, bench.envs, threads)?;
        let mut batch = vec![0.0; bench.envs * act_dim];
        let start = Instant::now();
        for t in 0..bench.steps {
            for (i, b) in batch.chunks_mut(act_dim).enumerate() {
                let row = (t + 97 * i) % bench.steps;
                b.copy_from_slice(&actions[row * act_dim..(row + 1) * act_dim]);
            }
            venv.step(&batch)?;
        }
        runs.vectorised.push((bench.steps * bench.envs) as f64 / start.elapsed().as_secs_f64());
    }
    let best = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    let (bare, single, vectorised) = (best(&runs.bare), best(&runs.single), best(&runs.vectorised));
    let bare_parallel = best(&runs.bare_parallel);
    let report = BenchReport {
        task: task.name(),
        frame_skip,
        integrator: model.integrator(),
        timestep: model.timestep(),
        steps_per_env: bench.steps,
        repeat: bench.repeat,
        envs: bench.envs,
        threads,
        available_cores: cores,
        bare_env_steps_per_s: bare,
        bare_parallel_env_steps_per_s: bare_parallel,
        single_env_steps_per_s: single,
        vec_env_steps_per_s: vectorised,
        single_vs_bare: single / bare,
        vec_speedup: vectorised / single,
        bare_parallel_speedup: bare_parallel / bare,
        runs,
    };
    Ok(report)
}

/// `mj_step` × `frame_skip` per action row, resetting after the rows in `resets_after` the way the
/// environment does (state reset + `mj_forward`, no reset noise), so the comparison isolates the
/// environment's own overhead.
fn bare_loop(sim: &mut Simulation, actions: &[f64], act_dim: usize, frame_skip: usize, resets_after: &[usize]) {
    sim.reset_state();
    sim.forward();
    let mut next_reset = resets_after.iter().copied().peekable();
    for (t, a) in actions.chunks(act_dim).enumerate() {
        sim.ctrl_mut().copy_from_slice(a);
        for _ in 0..frame_skip {
            sim.step();
        }
        if next_reset.peek() == Some(&t) {
            next_reset.next();
            sim.reset_state();
            sim.forward();
        }
    }
}
