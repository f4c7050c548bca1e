//! Command-line interface: clap definitions and dispatch to the library. This module parses and
//! prints; it computes nothing itself. Each command area has its own file under `cli/`.

mod bench;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    /// Microbenchmarks (kernels on a device).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

/// Parses the process arguments and runs the chosen command.
pub fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Bench(command) => bench::run(command),
    }
}

/// The exit code for an error that reached `main`.
pub fn exit_code_for(_err: &anyhow::Error) -> u8 {
    EXIT_BAD_INPUT
}
