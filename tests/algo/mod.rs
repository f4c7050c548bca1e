//! Algorithms: SAC's replay buffer and update program on both backends; the dynamics ensemble;
//! COMBO's gradient step; the ReLCE trajectory buffer.

mod combo;
mod dynamics;
mod offline;
mod sac;
mod trajectory;
