//! Device state ↔ checkpoints, for every algorithm: parameters (value and Adam moments) as named
//! tensors of the checkpoint, u32 counters (random-stream draws, Adam steps) as plain numbers of the
//! job's JSON state. Restoring checks every shape against the network being restored into.

use crate::Result;
use crate::compute::{Device, Tensor};
use crate::nn::Param;
use crate::run::{Checkpoint, Snapshot};

/// Adds each parameter's value, and a trained one's Adam moments as `<name>.adam_m` / `<name>.adam_v`.
pub fn save_params<'a>(
    device: &mut Device,
    snapshot: &mut Snapshot,
    params: impl IntoIterator<Item = &'a Param>,
) -> Result<()> {
    for p in params {
        for (suffix, t) in moments(p) {
            snapshot.tensor(format!("{}{suffix}", p.name), &p.shape, &device.read(t)?);
        }
    }
    Ok(())
}

/// Writes what [`save_params`] saved back into `params` (same names and shapes).
pub fn load_params<'a>(
    device: &mut Device,
    ckpt: &Checkpoint,
    params: impl IntoIterator<Item = &'a Param>,
) -> Result<()> {
    for p in params {
        for (suffix, t) in moments(p) {
            device.write(t, ckpt.tensor(&format!("{}{suffix}", p.name), &p.shape)?)?;
        }
    }
    Ok(())
}

/// The value, then a trained parameter's Adam moments.
fn moments(p: &Param) -> Vec<(&'static str, Tensor)> {
    let mut tensors = vec![("", p.value)];
    tensors.extend(p.slots.iter().flat_map(|s| [(".adam_m", s.m), (".adam_v", s.v)]));
    tensors
}

/// The first element of each u32 counter tensor.
pub fn read_counters(device: &mut Device, counters: &[Tensor]) -> Result<Vec<u32>> {
    counters.iter().map(|&t| device.read_u32(t).map(|v| v[0])).collect()
}

/// Sets each u32 counter tensor to its saved value.
pub fn write_counters(device: &mut Device, counters: &[Tensor], values: &[u32]) -> Result<()> {
    if counters.len() != values.len() {
        return Err(crate::Error::Input(format!(
            "checkpoint holds {} counters, the agent has {}",
            values.len(),
            counters.len()
        )));
    }
    for (&t, &v) in counters.iter().zip(values) {
        device.write_u32(t, &[v])?;
    }
    Ok(())
}
