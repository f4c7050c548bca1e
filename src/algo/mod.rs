//! Algorithms built on `nn` and `compute`: each one readable top to bottom in its own file.

pub mod bench;
pub mod collect;
pub mod combo;
pub mod dynamics;
pub mod encoder;
pub mod evaluation;
pub mod offline;
pub mod relce;
pub mod residual;
pub mod sac;
pub mod sac_online;
pub mod state;
pub mod termination;
pub mod trajectory;
