//! Algorithms: SAC's replay buffer and update program on both backends; the dynamics ensemble;
//! COMBO's gradient step.

mod combo;
mod dynamics;
mod offline;
mod sac;
