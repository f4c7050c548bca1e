//! `relce-gpu eval`: what a trained online method's run (ReLCE or a baseline of
//! `pipeline::METHODS`) does beyond its training distribution. The method's online policy is named by
//! its job (`relce`, `adaptive-bc`, `pex`, `rnn-sac`, `residual-rnn-sac`, `pearl`) in the files
//! written; the offline policy alone is evaluated beside it where the method starts from one.
//!
//! - Sweeps (SPEC decision 5): one factor (mass, damping, sliding friction, foot length) set to each
//!   value of a grid (or of the user's list) while the others stay nominal; N deterministic episodes
//!   per value for the method and for the offline policy alone; `ood_<factor>.csv` and one box plot
//!   per policy with the training range shaded.
//! - Under the run's own perturbations: N deterministic episodes of each policy, by mass and damping
//!   ratio (`perturbed.csv` and a table).
//! - Predictions (ReLCE only): one perturbed episode of ReLCE; from step H on, every 10 steps, the decoder rolls
//!   10 steps open loop (fewer where the episode ends) from the true state with the executed actions
//!   and the latent of the preceding window; `predictions.csv` and one panel per state dimension.
//!
//! Each loads the run's newest checkpoint, or the one the user names (a step, or `best`: the state at
//! the best evaluation); files written from a named checkpoint carry its step
//! (`ood_mass_step40000.csv`), so the newest checkpoint's files stay.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::algo::adaptive_bc::online::{AdaptiveBc, AdaptiveBcConfig};
use crate::algo::online::{Evaluable, Policy, open_run};
use crate::algo::pearl::online::{Pearl, PearlConfig};
use crate::algo::pex::online::{Pex, PexConfig};
use crate::algo::relce::{Context, Relce, RelceConfig, chosen_actions};
use crate::algo::rnn_sac::online::{ResidualRnnSacConfig, RnnSacJob, RnnSacJobConfig};
use crate::compute::DeviceChoice;
use crate::env::{Env, EnvConfig, Perturbation, PerturbationSpec, Task};
use crate::error::{Error, Result};
use crate::files::write_atomic;
use crate::plot::{BoxGroup, BoxPlot, LineChart, Panels, Series, box_plot, panels};
use crate::report::Labels;
use crate::run::checkpoint::Choice;

/// The sweepable factors.
pub const FACTORS: [&str; 4] = ["mass", "damping", "friction", "foot"];

/// Steps each open-loop prediction runs.
pub const PREDICTION_STEPS: usize = 10;

/// The run an evaluation loads.
#[derive(Clone, Copy, Debug)]
pub struct Target<'a> {
    /// The ReLCE run directory.
    pub dir: &'a Path,
    /// Where the networks run (`None`: the run's own device).
    pub device: Option<DeviceChoice>,
    /// The checkpoint to load.
    pub checkpoint: Choice,
}

/// An online method's run as a checkpoint left it, for evaluations.
struct Loaded {
    job: Box<dyn Evaluable>,
    /// The run's job (`relce`, …): the online policy's name in the files written.
    algo: String,
    labels: Labels,
    /// `online.perturbation` and the run's seed.
    perturbation: String,
    seed: u64,
    /// The checkpoint's step, and the suffix of the files written from it: none for the newest
    /// checkpoint, `_step<N>` for a named one (the best one too).
    step: u64,
    suffix: String,
}

