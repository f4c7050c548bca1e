//! Command-line interface: clap definitions and dispatch to the library. This module parses and
//! prints; it computes nothing itself. Each command area has its own file under `cli/`.

mod bench;
mod config;
mod data;
mod env;
mod eval;
mod report;
pub mod run;
mod sac;
mod sweep;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::error::Error;
use crate::run::Override;

/// Exit code for bad input: an invalid flag, config, file or an unusable device.
pub const EXIT_BAD_INPUT: u8 = 2;
/// Exit code of a run stopped by SIGINT/SIGTERM/SIGUSR1 after writing its checkpoint (requeue it
/// with `--resume auto`).
pub const EXIT_INTERRUPTED: u8 = 3;
/// Exit code of a run stopped because a loss or parameter became NaN or infinite.
pub const EXIT_DIVERGED: u8 = 4;

/// relce-gpu: adaptive offline-to-online RL (ReLCE) on WGSL compute shaders and a native CPU backend.
#[derive(Debug, Parser)]
#[command(name = "relce-gpu", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Benchmarks: kernels, SAC updates, environment steps.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Generate offline datasets in D4RL's schema: random, SAC replay, medium, medium-replay, expert.
    Collect(run::RunArgs),
    /// Train COMBO on an offline dataset (dynamics ensemble, then conservative policy optimisation).
    Offline(OfflineArgs),
    /// The whole pipeline: dataset → COMBO → ReLCE, each stage reused while its config is unchanged
    /// (no flags: the InvertedPendulum quickstart).
    Train(run::TrainArgs),
    /// A trained ReLCE run: its score table, out-of-distribution sweeps (`--sweep`), decoder
    /// predictions (`--predict`).
    Eval(eval::EvalArgs),
    /// Fine-tune online with ReLCE (context encoder + residual SAC) from a trained COMBO run.
    Relce(run::RunArgs),
    /// Pre-train TD3+BC (REDQ critic ensemble) on an offline dataset.
    Td3bc(run::RunArgs),
    /// Fine-tune a TD3+BC run online with Adaptive BC (α set by a PD rule per episode).
    AdaptiveBc(run::RunArgs),
    /// Train IQL on an offline dataset (PEX's offline phase).
    Iql(run::RunArgs),
    /// Fine-tune online with PEX (policy expansion) from a trained IQL run.
    Pex(run::RunArgs),
    /// Train recurrent SAC (GRU actor and critic) online from scratch.
    RnnSac(run::RunArgs),
    /// Train recurrent SAC online as the residual on a trained COMBO run's actor.
    ResidualRnnSac(run::RunArgs),
    /// Train PEARL online from scratch (probabilistic context encoder + SAC with a V network).
    Pearl(run::RunArgs),
    /// The experiment report over many online runs (an experiment file's, or the run directories
    /// given): Table 1 (mean ± std, the paper's numbers), IQMs with bootstrap intervals, probability of
    /// improvement, learning curves; CSV, Markdown, LaTeX, SVG/PNG and one self-contained HTML page.
    Report(report::ReportArgs),
    /// Experiments (`experiments/*.toml`): plan a sweep of methods × tasks × seeds, run it here, see
    /// its state.
    #[command(subcommand)]
    Sweep(sweep::SweepCommand),
    /// Check or print run configs.
    #[command(subcommand)]
    Config(config::ConfigCommand),
    /// A small deterministic job that exercises the run machinery (checkpoints, resume, logs); for tests.
    #[command(hide = true)]
    Toy(run::RunArgs),
    /// Inspect offline datasets (`data inspect FILE`): D4RL's HDF5 files and ours.
    Data(data::DataArgs),
    /// Inspect the MuJoCo environments (`env info --task T`).
    Env(env::EnvArgs),
    /// Run one episode and write its trajectory as JSON.
    Rollout(env::RolloutArgs),
    /// Train SAC online on a nominal task, printing each evaluation.
    Sac(sac::SacArgs),
}

