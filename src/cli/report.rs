//! `relce-gpu report EXP|RUN_DIRS… --out DIR [--reps N] [--seed S]`: the experiment report over many
//! online runs (computed and written by `crate::report::experiment`): the runs of an experiment file,
//! or the online run directories given.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use crate::error::{Error, Result};
use crate::report::experiment::{self, Options, ReportRun};

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// An experiment file (`experiments/*.toml`), or online run directories (each with its
    /// `config.toml`, `eval.csv` and, from newer runs, `final_eval.csv`).
    #[arg(value_name = "EXP|RUN_DIR")]
    inputs: Vec<PathBuf>,
    /// Directory the report is written into (created if missing; its files are replaced).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Bootstrap replications per interval.
    #[arg(long, default_value_t = crate::report::stats::DEFAULT_REPS)]
    reps: usize,
    /// Seed of the bootstrap's random streams.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// The runs the inputs name.
fn runs(inputs: &[PathBuf]) -> Result<Vec<ReportRun>> {
    let is_experiment = |p: &PathBuf| p.extension().is_some_and(|e| e == "toml");
    match inputs {
        [] => Err(Error::Input(
            "no input: give an experiment file (`relce-gpu report experiments/pendulum.toml --out DIR`) or online \
             run directories (`relce-gpu report runs/a runs/b --out DIR`)"
                .into(),
        )),
        [exp] if is_experiment(exp) => experiment::runs_of_experiment(exp),
        _ => {
            if let Some(exp) = inputs.iter().find(|p| is_experiment(p)) {
                return Err(Error::Input(format!(
                    "{}: an experiment file among run directories; give one experiment file alone, or run \
                     directories only",
                    exp.display()
                )));
            }
            inputs.iter().map(|d| ReportRun::of_dir(d)).collect()
        }
    }
}

pub fn run(args: ReportArgs) -> anyhow::Result<ExitCode> {
    let report = experiment::build(runs(&args.inputs)?, Options { reps: args.reps, seed: args.seed })?;
    for note in crate::report::tables::notes(&report) {
        eprintln!("note: {note}");
    }
    let written = experiment::write(&report, &args.out)?;
    print!("{}", crate::report::tables::markdown(&report));
    eprintln!("report: {} files in {}", written.len(), args.out.display());
    Ok(ExitCode::SUCCESS)
}
