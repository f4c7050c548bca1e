//! The environment commands: `env info` (what a task's model compiles to), `rollout` (one episode to a
//! JSON trajectory file) and `bench env`'s arguments and table (the measurements are `crate::bench::env`).
//! The environments themselves are `crate::env`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use serde::Serialize;

use crate::env::{
    EnvConfig, HostStream, Integrator, Model, POLICY_STREAM, Perturbation, PerturbationSpec, Task, model_path,
    mujoco_version,
};

/// `relce-gpu env …`
#[derive(Debug, Args)]
pub struct EnvArgs {
    #[command(subcommand)]
    command: EnvCommand,
}

#[derive(Debug, Subcommand)]
enum EnvCommand {
    /// Print a task's dimensions, action range, timing, integrator, masses, damping and frictions.
    Info(InfoArgs),
}

#[derive(Debug, Args)]
struct InfoArgs {
    /// Task: hopper, walker2d, halfcheetah or invertedpendulum.
    #[arg(long)]
    task: String,
    /// Directory with the MJCF models (default: $RELCE_MODELS_DIR, else the crate's models/).
    #[arg(long)]
    models_dir: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// `relce-gpu rollout …`: one episode written as JSON.
#[derive(Debug, Args)]
pub struct RolloutArgs {
    /// Task: hopper, walker2d, halfcheetah or invertedpendulum.
    #[arg(long)]
    task: String,
    /// Seed of the reset noise (and of the random policy).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Dynamics: `nominal`, `random` (the training distribution), or fixed ratios such as
    /// `mass=1.25,damping=0.75`, `friction=0.8`, `foot=1.2`.
    #[arg(long, default_value = "nominal")]
    perturb: String,
    /// CSV file with one action per row (agent scale [-1, 1]); the episode ends at its last row at the latest.
    #[arg(long, conflicts_with = "policy")]
    actions: Option<PathBuf>,
    /// Built-in policy when no actions file is given.
    #[arg(long, value_enum, default_value_t = Policy::Random)]
    policy: Policy,
    /// At most this many steps (the 1000-step limit applies anyway).
    #[arg(long, default_value_t = 1000)]
    steps: u32,
    /// Output JSON file.
    #[arg(long)]
    out: PathBuf,
    /// Directory with the MJCF models (default: $RELCE_MODELS_DIR, else the crate's models/).
    #[arg(long)]
    models_dir: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Policy {
    /// Uniform in [-1, 1] per component, from the seed's policy stream.
    Random,
    /// All zeros.
    Zero,
}

/// `relce-gpu bench env …`
#[derive(Debug, Args)]
pub struct BenchEnvArgs {
    /// Task: hopper, walker2d, halfcheetah or invertedpendulum.
    #[arg(long, default_value = "hopper")]
    task: String,
    /// Environments in the vectorised run.
    #[arg(long, default_value_t = 2)]
    envs: usize,
    /// Threads of the vectorised run (default: min(envs, available cores)).
    #[arg(long)]
    threads: Option<usize>,
    /// Env steps per environment per measurement.
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Measurements of each kind; the best is reported (the machine is shared).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Directory with the MJCF models (default: $RELCE_MODELS_DIR, else the crate's models/).
    #[arg(long)]
    models_dir: Option<PathBuf>,
}

pub(super) fn parse_task(name: &str) -> anyhow::Result<Task> {
    Ok(name.parse::<Task>()?)
}

fn version_string(v: i32) -> String {
    format!("{}.{}.{}", v / 100, (v / 10) % 10, v % 10)
}

// -------------------------------------------------------------------------------------------------
// env info
// -------------------------------------------------------------------------------------------------

#[derive(Debug, Serialize)]
struct Info {
    task: &'static str,
    model: PathBuf,
    mujoco_version: String,
    obs_dim: usize,
    act_dim: usize,
    nq: usize,
    nv: usize,
    agent_action_range: [f64; 2],
    ctrlrange: Vec<[f64; 2]>,
    gear: Vec<f64>,
    frame_skip: usize,
    timestep: f64,
    dt: f64,
    integrator: Integrator,
    max_episode_steps: u32,
    body_masses: Vec<(String, f64)>,
    dof_damping: Vec<(String, f64)>,
    geom_frictions: Vec<(String, [f64; 3])>,
    d4rl_reference: [f64; 2],
}

/// Runs `env …`.
pub fn run_env(args: EnvArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        EnvCommand::Info(info) => run_info(info),
    }
}

fn run_info(args: InfoArgs) -> anyhow::Result<ExitCode> {
    let task = parse_task(&args.task)?;
    let path = model_path(task, args.models_dir.as_deref());
    let m = Model::from_xml_file(&path)?;
    let joint_dofs = m.njnt() == m.nv(); // every joint of these models has one dof
    let info = Info {
        task: task.name(),
        model: path,
        mujoco_version: version_string(mujoco_version()),
        obs_dim: task.obs_dim(),
        act_dim: task.act_dim(),
        nq: m.nq(),
        nv: m.nv(),
        agent_action_range: [-1.0, 1.0],
        ctrlrange: m.actuator_ctrlrange().chunks(2).map(|r| [r[0], r[1]]).collect(),
        gear: m.actuator_gear().chunks(6).map(|g| g[0]).collect(),
        frame_skip: task.frame_skip(),
        timestep: m.timestep(),
        dt: m.timestep() * task.frame_skip() as f64,
        integrator: m.integrator(),
        max_episode_steps: crate::env::MAX_EPISODE_STEPS,
        body_masses: m.body_mass().iter().enumerate().map(|(i, &v)| (m.body_name(i), v)).collect(),
        dof_damping: m
            .dof_damping()
            .iter()
            .enumerate()
            .map(|(i, &v)| (if joint_dofs { m.joint_name(i) } else { format!("dof{i}") }, v))
            .collect(),
        geom_frictions: m
            .geom_friction()
            .chunks(3)
            .enumerate()
            .map(|(i, f)| (m.geom_name(i), [f[0], f[1], f[2]]))
            .collect(),
        d4rl_reference: {
            let (lo, hi) = task.score_reference();
            [lo, hi]
        },
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(ExitCode::SUCCESS);
    }
    let list = |items: Vec<String>| items.join(", ");
    let named = |v: &[(String, f64)], digits: usize| list(v.iter().map(|(n, x)| format!("{n} {x:.digits$}")).collect());
    println!("task               {}", info.task);
    println!("model              {}", info.model.display());
    println!("mujoco version     {} ({})", info.mujoco_version, mujoco_version());
    println!("observation dim    {}", info.obs_dim);
    println!("action dim         {}  (nq {}, nv {})", info.act_dim, info.nq, info.nv);
    println!(
        "action range       agent [-1, 1] -> ctrlrange {}; gear {}",
        list(info.ctrlrange.iter().map(|r| format!("[{}, {}]", r[0], r[1])).collect()),
        list(info.gear.iter().map(|g| g.to_string()).collect())
    );
    println!("frame skip         {}", info.frame_skip);
    println!("timestep           {} s (env step dt {} s)", info.timestep, info.dt);
    println!("integrator         {}", info.integrator);
    println!("episode limit      {} steps", info.max_episode_steps);
    println!("body masses        {}", named(&info.body_masses, 4));
    println!("dof damping        {}", named(&info.dof_damping, 2));
    println!(
        "geom frictions     {}",
        list(info.geom_frictions.iter().map(|(n, f)| format!("{n} ({}, {}, {})", f[0], f[1], f[2])).collect())
    );
    println!("D4RL reference     min {}, max {}", info.d4rl_reference[0], info.d4rl_reference[1]);
    Ok(ExitCode::SUCCESS)
}

// -------------------------------------------------------------------------------------------------
// rollout
// -------------------------------------------------------------------------------------------------

#[derive(Debug, Serialize)]
struct Trajectory {
    task: &'static str,
    mujoco_version: String,
    seed: u64,
    perturbation: Perturbation,
    qpos0: Vec<f64>,
    qvel0: Vec<f64>,
    obs0: Vec<f64>,
    steps: Vec<TrajStep>,
}

#[derive(Debug, Serialize)]
struct TrajStep {
    action: Vec<f64>,
    obs: Vec<f64>,
    reward: f64,
    terminated: bool,
    truncated: bool,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

/// Reads one action per non-empty CSV row (`#` starts a comment line).
fn read_actions(path: &Path) -> anyhow::Result<Vec<Vec<f64>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read actions file {}", path.display()))?;
    let mut rows = Vec::new();
    for (line_no, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let row =
            line.split(',').map(|v| v.trim().parse::<f64>()).collect::<Result<Vec<_>, _>>().map_err(|e| {
                anyhow::anyhow!("actions file {} line {}: {e} in `{line}`", path.display(), line_no + 1)
            })?;
        rows.push(row);
    }
    Ok(rows)
}

/// Runs `rollout …`.
pub fn run_rollout(args: RolloutArgs) -> anyhow::Result<ExitCode> {
    let task = parse_task(&args.task)?;
    let spec = PerturbationSpec::parse(&args.perturb, task)?;
    let actions = args.actions.as_deref().map(read_actions).transpose()?;
    let config = EnvConfig { models_dir: args.models_dir.clone(), perturbation: spec, per_env: Vec::new() };
    let mut env = crate::env::Env::new(task, &config, args.seed, 0)?;
    let obs0 = env.reset().to_vec();
    let mut traj = Trajectory {
        task: task.name(),
        mujoco_version: version_string(mujoco_version()),
        seed: args.seed,
        perturbation: env.perturbation(),
        qpos0: env.qpos().to_vec(),
        qvel0: env.qvel().to_vec(),
        obs0,
        steps: Vec::new(),
    };
    let mut policy_rng = HostStream::with_id(args.seed, POLICY_STREAM);
    for t in 0..args.steps as usize {
        let action = match (&actions, args.policy) {
            (Some(rows), _) => match rows.get(t) {
                Some(row) => row.clone(),
                None => break,
            },
            (None, Policy::Random) => (0..task.act_dim()).map(|_| policy_rng.uniform_f64(-1.0, 1.0)).collect(),
            (None, Policy::Zero) => vec![0.0; task.act_dim()],
        };
        let step = env.step(&action).with_context(|| format!("rollout step {}", t + 1))?;
        let done = step.terminated || step.truncated;
        traj.steps.push(TrajStep {
            action,
            obs: step.obs,
            reward: step.reward,
            terminated: step.terminated,
            truncated: step.truncated,
            qpos: env.qpos().to_vec(),
            qvel: env.qvel().to_vec(),
        });
        if done {
            break;
        }
    }
    let json = serde_json::to_string(&traj)?;
    std::fs::write(&args.out, json).with_context(|| format!("cannot write {}", args.out.display()))?;
    let summary = env.episode_summary();
    let end = if summary.terminated {
        "terminated"
    } else if summary.truncated {
        "truncated"
    } else {
        "stopped"
    };
    println!(
        "{}: {} steps ({end}), return {:.3}, D4RL-normalised score {:.2}, {} clipped action components -> {}",
        task,
        summary.length,
        summary.episode_return,
        summary.normalized_score,
        summary.clipped_actions,
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

// -------------------------------------------------------------------------------------------------
// bench env
// -------------------------------------------------------------------------------------------------

/// Runs `bench env …`.
pub fn run_bench(args: BenchEnvArgs) -> anyhow::Result<ExitCode> {
    let bench = crate::bench::env::EnvBench {
        task: parse_task(&args.task)?,
        envs: args.envs,
        threads: args.threads,
        steps: args.steps,
        repeat: args.repeat,
        models_dir: args.models_dir,
    };
    let report = crate::bench::env::run(&bench)?;
    let (frame_skip, threads, cores) = (report.frame_skip, report.threads, report.available_cores);
    let (bare, single, vectorised) =
        (report.bare_env_steps_per_s, report.single_env_steps_per_s, report.vec_env_steps_per_s);
    let bare_parallel = report.bare_parallel_env_steps_per_s;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "bench env: {} (frame skip {}, {}, timestep {} s), {} env steps per env per run, best of {}, {} core(s) available",
        report.task, frame_skip, report.integrator, report.timestep, args.steps, args.repeat, cores
    );
    println!("{:<40} {:>12} {:>12} {:>10}", "", "env steps/s", "mj_step/s", "ratio");
    println!("{:<40} {:>12.0} {:>12.0} {:>10}", "bare mj_step loop (1 thread)", bare, bare * frame_skip as f64, "1.00");
    println!(
        "{:<40} {:>12.0} {:>12.0} {:>9.2} of bare",
        "single env (1 thread)",
        single,
        single * frame_skip as f64,
        report.single_vs_bare
    );
    println!(
        "{:<40} {:>12.0} {:>12.0} {:>9.2}x single",
        format!("vectorised ({} envs, {} threads)", args.envs, threads),
        vectorised,
        vectorised * frame_skip as f64,
        report.vec_speedup
    );
    println!(
        "{:<40} {:>12.0} {:>12.0} {:>9.2}x bare",
        format!("bare mj_step loop ({threads} threads, no sync)"),
        bare_parallel,
        bare_parallel * frame_skip as f64,
        report.bare_parallel_speedup
    );
    Ok(ExitCode::SUCCESS)
}