/// `relce-gpu offline`: a run's arguments plus the dynamics model to reuse.
#[derive(Debug, clap::Args)]
struct OfflineArgs {
    #[command(flatten)]
    run: run::RunArgs,
    /// A trained dynamics ensemble (`dynamics.safetensors` of an earlier run) to use instead of
    /// training one (sets `dynamics.path`).
    #[arg(long, value_name = "PATH")]
    dynamics: Option<std::path::PathBuf>,
}

/// Parses the process arguments and runs the chosen command.
pub fn run() -> anyhow::Result<ExitCode> {
    dispatch(Cli::parse())
}

/// Parses `args` (the program name first, as `std::env::args_os`) and runs the chosen command in this
/// process: what tests use to run many cheap commands (`config check`) without a process each. A
/// parse error is returned (exit code 2 through [`exit_code_for`]) instead of ending the process.
pub fn run_from<I, T>(args: I) -> anyhow::Result<ExitCode>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    dispatch(Cli::try_parse_from(args)?)
}

fn dispatch(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Bench(command) => bench::run(command),
        Command::Collect(args) => {
            // Each seed of a group writes its datasets in its own run directory, not all in `run.data_dir`.
            crate::run::group::run_with(&args.request("collect")?, crate::algo::collect::run, |dir| {
                let data = dir.join(crate::data::DEFAULT_DATA_DIR);
                vec![Override::string("run.data_dir", &data.to_string_lossy(), "the group".into())]
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Offline(mut args) => {
            if let Some(path) = &args.dynamics {
                let quoted = toml::Value::String(path.to_string_lossy().into_owned()).to_string();
                args.run.overrides.set.push(format!("dynamics.path={quoted}"));
            }
            crate::run::group::run(&args.run.request("combo")?, crate::algo::combo::offline::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Train(args) => {
            crate::pipeline::run(&args.request()?)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval(args) => eval::run(args),
        Command::Relce(args) => {
            crate::run::group::run(&args.request("relce")?, crate::algo::relce::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Td3bc(args) => {
            crate::run::group::run(&args.request("td3bc")?, crate::algo::adaptive_bc::offline::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::AdaptiveBc(args) => {
            crate::run::group::run(&args.request("adaptive-bc")?, crate::algo::adaptive_bc::online::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Iql(args) => {
            crate::run::group::run(&args.request("iql")?, crate::algo::pex::offline::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Pex(args) => {
            crate::run::group::run(&args.request("pex")?, crate::algo::pex::online::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::RnnSac(args) => {
            crate::run::group::run(&args.request("rnn-sac")?, crate::algo::rnn_sac::online::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::ResidualRnnSac(args) => {
            crate::run::group::run(&args.request("residual-rnn-sac")?, crate::algo::rnn_sac::online::run_residual)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Pearl(args) => {
            crate::run::group::run(&args.request("pearl")?, crate::algo::pearl::online::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Report(args) => report::run(args),
        Command::Sweep(command) => sweep::run(command),
        Command::Config(cmd) => config::run(&cmd),
        Command::Toy(args) => {
            crate::run::group::run(&args.request("toy")?, crate::toy::run)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Data(args) => data::run(args),
        Command::Env(args) => env::run_env(args),
        Command::Rollout(args) => env::run_rollout(args),
        Command::Sac(args) => sac::run(args),
    }
}

/// The exit code for an error that reached `main`.
pub fn exit_code_for(err: &anyhow::Error) -> u8 {
    err.downcast_ref::<Error>().map_or(EXIT_BAD_INPUT, exit_code_of)
}

/// The exit code of one of our errors (a group's: its most serious seed's).
fn exit_code_of(err: &Error) -> u8 {
    match err {
        Error::Interrupted { .. } | Error::Stopped { .. } => EXIT_INTERRUPTED,
        Error::Diverged { .. } => EXIT_DIVERGED,
        Error::Seeds { failures, .. } => {
            let codes: Vec<u8> = failures.iter().map(|(_, e)| exit_code_of(e)).collect();
            [EXIT_BAD_INPUT, EXIT_DIVERGED, EXIT_INTERRUPTED]
                .into_iter()
                .find(|c| codes.contains(c))
                .unwrap_or(EXIT_BAD_INPUT)
        }
        _ => EXIT_BAD_INPUT,
    }
}