impl Target<'_> {
    /// The run as the checkpoint left it, whichever method it is.
    fn open(&self) -> Result<Loaded> {
        let algo = crate::run::config::ConfigSource::read(&self.dir.join(crate::run::dir::CONFIG_FILE))?.algo()?;
        let labels = Labels::of(&algo).ok_or_else(|| not_online(self.dir, &algo))?;
        let (job, perturbation, seed, step): (Box<dyn Evaluable>, String, u64, u64) = match algo.as_str() {
            "relce" => {
                let (config, job, step) = open_run(self.dir, self.device, self.checkpoint, Relce::new)?;
                let config: RelceConfig = config;
                (Box::new(job), config.online.perturbation, config.run.seed, step)
            }
            "adaptive-bc" => {
                let (config, job, step) = open_run(self.dir, self.device, self.checkpoint, AdaptiveBc::new)?;
                let config: AdaptiveBcConfig = config;
                (Box::new(job), config.online.perturbation, config.run.seed, step)
            }
            "pex" => {
                let (config, job, step) = open_run(self.dir, self.device, self.checkpoint, Pex::new)?;
                let config: PexConfig = config;
                (Box::new(job), config.online.perturbation, config.run.seed, step)
            }
            "rnn-sac" => {
                let (config, job, step) = open_run(self.dir, self.device, self.checkpoint, RnnSacJob::new)?;
                let config: RnnSacJobConfig = config;
                (Box::new(job), config.online.perturbation, config.run.seed, step)
            }
            "residual-rnn-sac" => {
                let (config, job, step) = open_run(self.dir, self.device, self.checkpoint, RnnSacJob::new_residual)?;
                let config: ResidualRnnSacConfig = config;
                (Box::new(job), config.online.perturbation, config.run.seed, step)
            }
            "pearl" => {
                let (config, job, step) = open_run(self.dir, self.device, self.checkpoint, Pearl::new)?;
                let config: PearlConfig = config;
                (Box::new(job), config.online.perturbation, config.run.seed, step)
            }
            _ => return Err(not_online(self.dir, &algo)),
        };
        eprintln!("{}: the checkpoint at step {step}", self.dir.display());
        job.device().announce();
        let suffix = if self.checkpoint == Choice::Newest { String::new() } else { format!("_step{step}") };
        Ok(Loaded { job, algo, labels, perturbation, seed, step, suffix })
    }

    /// The ReLCE run as the checkpoint left it (for what only ReLCE has: the decoder).
    fn open_relce(&self) -> Result<(RelceConfig, Relce, u64, String)> {
        let (config, job, step) = open_run(self.dir, self.device, self.checkpoint, Relce::new)?;
        eprintln!("{}: the checkpoint at step {step}", self.dir.display());
        job.device.announce();
        let suffix = if self.checkpoint == Choice::Newest { String::new() } else { format!("_step{step}") };
        Ok((config, job, step, suffix))
    }
}

impl Loaded {
    /// The policies the run has: the method's, then the offline one it started from (none for a
    /// method trained from scratch online).
    fn policies(&self) -> Vec<Policy> {
        let offline = self.job.has_offline_policy().then_some(Policy::Offline);
        std::iter::once(Policy::Online).chain(offline).collect()
    }

    /// What the plots and tables call `policy`.
    fn label(&self, policy: Policy) -> &str {
        match policy {
            Policy::Offline => "offline policy alone",
            Policy::Online => self.labels.online,
        }
    }

    /// The name of `policy` in the files written.
    fn name(&self, policy: Policy) -> &str {
        match policy {
            Policy::Offline => "offline",
            Policy::Online => &self.algo,
        }
    }
}

/// The score table of the online run at `dir`, from its `eval.csv` (see `report::score_table`).
pub fn score_table(dir: &Path) -> Result<String> {
    let src = crate::run::config::ConfigSource::read(&dir.join(crate::run::dir::CONFIG_FILE))?;
    let algo = src.algo()?;
    let labels = Labels::of(&algo).ok_or_else(|| not_online(dir, &algo))?;
    // Every online job's `[online]` has the key, `random` by default.
    let merged: toml::Value = crate::run::config::resolve_plain(&src)?;
    let perturbation = merged.get("online").and_then(|o| o.get("perturbation")).and_then(|p| p.as_str());
    crate::report::score_table(dir, perturbation.unwrap_or("random"), &labels)
}

