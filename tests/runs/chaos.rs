//! Chaos (issue 23): a short run of each job kind that has a run directory (`toy`, `collect`,
//! `offline`, `relce`; `sac` only prints its evaluations) is killed with SIGKILL at [`KILLS`] moments,
//! resumed with `--resume auto` after each kill, then left to finish; it must end with the files of a
//! run that was never killed, byte for byte: logs, TensorBoard events, the checkpoints kept (the same
//! set), artifacts and datasets. The moments come from a seeded generator: a random time after the
//! start, inside a checkpoint directory's write or removal (a `.tmp-*` entry under `ckpt/` or
//! `best/`), inside another atomic write (a `*.tmp-*` file: `meta.json`, `config.toml`, the dynamics
//! model, a dataset), or right after a checkpoint or a dataset is published. Only the lock file,
//! `meta.json`'s sessions (`started`, `resumes`: times, pids, command lines) and the pid in the event
//! file's name may differ. Each kill is described in the failure message, for a reproduction.

use std::collections::{BTreeMap, BTreeSet};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use relce_gpu::run::checkpoint;

use super::{TestRng, assert_exit, bin, scratch, toy_config};

/// Kills per job.
const KILLS: usize = 10;

/// A job to kill: its subcommand and config, where it writes, and the scratch root it lives in.
struct Job {
    verb: &'static str,
    config: PathBuf,
    root: PathBuf,
    /// The directory of the datasets it writes (`collect`), compared as the run directory is.
    writes_data: bool,
    /// Flags every command gets.
    flags: &'static [&'static str],
}

impl Job {
    fn run_dir(&self) -> PathBuf {
        self.root.join("run")
    }

    /// The trees compared with the uninterrupted run's: the run directory, and the data directory.
    fn outputs(&self) -> Vec<&'static str> {
        if self.writes_data { vec!["run", "data"] } else { vec!["run"] }
    }

    fn command(&self, resume: bool) -> Command {
        let mut cmd = bin();
        cmd.arg(self.verb).arg("--config").arg(&self.config).arg("--run-dir").arg(self.run_dir()).args(self.flags);
        if resume {
            cmd.args(["--resume", "auto"]);
        }
        cmd
    }

    /// Starts process `n` of the chaos run, its stderr going to a file of the root.
    fn spawn(&self, n: usize) -> Child {
        let log = std::fs::File::create(self.stderr_path(n)).expect("should create the stderr file");
        self.command(n > 0).stdout(Stdio::null()).stderr(log).spawn().expect("should start relce-gpu")
    }

    fn stderr_path(&self, n: usize) -> PathBuf {
        self.root.join(format!("stderr-{n}.txt"))
    }

    /// The end of process `n`'s stderr.
    fn stderr_tail(&self, n: usize) -> String {
        let text = std::fs::read_to_string(self.stderr_path(n)).unwrap_or_default();
        let start = text.char_indices().rev().nth(1500).map_or(0, |(i, _)| i);
        text[start..].to_string()
    }
}

/// When to kill a process.
#[derive(Debug, Clone, Copy)]
enum Moment {
    /// This long after it started.
    After(Duration),
    /// `delay` after the `nth` new `.tmp-*` entry of `ckpt/` or `best/` appeared (a checkpoint
    /// being written, or one being removed).
    InCheckpointWrite { nth: u32, delay: Duration },
    /// `delay` after the `nth` new `*.tmp-*` file of the run directory appeared (`meta.json`,
    /// `config.toml`, the dynamics model being written).
    InFileWrite { nth: u32, delay: Duration },
    /// `delay` after the `nth` new `*.tmp-*` file of the data directory appeared (a dataset being
    /// written).
    InDatasetWrite { nth: u32, delay: Duration },
    /// `delay` after the `nth` new checkpoint or dataset appeared.
    AfterPublish { nth: u32, delay: Duration },
}

impl Moment {
    /// A moment for a run that lasts about `run_time` when never killed (and writes datasets).
    fn draw(rng: &mut TestRng, run_time: Duration, writes_data: bool) -> Moment {
        let nth = 1 + rng.below(2) as u32;
        let delay = Duration::from_micros(rng.below(1500));
        match rng.below(if writes_data { 5 } else { 4 }) {
            0 => Moment::After(Duration::from_micros(rng.below(run_time.as_micros() as u64 / 3))),
            1 => Moment::InCheckpointWrite { nth, delay },
            2 => Moment::InFileWrite { nth, delay },
            3 => Moment::AfterPublish { nth, delay },
            _ => Moment::InDatasetWrite { nth, delay },
        }
    }

