//! `relce-gpu bench …`: the benchmarks' flags, and their records printed as a text table or JSON
//! lines (the benchmarks themselves are `crate::bench`).

use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Subcommand};

use crate::algo::combo::dynamics::DynamicsConfig;
use crate::bench::groups::Window;
use crate::bench::steps::UpdateRecord;
use crate::bench::{Shapes, kernels as bench};
use crate::compute::{Device, DeviceChoice};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Compute kernels at RL shapes: GFLOP/s and µs per op and shape.
    Kernels(KernelsArgs),
    /// Whole SAC updates (minibatch sampling, critic, actor, α, Polyak) per second.
    SacUpdate(SacUpdateArgs),
    /// Whole COMBO gradient steps (real + model minibatches, actor, α, TD + CQL critics, Polyak) per
    /// second; optionally a dynamics training epoch and a model rollout.
    ComboUpdate(ComboUpdateArgs),
    /// Whole ReLCE online steps per second: the acting program, one environment step, one encoder
    /// update and one residual SAC update (one program), at the task's shapes and SPEC's sizes.
    RelceStep(RelceStepArgs),
    /// Whole Adaptive BC online steps per second: acting, one environment step, 10 REDQ critic
    /// updates (5 with the delayed actor step), hopper shapes by default.
    AdaptiveBcStep(AdaptiveBcStepArgs),
    /// Whole PEX online steps per second: the composed action (one acting program) and one PEX
    /// update (128 online + 128 offline rows; V, Q, π1's AWR at composed actions: one program).
    PexStep(PexStepArgs),
    /// Whole recurrent SAC updates per second (sub-sequence draw and upload, GRU actor, target and
    /// online critics over B × (T + 1) steps, critic, actor, α, Polyak: one program), hopper shapes.
    RnnSacUpdate(RnnSacUpdateArgs),
    /// PEARL updates per second: index tables drawn and uploaded, then one program (encoder and
    /// posterior of 10 tasks × 100 context rows, Q, V, policy on 10 × 256 rows).
    PearlUpdate(PearlUpdateArgs),
    /// Environment steps/s, single and vectorised, next to a bare `mj_step` loop.
    Env(super::env::BenchEnvArgs),
}

#[derive(Debug, Args)]
pub struct SacUpdateArgs {
    /// Where the update runs.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Minibatch rows.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Observation dimension (hopper: 11).
    #[arg(long, default_value_t = 11)]
    obs: usize,
    /// Action dimension (hopper: 3).
    #[arg(long, default_value_t = 3)]
    act: usize,
    /// Hidden widths, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    hidden: Vec<usize>,
    /// Also time every kernel (cpu: the clock; wgpu: timestamp queries) and print where the time
    /// goes, largest first.
    #[arg(long)]
    profile: bool,
    /// Seed groups to measure instead, by size (e.g. `1,2,4,8,16`): E copies at once, on the devices
    /// `--seeds` gives a group (one shared device on wgpu, one each on cpu); prints their steps/s in
    /// all and per seed.
    #[arg(long, value_delimiter = ',', value_name = "E,...")]
    seeds: Vec<usize>,
    /// Print one JSON record instead of a line of text.
    #[arg(long)]
    json: bool,
    /// Seconds of timed updates.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
}

#[derive(Debug, Args)]
pub struct RelceStepArgs {
    /// Where the updates run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// The environment: hopper, walker2d, halfcheetah or invertedpendulum.
    #[arg(long, default_value = "hopper")]
    task: String,
    /// Also time every kernel (cpu: the clock; wgpu: timestamp queries) and print where the time
    /// goes, largest first.
    #[arg(long)]
    profile: bool,
    /// Seed groups to measure instead, by size (e.g. `1,2,4,8,16`): E copies at once, on the devices
    /// `--seeds` gives a group (one shared device on wgpu, one each on cpu); prints their steps/s in
    /// all and per seed.
    #[arg(long, value_delimiter = ',', value_name = "E,...")]
    seeds: Vec<usize>,
    /// Print one JSON record instead of a line of text.
    #[arg(long)]
    json: bool,
    /// Seconds of timed steps.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
}

