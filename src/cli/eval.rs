//! `relce-gpu eval --run DIR [--sweep FACTOR [--values LIST]] [--episodes N] [--predict]
//! [--checkpoint STEP|best]`: a trained ReLCE run's score table (or, with `--episodes` alone, both policies
//! re-evaluated under its perturbations), out-of-distribution sweeps and decoder predictions (computed
//! in `crate::eval`), from the newest checkpoint or the named one.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;

use crate::compute::DeviceChoice;
use crate::error::{Error, Result};
use crate::run::checkpoint::Choice;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A ReLCE run directory, or a `relce-gpu train` pipeline directory (its relce stage is used).
    #[arg(long, value_name = "DIR")]
    run: PathBuf,
    /// Sweep one factor out of the training distribution: mass, damping, friction or foot.
    #[arg(long, value_name = "FACTOR", value_parser = clap::builder::PossibleValuesParser::new(crate::eval::FACTORS))]
    sweep: Option<String>,
    /// The scales to sweep, comma-separated (e.g. 0.1,0.2,5,10), instead of the default grid: 0.5 …
    /// 1.5 by 0.1 (foot length 0.75 … 1.25 by 0.05).
    #[arg(long, value_name = "LIST", value_delimiter = ',', requires = "sweep")]
    values: Option<Vec<f64>>,
    /// Evaluation episodes per sweep value and policy; with neither --sweep nor --predict, evaluate
    /// both policies this many episodes under the run's own perturbations (`perturbed.csv`, by ratio).
    #[arg(long)]
    episodes: Option<usize>,
    /// Plot the decoder's 10-step open-loop predictions along one perturbed episode.
    #[arg(long)]
    predict: bool,
    /// Evaluate the checkpoint written at this step instead of the newest (the steps are the names of
    /// the run's `ckpt/step_*` directories), or `best`: the state at the run's best evaluation
    /// (`best/`); the files written carry the step (`ood_mass_step<N>.csv`).
    #[arg(long, value_name = "STEP|best")]
    checkpoint: Option<Choice>,
    /// Where the networks run (default: the run's device).
    #[arg(long, value_enum)]
    device: Option<DeviceChoice>,
}

/// The ReLCE run behind `dir`: itself, or the relce stage listed in a pipeline's `stages.json`.
fn relce_dir(dir: &Path) -> Result<PathBuf> {
    let listing = dir.join("stages.json");
    if !listing.is_file() {
        return Ok(dir.to_path_buf());
    }
    let text = std::fs::read_to_string(&listing).map_err(|e| Error::io("reading", &listing, e))?;
    let records: Vec<crate::pipeline::StageRecord> = serde_json::from_str(&text)
        .map_err(|e| Error::Input(format!("{}: not a stage listing ({e})", listing.display())))?;
    records.into_iter().find(|r| r.stage == "relce" && r.status != "pending").map(|r| r.dir).ok_or_else(|| {
        Error::Input(format!("{}: the relce stage has not finished; run `relce-gpu train` first", listing.display()))
    })
}

pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let dir = relce_dir(&args.run)?;
    if args.episodes == Some(0) {
        return Err(Error::Input("--episodes must be at least 1".into()).into());
    }
    let evaluates = args.sweep.is_some() || args.predict || args.episodes.is_some();
    if args.checkpoint.is_some() && !evaluates {
        return Err(Error::Input(
            "--checkpoint needs --sweep, --predict or --episodes to evaluate it; the score table alone comes from \
             the run's eval.csv"
                .into(),
        )
        .into());
    }
    let checkpoint = args.checkpoint.unwrap_or(Choice::Newest);
    let target = crate::eval::Target { dir: &dir, device: args.device, checkpoint };
    let mut written = Vec::new();
    if let Some(factor) = &args.sweep {
        let episodes = args.episodes.unwrap_or(100);
        written.extend(crate::eval::sweep(target, factor, args.values.as_deref(), episodes)?);
    }
    if args.predict {
        written.extend(crate::eval::predict(target)?);
    }
    if args.sweep.is_none() && !args.predict {
        match args.episodes {
            Some(n) => {
                let (path, table) = crate::eval::perturbed(target, n)?;
                eprint!("{table}");
                written.push(path);
            }
            None => {
                let src = crate::run::config::ConfigSource::read(&dir.join(crate::run::dir::CONFIG_FILE))?;
                let config: crate::algo::relce::RelceConfig = crate::run::config::resolve(&src)?;
                eprint!("{}", crate::report::score_table(&dir, &config.online.perturbation)?);
            }
        }
    }
    for path in written {
        println!("{}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}
