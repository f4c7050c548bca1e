//! `relce-gpu sweep plan|status|run|task EXP`: an experiment's stage graph, its runs' states, the
//! local executor and one stage in this process (see `crate::experiment`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::experiment::status::{self, State};
use crate::experiment::{self, LEVELS, SweepPlan, local, slurm};

#[derive(Debug, clap::Subcommand)]
pub enum SweepCommand {
    /// The runs, the stages they share, how many have finished, and the estimated cost.
    Plan(ExperimentArg),
    /// Each run: done, running, interrupted, failed or pending, with its step and latest score.
    Status(ExperimentArg),
    /// Runs the stage graph on this machine, N stages at once; again, it continues where it stopped.
    Run(RunArgs),
    /// Runs one stage of the plan in this process (what `sweep run` and a Slurm array task run).
    Task(TaskArgs),
    /// Writes one sbatch job array per stage level (in `<runs_root>/slurm/`) and submits them in
    /// level order; again, it submits only the stages not finished.
    Slurm(SlurmArgs),
}

#[derive(Debug, clap::Args)]
pub struct ExperimentArg {
    /// The experiment file (`experiments/*.toml`).
    experiment: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The experiment file (`experiments/*.toml`).
    experiment: PathBuf,
    /// Stages run at once; each gets cores / N threads.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
}

#[derive(Debug, clap::Args)]
pub struct TaskArgs {
    /// The experiment file (`experiments/*.toml`).
    experiment: PathBuf,
    /// The stage's index in the plan (`sweep plan` lists them; Slurm's `SLURM_ARRAY_TASK_ID`).
    #[arg(long)]
    index: usize,
    /// Print the stage's log file (`<dir>.log`) and run nothing.
    #[arg(long)]
    log_path: bool,
}

#[derive(Debug, clap::Args)]
pub struct SlurmArgs {
    /// The experiment file (`experiments/*.toml`).
    experiment: PathBuf,
    /// The partition (default: the experiment's resources.partition, else the cluster's default).
    #[arg(long)]
    partition: Option<String>,
    /// Time limit per array task, Slurm's format (default: the experiment's resources.time).
    #[arg(long)]
    time: Option<String>,
    /// GPUs per array task (default: the experiment's resources.gpus_per_job).
    #[arg(long, value_name = "G")]
    gpus_per_job: Option<usize>,
    /// Write the scripts, submit nothing.
    #[arg(long)]
    dry_run: bool,
}