#[derive(Debug, Args)]
pub struct AdaptiveBcStepArgs {
    /// Where the updates run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// The environment: hopper, walker2d, halfcheetah or invertedpendulum.
    #[arg(long, default_value = "hopper")]
    task: String,
    /// Also time every kernel (cpu: the clock; wgpu: timestamp queries) and print where the time
    /// goes, largest first.
    #[arg(long)]
    profile: bool,
    /// Print one JSON record instead of a line of text.
    #[arg(long)]
    json: bool,
    /// Seconds of timed steps.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
}

#[derive(Debug, Args)]
pub struct PearlUpdateArgs {
    /// Where the updates run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Tasks per update.
    #[arg(long, default_value_t = 10)]
    meta_batch: usize,
    /// RL rows per task.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Context rows per task.
    #[arg(long, default_value_t = 100)]
    context_batch: usize,
    /// Observation dimension (hopper: 11).
    #[arg(long, default_value_t = 11)]
    obs: usize,
    /// Action dimension (hopper: 3).
    #[arg(long, default_value_t = 3)]
    act: usize,
    /// Hidden widths of policy, Q and V, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "300,300,300")]
    hidden: Vec<usize>,
    /// Hidden widths of the encoder, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "200,200,200")]
    encoder_hidden: Vec<usize>,
    /// Also time every kernel (cpu: the clock; wgpu: timestamp queries) and print where the time
    /// goes, largest first.
    #[arg(long)]
    profile: bool,
    /// Print one JSON record instead of a line of text.
    #[arg(long)]
    json: bool,
    /// Seconds of timed updates.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
}

#[derive(Debug, Args)]
pub struct PexStepArgs {
    /// Where the steps run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Rows per update, online and offline together (half each).
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Observation dimension (hopper: 11).
    #[arg(long, default_value_t = 11)]
    obs: usize,
    /// Action dimension (hopper: 3).
    #[arg(long, default_value_t = 3)]
    act: usize,
    /// Hidden widths, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    hidden: Vec<usize>,
    /// Also time every kernel (cpu: the clock; wgpu: timestamp queries) and print where the time
    /// goes, largest first.
    #[arg(long)]
    profile: bool,
    /// Print one JSON record instead of a line of text.
    #[arg(long)]
    json: bool,
    /// Seconds of timed steps.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
}

#[derive(Debug, Args)]
pub struct ComboUpdateArgs {
    /// Where the step runs.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Rows per step, real and model together (half each).
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Observation dimension (hopper: 11).
    #[arg(long, default_value_t = 11)]
    obs: usize,
    /// Action dimension (hopper: 3).
    #[arg(long, default_value_t = 3)]
    act: usize,
    /// Hidden widths, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "256,256,256")]
    hidden: Vec<usize>,
    /// Actions per state and source in the conservative term (R).
    #[arg(long, default_value_t = 10)]
    repeat: usize,
    /// Also time one dynamics-ensemble training epoch on this many random transitions (0: skip).
    #[arg(long, default_value_t = 0)]
    dynamics_rows: usize,
    /// Also time one uniform-action hopper model rollout from this many start states (0: skip; SPEC: 50000).
    #[arg(long, default_value_t = 0)]
    rollout_rows: usize,
    /// Steps of that rollout (SPEC: 5).
    #[arg(long, default_value_t = 5)]
    rollout_length: usize,
    /// Also time every kernel (cpu: the clock; wgpu: timestamp queries) and print where the time
    /// goes, largest first.
    #[arg(long)]
    profile: bool,
    /// Seed groups to measure instead, by size (e.g. `1,2,4,8,16`): E copies at once, on the devices
    /// `--seeds` gives a group (one shared device on wgpu, one each on cpu); prints their steps/s in
    /// all and per seed.
    #[arg(long, value_delimiter = ',', value_name = "E,...")]
    seeds: Vec<usize>,
    /// Print one JSON record instead of a line of text.
    #[arg(long)]
    json: bool,
    /// Seconds of timed steps.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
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
        BenchCommand::SacUpdate(args) => sac_update(args),
        BenchCommand::ComboUpdate(args) => combo_update(args),
        BenchCommand::RelceStep(args) => relce_step(args),
        BenchCommand::AdaptiveBcStep(args) => adaptive_bc_step(args),
        BenchCommand::PexStep(args) => pex_step(args),
        BenchCommand::RnnSacUpdate(args) => rnn_sac_update(args),
        BenchCommand::PearlUpdate(args) => pearl_update(args),
        BenchCommand::Env(args) => super::env::run_bench(args),
    }
}

