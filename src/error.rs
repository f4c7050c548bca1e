//! The library's error type. Every variant says what was wrong, where (op, tensor labels, shapes, file,
//! key) and, where it helps, what to do. The CLI maps all of them to exit code 2 (bad input or an
//! unusable machine); panics are reserved for broken internal invariants.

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
}

/// Result with the library's error type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
