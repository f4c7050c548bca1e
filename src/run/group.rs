//! Seed groups: `run.seeds = [0, 1, 2]` (`--seeds 0..3`) trains the seeds of one job together, in
//! this process. Each seed is a run of its own, exactly the run that `run.seed = e` is alone (the same
//! `config.toml`, logs, `eval.csv`, checkpoints and `best/`, bit for bit on the same backend), in
//! `<group>/s<e>/`; `<group>/group.json` ([`GroupFile`]) names the group's runs and, once they end,
//! how each ended. The group directory is `run.run_dir`, or `<runs_root>/<task>__<algo>__g<seeds>__<time>`.
//!
//! How the seeds share the machine: each seed runs its job on a thread of its own, whose rayon pool
//! (the cpu backend's second thread) has `cores / E` threads, at least one; at most `min(E, cores)`
//! seeds compute at once ([`Slots`]), each handing its slot on at a step boundary once it has held
//! it for [`TURN`], so the seeds advance together. A run's values do not depend on its thread count
//! (the cpu backend splits work by shape only; the group tests check it). On wgpu (`gpu`,
//! `software`) the seeds share one device instead (`Device::group`, `compute/shared.rs`): each
//! seed's run of a program waits for the other seeds' runs, and all of them go to the GPU in one
//! submission (a kernel the same for neighbouring seeds in step one dispatch over their copies), so
//! every seed computes at once and none holds a slot.
//!
//! Ending: a seed that fails (divergence, bad input) stops with its own message and checkpoint, as
//! it would alone, while the others go on; the group then ends with [`Error::Seeds`] naming each
//! failed seed. A stop signal stops every seed at its next step boundary, each writing its
//! checkpoint. A resume (`--resume auto`, or `--resume <group dir>`) continues every seed from its
//! own newest checkpoint (a seed that had none starts over), which is exactly where the seed alone
//! would continue: a resumed group equals the uninterrupted one.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::config::{self, ConfigSource, Override, RunSection};
use super::{Resume, RunRequest};
use crate::compute::Device;
use crate::error::{Error, Result};
use crate::files::write_atomic;

/// The group directory's listing of its runs.
pub const GROUP_FILE: &str = "group.json";

/// How long a seed computes before it lets a waiting seed in (at its next step boundary).
pub const TURN: Duration = Duration::from_millis(20);

/// `group.json`: what the group runs and how each of its runs ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupFile {
    pub task: String,
    pub algo: String,
    pub seeds: Vec<u64>,
    /// The config file the group was started with (absolute path).
    pub config: PathBuf,
    /// The overrides it was started with, in order (`key`, `value`), besides each seed's own.
    pub overrides: Vec<(String, String)>,
    pub members: Vec<MemberRecord>,
}

/// One run of a group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MemberRecord {
    pub seed: u64,
    /// The run directory, relative to the group directory.
    pub dir: PathBuf,
    /// `running`, `finished`, `interrupted`, `diverged` or `failed`.
    pub status: String,
    /// The error a run that did not finish ended with.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub message: String,
}

/// At most `count` seeds compute at once; the others wait in order of arrival.
#[derive(Debug)]
pub struct Slots {
    state: Mutex<SlotState>,
    turn: Condvar,
}

#[derive(Debug)]
struct SlotState {
    free: usize,
    next_ticket: u64,
    /// Tickets of the waiting seeds, oldest first.
    waiting: std::collections::VecDeque<u64>,
}

impl Slots {
    pub fn new(count: usize) -> Self {
        let state = SlotState { free: count.max(1), next_ticket: 0, waiting: Default::default() };
        Slots { state: Mutex::new(state), turn: Condvar::new() }
    }

    /// Waits for a free slot, after every seed that asked before.
    pub fn acquire(&self) {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let ticket = s.next_ticket;
        s.next_ticket += 1;
        s.waiting.push_back(ticket);
        while !(s.free > 0 && s.waiting.front() == Some(&ticket)) {
            s = self.turn.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        s.waiting.pop_front();
        s.free -= 1;
        self.turn.notify_all();
    }

    pub fn release(&self) {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        s.free += 1;
        self.turn.notify_all();
    }

    /// Lets a waiting seed in, if one waits, and queues behind it.
    fn hand_on(&self) {
        let waits = !self.state.lock().unwrap_or_else(|e| e.into_inner()).waiting.is_empty();
        if waits {
            self.release();
            self.acquire();
        }
    }
}

/// Holds a slot until dropped (a seed's job that returns or panics frees it).
struct SlotGuard<'a>(&'a Slots);