fn not_online(dir: &Path, algo: &str) -> Error {
    let jobs: Vec<&str> = crate::pipeline::METHODS.iter().map(|m| m.online.algo).collect();
    Error::Input(format!(
        "{}: a run of `{algo}`; `relce-gpu eval` evaluates runs of the online methods ({})",
        dir.display(),
        jobs.join(", ")
    ))
}

/// The factor's grid: 0.5 … 1.5 by 0.1, foot length 0.75 … 1.25 by 0.05.
pub fn grid(factor: &str) -> Vec<f64> {
    let (lo, step) = if factor == "foot" { (0.75, 0.05) } else { (0.5, 0.1) };
    (0..11).map(|i| ((lo + step * f64::from(i)) * 100.0).round() / 100.0).collect()
}

/// The range of the factor the run trained under (ratios drawn per episode; a fixed factor's range is
/// its one value).
fn training_range(factor: &str, spec: &PerturbationSpec) -> (f64, f64) {
    let values = match factor {
        "mass" => spec.mass.values(),
        "damping" => spec.damping.values(),
        "friction" => spec.friction.values(),
        _ => std::slice::from_ref(&spec.foot),
    };
    values.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)))
}

fn perturbation(factor: &str, value: f64) -> Perturbation {
    let mut p = Perturbation::NOMINAL;
    match factor {
        "mass" => p.mass = value,
        "damping" => p.damping = value,
        "friction" => p.friction = value,
        _ => p.foot = value,
    }
    p
}

/// A sweep value as its axis label: two decimals, or as many as it needs (0.125).
fn value_label(value: f64) -> String {
    let short = format!("{value:.2}");
    if short.parse::<f64>() == Ok(value) { short } else { value.to_string() }
}