fn positive_seconds(seconds: f64) -> crate::Result<Duration> {
    if seconds > 0.0 && seconds.is_finite() {
        Ok(Duration::from_secs_f64(seconds))
    } else {
        Err(crate::Error::Input(format!("--seconds must be a positive number, got {seconds}")))
    }
}

fn check_shapes(batch: usize, obs: usize, act: usize, hidden: &[usize]) -> crate::Result<()> {
    if batch == 0 || obs == 0 || act == 0 || hidden.is_empty() || hidden.contains(&0) {
        return Err(crate::Error::Input("--batch, --obs, --act and every --hidden width must be positive".into()));
    }
    Ok(())
}

fn print_record(record: &UpdateRecord, json: bool, unit: &str) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(record)?);
    } else {
        println!(
            "{} batch {} obs {} act {} hidden {:?}: {:.1} {unit}s/s ({:.0} µs/{unit}, {} {unit}s)",
            record.bench,
            record.batch,
            record.obs,
            record.act,
            record.hidden,
            record.updates_per_s,
            record.us_per_update,
            record.updates
        );
    }
    Ok(())
}

/// Measures seed groups of each size in `sizes` and prints a line (or a JSON record) per size.
fn seed_groups(
    sizes: &[usize],
    choice: DeviceChoice,
    profile: bool,
    budget: Duration,
    json: bool,
    unit: &str,
    bench: impl Fn(&mut Device, &Window<'_>) -> crate::Result<UpdateRecord> + Sync,
) -> anyhow::Result<ExitCode> {
    if profile {
        return Err(crate::Error::Input("--profile times one seed's kernels: leave out --seeds".into()).into());
    }
    Device::new(choice)?.announce();
    for r in crate::bench::groups::seed_groups(sizes, budget, |e| Device::group(choice, e), bench)? {
        if json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            let ratio = r.vs_one_seed.map_or(String::new(), |x| format!(", {x:.2}× E = 1"));
            println!(
                "{} E = {}: {:.1} {unit}s/s in all, {:.1} per seed{ratio} ({} {unit}s in {:.1} s)",
                r.bench, r.seeds, r.steps_per_s, r.per_seed_steps_per_s, r.steps, r.seconds
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Opens the device, starting its kernel profile when asked.
fn open_device(choice: DeviceChoice, profile: bool) -> anyhow::Result<Device> {
    let mut device = Device::new(choice)?;
    device.announce();
    if profile {
        device.start_profile()?;
    }
    Ok(device)
}

/// Kernel time by program, then the profile's 25 largest kernel groups (every group as JSON lines).
fn print_profile(device: &Device, json: bool) -> anyhow::Result<()> {
    let times = device.profile();
    let kernels = bench::profile_rows(&times, |t| &t.kernel);
    if json {
        for r in &kernels {
            println!("{}", serde_json::to_string(r)?);
        }
        return Ok(());
    }
    let total: f64 = kernels.iter().map(|r| r.seconds).sum();
    let programs = bench::profile_rows(&times, |t| &t.program);
    let by_program: Vec<String> = programs.iter().map(|r| format!("{} {:.1}%", r.name, 100.0 * r.share)).collect();
    println!("kernel time {total:.3} s: {}", by_program.join(", "));
    println!("{} kinds of kernel; largest:", kernels.len());
    println!("{:>6} {:>9} {:>10} {:>8}  kernel", "share", "s", "calls", "µs/call");
    for r in kernels.iter().take(25) {
        let per_call = r.seconds * 1e6 / r.calls.max(1) as f64;
        println!("{:>5.1}% {:>9.3} {:>10} {:>8.1}  {}", 100.0 * r.share, r.seconds, r.calls, per_call, r.name);
    }
    Ok(())
}

fn sac_update(args: SacUpdateArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    check_shapes(args.batch, args.obs, args.act, &args.hidden)?;
    let shapes = Shapes { batch: args.batch, obs: args.obs, act: args.act, hidden: args.hidden };
    if !args.seeds.is_empty() {
        return seed_groups(&args.seeds, args.device, args.profile, budget, args.json, "update", |device, window| {
            crate::bench::sac_update(device, shapes.clone(), window)
        });
    }
    let mut device = open_device(args.device, args.profile)?;
    let record = crate::bench::sac_update(&mut device, shapes, &Window::Alone(budget))?;
    print_record(&record, args.json, "update")?;
    if args.profile {
        print_profile(&device, args.json)?;
    }
    Ok(ExitCode::SUCCESS)
}

fn combo_update(args: ComboUpdateArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    check_shapes(args.batch, args.obs, args.act, &args.hidden)?;
    if args.batch < 2 || args.repeat == 0 {
        return Err(crate::Error::Input(
            "--batch must be at least 2 (real and model rows) and --repeat positive".into(),
        )
        .into());
    }
    let shapes = Shapes { batch: args.batch, obs: args.obs, act: args.act, hidden: args.hidden };
    if !args.seeds.is_empty() {
        if args.dynamics_rows > 0 || args.rollout_rows > 0 {
            let detail = "--seeds measures the gradient step only: leave out --dynamics-rows and --rollout-rows";
            return Err(crate::Error::Input(detail.into()).into());
        }
        return seed_groups(&args.seeds, args.device, args.profile, budget, args.json, "step", |device, window| {
            crate::bench::combo_update(device, shapes.clone(), args.repeat, window)
        });
    }
    let mut device = open_device(args.device, args.profile)?;
    let record = crate::bench::combo_update(&mut device, shapes, args.repeat, &Window::Alone(budget))?;
    print_record(&record, args.json, "step")?;
    if args.profile {
        print_profile(&device, args.json)?;
    }
    // The rest of a COMBO epoch's work: fitting the ensemble and the rollout into the model buffer.
    let dynamics = DynamicsConfig::new(args.obs, args.act);
    let mut records = Vec::new();
    if args.dynamics_rows > 0 {
        records.push(crate::bench::steps::dynamics_epoch(&mut device, dynamics.clone(), args.dynamics_rows)?);
    }
    if args.rollout_rows > 0 {
        records.push(crate::bench::steps::dynamics_rollout(
            &mut device,
            dynamics,
            args.rollout_rows,
            args.rollout_length,
        )?);
    }
    for r in &records {
        if args.json {
            println!("{}", serde_json::to_string(r)?);
        } else {
            println!(
                "{} obs {} act {} members {} hidden {:?}: {} rows, {} steps in {:.2} s",
                r.bench, r.obs, r.act, r.members, r.hidden, r.rows, r.steps, r.seconds
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn relce_step(args: RelceStepArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    let task: crate::env::Task = args.task.parse()?;
    if !args.seeds.is_empty() {
        return seed_groups(&args.seeds, args.device, args.profile, budget, args.json, "step", |device, window| {
            crate::bench::relce_step(device, task, window)
        });
    }
    let mut device = open_device(args.device, args.profile)?;
    let record = crate::bench::relce_step(&mut device, task, &Window::Alone(budget))?;
    print_record(&record, args.json, "step")?;
    if args.profile {
        print_profile(&device, args.json)?;
    }
    Ok(ExitCode::SUCCESS)
}

fn adaptive_bc_step(args: AdaptiveBcStepArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    let task: crate::env::Task = args.task.parse()?;
    let mut device = open_device(args.device, args.profile)?;
    let config = crate::algo::adaptive_bc::Td3BcConfig::default();
    let r = crate::bench::steps::adaptive_bc_step(&mut device, task, config, 10, budget)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "{} {} batch {} E {} hidden {:?} UTD {}: {:.2} env steps/s, {:.1} updates/s, {:.3} GFLOP/env step, products at {:.1} GFLOP/s ({} steps)",
            r.bench,
            r.task,
            r.batch,
            r.ensemble,
            r.hidden,
            r.utd,
            r.env_steps_per_s,
            r.updates_per_s,
            r.gflop_per_env_step,
            r.product_gflops,
            r.env_steps
        );
    }
    if args.profile {
        print_profile(&device, args.json)?;
    }
    Ok(ExitCode::SUCCESS)
}

fn pex_step(args: PexStepArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    check_shapes(args.batch, args.obs, args.act, &args.hidden)?;
    if args.batch < 2 {
        return Err(crate::Error::Input("--batch: expected ≥ 2 rows (half online, half offline)".into()).into());
    }
    let mut device = open_device(args.device, args.profile)?;
    let config = crate::algo::pex::IqlConfig {
        obs_dim: args.obs,
        act_dim: args.act,
        hidden: args.hidden,
        batch: args.batch,
        ..crate::algo::pex::IqlConfig::default()
    };
    let r = crate::bench::steps::pex_step(&mut device, config, budget)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        print_record(&r.timing, false, "step")?;
        println!("{:.4} GFLOP per update in products: {:.1} GFLOP/s", r.gflop_per_update, r.gflops);
    }
    if args.profile {
        print_profile(&device, args.json)?;
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, Args)]
pub struct RnnSacUpdateArgs {
    /// Where the updates run.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Sub-sequences per update (B).
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Transitions per sub-sequence (T; the GRU runs T + 1 steps).
    #[arg(long, default_value_t = 64)]
    seq_len: usize,
    /// GRU hidden width.
    #[arg(long, default_value_t = 128)]
    gru_hidden: usize,
    /// Observation dimension (hopper: 11).
    #[arg(long, default_value_t = 11)]
    obs: usize,
    /// Action dimension (hopper: 3).
    #[arg(long, default_value_t = 3)]
    act: usize,
    /// Hidden widths of the actor and Q heads, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    hidden: Vec<usize>,
    /// Also time every kernel (cpu: the clock; wgpu: timestamp queries) and print where the time
    /// goes, largest first.
    #[arg(long)]
    profile: bool,
    /// Print one JSON record instead of a line of text.
    #[arg(long)]
    json: bool,
    /// Seconds of timed updates.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
}

fn rnn_sac_update(args: RnnSacUpdateArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    check_shapes(args.batch, args.obs, args.act, &args.hidden)?;
    let config = crate::algo::rnn_sac::RnnSacConfig {
        batch: args.batch,
        seq_len: args.seq_len,
        gru_hidden: args.gru_hidden,
        hidden: args.hidden,
        ..crate::algo::rnn_sac::RnnSacConfig::default()
    };
    let max_hidden = crate::compute::kernel::GRU_MAX_HIDDEN;
    if !(1..=1000).contains(&args.seq_len) || !(1..=max_hidden).contains(&config.gru_hidden) || config.batch > 1024 {
        let detail =
            format!("--seq-len must be in 1..=1000, --gru-hidden in 1..={max_hidden} and --batch at most 1024");
        return Err(crate::Error::Input(detail).into());
    }
    let mut device = open_device(args.device, args.profile)?;
    let r = crate::bench::steps::rnn_sac_update(&mut device, config, (args.obs, args.act), budget)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        print_record(&r.timing, false, "update")?;
        println!(
            "B {} × T {} (+1), GRU {}: {:.3} GFLOP per update ({:.3} in GRU recurrences): {:.1} GFLOP/s",
            r.timing.batch, r.seq_len, r.gru_hidden, r.gflop_per_update, r.gru_gflop_per_update, r.gflops
        );
    }
    if args.profile {
        print_profile(&device, args.json)?;
    }
    Ok(ExitCode::SUCCESS)
}

fn pearl_update(args: PearlUpdateArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    check_shapes(args.batch, args.obs, args.act, &args.hidden)?;
    if args.context_batch == 0 || args.encoder_hidden.is_empty() || args.encoder_hidden.contains(&0) {
        let detail = "--context-batch and every --encoder-hidden width must be positive";
        return Err(crate::Error::Input(detail.into()).into());
    }
    let config = crate::algo::pearl::PearlSection {
        meta_batch: args.meta_batch,
        batch: args.batch,
        context_batch: args.context_batch,
        hidden: args.hidden,
        encoder_hidden: args.encoder_hidden,
        ..crate::algo::pearl::PearlSection::default()
    };
    if !(1..=256).contains(&config.meta_batch) {
        return Err(crate::Error::Input("--meta-batch: expected 1..=256 tasks".into()).into());
    }
    let mut device = open_device(args.device, args.profile)?;
    let r = crate::bench::steps::pearl_update(&mut device, config, (args.obs, args.act), budget)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        print_record(&r.timing, false, "update")?;
        println!(
            "{:.4} GFLOP per update in products ({:.0} % in the encoder): {:.1} GFLOP/s",
            r.gflop_per_update,
            100.0 * r.encoder_share,
            r.gflops
        );
    }
    if args.profile {
        print_profile(&device, args.json)?;
    }
    Ok(ExitCode::SUCCESS)
}

fn kernels(args: KernelsArgs) -> anyhow::Result<ExitCode> {
    let budget = positive_seconds(args.seconds)?;
    let mut device = open_device(args.device, false)?;
    let records = bench::run_all(&mut device, &args.filter, budget)?;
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
