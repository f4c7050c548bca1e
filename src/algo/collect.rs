//! Dataset generation (`relce-gpu collect --config configs/collect/<task>.toml`): D4RL's recipe with our
//! own SAC, in D4RL's schema plus `infos/qpos`, `infos/qvel` and `metadata/*`:
//!
//! 1. `<name>-random`: uniform actions in [-1, 1].
//! 2. SAC trains on nominal dynamics for `collect.train_steps` environment steps (one environment,
//!    update-to-data ratio from `[sac]`), evaluating every `collect.eval_interval` steps and keeping a
//!    copy of the actor at each evaluation; every training transition is recorded.
//! 3. `<name>-replay`: every training transition (the paper's InvertedPendulum dataset);
//!    `<name>-medium-replay`: the training transitions up to the medium policy's evaluation step.
//! 4. `<name>-medium`: rollouts of the evaluated actor whose score is closest to `medium_fraction` ×
//!    the final actor's (D4RL: "about one third of the expert"); `<name>-expert`: rollouts of the final
//!    actor. Rollouts sample the stochastic policy, as D4RL's did; episodes are stored contiguously.
//!
//! `collect.formats` chooses the layouts written: `d4rl` (`<data_dir>/<name>-<kind>.hdf5`, what the
//! offline stages' configs name) and `minari` (the Minari dataset `relce-gpu/<name>/<kind>-v0` in
//! `<data_dir>/relce-gpu/<name>/<kind>-v0/`, so `MINARI_DATASETS_PATH=<data_dir>` lets any Minari
//! client load it; `algorithm_name` and its metadata name the behaviour policy); both by default.
//! Each dataset is written atomically and never overwrites an existing one unless `collect.overwrite`.
//! Resumable: training checkpoints only at episode ends (so the environment's state is the reset state,
//! which the checkpoint restores exactly). Before a dataset is made, a checkpoint records its kind as
//! pending; once its file is written, the next checkpoint records it as written, and a resume skips it.
//! A file of the pending kind found on resume is this run's own, published just before the process
//! died (between the file's rename and the checkpoint): it is made again (the same bytes: every
//! dataset is determined by the seed and the checkpoint) rather than refused as someone else's.
//! A stop signal ends training at the next episode end with a checkpoint; mid-episode, mid-rollout and
//! mid-evaluation it ends the job at once (`Error::Stopped`), and a resume redoes that part.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::algo::Dims;
use crate::algo::evaluation::eval_rows;
use crate::algo::replay::Transitions;
use crate::algo::sac::SacConfig;
use crate::algo::sac::online::{OnlineConfig, OnlineSac, evaluate};
use crate::algo::state::{load_params, read_counters, save_params, write_counters};
use crate::compute::rng::HostStream;
use crate::compute::{Device, Tensor};
use crate::data::{Dataset, Table, Transition, meta};
use crate::env::{EnvConfig, EnvRngState, Task, VecEnv};
use crate::error::{Error, Result};
use crate::run::names::{
    ALPHA, EPISODE_LENGTH, EPISODIC_RETURN, EVAL_RETURN, LOSS_ACTOR, LOSS_CRITIC, NORMALIZED_RETURN, Q_MEAN,
};
use crate::run::{
    Checkpoint, Checkpointable, Run, RunConfig, RunRequest, RunSection, Section, Snapshot, Validate, Validator, signal,
};

/// The collection job's config: `[run]`, `[collect]` and `[sac]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectConfig {
    /// The common run section; `run.task` is the environment (`hopper`, `walker2d`, `halfcheetah`,
    /// `invertedpendulum`).
    pub run: RunSection,
    /// What to collect.
    #[serde(default)]
    pub collect: CollectSection,
    /// The behaviour agent.
    #[serde(default)]
    pub sac: SacConfig,
}

/// The dataset kinds, in the order they are written.
pub const KINDS: [&str; 5] = ["random", "replay", "medium-replay", "medium", "expert"];