/// Runs the sweep of `factor` over `values` (the factor's [`grid`] when `None`) with `episodes` per
/// value and policy; returns the files written.
pub fn sweep(target: Target, factor: &str, values: Option<&[f64]>, episodes: usize) -> Result<Vec<PathBuf>> {
    if !FACTORS.contains(&factor) {
        return Err(Error::Input(format!("--sweep `{factor}`: expected one of {}", FACTORS.join(", "))));
    }
    if let Some(v) = values.and_then(|v| v.iter().find(|v| !(v.is_finite() && **v > 0.0))) {
        return Err(Error::Input(format!("--values: {v} is not a finite positive scale")));
    }
    let mut run = target.open()?;
    let (dir, task, step) = (target.dir, run.job.task(), run.step);
    if factor == "foot" && task.foot_geoms().is_empty() {
        return Err(Error::Input(format!("--sweep foot: {} has no foot to lengthen", task.name())));
    }
    let (lo, hi) = training_range(factor, &crate::algo::online::env_config(&run.perturbation, task)?.perturbation);
    // Ascending and distinct, so that the shaded training range is one run of boxes.
    let mut values = values.map_or_else(|| grid(factor), <[f64]>::to_vec);
    values.sort_by(f64::total_cmp);
    values.dedup();
    if values.iter().all(|&v| v >= lo - 1e-9 && v <= hi + 1e-9) {
        eprintln!(
            "note: every {factor} value swept lies inside the range the run trained under ({lo}–{hi}); \
             pass --values (e.g. --values {},{}) to sweep outside it",
            lo / 2.0,
            hi * 2.0
        );
    }
    // Apart from the training (seed) and evaluation environments.
    let seed = crate::algo::online::eval_seed(run.seed).wrapping_add(1_000_000);
    let mut csv = String::from("factor,value,policy,episode,return,normalized,length\n");
    let policies = run.policies();
    // Per policy, per value: the episodes' normalised scores.
    let mut scores: Vec<Vec<Vec<f64>>> = vec![Vec::new(); policies.len()];
    for &value in &values {
        let env =
            EnvConfig { perturbation: PerturbationSpec::fixed(perturbation(factor, value)), ..EnvConfig::default() };
        let mut means = Vec::new();
        for (i, &policy) in policies.iter().enumerate() {
            let summaries = run.job.evaluate_in(policy, &env, seed, episodes)?;
            for (e, s) in summaries.iter().enumerate() {
                let name = run.name(policy);
                let (ret, score, len) = (s.episode_return, s.normalized_score, s.length);
                writeln!(csv, "{factor},{value},{name},{e},{ret},{score},{len}").expect("writing to a string");
            }
            let values: Vec<f64> = summaries.iter().map(|s| s.normalized_score).collect();
            means.push(format!("{} {:.1}", run.name(policy), values.iter().sum::<f64>() / values.len().max(1) as f64));
            scores[i].push(values);
        }
        eprintln!("{factor} {}: {} (mean normalised score, {episodes} episodes)", value_label(value), means.join(", "));
    }
    let csv_path = dir.join(format!("ood_{factor}{}.csv", run.suffix));
    write_atomic(&csv_path, &csv)?;
    let marked_first = values.iter().position(|&v| v >= lo - 1e-9);
    let marked_end = values.iter().rposition(|&v| v <= hi + 1e-9).map(|i| i + 1);
    let marked = match (marked_first, marked_end) {
        (Some(a), Some(b)) if a < b => Some(a..b),
        _ => None,
    };
    let mut written = vec![csv_path];
    // The step goes into the method's legend entry (a longer title would not fit a narrow figure);
    // the offline policy is the same at every checkpoint.
    for (i, &policy) in policies.iter().enumerate() {
        let label = run.label(policy);
        let legend = if policy == Policy::Online { format!("{label} at step {step}") } else { label.to_string() };
        let plot = BoxPlot {
            title: format!("{}: {label}, {factor} scaled (others nominal), {episodes} episodes each", task.name()),
            x_label: format!("{factor} scale"),
            y_label: "normalised score".into(),
            groups: values
                .iter()
                .zip(&scores[i])
                .map(|(&v, s)| BoxGroup { label: value_label(v), values: s.clone() })
                .collect(),
            series_label: legend,
            marked: marked.clone(),
        };
        written.extend(box_plot(&dir.join(format!("ood_{factor}_{}{}", run.name(policy), run.suffix)), &plot)?);
    }
    Ok(written)
}

/// Evaluates ReLCE and the offline policy alone with `episodes` deterministic episodes each under the
/// run's training perturbations (the environments of the run's evaluation at the checkpoint's step,
/// [`crate::algo::online::eval_seed_at`]); writes `perturbed.csv` and returns a
/// table of mean normalised scores, overall and by (mass, damping) ratio.
pub fn perturbed(target: Target, episodes: usize) -> Result<(PathBuf, String)> {
    let mut run = target.open()?;
    let env = crate::algo::online::env_config(&run.perturbation, run.job.task())?;
    let seed = crate::algo::online::eval_seed_at(run.seed, run.step);
    let mut csv = String::from("policy,episode,mass_ratio,damping_ratio,return,normalized,length\n");
    let mut rows: Vec<(Policy, f64, f64, f64)> = Vec::new();
    let mut policies = run.policies();
    policies.reverse();
    for &policy in &policies {
        for (e, s) in run.job.evaluate_in(policy, &env, seed, episodes)?.iter().enumerate() {
            let (m, d) = (s.perturbation.mass, s.perturbation.damping);
            let (name, ret, score, len) = (run.name(policy), s.episode_return, s.normalized_score, s.length);
            writeln!(csv, "{name},{e},{m},{d},{ret},{score},{len}").expect("writing to a string");
            rows.push((policy, m, d, score));
        }
    }
    let path = target.dir.join(format!("perturbed{}.csv", run.suffix));
    write_atomic(&path, &csv)?;
    let mut keys: Vec<(f64, f64)> = rows.iter().map(|r| (r.1, r.2)).collect();
    keys.sort_by(|a, b| a.partial_cmp(b).expect("finite ratios"));
    keys.dedup();
    let mean = |policy: Policy, key: Option<(f64, f64)>| -> (f64, usize) {
        let v: Vec<f64> =
            rows.iter().filter(|r| r.0 == policy && key.is_none_or(|k| (r.1, r.2) == k)).map(|r| r.3).collect();
        (v.iter().sum::<f64>() / v.len().max(1) as f64, v.len())
    };
    let mut table = format!(
        "normalised score under `{}` ({episodes} episodes per policy, {} at step {}):\n",
        run.perturbation, run.labels.online, run.step
    );
    write!(table, "  {:<22}", "mass × damping").expect("writing to a string");
    for &policy in &policies {
        let column = if policy == Policy::Online { run.labels.online } else { "offline" };
        write!(table, " {column:>8}").expect("writing to a string");
    }
    writeln!(table, " {:>9}", "episodes").expect("writing to a string");
    for key in keys.iter().copied().map(Some).chain([None]) {
        write!(table, "  {:<22}", key.map_or("all".to_string(), |(m, d)| format!("{m} × {d}"))).expect("writing");
        for &policy in &policies {
            write!(table, " {:>8.1}", mean(policy, key).0).expect("writing to a string");
        }
        writeln!(table, " {:>9}", mean(Policy::Online, key).1).expect("writing to a string");
    }
    Ok((path, table))
}

