//! The single integration-test binary: each `mod` below is one area of the suite.

/// Compute core: ops vs f64 reference on cpu and the software adapter, layers, determinism, errors.
mod compute;

/// Runs (issue 4): configs, run directories, logs, TensorBoard files, checkpoints, resume, signals.
mod runs;

/// The WGSL shaders and the wgpu backend: naga validation of `shaders/`, params layouts, adapter
/// selection, and a cpu-vs-software comparison of every kernel (a regression guard for the shaders).
mod shaders;

/// Algorithms: SAC's replay buffer and update on both backends.
mod algo;

/// MuJoCo environments: FFI layout, models vs SPEC §2, tasks, perturbations, vectorised stepping, CLI.
mod env;

/// Offline datasets (issue 5): HDF5 round trip, h5py-written D4RL-style files, errors, statistics, `data inspect`.
mod data;

/// Figures: line charts, box plots and panel grids as SVG and PNG, box-plot statistics, errors.
mod plot;