/// `[collect]`: which datasets, how large, and the training budget of the behaviour agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CollectSection {
    /// Datasets to write, from `random`, `medium`, `medium-replay`, `expert`, `replay`.
    pub datasets: Vec<String>,
    /// Dataset base name (files `<data_dir>/<name>-<kind>.hdf5`); empty: `run.task`.
    pub name: String,
    /// Environment steps SAC trains for (steps, ≥ 1; not used when only `random` is collected).
    pub train_steps: u64,
    /// Steps of uniform random actions before SAC acts and learns (steps).
    pub warmup_steps: u64,
    /// Transitions of each rollout dataset: random, medium, expert (count, ≥ 1).
    pub transitions: u64,
    /// Environment steps between evaluations, each keeping a copy of the actor (steps, ≥ 1).
    pub eval_interval: u64,
    /// Deterministic episodes per evaluation (count, 1..=100).
    pub eval_episodes: u64,
    /// The medium policy's target score as a fraction of the final policy's normalised score (in (0, 1)).
    pub medium_fraction: f64,
    /// Environments stepped together in rollouts (count, 1..=256).
    pub rollout_envs: usize,
    /// Replace dataset files that already exist (bool).
    pub overwrite: bool,
    /// Layouts written: `d4rl` (one HDF5 file per dataset) and/or `minari` (a Minari dataset directory).
    pub formats: Vec<String>,
}

/// The dataset layouts `collect.formats` may name.
pub const FORMATS: [&str; 2] = ["d4rl", "minari"];

/// The namespace of the Minari datasets collect writes.
pub const MINARI_NAMESPACE: &str = "relce-gpu";

impl Default for CollectSection {
    fn default() -> Self {
        CollectSection {
            datasets: ["random", "medium", "medium-replay", "expert"].map(String::from).to_vec(),
            name: String::new(),
            train_steps: 1_000_000,
            warmup_steps: 5_000,
            transitions: 1_000_000,
            eval_interval: 10_000,
            eval_episodes: 10,
            medium_fraction: 1.0 / 3.0,
            rollout_envs: 10,
            overwrite: false,
            // Both: the D4RL file is what our offline configs read, the Minari copy what other
            // libraries (CORL, TorchRL, d3rlpy, `minari.load_dataset`) read to check our results.
            formats: FORMATS.map(String::from).to_vec(),
        }
    }
}

impl Validate for CollectSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        let known = self.datasets.iter().all(|d| KINDS.contains(&d.as_str()));
        v.rule(
            "datasets",
            known && !self.datasets.is_empty(),
            "expected kinds from random, medium, medium-replay, expert, replay",
        );
        let name_ok = self.name.chars().all(|ch| ch.is_ascii_alphanumeric() || "._-".contains(ch));
        v.rule("name", name_ok, "expected letters, digits, `.`, `_`, `-`");
        v.rule("train_steps", self.train_steps >= 1, "expected ≥ 1 step");
        v.rule("transitions", self.transitions >= 1, "expected ≥ 1 transition");
        v.rule("eval_interval", self.eval_interval >= 1, "expected ≥ 1 step");
        v.in_range("eval_episodes", self.eval_episodes, 1, 100);
        let fraction_ok = self.medium_fraction > 0.0 && self.medium_fraction < 1.0;
        v.rule("medium_fraction", fraction_ok, "expected a fraction in (0, 1)");
        v.in_range("rollout_envs", self.rollout_envs, 1, 256);
        let formats_ok = !self.formats.is_empty() && self.formats.iter().all(|f| FORMATS.contains(&f.as_str()));
        v.rule("formats", formats_ok, "expected one or both of \"d4rl\", \"minari\"");
    }
}

impl RunConfig for CollectConfig {
    fn run(&self) -> &RunSection {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunSection {
        &mut self.run
    }
    fn validate(&self, v: &mut Validator<'_>) {
        let task = self.run.task.parse::<Task>();
        v.rule("run.task", task.is_ok(), "expected an environment: hopper, walker2d, halfcheetah or invertedpendulum");
        v.section("collect", &self.collect);
        v.rule(
            "run.checkpoint_buffers",
            self.run.checkpoint_buffers,
            "collection resumes from its recorded transitions: keep checkpoint_buffers = true",
        );
        v.section("sac", &self.sac);
    }
}

impl CollectConfig {
    fn task(&self) -> Task {
        self.run.task.parse().expect("validated")
    }