/// Runs the prediction check on one perturbed evaluation episode; returns the files written.
pub fn predict(target: Target) -> Result<Vec<PathBuf>> {
    let (config, mut job, step, suffix) = target.open_relce()?;
    let task = job.task;
    let (o, a, h) = (task.obs_dim(), task.act_dim(), job.agent.encoder.config.context);
    let env_config = config.env_config(task)?;
    let seed = crate::algo::online::eval_seed(config.run.seed);
    let (states, actions, perturbation) = record_episode(&mut job, task, &env_config, seed)?;
    let t_len = actions.len() / a;
    if t_len <= h {
        return Err(Error::Input(format!(
            "--predict: the episode ended after {t_len} steps, before a context of H = {h} steps existed to predict from"
        )));
    }
    // Segments start every 10 steps after the first H; one that reaches the episode's end is shorter.
    let starts: Vec<usize> = (h..t_len).step_by(PREDICTION_STEPS).collect();
    let lengths: Vec<usize> = starts.iter().map(|&t| PREDICTION_STEPS.min(t_len - t)).collect();
    let window = |values: &[f32], d: usize, t: usize| values[(t - h) * d..t * d].to_vec();
    let ctx_states: Vec<f32> = starts.iter().flat_map(|&t| window(&states, o, t)).collect();
    let ctx_actions: Vec<f32> = starts.iter().flat_map(|&t| window(&actions, a, t)).collect();
    let latents = job.agent.encoder.latents(&mut job.device, &ctx_states, &ctx_actions, 1)?;
    let l = job.agent.encoder.config.latent_dim;
    // predicted[i] holds segment i's states after 1, 2, … steps (lengths[i] × obs).
    let mut predicted: Vec<Vec<f32>> = vec![Vec::new(); starts.len()];
    for k in 0..PREDICTION_STEPS {
        let active: Vec<usize> = (0..starts.len()).filter(|&i| lengths[i] > k).collect();
        if active.is_empty() {
            break;
        }
        let current: Vec<f32> = active
            .iter()
            .flat_map(|&i| {
                let t = starts[i];
                if k == 0 { states[t * o..(t + 1) * o].to_vec() } else { predicted[i][(k - 1) * o..k * o].to_vec() }
            })
            .collect();
        let step_actions: Vec<f32> = active
            .iter()
            .flat_map(|&i| actions[(starts[i] + k) * a..(starts[i] + k + 1) * a].iter().copied())
            .collect();
        let z: Vec<f32> = active.iter().flat_map(|&i| latents[i * l..(i + 1) * l].iter().copied()).collect();
        let next = job.agent.encoder.predict_next(&mut job.device, &current, &step_actions, &z)?;
        for (row, &i) in next.chunks(o).zip(&active) {
            predicted[i].extend_from_slice(row);
        }
    }
    let mut csv = String::from("start,step,dim,true,predicted\n");
    for (&t, rows) in starts.iter().zip(&predicted) {
        for (k, row) in rows.chunks(o).enumerate() {
            for (d, p) in row.iter().enumerate() {
                let truth = states[(t + k + 1) * o + d];
                writeln!(csv, "{t},{},{d},{truth},{p}", t + k + 1).expect("writing to a string");
            }
        }
    }
    let csv_path = target.dir.join(format!("predictions{suffix}.csv"));
    write_atomic(&csv_path, &csv)?;
    let charts = (0..o)
        .map(|d| {
            let truth = (0..=t_len).map(|t| (t as f64, f64::from(states[t * o + d]))).collect();
            // One series with a NaN between segments, so each 10-step prediction is its own line.
            let mut points = Vec::new();
            for (&t, rows) in starts.iter().zip(&predicted) {
                points.push((t as f64, f64::from(states[t * o + d])));
                points.extend(rows.chunks(o).enumerate().map(|(k, r)| ((t + k + 1) as f64, f64::from(r[d]))));
                points.push((t as f64, f64::NAN));
            }
            LineChart {
                title: format!("state[{d}]"),
                x_label: "episode step".into(),
                y_label: "value".into(),
                series: vec![
                    Series { label: "true".into(), points: truth },
                    Series { label: format!("decoder, {PREDICTION_STEPS}-step open loop"), points },
                ],
                hlines: Vec::new(),
            }
        })
        .collect();
    let p = &perturbation;
    let figure = Panels {
        title: format!(
            "{}: decoder predictions at step {step} along one episode (mass ×{}, damping ×{})",
            task.name(),
            p.mass,
            p.damping
        ),
        columns: 3,
        panels: charts,
    };
    let mut written = vec![csv_path];
    written.extend(panels(&target.dir.join(format!("predictions{suffix}")), &figure)?);
    Ok(written)
}

