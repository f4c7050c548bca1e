//! Adam over a set of parameters with a device-resident step counter (so an update step needs no
//! host write), gradient zeroing, and Polyak averaging of target parameters.

use super::param::{Param, Slots};
use crate::Result;
use crate::compute::{AdamConfig, Device, ProgramBuilder, Tensor};

/// One Adam optimiser: its step counter and the configuration of each parameter it updates.
#[derive(Clone, Debug)]
pub struct Adam {
    /// u32 (1): how many steps were taken; incremented on the device before each update.
    pub step: Tensor,
    entries: Vec<(Param, AdamConfig)>,
}

impl Adam {
    pub fn new(device: &mut Device, name: &str) -> Result<Adam> {
        Ok(Adam { step: device.tensor_u32(&format!("{name}.step"), &[1])?, entries: Vec::new() })
    }

    /// Adds parameters updated with `config` (per-tensor weight decay goes in `config`).
    pub fn add<'a>(&mut self, params: impl IntoIterator<Item = &'a Param>, config: AdamConfig) {
        self.entries.extend(params.into_iter().map(|p| (p.clone(), config)));
    }

    pub fn params(&self) -> impl Iterator<Item = &Param> {
        self.entries.iter().map(|(p, _)| p)
    }

    /// Records one update of every parameter from its `grad`.
    pub fn record_step(&self, b: &mut ProgramBuilder<'_>) -> Result<()> {
        b.increment(self.step)?;
        for (p, config) in &self.entries {
            let Slots { grad, m, v } = p.slots()?;
            b.adam(p.value, grad, m, v, self.step, *config)?;
        }
        Ok(())
    }

    /// Records zeroing of every gradient (needed before accumulating backward passes).
    pub fn record_zero_grad(&self, b: &mut ProgramBuilder<'_>) -> Result<()> {
        for (p, _) in &self.entries {
            b.fill(p.grad()?, 0.0)?;
        }
        Ok(())
    }
}

/// Records `target = (1 − τ)·target + τ·source` for matching parameter lists.
pub fn record_polyak<'a>(
    b: &mut ProgramBuilder<'_>,
    targets: impl IntoIterator<Item = &'a Param>,
    sources: impl IntoIterator<Item = &'a Param>,
    tau: f32,
) -> Result<()> {
    for (t, s) in targets.into_iter().zip(sources) {
        b.polyak(t.value, s.value, tau)?;
    }
    Ok(())
}