    fn wants(&self, kind: &str) -> bool {
        self.collect.datasets.iter().any(|d| d == kind)
    }

    /// Whether any requested dataset needs a trained policy.
    fn trains(&self) -> bool {
        KINDS[1..].iter().any(|k| self.wants(k))
    }

    /// The dataset's name: `<collect.name or run.task>-<kind>`.
    fn dataset_name(&self, kind: &str) -> String {
        let base = if self.collect.name.is_empty() { &self.run.task } else { &self.collect.name };
        format!("{base}-{kind}")
    }

    fn writes(&self, format: &str) -> bool {
        self.collect.formats.iter().any(|f| f == format)
    }

    fn path(&self, kind: &str) -> PathBuf {
        self.run.data_dir.join(format!("{}.hdf5", self.dataset_name(kind)))
    }

    /// The Minari id of dataset `kind`: `relce-gpu/<collect.name or run.task>/<kind>-v0`.
    fn minari_id(&self, kind: &str) -> String {
        let base = if self.collect.name.is_empty() { &self.run.task } else { &self.collect.name };
        format!("{MINARI_NAMESPACE}/{base}/{kind}-v0")
    }

    /// Where dataset `kind` is written, in each format of `collect.formats`.
    fn paths(&self, kind: &str) -> Vec<PathBuf> {
        let mut out = Vec::new();
        if self.writes("d4rl") {
            out.push(self.path(kind));
        }
        if self.writes("minari") {
            out.push(self.run.data_dir.join(self.minari_id(kind)));
        }
        out
    }

    fn online(&self) -> OnlineConfig {
        let task = self.task();
        let mut c = OnlineConfig::new(task, self.run.seed, self.collect.train_steps as usize);
        c.warmup_steps = self.collect.warmup_steps as usize;
        c.eval_every = self.collect.eval_interval as usize;
        c.eval_episodes = self.collect.eval_episodes as usize;
        c.sac = self.sac.clone().with_dims(Dims::of(task));
        c
    }
}

/// One evaluation of the training run, with the actor evaluated (kept for the medium dataset).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct EvalPoint {
    step: u64,
    mean_return: f64,
    score: f64,
}

/// The JSON part of the checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CollectState {
    /// Dataset kinds already written.
    written: Vec<String>,
    /// The dataset kind being made after this checkpoint, whose file may exist without being in
    /// `written` (absent in checkpoints of older versions).
    #[serde(default)]
    pending: Option<String>,
    /// The newest finished training episode's return and length, which every log row repeats (absent
    /// in checkpoints of older versions).
    #[serde(default)]
    last_episode: Option<(f64, u32)>,
    evals: Vec<EvalPoint>,
    /// u32 counters of the agent (see `Sac::counters`).
    counters: Vec<u32>,
    warmup: HostStream,
    env_rng: Vec<EnvRngState>,
    /// The training environment's state: the start of an episode (checkpoints happen at episode ends).
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

/// The job: agent, its training record, the actors kept at evaluations, and what was written.
struct Collect {
    device: Device,
    online: OnlineSac,
    /// Every training transition, in order (one environment: episodes are contiguous).
    record: Dataset,
    /// The actor's parameter values at each evaluation (same order as `evals`).
    actors: Vec<Vec<Vec<f32>>>,
    evals: Vec<EvalPoint>,
    written: Vec<String>,
    /// See [`CollectState::pending`].
    pending: Option<String>,
    /// See [`CollectState::last_episode`].
    last_episode: Option<(f64, u32)>,
}

const RECORD: &str = "record";

