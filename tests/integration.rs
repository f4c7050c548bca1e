//! The single integration-test binary: each `mod` below is one area of the suite.

// MuJoCo environments: FFI layout, models vs SPEC §2, tasks, perturbations, vectorised stepping, CLI.
mod env;
