//! Command-line interface: clap definitions and dispatch to the library. This module parses and
//! prints; it computes nothing itself.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod env;

/// Exit code for bad input: an invalid flag, config, file or an unusable device.
pub const EXIT_BAD_INPUT: u8 = 2;

/// relce-gpu: adaptive offline-to-online RL (ReLCE) on WGSL compute shaders and a native CPU backend.
#[derive(Debug, Parser)]
#[command(name = "relce-gpu", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Inspect the MuJoCo environments (`env info --task T`).
    Env(env::EnvArgs),
    /// Run one episode and write its trajectory as JSON.
    Rollout(env::RolloutArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Environment steps/s, single and vectorised, next to a bare `mj_step` loop.
    Env(env::BenchEnvArgs),
}

/// Parses the process arguments and runs the chosen command.
pub fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Env(args) => env::run_env(args),
        Command::Rollout(args) => env::run_rollout(args),
        Command::Bench(BenchCommand::Env(args)) => env::run_bench(args),
    }
}

/// The exit code for an error that reached `main`.
pub fn exit_code_for(_err: &anyhow::Error) -> u8 {
    EXIT_BAD_INPUT
}
