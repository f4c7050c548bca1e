//! One wgpu device shared by the seeds of a group (`Device::group`): each seed's `Device` is a
//! member whose backend ([`MemberBackend`]) keeps its tensors as its instance's copies in the shared
//! backend's buffers (`wgpu_backend.rs`, instances) and compiles its programs over them. The
//! members' runs meet at a barrier: a member's `run` waits until every member still attached has
//! queued a run, and then the last to arrive records all of them, in member order, into one pass
//! and one submission. So E seeds cost one submission per step instead of E, and a seed's kernels
//! see exactly the inputs they see alone (the same shaders on the same values, at an offset).
//!
//! A member that has not queued a run yet is waited for (it may be stepping its environment); one
//! that drops its device (finished, failed or stopped) leaves the barrier, so the others go on. Every
//! member must create the same tensors in the same order (the seeds of one job do); a mismatch is
//! an error naming both shapes.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use super::backend::Backend;
use super::device::{BackendInfo, KernelTime, TensorInfo};
use super::kernel::{BufferId, Kernel};
use super::wgpu_backend::WgpuBackend;
use crate::{Error, Result};

/// What the members share.
pub(crate) struct Shared {
    state: Mutex<State>,
    /// Signalled when a submission took the waiting members' runs.
    submitted: Condvar,
}

struct State {
    backend: WgpuBackend,
    /// The tensors created so far (the first member to create the k-th one defines it).
    tensors: Vec<TensorInfo>,
    /// Per member: whether it still holds its device.
    attached: Vec<bool>,
    /// Per member: the program it waits to run.
    queued: Vec<Option<usize>>,
    /// Per member: the outcome of its last queued run, once submitted.
    outcome: Vec<Option<std::result::Result<(), String>>>,
}

impl State {
    /// Submits every queued run once no attached member is still to queue one.
    fn submit_when_all_queued(&mut self) -> bool {
        let ready = self.attached.iter().zip(&self.queued).all(|(&a, q)| !a || q.is_some());
        if !ready || self.queued.iter().all(Option::is_none) {
            return false;
        }
        let members: Vec<usize> = (0..self.queued.len()).filter(|&m| self.queued[m].is_some()).collect();
        let programs: Vec<usize> = members.iter().filter_map(|&m| self.queued[m].take()).collect();
        let outcome = self.backend.submit(&programs).map_err(|e| e.to_string());
        for m in members {
            self.outcome[m] = Some(outcome.clone());
        }
        true
    }
}

/// One member's view of the shared device: the `Backend` of its seed's `Device`.
pub(crate) struct MemberBackend {
    shared: Arc<Shared>,
    member: usize,
    /// This member's program k is the shared backend's program `programs[k]`.
    programs: Vec<usize>,
}

/// `count` members of one shared wgpu device (the software adapter when `software`).
pub(crate) fn open(software: bool, count: usize) -> Result<Vec<MemberBackend>> {
    let backend = WgpuBackend::with_instances(software, count)?;
    let state = State {
        backend,
        tensors: Vec::new(),
        attached: vec![true; count],
        queued: vec![None; count],
        outcome: vec![None; count],
    };
    let shared = Arc::new(Shared { state: Mutex::new(state), submitted: Condvar::new() });
    Ok((0..count).map(|member| MemberBackend { shared: Arc::clone(&shared), member, programs: Vec::new() }).collect())
}

impl MemberBackend {
    fn state(&self) -> MutexGuard<'_, State> {
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Backend for MemberBackend {
    fn info(&self) -> BackendInfo {
        self.state().backend.info()
    }

    fn create(&mut self, id: BufferId, info: &TensorInfo) -> Result<()> {
        let mut s = self.state();
        match s.tensors.get(id as usize) {
            Some(first) if first.shape == info.shape && first.dtype == info.dtype => Ok(()),
            Some(first) => Err(Error::Tensor {
                label: info.label.clone(),
                detail: format!(
                    "the seeds of a group share one device and must create the same tensors, but this seed's \
                     tensor #{id} is {:?} {:?} where another seed's (`{}`) is {:?} {:?}; run the seeds as \
                     separate jobs",
                    info.dtype, info.shape, first.label, first.dtype, first.shape
                ),
            }),
            None => {
                s.backend.create(id, info)?;
                s.tensors.push(info.clone());
                Ok(())
            }
        }
    }

    fn write(&mut self, id: BufferId, offset: usize, words: &[u32]) -> Result<()> {
        let member = self.member;
        self.state().backend.write_to(member, id, offset, words)
    }

    fn read(&mut self, id: BufferId) -> Result<Vec<u32>> {
        let member = self.member;
        self.state().backend.read_from(member, id)
    }

    fn compile(&mut self, label: &str, kernels: &[Kernel], _tensors: &[TensorInfo]) -> Result<usize> {
        let member = self.member;
        let index = self.state().backend.compile_for(member, label, kernels)?;
        self.programs.push(index);
        Ok(self.programs.len() - 1)
    }

    /// Queues the run, then waits until a submission has taken it (see the module doc).
    fn run(&mut self, program: usize) -> Result<()> {
        let (member, index) = (self.member, self.programs[program]);
        let mut s = self.state();
        s.queued[member] = Some(index);
        if s.submit_when_all_queued() {
            self.shared.submitted.notify_all();
        }
        while s.outcome[member].is_none() {
            s = self.shared.submitted.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        s.outcome[member].take().expect("checked above").map_err(Error::Gpu)
    }

    fn sync(&mut self) -> Result<()> {
        self.state().backend.sync()
    }

    fn start_profile(&mut self) -> Result<()> {
        Err(Error::Input("kernel profiles time one seed's device: profile without seeds".into()))
    }

    fn profile(&self) -> Vec<KernelTime> {
        Vec::new()
    }
}

/// Leaving the barrier: the others no longer wait for this member.
impl Drop for MemberBackend {
    fn drop(&mut self) {
        let mut s = self.state();
        s.attached[self.member] = false;
        s.queued[self.member] = None;
        if s.submit_when_all_queued() {
            self.shared.submitted.notify_all();
        }
    }
}
