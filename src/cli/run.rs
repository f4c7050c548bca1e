//! The flags every run command shares (`--config`, `--set`, `--seed`, `--device`, `--run-dir`,
//! `--resume`) and `train`'s, turned into the library's [`RunRequest`] and [`TrainRequest`]; and
//! `--device`'s values.

use std::path::PathBuf;

use clap::ValueEnum;
use clap::builder::PossibleValue;

use crate::compute::DeviceChoice;
use crate::pipeline::{STAGES, TrainRequest};
use crate::run::config::ConfigSource;
use crate::run::dir::CONFIG_FILE;
use crate::run::{Override, Resume, RunRequest};

/// The command that runs a config, by its `run.algo`.
const COMMANDS: [(&str, &str); 12] = [
    ("toy", "toy"),
    ("collect", "collect"),
    ("combo", "offline"),
    ("relce", "relce"),
    ("train", "train"),
    ("td3bc", "td3bc"),
    ("adaptive-bc", "adaptive-bc"),
    ("iql", "iql"),
    ("pex", "pex"),
    ("rnn-sac", "rnn-sac"),
    ("residual-rnn-sac", "residual-rnn-sac"),
    ("pearl", "pearl"),
];

fn command_for(algo: &str) -> Option<&'static str> {
    COMMANDS.iter().find(|(a, _)| *a == algo).map(|(_, c)| *c)
}

/// Refuses `file` (with the overrides) unless its `run.algo` is `algo`, naming the command it is for.
fn require_algo(file: &std::path::Path, overrides: Vec<Override>, algo: &str) -> crate::Result<()> {
    let mut src = ConfigSource::read(file)?;
    src.overrides = overrides;
    src.require_algo(algo, command_for)
}

/// Config overrides from the command line, shared by every command that reads a run config.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct OverrideArgs {
    /// Override a config value (repeatable). VALUE is TOML (`3`, `0.5`, `true`, `"text"`, `[1, 2]`); a bare word is a string.
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub set: Vec<String>,
    /// Master seed (overrides `run.seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Seeds trained together in this process, one run directory each (overrides `run.seeds`):
    /// `0..10` (end excluded), `0..=9`, `1,4,7`.
    #[arg(long, value_name = "SEEDS", conflicts_with = "seed")]
    pub seeds: Option<String>,
    /// Device (overrides `run.device`).
    #[arg(long, value_enum)]
    pub device: Option<DeviceChoice>,
    /// Run directory, used exactly as given (overrides `run.run_dir`).
    #[arg(long, value_name = "DIR")]
    pub run_dir: Option<PathBuf>,
}

impl OverrideArgs {
    /// The overrides in the order they apply: `--set` first, then `--seed`, `--seeds`, `--device`, `--run-dir`.
    pub fn overrides(&self) -> crate::Result<Vec<Override>> {
        let mut out = self.set.iter().map(|s| Override::parse_set(s)).collect::<crate::Result<Vec<_>>>()?;
        if let Some(seed) = self.seed {
            out.push(Override { key: "run.seed".into(), value: seed.to_string(), origin: format!("--seed {seed}") });
        }
        if let Some(text) = &self.seeds {
            let seeds = crate::run::group::parse_seeds(text)?;
            out.push(Override {
                key: "run.seeds".into(),
                value: format!("{seeds:?}"),
                origin: format!("--seeds {text}"),
            });
        }
        if let Some(device) = self.device {
            out.push(Override::string("run.device", device.as_str(), format!("--device {}", device.as_str())));
        }
        if let Some(dir) = &self.run_dir {
            let d = dir.to_string_lossy();
            out.push(Override::string("run.run_dir", &d, format!("--run-dir {d}")));
        }
        Ok(out)
    }
}

/// The arguments of every run command (`collect`, `offline`, `relce`, ...).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// The run's config file (TOML). With `--resume`, defaults to the run directory's `config.toml`.
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Config overrides.
    #[command(flatten)]
    pub overrides: OverrideArgs,
    /// Continue a run: `auto` (the newest checkpoint of the run directory, or of the newest run of
    /// this task/algo/seed; a fresh start if there is none) or the path of a run directory or checkpoint.
    #[arg(long, value_name = "auto|PATH")]
    pub resume: Option<String>,
}