impl Checkpointable for Collect {
    fn snapshot(&mut self, with_buffers: bool) -> Result<Snapshot> {
        let counters: Vec<Tensor> = self.online.sac.counters().to_vec();
        let env = &self.online.envs.envs()[0];
        let state = CollectState {
            written: self.written.clone(),
            pending: self.pending.clone(),
            last_episode: self.last_episode,
            evals: self.evals.clone(),
            counters: read_counters(&mut self.device, &counters)?,
            warmup: self.online.warmup.clone(),
            env_rng: self.online.envs.rng_states(),
            qpos: env.qpos().to_vec(),
            qvel: env.qvel().to_vec(),
        };
        let mut s = Snapshot::new(&state)?;
        let params: Vec<_> = self.online.sac.params().cloned().collect();
        save_params(&mut self.device, &mut s, &params)?;
        if with_buffers {
            for (name, table) in record_tables(&self.record) {
                s.buffer(format!("{RECORD}.{name}"), &[table.rows(), table.cols], &table.data);
            }
            let actor_params: Vec<_> = self.online.sac.nets.actor.mlp.params().collect();
            for (eval, values) in self.evals.iter().zip(&self.actors) {
                for (p, v) in actor_params.iter().zip(values) {
                    s.buffer(format!("actor_at_{}.{}", eval.step, p.name), &p.shape, v);
                }
            }
        }
        Ok(s)
    }
}

/// The record's arrays as tables (flags and rewards as one-column tables of 0/1 and values).
fn record_tables(ds: &Dataset) -> Vec<(&'static str, Table)> {
    let column = |v: Vec<f32>| Table { cols: 1, data: v };
    let flags = |v: &[bool]| column(v.iter().map(|&b| f32::from(u8::from(b))).collect());
    let empty = |cols| Table { cols, data: Vec::new() };
    vec![
        ("observations", ds.observations.clone()),
        ("actions", ds.actions.clone()),
        ("rewards", column(ds.rewards.clone())),
        ("next_observations", ds.next_observations.clone()),
        ("terminals", flags(&ds.terminals)),
        ("timeouts", flags(&ds.timeouts)),
        ("qpos", ds.qpos.clone().unwrap_or_else(|| empty(0))),
        ("qvel", ds.qvel.clone().unwrap_or_else(|| empty(0))),
    ]
}

impl Collect {
    fn new(config: &CollectConfig, device: Device) -> Result<Collect> {
        let mut device = device;
        let online = OnlineSac::new(&mut device, &config.online())?;
        Ok(Collect {
            device,
            online,
            record: Dataset::new(config.task()),
            actors: Vec::new(),
            evals: Vec::new(),
            written: Vec::new(),
            pending: None,
            last_episode: None,
        })
    }

    /// The job as it was at `ckpt`: networks, counters, replay buffer (rebuilt from the record),
    /// environment streams and state.
    fn restore(config: &CollectConfig, device: Device, ckpt: &Checkpoint) -> Result<Collect> {
        let mut job = Collect::new(config, device)?;
        let state: CollectState = ckpt.state()?;
        let params: Vec<_> = job.online.sac.params().cloned().collect();
        load_params(&mut job.device, ckpt, &params)?;
        write_counters(&mut job.device, &job.online.sac.counters(), &state.counters)?;
        let task = config.task();
        let rows = ckpt.step as usize;
        let table = |name: &str, cols: usize| -> Result<Table> {
            Ok(Table { cols, data: ckpt.buffer(&format!("{RECORD}.{name}"), &[rows, cols])?.to_vec() })
        };
        let flags = |name: &str| -> Result<Vec<bool>> { Ok(table(name, 1)?.data.iter().map(|&v| v != 0.0).collect()) };
        let nq = state.qpos.len();
        let nv = state.qvel.len();
        let r = &mut job.record;
        r.observations = table("observations", task.obs_dim())?;
        r.actions = table("actions", task.act_dim())?;
        r.rewards = table("rewards", 1)?.data;
        r.next_observations = table("next_observations", task.obs_dim())?;
        r.terminals = flags("terminals")?;
        r.timeouts = flags("timeouts")?;
        if rows > 0 {
            r.qpos = Some(table("qpos", nq)?);
            r.qvel = Some(table("qvel", nv)?);
        }
        r.validate()?;
        let chunk = Transitions {
            obs: r.observations.data.clone(),
            action: r.actions.data.clone(),
            reward: r.rewards.clone(),
            next_obs: r.next_observations.data.clone(),
            terminated: r.terminals.iter().map(|&t| f32::from(u8::from(t))).collect(),
        };
        if !chunk.is_empty() {
            job.online.sac.buffer.push(&mut job.device, &chunk)?;
        }
        let actor_params: Vec<_> = job.online.sac.nets.actor.mlp.params().cloned().collect();
        for eval in &state.evals {
            let values = actor_params
                .iter()
                .map(|p| Ok(ckpt.buffer(&format!("actor_at_{}.{}", eval.step, p.name), &p.shape)?.to_vec()))
                .collect::<Result<Vec<_>>>()?;
            job.actors.push(values);
        }
        job.online.envs.set_rng_states(state.env_rng)?;
        job.online.envs.set_state(0, &state.qpos, &state.qvel)?;
        job.online.sync_obs();
        job.online.warmup = state.warmup;
        job.online.step = rows;
        job.evals = state.evals;
        job.written = state.written;
        job.pending = state.pending;
        job.last_episode = state.last_episode;
        Ok(job)
    }

