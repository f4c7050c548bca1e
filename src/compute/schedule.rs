//! The CPU backend's second thread at the level of a program: `plan_fork` finds a point after which
//! a program's kernels fall into two groups that share no buffer either of them writes, so the two
//! groups can run side by side in any interleaving and give the same values as the program's order
//! (ReLCE's step: the encoder's update beside the residual SAC update, both after the latents).
//! Which buffers a kernel reads and writes comes from its shader bindings (`shaders::lower`), the
//! one list the wgpu backend binds by.

use super::kernel::{BufferId, Kernel};
use super::shaders::{self, Access, Slot, Tuning};

/// The tail of a program from `start` on, split into two groups (kernel indices in program order):
/// `main` stays on the calling thread, `side` runs on the other. Of the buffers the side group
/// touches, `moved` are those no main kernel touches and `copied` those both groups only read.
#[derive(Debug, Clone, PartialEq)]
pub struct Fork {
    pub start: usize,
    pub main: Vec<usize>,
    pub side: Vec<usize>,
    pub moved: Vec<BufferId>,
    pub copied: Vec<BufferId>,
}

/// A fork only pays when it saves at least this share of the program's estimated work (moving the
/// buffers and waking the other thread cost a few microseconds).
const MIN_SAVING: f64 = 0.1;

/// An elementwise value costs about as much as this many multiply-adds of a large product
/// (CI machine: 0.6 ns per value of an activation backward, 0.02 ns per multiply-add of 256³).
const VALUE_COST: f64 = 25.0;

/// The buffers a kernel touches and whether it writes each (a written buffer may also be read).
fn buffer_access(kernel: &Kernel) -> Vec<(BufferId, bool)> {
    let launch = shaders::lower(kernel, &Tuning::software());
    let mut access = Vec::new();
    for (slot, mode) in launch.slots.iter().zip(launch.entry.spec().bindings) {
        if let Slot::Tensor(id) = *slot {
            note(&mut access, id, matches!(mode, Access::ReadWrite));
        }
    }
    access
}

/// Adds a buffer to a list of (buffer, written), once per buffer.
fn note(access: &mut Vec<(BufferId, bool)>, id: BufferId, writes: bool) {
    match access.iter_mut().find(|(b, _)| *b == id) {
        Some((_, w)) => *w |= writes,
        None => access.push((id, writes)),
    }
}

/// Estimated work of a kernel: its multiply-adds plus `VALUE_COST` per value of the buffers it
/// touches (an overestimate for kernels that touch part of a buffer; only the balance matters).
fn work(access: &[(BufferId, bool)], len: &impl Fn(BufferId) -> usize, macs: usize) -> f64 {
    let values: usize = access.iter().map(|&(id, _)| len(id)).sum();
    macs as f64 + VALUE_COST * values as f64
}

/// The fork with the smallest estimated makespan (serial head + the larger group), if it saves at
/// least `MIN_SAVING` of the program's work and at least `min_saved` multiply-adds' worth (what
/// waking the other thread costs the backend). `len(buffer)` is a buffer's length in values and
/// `macs(kernel)` the backend's multiply-add count of a kernel's largest product. Quadratic in the
/// program's length (every start is tried), which is fine for the few hundred kernels of an update.
pub fn plan_fork(
    kernels: &[Kernel],
    len: impl Fn(BufferId) -> usize,
    macs: impl Fn(&Kernel) -> usize,
    min_saved: f64,
) -> Option<Fork> {
    let access: Vec<_> = kernels.iter().map(buffer_access).collect();
    let costs: Vec<f64> = kernels.iter().zip(&access).map(|(k, a)| work(a, &len, macs(k))).collect();
    let total: f64 = costs.iter().sum();
    let mut best: Option<(f64, usize, Vec<usize>)> = None;
    let mut head = 0.0;
    for start in 0..kernels.len() {
        let groups = components(&access[start..]);
        let (span, side) = balance(&groups, &costs[start..]);
        let makespan = head + span;
        if makespan <= (total * (1.0 - MIN_SAVING)).min(total - min_saved)
            && best.as_ref().is_none_or(|(m, _, _)| makespan < *m)
        {
            best = Some((makespan, start, side.into_iter().map(|i| i + start).collect()));
        }
        head += costs[start];
    }
    let (_, start, side) = best?;
    let main: Vec<usize> = (start..kernels.len()).filter(|i| !side.contains(i)).collect();
    let touched = |group: &[usize]| {
        let mut ids = Vec::new();
        group.iter().flat_map(|&k| &access[k]).for_each(|&(id, w)| note(&mut ids, id, w));
        ids
    };
    let main_ids = touched(&main);
    let (mut moved, mut copied) = (Vec::new(), Vec::new());
    for (id, _) in touched(&side) {
        if main_ids.iter().any(|(b, _)| *b == id) { copied.push(id) } else { moved.push(id) }
    }
    Some(Fork { start, main, side, moved, copied })
}

/// Groups of kernels (indices into `access`) that must keep their relative order: two kernels are
/// in one group when they touch a buffer that some kernel of the slice writes.
fn components(access: &[Vec<(BufferId, bool)>]) -> Vec<Vec<usize>> {
    let mut parent: Vec<usize> = (0..access.len()).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let written: std::collections::HashSet<BufferId> =
        access.iter().flatten().filter(|(_, w)| *w).map(|&(id, _)| id).collect();
    let mut first: std::collections::HashMap<BufferId, usize> = std::collections::HashMap::new();
    for (k, a) in access.iter().enumerate() {
        for &(id, _) in a.iter().filter(|(id, _)| written.contains(id)) {
            let other = *first.entry(id).or_insert(k);
            let (x, y) = (root(&mut parent, k), root(&mut parent, other));
            parent[x] = y;
        }
    }
    let mut groups: std::collections::BTreeMap<usize, Vec<usize>> = std::collections::BTreeMap::new();
    for k in 0..access.len() {
        let r = root(&mut parent, k);
        groups.entry(r).or_default().push(k);
    }
    groups.into_values().collect()
}

/// Two bins by cost, largest group first into the lighter bin: the larger bin's cost and the
/// members of the bin that does not hold the first kernel (the side group), sorted.
fn balance(groups: &[Vec<usize>], costs: &[f64]) -> (f64, Vec<usize>) {
    let cost = |g: &[usize]| g.iter().map(|&k| costs[k]).sum::<f64>();
    let mut order: Vec<(f64, &Vec<usize>)> = groups.iter().map(|g| (cost(g), g)).collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut bins, mut members) = ([0.0f64; 2], [Vec::new(), Vec::new()]);
    for (c, g) in order {
        let bin = if bins[0] <= bins[1] { 0 } else { 1 };
        bins[bin] += c;
        members[bin].extend_from_slice(g);
    }
    let side = if members[0].contains(&0) { 1 } else { 0 };
    let mut side_members = std::mem::take(&mut members[side]);
    side_members.sort_unstable();
    (bins[0].max(bins[1]), side_members)
}
