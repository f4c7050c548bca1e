//! The single integration-test binary: each `mod` below is one area of the suite.

use relce_gpu::compute::DeviceChoice;

/// The wgpu adapter of the suite's cpu-vs-wgpu comparisons: wgpu's fallback adapter (lavapipe), or
/// the hardware GPU with `RELCE_TEST_WGPU=gpu` (how `.ci/gpu-check` runs them on a GPU machine).
pub fn wgpu_choice() -> DeviceChoice {
    match std::env::var("RELCE_TEST_WGPU").as_deref() {
        Ok("gpu") => DeviceChoice::Gpu,
        Ok("software") | Err(_) => DeviceChoice::Software,
        Ok(other) => panic!("RELCE_TEST_WGPU={other:?}: expected \"gpu\" or \"software\""),
    }
}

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

/// Experiments (issue 26): plans of the shipped sweeps, the local executor, `sweep status`.
mod experiment;

/// The Slurm executor's batch scripts (issue 26), run by bash with stand-ins for relce-gpu and scontrol.
mod slurm;

/// The experiment report (`relce-gpu report`): hand-made run trees against hand-computed statistics,
/// the HTML and LaTeX outputs, bad input.
mod report;
