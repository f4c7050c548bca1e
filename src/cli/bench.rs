//! `relce-gpu bench …`: runs a benchmark table and prints it as a text table or JSON lines.

use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Subcommand};

use crate::compute::{Device, DeviceChoice, bench};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Compute kernels at RL shapes: GFLOP/s and µs per op and shape.
    Kernels(KernelsArgs),
}

#[derive(Debug, Args)]
pub struct KernelsArgs {
    /// Where the kernels run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Print one JSON record per op and shape instead of a table.
    #[arg(long)]
    json: bool,
    /// Only cases whose op or shape contains this text.
    #[arg(long, default_value = "")]
    filter: String,
    /// Seconds of timed runs per case.
    #[arg(long, default_value_t = 0.5)]
    seconds: f64,
}

pub fn run(command: BenchCommand) -> anyhow::Result<ExitCode> {
    match command {
        BenchCommand::Kernels(args) => kernels(args),
    }
}

fn kernels(args: KernelsArgs) -> anyhow::Result<ExitCode> {
    if !(args.seconds > 0.0 && args.seconds.is_finite()) {
        return Err(crate::Error::Input(format!("--seconds must be a positive number, got {}", args.seconds)).into());
    }
    let mut device = Device::new(args.device)?;
    eprintln!("device: {}", device.info());
    let records = bench::run_all(&mut device, &args.filter, Duration::from_secs_f64(args.seconds))?;
    if args.json {
        for r in &records {
            println!("{}", serde_json::to_string(r)?);
        }
    } else {
        println!("{:<24} {:<22} {:>12} {:>10} {:>8}", "op", "shape", "µs/run", "GFLOP/s", "runs");
        for r in &records {
            let gflops = if r.flops > 0.0 { format!("{:.2}", r.gflops) } else { "-".into() };
            println!("{:<24} {:<22} {:>12.1} {:>10} {:>8}", r.op, r.shape, r.us, gflops, r.runs);
        }
    }
    Ok(ExitCode::SUCCESS)
}