    fn watches(self, kind: Entry) -> Option<(u32, Duration)> {
        match (self, kind) {
            (Moment::InCheckpointWrite { nth, delay }, Entry::CheckpointTemporary)
            | (Moment::InFileWrite { nth, delay }, Entry::FileTemporary)
            | (Moment::InDatasetWrite { nth, delay }, Entry::DatasetTemporary)
            | (Moment::AfterPublish { nth, delay }, Entry::Published) => Some((nth, delay)),
            _ => None,
        }
    }
}

/// What an entry of a watched directory is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Entry {
    CheckpointTemporary,
    FileTemporary,
    DatasetTemporary,
    Published,
    Other,
}

/// The entries of the run directory, `ckpt/`, `best/` and the data directory, classified.
fn watched(root: &Path) -> BTreeSet<(Entry, String)> {
    let mut out = BTreeSet::new();
    for (dir, checkpoints) in [("run", false), ("run/ckpt", true), ("run/best", true), ("data", false)] {
        let Ok(entries) = std::fs::read_dir(root.join(dir)) else { continue };
        for name in entries.flatten().map(|e| e.file_name().to_string_lossy().into_owned()) {
            let kind = if checkpoints && name.starts_with(".tmp-") {
                Entry::CheckpointTemporary
            } else if dir == "data" && name.contains(".tmp-") {
                Entry::DatasetTemporary
            } else if dir == "run" && name.contains(".tmp-") {
                Entry::FileTemporary
            } else if (checkpoints && name.starts_with("step_")) || (dir == "data" && name.ends_with(".hdf5")) {
                Entry::Published
            } else {
                Entry::Other
            };
            out.insert((kind, format!("{dir}/{name}")));
        }
    }
    out
}

/// Waits for `moment` in `child`'s life: returns what was seen when it came, or `None` when the
/// child exited before it.
/// A moment waited for in vain ends at `deadline` after the start.
fn wait_for_moment(root: &Path, child: &mut Child, moment: Moment, deadline: Duration) -> Option<String> {
    let start = Instant::now();
    let mut seen = watched(root);
    let mut count = 0;
    loop {
        if child.try_wait().expect("should poll the child").is_some() {
            return None;
        }
        if let Moment::After(after) = moment {
            if start.elapsed() >= after {
                return Some(format!("{} ms after the start", after.as_millis()));
            }
            std::thread::sleep(Duration::from_micros(500));
            continue;
        }
        if start.elapsed() >= deadline {
            return Some(format!("at the deadline, {} ms after the start, before {moment:?}", deadline.as_millis()));
        }
        let now = watched(root);
        for (kind, name) in now.difference(&seen) {
            if let Some((nth, delay)) = moment.watches(*kind) {
                count += 1;
                if count == nth {
                    std::thread::sleep(delay);
                    return Some(format!("{} µs after `{name}` appeared (the {nth}. such)", delay.as_micros()));
                }
            }
        }
        seen = now;
        std::thread::sleep(Duration::from_micros(100));
    }
}

/// What the run directory held right after a kill: the newest checkpoint and any temporaries.
fn left_behind(root: &Path) -> String {
    let newest = checkpoint::latest(&root.join("run/ckpt")).ok().flatten();
    let newest = newest.and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()));
    let temporaries: Vec<String> = watched(root)
        .into_iter()
        .filter(|(k, _)| matches!(k, Entry::CheckpointTemporary | Entry::FileTemporary | Entry::DatasetTemporary))
        .map(|(_, n)| n)
        .collect();
    format!("newest checkpoint {}, temporaries {temporaries:?}", newest.as_deref().unwrap_or("none"))
}