    fn is_written(&self, kind: &str) -> bool {
        self.written.iter().any(|w| w == kind)
    }

    /// Records `kind` as the dataset being made, in a checkpoint (unless the newest one says so), so
    /// that a resume knows its file, if one exists, is this run's.
    fn begin(&mut self, run: &mut Run<CollectConfig>, kind: &str) -> Result<()> {
        if self.pending.as_deref() != Some(kind) {
            self.pending = Some(kind.to_string());
            run.checkpoint(self.online.step as u64, self)?;
        }
        Ok(())
    }

    /// Writes `ds` as dataset `kind` (atomically), then checkpoints it as written, with `next` (the
    /// dataset made next, if it follows at once) as pending.
    fn publish(
        &mut self,
        run: &mut Run<CollectConfig>,
        kind: &str,
        mut ds: Dataset,
        algorithm: &str,
        next: Option<&str>,
    ) -> Result<()> {
        signal::check(|| format!("the {kind} dataset"))?;
        let config = run.config().clone();
        let task = config.task();
        let stats = ds.episode_stats();
        let behaviour = stats.r#return.map_or(0.0, |s| s.mean);
        let m = &mut ds.metadata;
        m.insert(meta::ALGORITHM, algorithm);
        m.insert(meta::KIND, kind);
        m.insert(meta::NAME, config.dataset_name(kind));
        m.insert(meta::SEED, config.run.seed);
        m.insert(meta::BEHAVIOUR_RETURN, behaviour);
        m.insert(meta::BEHAVIOUR_SCORE, task.normalized_score(behaviour));
        m.insert(meta::MUJOCO_VERSION, i64::from(crate::env::mujoco_version()));
        m.insert(meta::GIT_COMMIT, crate::run::dir::GIT_COMMIT);
        let paths = config.paths(kind);
        if config.writes("d4rl") {
            let path = config.path(kind);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| Error::io("creating directory", parent, e))?;
                // A write of this file that a kill cut short (this run is the file's only writer: an
                // existing file of a kind it has not made is refused at the start).
                let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
                crate::files::remove_temporaries(parent, name.as_deref())?;
            }
            ds.write(&path)?;
        }
        if config.writes("minari") {
            let id = config.minari_id(kind);
            crate::data::minari::write(&ds, &config.run.data_dir.join(&id), &id)?;
        }
        let shown: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
        run.println(&format!(
            "wrote {}: {} transitions, {} episodes, behaviour return {behaviour:.1} (normalised {:.1})",
            shown.join(" and "),
            ds.len(),
            stats.episodes,
            task.normalized_score(behaviour)
        ));
        self.written.push(kind.to_string());
        self.pending = next.map(str::to_string);
        let step = self.online.step as u64;
        run.checkpoint(step, self)?;
        Ok(())
    }

    /// One training step of the agent, recorded.
    fn train_step(&mut self) -> Result<Option<(f64, u32)>> {
        let env = &self.online.envs.envs()[0];
        let qpos: Vec<f32> = env.qpos().iter().map(|&v| v as f32).collect();
        let qvel: Vec<f32> = env.qvel().iter().map(|&v| v as f32).collect();
        let record = self.online.step(&mut self.device)?;
        let t = record.transitions;
        self.record.push(&Transition {
            observation: &t.obs,
            action: &t.action,
            reward: t.reward[0],
            next_observation: &t.next_obs,
            terminal: t.terminated[0] != 0.0,
            timeout: record.truncated[0] && t.terminated[0] == 0.0,
            qpos: Some(&qpos),
            qvel: Some(&qvel),
            action_log_prob: None,
        })?;
        Ok(record.episodes.first().map(|(_, e)| (e.episode_return, e.length)))
    }
}

