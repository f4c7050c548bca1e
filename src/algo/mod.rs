//! Algorithms built on `nn` and `compute`: each one readable top to bottom in its own file.

pub mod bench;
pub mod combo;
pub mod sac;
pub mod sac_online;
