//! The compute core: every op against the f64 reference on both backends, nn layer stacks,
//! determinism, and error paths.

mod errors;
mod gru;
mod layers;
mod ops;
mod reference;
mod shared;
mod threads;
pub mod util;
