//! `relce-gpu sac`: online SAC on a nominal task, printing each evaluation (the learning check of
//! the SAC issue; dataset collection builds on the same loop).

use std::process::ExitCode;
use std::time::Instant;

use clap::Args;

use crate::algo::sac::online::{OnlineConfig, train};
use crate::compute::{Device, DeviceChoice};

#[derive(Debug, Args)]
pub struct SacArgs {
    /// Task: hopper, walker2d, halfcheetah or invertedpendulum.
    #[arg(long)]
    task: String,
    /// Environment steps.
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the networks run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Steps of uniform random actions before learning starts.
    #[arg(long, default_value_t = 5_000)]
    warmup: usize,
    /// Evaluate (10 deterministic episodes) every this many steps.
    #[arg(long, default_value_t = 5_000)]
    eval_every: usize,
}

pub fn run(args: SacArgs) -> anyhow::Result<ExitCode> {
    let task = super::env::parse_task(&args.task)?;
    if args.steps == 0 || args.eval_every == 0 {
        return Err(crate::Error::Input("--steps and --eval-every must be positive".into()).into());
    }
    // Before the device is opened (which can take seconds): from here a signal stops with exit 3.
    crate::run::signal::Signals::install()?;
    let mut device = Device::new(args.device)?;
    device.announce();
    let mut config = OnlineConfig::new(task, args.seed, args.steps);
    config.warmup_steps = args.warmup;
    config.eval_every = args.eval_every;
    let start = Instant::now();
    let result = train(&mut device, &config, |e| {
        let train = e.train_return.map_or("-".to_string(), |r| format!("{r:.1}"));
        let losses = e.metrics.map_or(String::new(), |m| {
            format!("  critic {:.3}  actor {:.3}  alpha {:.4}  q {:.2}", m.critic_loss, m.actor_loss, m.alpha, m.q)
        });
        println!(
            "step {:>8}  eval return {:>9.1}  normalised {:>6.1}  train return {train:>8}{losses}  wall {:>7.1} s",
            e.step,
            e.mean_return,
            e.mean_normalized,
            start.elapsed().as_secs_f64()
        );
    })?;
    println!("{} training episodes in {:.1} s", result.train_returns.len(), start.elapsed().as_secs_f64());
    Ok(ExitCode::SUCCESS)
}
