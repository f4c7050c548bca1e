//! relce-gpu: ReLCE (residual learning and context encoding for adaptive offline-to-online RL) and its
//! baselines, with every neural-network op written as a WGSL compute shader (wgpu) and twinned by a native
//! CPU backend.
//!
//! Data flows one way: `cli` → pipeline → algorithms → `nn` layers → `compute` ops → backends.
//! Nothing below `compute` knows about layers, and nothing in `compute` knows about RL.
//! `unsafe` is denied everywhere but in the MuJoCo FFI (`env::ffi`).

#![deny(unsafe_code)]

pub mod algo;
pub mod bench;
pub mod cli;
pub mod compute;
pub mod data;
pub mod env;
pub mod error;
pub mod eval;
pub mod experiment;
pub mod files;
pub mod nn;
pub mod pipeline;
pub mod plot;
pub mod report;
pub mod run;
pub mod toy;

pub use error::{Error, Result};