impl Drop for SlotGuard<'_> {
    fn drop(&mut self) {
        self.0.release();
    }
}

/// What a run of a group knows of it: its name on the console, the slots it shares and the device
/// the group opened for it.
#[derive(Debug, Clone)]
pub struct Member {
    /// `s<seed>`: the prefix of the run's console lines.
    pub label: String,
    slots: Arc<Slots>,
    device: Arc<Mutex<Option<Device>>>,
}

impl Member {
    /// The device the group opened for this seed (`Device::group`), the first time it is asked for;
    /// `None` when the seed opens its own.
    pub fn take_device(&self) -> Option<Device> {
        self.device.lock().unwrap_or_else(|e| e.into_inner()).take()
    }

    /// At a step boundary: hands the slot on if it was held for [`TURN`] since `since` (then reset).
    pub(crate) fn step_boundary(&self, since: &mut Instant) {
        if since.elapsed() >= TURN {
            self.slots.hand_on();
            *since = Instant::now();
        }
    }
}

/// A job's entry point (`algo::relce::run`, …).
pub type Job = fn(&RunRequest) -> Result<()>;

/// `[run]` alone, of a config with any other sections.
#[derive(Deserialize)]
struct RunOnly {
    run: RunSection,
}

/// Runs `request` with `job`: as one run, or, when the config lists `run.seeds` (or `--resume` names a
/// group directory), as a group of one run per seed.
pub fn run(request: &RunRequest, job: Job) -> Result<()> {
    run_with(request, job, |_| Vec::new())
}

/// [`run`], where each seed's run also gets `own(run directory)`'s overrides: for a job that writes
/// files outside its run directory, which would otherwise be every seed's same file (`collect`'s
/// datasets in `run.data_dir`).
pub fn run_with(request: &RunRequest, job: Job, own: impl Fn(&Path) -> Vec<Override> + Sync) -> Result<()> {
    // `--resume <group dir>`, or `--resume auto --run-dir <group dir>` without a config.
    let named = match (&request.resume, &request.run_dir) {
        (Some(Resume::Path(p)), _) => Some(p),
        (Some(Resume::Auto), Some(d)) if request.config.is_none() => Some(d),
        _ => None,
    };
    let resumed_group = match named {
        Some(p) if p.join(GROUP_FILE).is_file() => Some((p.clone(), read_group(p)?)),
        _ => None,
    };
    let (config, mut overrides) = match &resumed_group {
        Some((_, g)) => {
            let mut overrides: Vec<Override> = g
                .overrides
                .iter()
                .map(|(k, v)| Override { key: k.clone(), value: v.clone(), origin: format!("the group's `{k}`") })
                .collect();
            overrides.extend(request.overrides.iter().cloned());
            (request.config.clone().unwrap_or_else(|| g.config.clone()), overrides)
        }
        None => match &request.config {
            Some(c) => (c.clone(), request.overrides.clone()),
            None => return job(request),
        },
    };
    let mut src = ConfigSource::read(&config)?;
    src.overrides = overrides.clone();
    let section = config::resolve_plain::<RunOnly>(&src)?.run;
    if section.seeds.is_empty() {
        return match resumed_group {
            Some((dir, _)) => Err(Error::RunDir {
                path: dir,
                detail: "holds a group of seeds, but its config lists no `run.seeds`".into(),
            }),
            None => job(request),
        };
    }
    let seeds = section.seeds.clone();
    if !distinct(&seeds) {
        return Err(Error::Input(format!("run.seeds: expected distinct seeds, got {seeds:?}")));
    }
    let root = match &resumed_group {
        Some((dir, _)) => dir.clone(),
        None => super::choose_dir(&section, &seeds_tag(&section.seeds), request.resume.as_ref())?,
    };
    let config = std::path::absolute(&config).map_err(|e| Error::io("resolving", &config, e))?;
    let mut file = GroupFile {
        task: section.task.clone(),
        algo: section.algo.clone(),
        seeds: seeds.clone(),
        config: config.clone(),
        overrides: overrides
            .iter()
            .filter(|o| o.key != "run.run_dir")
            .map(|o| (o.key.clone(), o.value.clone()))
            .collect(),
        members: seeds
            .iter()
            .map(|&s| MemberRecord { seed: s, dir: member_dir(s), status: "running".into(), message: String::new() })
            .collect(),
    };
    check_existing(&root, &file, request.resume.is_some())?;
    let devices = Device::group(section.device, seeds.len())?;
    let created = !root.exists();
    std::fs::create_dir_all(&root).map_err(|e| Error::io("creating directory", &root, e))?;
    write_group(&root, &file)?;
    overrides.retain(|o| o.key != "run.run_dir");
    let shared = if devices.iter().any(Device::is_shared) { ", sharing one device" } else { "" };
    eprintln!("group of {} seeds {seeds:?} in {}{shared}", seeds.len(), root.display());

    let resume = request.resume.as_ref().map(|_| Resume::Auto);
    let requests: Vec<RunRequest> = seeds
        .iter()
        .map(|&seed| {
            let mut member_overrides = overrides.clone();
            let dir = root.join(member_dir(seed));
            member_overrides.extend([
                Override { key: "run.seeds".into(), value: "[]".into(), origin: "the group".into() },
                Override { key: "run.seed".into(), value: seed.to_string(), origin: "the group".into() },
                Override::string("run.run_dir", &dir.to_string_lossy(), "the group".into()),
            ]);
            member_overrides.extend(own(&dir));
            RunRequest {
                config: Some(config.clone()),
                overrides: member_overrides,
                run_dir: Some(dir),
                resume: resume.clone(),
                member: None,
            }
        })
        .collect();
    let labels: Vec<String> = seeds.iter().map(|s| format!("s{s}")).collect();
    let results = run_concurrently(&labels, devices, |i, member| {
        job(&RunRequest { member: Some(member.clone()), ..requests[i].clone() })
    });

    // No seed got as far as its run directory (a config error): the group leaves nothing behind.
    let started = seeds.iter().any(|&s| root.join(member_dir(s)).exists());
    if created && !started {
        let _ = std::fs::remove_file(root.join(GROUP_FILE));
        let _ = std::fs::remove_dir(&root);
    }
    for (member, result) in file.members.iter_mut().zip(&results) {
        let (status, message) = match result {
            Ok(()) => ("finished", String::new()),
            Err(e @ (Error::Interrupted { .. } | Error::Stopped { .. })) => ("interrupted", e.to_string()),
            Err(e @ Error::Diverged { .. }) => ("diverged", e.to_string()),
            Err(e) => ("failed", e.to_string()),
        };
        member.status = status.into();
        member.message = message;
    }
    if started || !created {
        write_group(&root, &file)?;
    }
    let names = seeds.iter().map(|s| format!("seed {s}"));
    let retry = format!(
        "once what stopped them is fixed, `--resume {}` continues every seed from its newest checkpoint",
        root.display()
    );
    all_finished(names, results, format!("the group in {}", root.display()), retry)?;
    eprintln!("group finished: {} runs in {}", seeds.len(), root.display());
    Ok(())
}

