//! The `relce-gpu` binary: parses the command line, runs it, and turns errors into exit codes.

use std::process::ExitCode;

fn main() -> ExitCode {
    match relce_gpu::cli::run() {
        Ok(code) => code,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::from(relce_gpu::cli::exit_code_for(&err))
        }
    }
}
