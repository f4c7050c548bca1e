//! Layers built from compute ops: parameters with their gradients and Adam moments, linear layers
//! and MLPs over an ensemble dimension, Conv1d stacks, a GRU over sequences, and the optimiser and
//! target-network steps.
//!
//! Backward passes are explicit, per layer, in the style of llm.c, not a tape: every model here is
//! a fixed stack known when the program is recorded, so an explicit backward records exactly the
//! kernels needed, allocates every intermediate once at build time, and reads top to bottom next
//! to the math. A tape would add a graph structure and dynamic allocation for no extra capability.
//! Each layer's forward keeps what its backward needs (its input, output and, for swish, the
//! pre-activation) in an `Activations` struct sized for one batch.

pub mod activations;
pub mod conv;
pub mod gru;
pub mod linear;
pub mod optim;
pub mod param;

pub use activations::{Activations, ParamGrads};
pub use conv::{Conv1d, Conv1dStack};
pub use gru::{Gru, GruActivations};
pub use linear::{Linear, Mlp};
pub use optim::{Adam, record_polyak};
pub use param::{Init, Param};