/// Rollouts of `transitions` steps in `n_envs` nominal environments for the dataset `kind`: uniform
/// actions when `policy` is `None`, else the stochastic policy of `policy`'s actor. Episodes are stored
/// whole and contiguously; the last one is cut where the budget ends. A stop signal ends them at once.
fn rollouts(
    device: &mut Device,
    mut policy: Option<&mut crate::algo::sac::Sac>,
    kind: &str,
    task: Task,
    seed: u64,
    n_envs: usize,
    transitions: usize,
) -> Result<Dataset> {
    let mut envs = VecEnv::new(task, &EnvConfig::default(), seed, n_envs, n_envs.min(2))?;
    let mut uniform = HostStream::new(seed, "collect.random_actions");
    let (obs_dim, act_dim) = (task.obs_dim(), task.act_dim());
    let mut out = Dataset::new(task);
    let mut episodes: Vec<Dataset> = (0..n_envs).map(|_| Dataset::new(task)).collect();
    let append = |out: &mut Dataset, episode: &Dataset| -> Result<()> {
        for i in 0..episode.len().min(transitions - out.len()) {
            out.push(&episode.transition(i))?;
        }
        Ok(())
    };
    let mut obs: Vec<f32> = envs.obs().iter().map(|&v| v as f32).collect();
    let mut actions64 = vec![0.0; n_envs * act_dim];
    let mut next = vec![0.0f32; obs_dim];
    // MuJoCo state of each environment before the step, reused every step.
    let mut states: Vec<(Vec<f32>, Vec<f32>)> = vec![(Vec::new(), Vec::new()); n_envs];
    while out.len() < transitions {
        signal::check(|| format!("the {kind} rollouts ({} of {transitions} transitions)", out.len()))?;
        let actions: Vec<f32> = match policy.as_deref_mut() {
            Some(sac) => sac.act(device, &obs, false)?,
            None => (0..n_envs * act_dim).map(|_| uniform.uniform(-1.0, 1.0)).collect(),
        };
        for ((qpos, qvel), e) in states.iter_mut().zip(envs.envs()) {
            qpos.clear();
            qpos.extend(e.qpos().iter().map(|&v| v as f32));
            qvel.clear();
            qvel.extend(e.qvel().iter().map(|&v| v as f32));
        }
        for (slot, &a) in actions64.iter_mut().zip(&actions) {
            *slot = f64::from(a);
        }
        let result = envs.step(&actions64)?;
        for env in 0..n_envs {
            let final_obs = result.final_obs.iter().find(|(i, _)| *i == env).map(|(_, o)| o.as_slice());
            let source = final_obs.unwrap_or(&result.obs[env * obs_dim..(env + 1) * obs_dim]);
            for (n, &v) in next.iter_mut().zip(source) {
                *n = v as f32;
            }
            let terminal = result.terminated[env];
            episodes[env].push(&Transition {
                observation: &obs[env * obs_dim..(env + 1) * obs_dim],
                action: &actions[env * act_dim..(env + 1) * act_dim],
                reward: result.reward[env] as f32,
                next_observation: &next,
                terminal,
                timeout: result.truncated[env] && !terminal,
                qpos: Some(&states[env].0),
                qvel: Some(&states[env].1),
                action_log_prob: None,
            })?;
            if (terminal || result.truncated[env]) && out.len() < transitions {
                append(&mut out, &episodes[env])?;
                episodes[env] = Dataset::new(task);
            }
        }
        obs.clear();
        obs.extend(result.obs.iter().map(|&v| v as f32));
        // Every environment's running episode is longer than what is left: cut one there.
        if let Some(longest) = episodes.iter().max_by_key(|e| e.len())
            && longest.len() >= transitions - out.len()
        {
            append(&mut out, longest)?;
        }
    }
    Ok(out)
}

