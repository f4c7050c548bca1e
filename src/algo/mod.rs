//! Algorithms built on `nn` and `compute`: one folder per method, its update and its job readable top
//! to bottom there (`sac/`, `combo/`, `relce/`), and beside them what the methods share: replay
//! buffers (`replay`), evaluation episodes (`evaluation`), device-state checkpointing (`state`) and
//! dataset collection (`collect`).

pub mod collect;
pub mod combo;
pub mod evaluation;
pub mod relce;
pub mod replay;
pub mod sac;
pub mod state;
