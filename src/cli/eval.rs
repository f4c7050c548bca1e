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
    /// An online method's run directory (ReLCE, Adaptive BC, PEX), or a `relce-gpu train` pipeline
    /// directory (its online stage is used; `--method` picks one where several methods ran).
    #[arg(long, value_name = "DIR")]
    run: PathBuf,
    /// With a pipeline directory: the method whose online stage to evaluate.
    #[arg(long, value_name = "METHOD")]
    method: Option<String>,
    /// Sweep one factor out of the training distribution: mass, damping, friction or foot.
    #[arg(long, value_name = "FACTOR", value_parser = clap::builder::PossibleValuesParser::new(crate::eval::FACTORS))]
    sweep: Option<String>,
    /// The scales to sweep, comma-separated (e.g. 0.1,0.2,5,10), instead of the default grid: 0.5 …
    /// 1.5 by 0.1 (foot length 0.75 … 1.25 by 0.05) where that reaches beyond the range the run
    /// trained on, else 11 values log-spaced from half its lowest to twice its highest ratio.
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

/// The online run behind `dir`: itself, or the online stage a pipeline's `stages.json` lists (of
/// `method`, needed where several methods ran there).
fn online_dir(dir: &Path, method: Option<&str>) -> Result<PathBuf> {
    let listing = dir.join("stages.json");
    if !listing.is_file() {
        return Ok(dir.to_path_buf());
    }
    let finished: Vec<crate::pipeline::StageRecord> = crate::pipeline::read_listing(&listing)?
        .into_iter()
        .filter(|r| r.stage == "online" && r.status != "pending")
        .collect();
    let methods: Vec<&str> = finished.iter().map(|r| r.method.as_str()).collect();
    let chosen = match method {
        Some(m) => finished.iter().find(|r| r.method == m),
        None if finished.len() == 1 => finished.first(),
        None if finished.is_empty() => None,
        None => {
            return Err(Error::Input(format!(
                "{}: the online stages of several methods finished here ({}): pick one with --method",
                listing.display(),
                methods.join(", ")
            )));
        }
    };
    chosen.map(|r| r.dir.clone()).ok_or_else(|| {
        let which = method.map_or(String::new(), |m| format!(" of method `{m}`"));
        let done = if methods.is_empty() { "none".to_string() } else { methods.join(", ") };
        Error::Input(format!(
            "{}: no online stage{which} has finished (finished: {done}); run `relce-gpu train` first",
            listing.display()
        ))
    })
}

pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let dir = online_dir(&args.run, args.method.as_deref())?;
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
                eprint!("{}", crate::eval::score_table(&dir)?);
            }
        }
    }
    for path in written {
        println!("{}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}
