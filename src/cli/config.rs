//! `relce-gpu config check|print FILE`: resolves a run config (file, then overrides, then typed
//! parsing and validation) and reports problems or prints the result. The config type is chosen by
//! the file's `run.algo` through [`ALGO_CONFIGS`]: adding an algorithm's config is one line there.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::builder::PossibleValue;
use clap::{Args, Subcommand, ValueEnum};

use super::run::OverrideArgs;
use crate::run::Override;
use crate::run::config::{self, AlgoEntry, ConfigSource, Format};

/// Every config type, by the `run.algo` value that selects it.
pub const ALGO_CONFIGS: &[AlgoEntry] = &[
    AlgoEntry::of::<crate::toy::ToyConfig>("toy"),
    AlgoEntry::of::<crate::algo::collect::CollectConfig>("collect"),
    AlgoEntry::of::<crate::algo::combo::offline::OfflineConfig>("combo"),
    AlgoEntry::of::<crate::algo::relce::RelceConfig>("relce"),
    AlgoEntry::of::<crate::algo::adaptive_bc::offline::Td3BcRunConfig>("td3bc"),
    AlgoEntry::of::<crate::algo::adaptive_bc::online::AdaptiveBcConfig>("adaptive-bc"),
    AlgoEntry::of::<crate::algo::pex::offline::IqlOfflineConfig>("iql"),
    AlgoEntry::of::<crate::algo::pex::online::PexConfig>("pex"),
    AlgoEntry::of::<crate::algo::rnn_sac::online::RnnSacJobConfig>("rnn-sac"),
    AlgoEntry::of::<crate::algo::rnn_sac::online::ResidualRnnSacConfig>("residual-rnn-sac"),
    AlgoEntry::of::<crate::algo::pearl::online::PearlConfig>("pearl"),
];

#[derive(Debug, Subcommand)]
pub enum ConfigCommand {
    /// Validate a config (with overrides); prints `ok` or the problems, with file, line and key.
    Check(ConfigArgs),
    /// Print the resolved config: defaults filled in, overrides applied.
    Print {
        #[command(flatten)]
        args: ConfigArgs,
        /// Output format.
        #[arg(long, value_enum, default_value = "toml")]
        format: Format,
    },
}

#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// The config file (TOML).
    file: PathBuf,
    #[command(flatten)]
    overrides: OverrideArgs,
}

fn source(args: &ConfigArgs) -> crate::Result<ConfigSource> {
    let mut src = ConfigSource::read(&args.file)?;
    src.overrides = args.overrides.overrides()?;
    Ok(src)
}

/// A `relce-gpu train` pipeline file (`run.algo = "train"`): its stages are checked and printed
/// through `pipeline::plan`.
fn is_pipeline(args: &ConfigArgs) -> crate::Result<bool> {
    Ok(source(args)?.algo()? == "train")
}

pub fn run(cmd: &ConfigCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        ConfigCommand::Check(args) if is_pipeline(args)? => {
            // Every method's stages, not only those `run.method` picks: a baseline's section is
            // checked before a sweep reaches it.
            for method in crate::pipeline::METHODS {
                let mut overrides = args.overrides.overrides()?;
                overrides.insert(0, Override::string("run.method", method.name, "config check".into()));
                crate::pipeline::plan(&args.file, &overrides)?;
            }
            println!("{}: ok (algo `train`: every stage of every method resolves)", args.file.display());
        }
        ConfigCommand::Print { args, .. } if is_pipeline(args)? => {
            print!("{}", crate::pipeline::plan(&args.file, &args.overrides.overrides()?)?.describe()?);
        }
        ConfigCommand::Check(args) => {
            let src = source(args)?;
            let entry = config::select(&src, ALGO_CONFIGS)?;
            (entry.render)(&src, Format::Toml)?;
            println!("{}: ok (algo `{}`)", args.file.display(), entry.algo);
        }
        ConfigCommand::Print { args, format } => {
            let src = source(args)?;
            let entry = config::select(&src, ALGO_CONFIGS)?;
            print!("{}", (entry.render)(&src, *format)?);
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `--format`'s values, with the help each one shows.
impl ValueEnum for Format {
    fn value_variants<'a>() -> &'a [Self] {
        &[Format::Toml, Format::Json]
    }

    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(match self {
            Format::Toml => PossibleValue::new("toml").help("TOML, as written to a run's `config.toml`"),
            Format::Json => PossibleValue::new("json").help("JSON, for tools without a TOML parser"),
        })
    }
}