/// Runs `job` uninterrupted (the reference, moved to `root/reference`), then again killed at
/// [`KILLS`] moments drawn from `seed` and resumed after each, and compares the two. Returns the
/// failures (each with the kills that led to it), empty when the runs agree.
fn chaos(job: &Job, seed: u64) -> Vec<String> {
    let t0 = Instant::now();
    let out = job.command(false).output().expect("should start relce-gpu");
    let run_time = t0.elapsed();
    assert_exit(&out, 0);
    let reference = job.root.join("reference");
    std::fs::create_dir_all(&reference).unwrap();
    for dir in job.outputs() {
        std::fs::rename(job.root.join(dir), reference.join(dir)).unwrap();
    }

    let t1 = Instant::now();
    let mut rng = TestRng(seed);
    let mut history: Vec<String> = Vec::new();
    let mut failures = Vec::new();
    let mut finished = false;
    let mut n = 0;
    while history.len() < KILLS {
        let moment = Moment::draw(&mut rng, run_time, job.writes_data);
        let mut child = job.spawn(n);
        let us = run_time.as_micros() as u64;
        let deadline = Duration::from_micros(us / 8 + rng.below(us / 4));
        let seen = wait_for_moment(&job.root, &mut child, moment, deadline);
        if seen.is_some() {
            let _ = child.kill(); // SIGKILL; fails only when it has exited and been reaped, never here
        }
        let status = child.wait().expect("should wait for the child");
        match (status.signal(), seen) {
            (Some(9), Some(seen)) => {
                history.push(format!("process {n} killed {seen} ({moment:?}): {}", left_behind(&job.root)))
            }
            _ if status.success() => {
                finished = true;
                break;
            }
            _ => {
                failures.push(unexpected_exit(job, n, status, &history));
                return failures;
            }
        }
        n += 1;
    }
    if !finished {
        let status = job.spawn(n).wait().expect("should wait for the child");
        if !status.success() {
            failures.push(unexpected_exit(job, n, status, &history));
            return failures;
        }
    }
    for dir in job.outputs() {
        for d in differences(&reference.join(dir), &job.root.join(dir)) {
            failures.push(format!("{}: {dir}/{d}", job.verb));
        }
    }
    eprintln!(
        "chaos {}: uninterrupted {:.1} s; {} kills over {} processes, {:.1} s; seed {seed}\n  {}",
        job.verb,
        run_time.as_secs_f64(),
        history.len(),
        n + 1,
        t1.elapsed().as_secs_f64(),
        history.join("\n  ")
    );
    if !failures.is_empty() {
        failures.push(format!("{} kills before: {}", job.verb, history.join("; ")));
    }
    failures
}

fn unexpected_exit(job: &Job, n: usize, status: ExitStatus, history: &[String]) -> String {
    format!(
        "{}: process {n} (resumed after the kills {history:?}) exited with {status}; its stderr ends:\n{}",
        job.verb,
        job.stderr_tail(n)
    )
}

/// The files under `root` by relative path, the event file's name without its pid, the lock left
/// out.
fn files(root: &Path) -> BTreeMap<String, PathBuf> {
    fn walk(dir: &Path, prefix: &str, out: &mut BTreeMap<String, PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())).flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            if prefix.is_empty() && name == ".lock" {
                continue;
            }
            if path.is_dir() {
                walk(&path, &format!("{prefix}{name}/"), out);
            } else if name.starts_with("events.out.tfevents.") {
                let without_pid = name.rsplit_once('.').map_or(name.as_str(), |(head, _)| head);
                out.insert(format!("{prefix}{without_pid}.<pid>"), path);
            } else {
                out.insert(format!("{prefix}{name}"), path);
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, "", &mut out);
    out
}

/// How the files under `run` differ from those under `reference`, one line per file.
fn differences(reference: &Path, run: &Path) -> Vec<String> {
    let (want, got) = (files(reference), files(run));
    let mut out = Vec::new();
    for name in want.keys().filter(|k| !got.contains_key(*k)) {
        out.push(format!("{name}: missing after the kills"));
    }
    for name in got.keys().filter(|k| !want.contains_key(*k)) {
        out.push(format!("{name}: left after the kills, not in the uninterrupted run"));
    }
    for (name, a) in &want {
        let Some(b) = got.get(name) else { continue };
        let (x, y) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
        if name == "meta.json" {
            let (x, y) = (without_sessions(&x), without_sessions(&y));
            if x != y {
                out.push(format!("meta.json (sessions left out) differs:\n    {x}\n    {y}"));
            }
        } else if x != y {
            out.push(format!("{name}: {}", first_difference(&x, &y)));
        }
    }
    out
}

/// `meta.json` without the sessions (`started`, `resumes`), which record times, pids and argv.
fn without_sessions(bytes: &[u8]) -> serde_json::Value {
    let mut meta: serde_json::Value = serde_json::from_slice(bytes).expect("meta.json should be JSON");
    let object = meta.as_object_mut().expect("meta.json should hold an object");
    object.remove("started");
    object.remove("resumes");
    meta
}

/// Where two files' bytes part: the first differing line of text, or byte of anything else.
fn first_difference(want: &[u8], got: &[u8]) -> String {
    let sizes = format!("{} bytes, uninterrupted {}", got.len(), want.len());
    if let (Ok(a), Ok(b)) = (std::str::from_utf8(want), std::str::from_utf8(got)) {
        let (mut a, mut b) = (a.lines(), b.lines());
        for line in 1.. {
            match (a.next(), b.next()) {
                (Some(x), Some(y)) if x == y => continue,
                (None, None) => break,
                (x, y) => {
                    let show = |l: Option<&str>| l.map_or("(none)".into(), |l| l.chars().take(160).collect::<String>());
                    return format!("{sizes}; line {line} is\n    {}\n  uninterrupted\n    {}", show(y), show(x));
                }
            }
        }
    }
    let at = want.iter().zip(got).position(|(p, q)| p != q).unwrap_or(want.len().min(got.len()));
    format!("{sizes}; first difference at byte {at}")
}