/// The first `rows` transitions of `ds`.
fn prefix(ds: &Dataset, rows: usize) -> Result<Dataset> {
    let mut out = Dataset::new(ds.task.expect("the record has a task"));
    for i in 0..rows {
        out.push(&ds.transition(i))?;
    }
    Ok(out)
}

/// Runs the collection job to completion (or until a signal stops it).
pub fn run(args: &RunRequest) -> Result<()> {
    let metrics =
        [EPISODIC_RETURN, EPISODE_LENGTH, EVAL_RETURN, NORMALIZED_RETURN, LOSS_CRITIC, LOSS_ACTOR, ALPHA, Q_MEAN];
    let (mut run, ckpt) = Run::<CollectConfig>::open(args, Default::default(), &metrics)?;
    // A stop in a phase that cannot checkpoint names the checkpoint a resume continues from.
    let mut job = collect(&mut run, ckpt.as_ref()).map_err(|e| run.stopped(e))?;
    let step = job.online.step as u64;
    run.finish(step, &mut job)?;
    Ok(())
}

/// The job's work from `ckpt` (or from the start) up to its final checkpoint, which the caller writes.
fn collect(run: &mut Run<CollectConfig>, ckpt: Option<&Checkpoint>) -> Result<Collect> {
    let config = run.config().clone();
    let task = config.task();
    let device = crate::algo::open_device(run)?;
    let mut job = match ckpt {
        Some(c) => Collect::restore(&config, device, c)?,
        None => Collect::new(&config, device)?,
    };
    // Nothing already on disk is replaced unless asked; the files this run wrote are skipped, and the
    // pending kind's file is this run's own (see the module doc).
    for kind in config.collect.datasets.iter().filter(|k| !job.is_written(k)) {
        let Some(path) = config.paths(kind).into_iter().find(|p| p.exists()) else { continue };
        if config.collect.overwrite {
            continue;
        }
        if job.pending.as_deref() == Some(kind.as_str()) {
            run.println(&format!(
                "`{}` was written by this run just before it stopped, before its checkpoint: making it again",
                path.display()
            ));
            continue;
        }
        return Err(Error::Input(format!(
            "dataset `{}` exists; move it away, or set `collect.overwrite = true` to replace it",
            path.display()
        )));
    }
    if config.collect.datasets.iter().all(|k| job.is_written(k)) {
        run.println("every dataset of this collection is written: nothing to do");
    }
    let transitions = config.collect.transitions as usize;
    let envs = config.collect.rollout_envs;
    // Rollout environments are seeded apart from training (seed) and evaluation (seed + 1_000_003).
    let rollout_seed = |kind: &str| {
        let offset = match kind {
            "random" => 2_000_003,
            "medium" => 3_000_017,
            _ => 4_000_037,
        };
        config.run.seed.wrapping_add(offset)
    };

    if config.wants("random") && !job.is_written("random") {
        job.begin(run, "random")?;
        run.println(&format!("collecting {transitions} transitions of uniform random actions"));
        let ds = rollouts(&mut job.device, None, "random", task, rollout_seed("random"), envs, transitions)?;
        job.publish(run, "random", ds, "uniform-random", None)?;
    }
    if !config.trains() {
        return Ok(job);
    }

    // ---- train the behaviour agent, recording every transition
    let total = config.collect.train_steps;
    let online = config.online();
    run.begin(total);
    while (job.online.step as u64) < total {
        let ended = job.train_step()?;
        let step = job.online.step as u64;
        if ended.is_some() {
            job.last_episode = ended;
        }
        let mut values = Vec::new();
        if step.is_multiple_of(config.collect.eval_interval) || step == total {
            let eval = evaluate(&mut job.device, &mut job.online.sac, &online, step as usize)?;
            let summary = run.log_eval(step, &eval_rows(&eval.episodes, eval.seed))?;
            let actor: Vec<Tensor> = job.online.sac.nets.actor.mlp.params().map(|p| p.value).collect();
            job.actors.push(actor.iter().map(|&t| job.device.read(t)).collect::<Result<_>>()?);
            job.evals.push(EvalPoint { step, mean_return: summary.mean_return, score: summary.score() });
            values.extend([(EVAL_RETURN, summary.mean_return), (NORMALIZED_RETURN, summary.score())]);
        }
        if run.is_log_step(step) && step >= config.collect.warmup_steps {
            let m = job.online.sac.metrics(&mut job.device)?;
            values.extend([
                (LOSS_CRITIC, f64::from(m.critic_loss)),
                (LOSS_ACTOR, f64::from(m.actor_loss)),
                (ALPHA, f64::from(m.alpha)),
                (Q_MEAN, f64::from(m.q)),
            ]);
            if let Some((ret, len)) = job.last_episode {
                values.extend([(EPISODIC_RETURN, ret), (EPISODE_LENGTH, f64::from(len))]);
            }
        }
        if !values.is_empty() {
            run.log(step, &values)?;
        }
        // The environment's state is restorable exactly only at an episode's start: a signal mid-episode
        // (which may last longer than the second a stop may take) stops without a checkpoint.
        if ended.is_some() || step == total {
            run.end_step(step, &mut job)?;
        } else {
            signal::check(|| format!("training step {step} (mid-episode: checkpoints fall on episode ends)"))?;
            run.advance(step);
        }
    }

    // ---- datasets from the training record and from the kept actors
    let expert = job.evals.last().cloned().expect("an evaluation at the last step");
    let target = config.collect.medium_fraction * expert.score;
    let medium_index = (0..job.evals.len())
        .min_by(|&a, &b| {
            let d = |i: usize| (job.evals[i].score - target).abs();
            d(a).total_cmp(&d(b))
        })
        .expect("at least one evaluation");
    let medium = job.evals[medium_index].clone();
    run.println(&format!(
        "final policy: normalised {:.1} (return {:.1}); medium policy: step {} normalised {:.1} (target {target:.1})",
        expert.score, expert.mean_return, medium.step, medium.score
    ));
    let expert_index = job.evals.len() - 1;
    let left: Vec<&str> = KINDS[1..].iter().copied().filter(|k| config.wants(k) && !job.is_written(k)).collect();
    for (i, &kind) in left.iter().enumerate() {
        job.begin(run, kind)?;
        let (ds, algorithm) = match kind {
            "replay" => (with_policy_steps(job.record.clone(), total), "sac-replay"),
            "medium-replay" => {
                (with_policy_steps(prefix(&job.record, medium.step as usize)?, medium.step), "sac-replay")
            }
            _ => {
                let (index, eval) = if kind == "medium" { (medium_index, &medium) } else { (expert_index, &expert) };
                run.println(&format!("collecting {transitions} transitions of the {kind} policy (step {})", eval.step));
                set_actor(&mut job, index)?;
                let ds = rollouts(
                    &mut job.device,
                    Some(&mut job.online.sac),
                    kind,
                    task,
                    rollout_seed(kind),
                    envs,
                    transitions,
                )?;
                (with_policy_steps(ds, eval.step), "sac")
            }
        };
        job.publish(run, kind, ds, algorithm, left.get(i + 1).copied())?;
    }
    // The last checkpoint holds the final actor.
    set_actor(&mut job, expert_index)?;
    Ok(job)
}

fn with_policy_steps(mut ds: Dataset, steps: u64) -> Dataset {
    ds.metadata.insert(meta::POLICY_STEPS, steps);
    ds
}

/// Loads the actor kept at evaluation `index` into the agent.
fn set_actor(job: &mut Collect, index: usize) -> Result<()> {
    let tensors: Vec<Tensor> = job.online.sac.nets.actor.mlp.params().map(|p| p.value).collect();
    for (t, v) in tensors.into_iter().zip(&job.actors[index]) {
        job.device.write(t, v)?;
    }
    Ok(())
}