/// `Ok` when every one of a group's `results` is, else [`Error::Seeds`] naming each that failed by
/// its name (`seed 3`), what the group is and how to continue it; when every one failed with the
/// same message (a config error), that error alone.
pub fn all_finished(
    names: impl IntoIterator<Item = String>,
    results: Vec<Result<()>>,
    group: String,
    retry: String,
) -> Result<()> {
    let count = results.len();
    let mut failures: Vec<(String, Error)> =
        names.into_iter().zip(results).filter_map(|(name, r)| r.err().map(|e| (name, e))).collect();
    let Some(first) = failures.first().map(|(_, e)| e.to_string()) else {
        return Ok(());
    };
    if failures.len() == count && failures.iter().all(|(_, e)| e.to_string() == first) {
        return Err(failures.swap_remove(0).1);
    }
    Err(Error::Seeds { group, failures, retry })
}

/// Runs `work(i, member)` for every label `i` on a thread of its own, as a group runs its seeds: each
/// on a rayon pool of `cores / n` threads (at least one), at most `min(n, cores)` computing at once
/// (each holds a slot, handed on at its step boundaries, see [`Member`]). `devices` (none, or one
/// per label) are handed to the members (`Member::take_device`); members of a shared device all
/// compute at once, since each of their runs waits for the others'. The results come in order; a
/// worker that panics gives an error naming its label.
pub fn run_concurrently<T: Send>(
    labels: &[String],
    devices: Vec<Device>,
    work: impl Fn(usize, &Member) -> Result<T> + Sync,
) -> Vec<Result<T>> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let n = labels.len().max(1);
    let shared = devices.iter().any(Device::is_shared);
    let slots = Arc::new(Slots::new(if shared { n } else { n.min(cores) }));
    let threads = (cores / n).max(1);
    let mut devices = devices.into_iter();
    let work = &work;
    std::thread::scope(|scope| {
        let handles: Vec<_> = labels
            .iter()
            .enumerate()
            .map(|(i, label)| {
                let device = Arc::new(Mutex::new(devices.next()));
                let member = Member { label: label.clone(), slots: Arc::clone(&slots), device };
                scope.spawn(move || {
                    let name = member.label.clone();
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .thread_name(move |t| format!("{name}-{t}"))
                        .build()
                        .map_err(|e| Error::Input(format!("{}: cannot start its threads: {e}", member.label)))?;
                    member.slots.acquire();
                    let _slot = SlotGuard(&member.slots);
                    pool.install(|| work(i, &member))
                })
            })
            .collect();
        handles
            .into_iter()
            .zip(labels)
            .map(|(h, label)| h.join().unwrap_or_else(|_| Err(Error::Input(format!("{label}: its work panicked")))))
            .collect()
    })
}