impl RunArgs {
    /// The library's request for these flags, for the job whose configs have `run.algo = algo`; a
    /// config of another job is refused here, naming the command it is for. (With `--resume` and no
    /// `--config`, the run directory's `config.toml` is checked when `--run-dir` names it.)
    pub fn request(&self, algo: &str) -> crate::Result<RunRequest> {
        let overrides = self.overrides.overrides()?;
        let stored = self.overrides.run_dir.as_ref().map(|d| d.join(CONFIG_FILE)).filter(|f| f.is_file());
        if let Some(file) = self.config.clone().or(stored.filter(|_| self.resume.is_some())) {
            require_algo(&file, overrides.clone(), algo)?;
        }
        // A seed group resumed without a config: its `group.json` names the job.
        let group = match self.resume.as_deref() {
            Some("auto") => self.overrides.run_dir.clone(),
            other => other.map(PathBuf::from),
        };
        if let Some(dir) = group.filter(|d| self.config.is_none() && d.join(crate::run::group::GROUP_FILE).is_file()) {
            let g = crate::run::group::read_group(&dir)?;
            if g.algo != algo {
                let command = command_for(&g.algo).unwrap_or(&g.algo);
                return Err(crate::Error::Input(format!(
                    "{} holds a group of `{}` runs: continue it with `relce-gpu {command} --resume {}`",
                    dir.display(),
                    g.algo,
                    dir.display()
                )));
            }
        }
        Ok(RunRequest {
            config: self.config.clone(),
            overrides,
            run_dir: self.overrides.run_dir.clone(),
            resume: self.resume.as_deref().map(|r| match r {
                "auto" => Resume::Auto,
                path => Resume::Path(PathBuf::from(path)),
            }),
            member: None,
        })
    }
}

/// The arguments of `relce-gpu train` (`--set`, `--seed`, `--device`, `--run-dir` apply to the pipeline file).
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// The pipeline config; default: the quickstart (`configs/quickstart.toml`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The method whose stages run (overrides `run.method`; default `relce`): ReLCE (COMBO → ReLCE),
    /// Adaptive BC (TD3+BC → Adaptive BC) or PEX (IQL → PEX).
    #[arg(long, value_name = "METHOD")]
    pub method: Option<String>,
    /// Run only this stage (`dataset`, `offline` or `online`); the stages before it must have finished.
    #[arg(long, value_name = "STAGE", value_parser = clap::builder::PossibleValuesParser::new(STAGES))]
    pub stage: Option<String>,
    #[command(flatten)]
    pub overrides: OverrideArgs,
}

impl TrainArgs {
    /// The library's request for these flags.
    pub fn request(&self) -> crate::Result<TrainRequest> {
        let mut overrides = self.overrides.overrides()?;
        if let Some(method) = &self.method {
            crate::pipeline::method(method)?;
            overrides.push(Override::string("run.method", method, format!("--method {method}")));
        }
        if let Some(file) = &self.config {
            require_algo(file, overrides.clone(), "train")?;
        }
        Ok(TrainRequest { config: self.config.clone(), stage: self.stage.clone(), overrides, member: None })
    }
}

/// `--device`'s values, with the help each one shows.
impl ValueEnum for DeviceChoice {
    fn value_variants<'a>() -> &'a [Self] {
        &DeviceChoice::ALL
    }

    fn to_possible_value(&self) -> Option<PossibleValue> {
        let help = match self {
            DeviceChoice::Auto => "A hardware GPU adapter if one exists, else the native CPU backend",
            DeviceChoice::Gpu => "A hardware GPU adapter; an error when only a software adapter exists",
            DeviceChoice::Software => "wgpu's fallback adapter (Vulkan lavapipe): for testing the shaders",
            DeviceChoice::Cpu => "The native CPU backend",
        };
        Some(PossibleValue::new(self.as_str()).help(help))
    }
}
