//! Algorithms: SAC's replay buffer and update program on both backends; COMBO's gradient step.

mod combo;
mod sac;
