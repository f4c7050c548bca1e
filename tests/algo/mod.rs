//! Algorithms: SAC's replay buffer and update program on both backends; the dynamics ensemble.

mod dynamics;
mod sac;
