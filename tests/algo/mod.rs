//! Algorithms: SAC's replay buffer and update program on both backends; the dynamics ensemble;
//! COMBO's gradient step; the ReLCE trajectory buffer and context encoder.

mod combo;
mod dynamics;
mod encoder;
mod offline;
mod sac;
mod trajectory;
