//! The `relce-gpu` binary: installs the stderr logger, parses the command line, runs it, and turns
//! errors into exit codes.

use std::io::IsTerminal;
use std::process::ExitCode;

use tracing_subscriber::EnvFilter;
use tracing_subscriber::filter::LevelFilter;

fn main() -> ExitCode {
    // `RUST_LOG` (e.g. `RUST_LOG=wgpu_hal=info,relce_gpu=debug`) filters; without it, warnings and
    // errors (wgpu's validation errors among them) reach stderr. `log` records (wgpu's) are bridged.
    let filter = EnvFilter::builder().with_default_directive(LevelFilter::WARN.into()).from_env_lossy();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match relce_gpu::cli::run() {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::from(relce_gpu::cli::exit_code_for(&err))
        }
    }
}
