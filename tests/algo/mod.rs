//! Algorithms: SAC's replay buffer and update program on both backends.

mod sac;