pub fn run(command: SweepCommand) -> anyhow::Result<ExitCode> {
    match command {
        SweepCommand::Plan(args) => {
            let (exp, plan) = open(&args.experiment)?;
            emit(&describe_plan(&exp, &plan));
            Ok(ExitCode::SUCCESS)
        }
        SweepCommand::Status(args) => {
            let (exp, plan) = open(&args.experiment)?;
            emit(&format!("experiment {}: runs in {}\n", exp.name, exp.runs_root.display()));
            emit(&describe_status(&plan));
            Ok(ExitCode::SUCCESS)
        }
        SweepCommand::Run(args) => {
            let (exp, plan) = open(&args.experiment)?;
            let outcome = local::run(&exp, &plan, args.jobs)?;
            eprint!("{}", describe_outcome(&plan, &outcome));
            Ok(if outcome.stopped_by.is_some() || !outcome.interrupted.is_empty() {
                ExitCode::from(super::EXIT_INTERRUPTED)
            } else if outcome.failed.is_empty() && outcome.skipped.is_empty() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(EXIT_SOME_FAILED)
            })
        }
        SweepCommand::Task(args) => {
            let (_, plan) = open(&args.experiment)?;
            if args.log_path {
                emit(&format!("{}\n", plan.stage(args.index)?.log_path().display()));
            } else {
                experiment::run_task(&plan, args.index)?;
            }
            Ok(ExitCode::SUCCESS)
        }
        SweepCommand::Slurm(args) => {
            let (exp, plan) = open(&args.experiment)?;
            let options = slurm::SlurmOptions {
                partition: args.partition,
                time: args.time,
                gpus_per_job: args.gpus_per_job,
                dry_run: args.dry_run,
            };
            slurm::run(&exp, &plan, &options)?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// Writes `text` to stdout; a closed pipe (`| head`) ends the output quietly.
fn emit(text: &str) {
    use std::io::Write;
    let _ = std::io::stdout().lock().write_all(text.as_bytes());
}

/// Stages listed per level by `sweep plan` (the rest are counted).
const LISTED_PER_LEVEL: usize = 8;

/// Exit code of `sweep run` when some stage failed (the others ran).
pub const EXIT_SOME_FAILED: u8 = 1;

fn open(file: &Path) -> crate::Result<(experiment::Experiment, SweepPlan)> {
    let exp = experiment::read(file)?;
    let plan = experiment::plan(&exp)?;
    Ok((exp, plan))
}

/// `sweep plan`'s text: the runs, then the stages by level with what they share and what finished.
fn describe_plan(exp: &experiment::Experiment, plan: &SweepPlan) -> String {
    let mut text = format!(
        "experiment {} ({}): {} method(s) × {} task(s) × {} seed(s) = {} runs, in {}\n",
        exp.name,
        exp.file.display(),
        exp.methods.len(),
        exp.tasks.len(),
        exp.seeds.len(),
        plan.runs.len(),
        exp.runs_root.display()
    );
    let done = plan.stages.iter().filter(|s| s.done).count();
    let jobs = plan.jobs().len();
    let in_jobs = if jobs < plan.stages.len() {
        format!(
            " in {jobs} jobs (up to {} seeds' stages together, `sweep task --index` of a job's first stage)",
            exp.seeds_per_job
        )
    } else {
        String::new()
    };
    text.push_str(&format!("{} stages{in_jobs}, {done} finished already:\n", plan.stages.len()));
    for level in plan.levels() {
        let kind = plan.stages[level[0]].kind;
        let finished = level.iter().filter(|&&i| plan.stages[i].done).count();
        let users = |i: usize| plan.runs.iter().filter(|r| r.stages.contains(&i)).count();
        let shared = level.iter().filter(|&&i| users(i) > 1).count();
        text.push_str(&format!(
            "  level {} {kind}: {} stage(s) [{}–{}], {finished} finished{}{}\n",
            LEVELS.iter().position(|&k| k == kind).unwrap_or(0),
            level.len(),
            level[0],
            level[level.len() - 1],
            if shared > 0 { format!(", {shared} shared by several runs") } else { String::new() },
            cost(plan, &level).map_or(String::new(), |c| format!("; {c}"))
        ));
        for &i in level.iter().take(LISTED_PER_LEVEL) {
            let s = &plan.stages[i];
            let by: Vec<String> = plan
                .runs
                .iter()
                .filter(|r| r.stages.contains(&i))
                .map(|r| format!("{}/{}/s{}", r.method, r.task, r.seed))
                .collect();
            text.push_str(&format!(
                "    {:>4} {:<17} {}{}{}  ← {}\n",
                i,
                s.algo,
                s.dir.strip_prefix(&exp.runs_root).unwrap_or(&s.dir).display(),
                if s.done { " (finished)" } else { "" },
                if s.job != i { format!(" (in job {})", s.job) } else { String::new() },
                summarise(&by)
            ));
        }
        if level.len() > LISTED_PER_LEVEL {
            text.push_str(&format!("    … and {} more\n", level.len() - LISTED_PER_LEVEL));
        }
    }
    let all: Vec<usize> = (0..plan.stages.len()).collect();
    match (&exp.rates, cost(plan, &all)) {
        (Some(rates), Some(c)) => text.push_str(&format!(
            "estimated cost, from {}: {c}\n  (one job at a time; N jobs at once divide the time by about N while they fit the machine)\n",
            rates.file.display()
        )),
        (Some(rates), None) => text.push_str(&format!("{} covers none of these stages' jobs\n", rates.file.display())),
        (None, _) => text.push_str("no cost estimate: the experiment names no `rates` file\n"),
    }
    text
}

/// `12.3 h of job time (4.5 h unfinished)` over the stages `indices` with an estimate, naming the
/// stages without one; `None` when none has one.
fn cost(plan: &SweepPlan, indices: &[usize]) -> Option<String> {
    let stages: Vec<&experiment::SweepStage> = indices.iter().map(|&i| &plan.stages[i]).collect();
    let known: Vec<&&experiment::SweepStage> = stages.iter().filter(|s| s.cost_s.is_some()).collect();
    if known.is_empty() {
        return None;
    }
    let hours = |f: &dyn Fn(&experiment::SweepStage) -> bool| {
        known.iter().filter(|s| f(s)).map(|s| s.cost_s.unwrap_or(0.0)).sum::<f64>() / 3600.0
    };
    let unknown = stages.len() - known.len();
    Some(format!(
        "{:.2} h of job time ({:.2} h unfinished){}",
        hours(&|_| true),
        hours(&|s| !s.done),
        if unknown > 0 { format!(", {unknown} stage(s) without rates") } else { String::new() }
    ))
}

/// At most three names, then a count.
fn summarise(names: &[String]) -> String {
    if names.len() <= 3 { names.join(", ") } else { format!("{}, … ({} runs)", names[..2].join(", "), names.len()) }
}

/// `sweep status`'s table: one line per run, then the counts.
fn describe_status(plan: &SweepPlan) -> String {
    let states = status::status(plan);
    let mut text = format!(
        "{:<18} {:<26} {:>5}  {:<12} {:<14} {:>8} {:>8}\n",
        "method", "task", "seed", "state", "stage", "step", "score"
    );
    let mut counts = [State::Done, State::Running, State::Interrupted, State::Failed, State::Pending].map(|s| (s, 0));
    for (run, st) in plan.runs.iter().zip(&states) {
        let step = st.step.map_or("–".to_string(), |s| s.to_string());
        let score = st.score.map_or("–".to_string(), |s| format!("{s:.1}"));
        let stage = format!("{} [{}]", st.stage.0, st.stage.1);
        text.push_str(&format!(
            "{:<18} {:<26} {:>5}  {:<12} {:<14} {:>8} {:>8}\n",
            run.method,
            run.task,
            run.seed,
            st.state.name(),
            stage,
            step,
            score
        ));
        if st.state == State::Failed {
            text.push_str(&format!("    log: {}\n", plan.stages[st.stage.1].log_path().display()));
        }
        if let Some(c) = counts.iter_mut().find(|(s, _)| *s == st.state) {
            c.1 += 1;
        }
    }
    let counts: Vec<String> = counts.iter().filter(|(_, n)| *n > 0).map(|(s, n)| format!("{n} {}", s.name())).collect();
    text.push_str(&format!("{} runs: {}\n", plan.runs.len(), counts.join(", ")));
    text
}

/// The executor's closing lines.
fn describe_outcome(plan: &SweepPlan, outcome: &local::Outcome) -> String {
    let mut text = format!(
        "sweep: {} stage(s) ran now, {} had finished before, {} failed, {} stopped, {} skipped\n",
        outcome.ran.len(),
        outcome.finished_before,
        outcome.failed.len(),
        outcome.interrupted.len(),
        outcome.skipped.len()
    );
    for (i, how) in &outcome.failed {
        let stage = &plan.stages[*i];
        text.push_str(&format!(
            "  failed: {} ({how}); log {}\n",
            local::describe(plan, stage),
            stage.log_path().display()
        ));
    }
    if !outcome.skipped.is_empty() {
        text.push_str("  skipped (a stage they need failed or stopped): ");
        let skipped: Vec<String> = outcome.skipped.iter().map(|i| i.to_string()).collect();
        text.push_str(&format!("{}\n", skipped.join(", ")));
    }
    if let Some(signal) = outcome.stopped_by {
        text.push_str(&format!(
            "stopped by {signal}: run the same `relce-gpu sweep run` command again to continue (finished stages are \
             kept, stopped ones resume from their checkpoints)\n"
        ));
    }
    text
}
