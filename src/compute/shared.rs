//! One wgpu device shared by the seeds of a group (`Device::group`): each seed's `Device` is a
//! member whose backend ([`MemberBackend`]) keeps its tensors as its instance's copies in the shared
//! backend's buffers (`wgpu_backend.rs`, instances) and compiles its programs over them. The
//! members' runs meet at a barrier: a member's `run` waits until every member still attached has
//! queued a run, and then the last to arrive records all of them, in member order, into one pass
//! and one submission. Neighbouring members that queued the same program (their k-th) run it as
//! one program over their copies, compiled once per such run of members: a kernel the same for each
//! of them is one dispatch over all their copies where its entry is instanced
//! (`Entry::instanced`), else one dispatch per copy (`WgpuBackend::compile_copies`). So E seeds in
//! step cost one submission and about one dispatch per kernel, and a seed's kernels see exactly the
//! inputs they see alone (the same shaders on the same values, at an offset).
//!
//! A member that has not queued a run yet is waited for (it may be stepping its environment); one
//! that drops its device (finished, failed or stopped) leaves the barrier, so the others go on. Every
//! member must create the same tensors in the same order (the seeds of one job do); a mismatch is
//! an error naming both shapes.

use std::collections::HashMap;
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
    /// Per member: its programs' kernels and their index in the backend, by the member's numbering.
    programs: Vec<Vec<(Vec<Kernel>, usize)>>,
    /// The backend's program for (member program k, first member, member count).
    together: HashMap<(usize, usize, usize), usize>,
    /// Per member: the program (its numbering) it waits to run.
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
        let outcome = self.runs().and_then(|programs| self.backend.submit(&programs)).map_err(|e| e.to_string());
        for m in 0..self.queued.len() {
            if self.queued[m].take().is_some() {
                self.outcome[m] = Some(outcome.clone());
            }
        }
        true
    }

    /// The backend programs that run what the members queued: neighbours that queued their k-th
    /// program, with kernel lists of one length, together; any other alone.
    fn runs(&mut self) -> Result<Vec<usize>> {
        let mut programs = Vec::new();
        let mut m = 0;
        while m < self.queued.len() {
            let Some(k) = self.queued[m] else {
                m += 1;
                continue;
            };
            let len = self.programs[m][k].0.len();
            let mut count = 1;
            while self.queued.get(m + count) == Some(&Some(k)) && self.programs[m + count][k].0.len() == len {
                count += 1;
            }
            if count == 1 {
                programs.push(self.programs[m][k].1);
            } else if let Some(&p) = self.together.get(&(k, m, count)) {
                programs.push(p);
            } else {
                let kernels: Vec<&[Kernel]> = (m..m + count).map(|i| self.programs[i][k].0.as_slice()).collect();
                let label = format!("{}×{count}", self.backend.program_label(self.programs[m][k].1));
                let p = self.backend.compile_copies(&label, &kernels, m)?;
                self.together.insert((k, m, count), p);
                programs.push(p);
            }
            m += count;
        }
        Ok(programs)
    }
}

/// One member's view of the shared device: the `Backend` of its seed's `Device`.
pub(crate) struct MemberBackend {
    shared: Arc<Shared>,
    member: usize,
}

/// `count` members of one shared wgpu device (the software adapter when `software`).
pub(crate) fn open(software: bool, count: usize) -> Result<Vec<MemberBackend>> {
    let backend = WgpuBackend::with_instances(software, count)?;
    let state = State {
        backend,
        tensors: Vec::new(),
        attached: vec![true; count],
        programs: vec![Vec::new(); count],
        together: HashMap::new(),
        queued: vec![None; count],
        outcome: vec![None; count],
    };
    let shared = Arc::new(Shared { state: Mutex::new(state), submitted: Condvar::new() });
    Ok((0..count).map(|member| MemberBackend { shared: Arc::clone(&shared), member }).collect())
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
        let mut s = self.state();
        let index = s.backend.compile_for(member, label, kernels)?;
        s.programs[member].push((kernels.to_vec(), index));
        Ok(s.programs[member].len() - 1)
    }

    /// Queues the run, then waits until a submission has taken it (see the module doc).
    fn run(&mut self, program: usize) -> Result<()> {
        let member = self.member;
        let mut s = self.state();
        s.queued[member] = Some(program);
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
