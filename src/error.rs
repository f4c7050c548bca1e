//! The library's error type. Every variant says what was wrong, where (op, tensor labels, shapes, file,
//! key) and, where it helps, what to do. The CLI maps `Interrupted` and `Diverged` to their own exit
//! codes (see `cli::exit_code_for`) and everything else to exit code 2 (bad input or an unusable
//! machine); panics are reserved for broken internal invariants.

use std::path::PathBuf;

use thiserror::Error as ThisError;

/// Errors of the compute core and of everything built on it.
#[derive(Debug, ThisError)]
pub enum Error {
    /// An op was given tensors whose shapes or dtypes do not fit together.
    #[error("op `{op}`: {detail}")]
    Shape {
        /// The op (and the program it was recorded into), e.g. `sac.update/linear_forward`.
        op: String,
        /// Which tensors (by label), which shapes, and what was expected.
        detail: String,
    },
    /// The requested compute device cannot be used on this machine.
    #[error("device: {0}")]
    Device(String),
    /// wgpu reported a validation or runtime failure.
    #[error("wgpu: {0}")]
    Gpu(String),
    /// A host-side read or write did not match a tensor.
    #[error("tensor `{label}`: {detail}")]
    Tensor {
        /// The tensor's label.
        label: String,
        /// What did not match.
        detail: String,
    },
    /// A user-supplied value (flag, config entry) is invalid.
    #[error("{0}")]
    Input(String),
    /// A config file or a command-line override is malformed or breaks a rule.
    #[error("{}", config_message(file, *line, key, detail))]
    Config {
        /// The config file (also for errors in `--set` overrides, which `detail` then names).
        file: PathBuf,
        /// 1-based line in `file`, when the key or value is written there.
        line: Option<usize>,
        /// The dotted key, e.g. `run.keep_last`.
        key: String,
        /// What is wrong and what was expected (with a "did you mean" for a typo).
        detail: String,
    },
    /// Reading or writing a file or directory of a run failed.
    #[error("{action} `{}`: {cause}", path.display())]
    Io {
        /// What was being done, e.g. "writing", "creating directory".
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The operating system's error, already in the message (not a `source`, so error chains
        /// do not print it twice).
        cause: std::io::Error,
    },
    /// A run directory cannot be used as asked (exists without `--resume`, holds another run, ...).
    #[error("run directory `{}`: {detail}", path.display())]
    RunDir {
        /// The run directory.
        path: PathBuf,
        /// What is wrong and what to do.
        detail: String,
    },
    /// A checkpoint is missing, incomplete, of another format version or does not fit the job.
    #[error("checkpoint `{}`: {detail}", path.display())]
    Checkpoint {
        /// The checkpoint directory or file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// A run stopped on SIGINT/SIGTERM/SIGUSR1 after writing a checkpoint (exit code 3).
    #[error(
        "interrupted by {signal} at step {step}; checkpoint written to `{}` (continue with `--resume auto`)",
        checkpoint.display()
    )]
    Interrupted {
        /// The signal's name, e.g. `SIGTERM`.
        signal: String,
        /// The global step the checkpoint holds.
        step: u64,
        /// The checkpoint directory.
        checkpoint: PathBuf,
    },
    /// A stop signal arrived in a phase that cannot checkpoint mid-way (a dataset rollout, dynamics
    /// training, an evaluation, an unfinished episode): the job stops at once, writing nothing (exit
    /// code 3), and a resume continues from the last checkpoint, redoing the phase.
    #[error(
        "interrupted by {signal} during {phase}, which cannot checkpoint mid-way; {}",
        match last_checkpoint {
            Some(p) => format!("`--resume auto` continues from the last checkpoint, `{}`", p.display()),
            None => "no checkpoint was written yet, so a resume starts over".to_string(),
        }
    )]
    Stopped {
        /// The signal's name, e.g. `SIGTERM`.
        signal: String,
        /// What the job was doing, e.g. `dynamics training (epoch 3)`.
        phase: String,
        /// The run's newest checkpoint (filled in by `Run::stopped`).
        last_checkpoint: Option<PathBuf>,
    },
    /// A loss or parameter became NaN or infinite (exit code 4); the last good checkpoint is kept.
    #[error(
        "`{metric}` is {value} at step {step}; stopped without checkpointing. Last good checkpoint: {}",
        last_good.as_ref().map(|p| format!("`{}`", p.display())).unwrap_or_else(|| "none".to_string())
    )]
    Diverged {
        /// The metric or tensor name, e.g. `losses/critic` or `actor.l0.weight`.
        metric: String,
        /// The global step at which it was seen.
        step: u64,
        /// The offending value (NaN, inf or -inf).
        value: f64,
        /// The newest complete checkpoint, if any.
        last_good: Option<PathBuf>,
    },
    /// Some seeds of a group did not finish (the others did); each failed seed's error, in seed order.
    /// The exit code is the most serious of theirs: bad input (2), then divergence (4), then a stop (3).
    #[error(
        "{} of {group} did not finish:\n{}\n{retry}",
        failures.len(),
        failures.iter().map(|(name, e)| format!("  {name}: {e}")).collect::<Vec<_>>().join("\n")
    )]
    Seeds {
        /// What the seeds are, e.g. `the group in runs/g`.
        group: String,
        /// Each failed seed (`seed 3`, `stage 12`) and its error.
        failures: Vec<(String, Error)>,
        /// How to continue them.
        retry: String,
    },

    // === Environments (src/env) ===
    /// An MJCF model file is missing, unreadable or does not compile (MuJoCo's message included).
    #[error("model {}: {detail}", path.display())]
    Model {
        /// The MJCF file (or the name of an in-memory MJCF text).
        path: std::path::PathBuf,
        /// What went wrong, with MuJoCo's own error text where it gave one.
        detail: String,
    },
    /// An environment was asked something it cannot do: unknown task, wrong action size, NaN action,
    /// a perturbation the task does not define.
    #[error("env `{task}`: {detail}")]
    Env {
        /// The task name as given (e.g. `hopper`).
        task: String,
        /// What was wrong, with the episode step where it applies.
        detail: String,
    },
    /// The MuJoCo library itself is unusable (wrong version, allocation failure).
    #[error("mujoco: {0}")]
    Mujoco(String),

    // === Datasets (src/data) ===
    /// A dataset file cannot be opened (not HDF5, truncated, corrupt) or a key is missing, has the
    /// wrong dtype or unreadable or invalid values.
    #[error("dataset `{}`: {}{detail}", path.display(), if key.is_empty() { String::new() } else { format!("key `{key}` ") })]
    Dataset {
        /// The HDF5 file.
        path: PathBuf,
        /// The key inside the file (e.g. `terminals`, `infos/qpos`); empty for the file as a whole.
        key: String,
        /// What is wrong, with the dtype or shape found and what was expected.
        detail: String,
    },
    /// A key of a dataset file has a shape other than the schema's or the task's.
    #[error(
        "dataset `{}`: key `{key}` has shape {}, expected {expected} (is this a D4RL v2 file of that task?)",
        path.display(), fmt_shape(got)
    )]
    DatasetShape {
        /// The HDF5 file.
        path: PathBuf,
        /// The key inside the file.
        key: String,
        /// The shape found.
        got: Vec<usize>,
        /// The shape expected, e.g. `(1000, 11) (hopper: obs_dim 11)`.
        expected: String,
    },
}

fn config_message(file: &std::path::Path, line: Option<usize>, key: &str, detail: &str) -> String {
    let line = line.map(|l| format!(":{l}")).unwrap_or_default();
    if key.is_empty() {
        format!("{}{line}: {detail}", file.display())
    } else {
        format!("{}{line}: `{key}`: {detail}", file.display())
    }
}

impl Error {
    /// An `Io` error for `path`.
    pub fn io(action: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { action, path: path.into(), cause: source }
    }
}

/// Result with the library's error type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// `(1000, 11)`-style text of a shape.
pub fn fmt_shape(shape: &[usize]) -> String {
    match shape {
        [n] => format!("({n},)"),
        _ => format!("({})", shape.iter().map(usize::to_string).collect::<Vec<_>>().join(", ")),
    }
}
