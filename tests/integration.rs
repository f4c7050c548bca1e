//! The single integration-test binary: each `mod` below is one area of the suite.

/// Runs (issue 4): configs, run directories, logs, TensorBoard files, checkpoints, resume, signals.
mod runs;