/// Fails listing every failure of every job.
fn assert_no_failures(failures: &[String]) {
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn chaos_toy_ends_as_an_uninterrupted_run() {
    let root = scratch("chaos-toy");
    // 3 ms a step, a checkpoint every 10 steps with a small buffer, two kept.
    let config = toy_config(&root, "step_sleep_ms = 3\nbuffer_len = 1000");
    let flags = &["--set", "toy.steps=200", "--set", "run.checkpoint_interval=10"];
    let job = Job { verb: "toy", config, root, writes_data: false, flags };
    assert_no_failures(&chaos(&job, 0x5EED_0001));
}

#[test]
fn chaos_collect_ends_as_an_uninterrupted_run() {
    let root = scratch("chaos-collect");
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\nseed = 3\ndevice = \"cpu\"\n\
         data_dir = \"{}\"\nlog_interval = 50\ncheckpoint_interval = 50\nkeep_last = 2\n\n\
         [collect]\ndatasets = [\"random\", \"replay\", \"medium-replay\", \"medium\", \"expert\"]\n\
         train_steps = 1200\nwarmup_steps = 200\ntransitions = 300\neval_interval = 200\neval_episodes = 1\n\
         rollout_envs = 2\n\n[sac]\nhidden = [16, 16]\nbatch = 32\n",
        root.join("data").display()
    );
    let config = root.join("collect.toml");
    std::fs::write(&config, text).unwrap();
    let job = Job { verb: "collect", config, root, writes_data: true, flags: &[] };
    assert_no_failures(&chaos(&job, 0x5EED_0002));
}

/// `offline` on a uniform-random dataset, then `relce` on the uninterrupted offline run.
#[test]
fn chaos_offline_and_relce_end_as_uninterrupted_runs() {
    let inputs = scratch("chaos-inputs");
    let collect = inputs.join("collect.toml");
    let text = format!(
        "[run]\ntask = \"invertedpendulum\"\nalgo = \"collect\"\ndevice = \"cpu\"\ndata_dir = \"{}\"\n\n\
         [collect]\ndatasets = [\"random\"]\ntransitions = 1000\n",
        inputs.join("data").display()
    );
    std::fs::write(&collect, text).unwrap();
    let out = bin().arg("collect").arg("--config").arg(&collect).arg("--run-dir").arg(inputs.join("collect")).output();
    assert_exit(&out.unwrap(), 0);

    let root = scratch("chaos-offline");
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"combo\"\nseed = 4\ndevice = \"cpu\"\n\
         data_dir = \"{}\"\nlog_interval = 10\ncheckpoint_interval = 10\nkeep_last = 2\n\n\
         [dataset]\nenv = \"invertedpendulum\"\nfiles = [\"invertedpendulum-random.hdf5\"]\n\n\
         [dynamics]\nhidden = [8, 8]\nweight_decays = [2.5e-5, 5e-5, 1e-4]\nmax_epochs = 2\n\n\
         [combo]\nhidden = [8, 8]\nnum_repeat_actions = 3\n\n\
         [train]\nepochs = 2\nsteps_per_epoch = 60\neval_episodes = 1\nrollout_freq = 60\nrollout_batch = 100\n",
        inputs.join("data").display()
    );
    let config = root.join("offline.toml");
    std::fs::write(&config, text).unwrap();
    let offline = Job { verb: "offline", config, root, writes_data: false, flags: &[] };
    let mut failures = chaos(&offline, 0x5EED_0003);

    let root = scratch("chaos-relce");
    let text = format!(
        "[run]\ntask = \"invertedpendulum-random\"\nalgo = \"relce\"\nseed = 5\ndevice = \"cpu\"\n\
         log_interval = 50\ncheckpoint_interval = 50\nkeep_last = 2\n\n\
         [offline]\nrun_dir = \"{}\"\n\n\
         [encoder]\ncontext = 3\nhorizon = 2\nkernels = [2, 1]\nbatch = 8\ntoken_width = 4\nlatent_dim = 4\n\
         decoder_hidden = [8]\n\n\
         [residual]\nhidden = [8, 8]\n\n\
         [online]\ntotal_steps = 600\nwarmup_episodes = 1\neval_every = 200\neval_episodes = 1\n\
         perturbation = \"random\"\n",
        offline.root.join("reference/run").display()
    );
    let config = root.join("relce.toml");
    std::fs::write(&config, text).unwrap();
    let relce = Job { verb: "relce", config, root, writes_data: false, flags: &[] };
    failures.extend(chaos(&relce, 0x5EED_0004));
    assert_no_failures(&failures);
}