/// One deterministic ReLCE episode in an evaluation environment: its states (T + 1 rows), actions and
/// perturbation.
fn record_episode(
    job: &mut Relce,
    task: Task,
    env_config: &EnvConfig,
    seed: u64,
) -> Result<(Vec<f32>, Vec<f32>, Perturbation)> {
    let (o, a, h) = (task.obs_dim(), task.act_dim(), job.agent.encoder.config.context);
    let mut env = Env::new(task, env_config, seed, 0)?;
    let mut states: Vec<f32> = env.reset().iter().map(|&v| v as f32).collect();
    let perturbation = env.perturbation();
    let (mut actions, mut context, mut obs64) = (Vec::new(), Context::new(h), vec![0.0f64; o]);
    let (mut ctx_states, mut ctx_actions) = (Vec::new(), Vec::new());
    loop {
        let obs = states[states.len() - o..].to_vec();
        ctx_states.clear();
        ctx_actions.clear();
        context.extend_into((o, a), &mut ctx_states, &mut ctx_actions);
        let out = job.agent.act(&mut job.device, &obs, (&ctx_states, &ctx_actions), true)?;
        let action = chosen_actions(&out, a, &[&context], h);
        context.push(&obs, &action);
        let action64: Vec<f64> = action.iter().map(|&v| f64::from(v)).collect();
        let info = env.step_into(&action64, &mut obs64)?;
        actions.extend_from_slice(&action);
        states.extend(obs64.iter().map(|&v| v as f32));
        if info.terminated || info.truncated {
            return Ok((states, actions, perturbation));
        }
    }
}