/// A seed's run directory in its group directory.
pub fn member_dir(seed: u64) -> PathBuf {
    PathBuf::from(format!("s{seed}"))
}

/// Whether no seed is listed twice.
pub fn distinct(seeds: &[u64]) -> bool {
    let mut sorted = seeds.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    sorted.len() == seeds.len()
}

/// The seeds in a directory name: `0-9` for a run of consecutive seeds, else `3_5_8`.
fn seeds_tag(seeds: &[u64]) -> String {
    let consecutive = seeds.windows(2).all(|w| w[1] == w[0] + 1);
    match (consecutive, seeds) {
        (true, [first, .., last]) => format!("g{first}-{last}"),
        _ => format!("g{}", seeds.iter().map(u64::to_string).collect::<Vec<_>>().join("_")),
    }
}

/// Refuses a directory whose `group.json` is another group's, or (without `--resume`) any group's.
fn check_existing(root: &Path, file: &GroupFile, resume: bool) -> Result<()> {
    if !root.join(GROUP_FILE).is_file() {
        return Ok(());
    }
    let old = read_group(root)?;
    let refuse = |detail: String| Err(Error::RunDir { path: root.to_path_buf(), detail });
    if (&old.task, &old.algo, &old.seeds) != (&file.task, &file.algo, &file.seeds) {
        return refuse(format!(
            "holds the group of {} {} seeds {:?}, not of {} {} seeds {:?}; choose another --run-dir",
            old.task, old.algo, old.seeds, file.task, file.algo, file.seeds
        ));
    }
    if !resume {
        return refuse(
            "holds this group already; pass `--resume auto` to continue it, or choose another --run-dir".into(),
        );
    }
    Ok(())
}

/// Reads `<dir>/group.json`.
pub fn read_group(dir: &Path) -> Result<GroupFile> {
    let path = dir.join(GROUP_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io("reading", &path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Input(format!("{}: not a group file ({e})", path.display())))
}

fn write_group(dir: &Path, file: &GroupFile) -> Result<()> {
    write_atomic(&dir.join(GROUP_FILE), serde_json::to_string_pretty(file).expect("group file serialises"))
}

/// Parses `--seeds`: ranges `0..10` (end excluded) or `0..=9`, single seeds, comma-separated.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let bad = |part: &str| {
        Error::Input(format!(
            "--seeds {text}: `{part}` is not a seed or a range (expected e.g. `0..10`, `0..=9`, `1,4,7`)"
        ))
    };
    let mut seeds = Vec::new();
    for part in text.split(',').map(str::trim) {
        let number = |s: &str| s.trim().parse::<u64>().map_err(|_| bad(part));
        if let Some((a, b)) = part.split_once("..=") {
            seeds.extend(number(a)?..=number(b)?);
        } else if let Some((a, b)) = part.split_once("..") {
            seeds.extend(number(a)?..number(b)?);
        } else {
            seeds.push(number(part)?);
        }
    }
    if seeds.is_empty() || !distinct(&seeds) || seeds.len() > 1024 {
        return Err(Error::Input(format!("--seeds {text}: expected 1 to 1024 distinct seeds")));
    }
    Ok(seeds)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_parse_and_name_their_group() {
        assert_eq!(parse_seeds("0..3").unwrap(), vec![0, 1, 2]);
        assert_eq!(parse_seeds("0..=2,7").unwrap(), vec![0, 1, 2, 7]);
        assert!(parse_seeds("3..3").is_err());
        assert!(parse_seeds("1,1").is_err());
        assert!(parse_seeds("a").is_err());
        assert_eq!(seeds_tag(&[0, 1, 2]), "g0-2");
        assert_eq!(seeds_tag(&[3, 5]), "g3_5");
        assert_eq!(seeds_tag(&[4]), "g4");
    }
}
