//! `relce-gpu sweep plan|status|run|task EXP`: an experiment's stage graph, its runs' states, the
//! local executor and one stage in this process (see `crate::experiment`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::experiment::status::{self, State};
use crate::experiment::{self, LEVELS, SweepPlan, local};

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

pub fn run(command: SweepCommand) -> anyhow::Result<ExitCode> {
    match command {
        SweepCommand::Plan(args) => {
            let (exp, plan) = open(&args.experiment)?;
            print!("{}", describe_plan(&exp, &plan));
            Ok(ExitCode::SUCCESS)
        }
        SweepCommand::Status(args) => {
            let (_, plan) = open(&args.experiment)?;
            print!("{}", describe_status(&plan));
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
                println!("{}", plan.stage(args.index)?.log_path().display());
            } else {
                experiment::run_task(&plan, args.index)?;
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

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
    text.push_str(&format!("{} stages, {done} finished already:\n", plan.stages.len()));
    for level in plan.levels() {
        let kind = plan.stages[level[0]].kind;
        let finished = level.iter().filter(|&&i| plan.stages[i].done).count();
        let users = |i: usize| plan.runs.iter().filter(|r| r.stages.contains(&i)).count();
        let shared = level.iter().filter(|&&i| users(i) > 1).count();
        text.push_str(&format!(
            "  level {} {kind}: {} stage(s) [{}–{}], {finished} finished{}\n",
            LEVELS.iter().position(|&k| k == kind).unwrap_or(0),
            level.len(),
            level[0],
            level[level.len() - 1],
            if shared > 0 { format!(", {shared} shared by several runs") } else { String::new() }
        ));
        for &i in &level {
            let s = &plan.stages[i];
            let by: Vec<String> = plan
                .runs
                .iter()
                .filter(|r| r.stages.contains(&i))
                .map(|r| format!("{}/{}/s{}", r.method, r.task, r.seed))
                .collect();
            text.push_str(&format!(
                "    {:>4} {:<17} {}{}  ← {}\n",
                i,
                s.algo,
                s.dir.strip_prefix(&exp.runs_root).unwrap_or(&s.dir).display(),
                if s.done { " (finished)" } else { "" },
                summarise(&by)
            ));
        }
    }
    text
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
        text.push_str(&format!("  failed: {} ({how}); log {}\n", local::describe(stage), stage.log_path().display()));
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
