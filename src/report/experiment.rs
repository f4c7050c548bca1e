//! The experiment report's numbers: the runs (one online run directory each, with its method, task
//! and seed), each run's score for the table, and the table over tasks × methods with the paper's
//! numbers beside ours, the IQMs with their intervals and the probability that ReLCE beats each
//! baseline (definitions in [`super::stats`]). Everything is read and computed before anything is
//! written, so bad input leaves the output directory untouched.
//!
//! A run's score is the mean normalised score (else return) of its final evaluation,
//! `final_eval.csv`; a run without one (an older run, or one not finished) is scored by its last evaluation in `eval.csv`
//! after step 0, and the report names it; a run with neither is listed as missing.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::pipeline::METHODS;
use crate::report::stats::{self, Interval};
use crate::report::{Labels, Score, score, scores};
use crate::run::dir::CONFIG_FILE;
use crate::run::log::{EVAL_CSV, FINAL_EVAL_CSV, read_eval_csv};

/// The method whose results the others are compared against (probability of improvement).
pub const OURS: &str = "relce";

/// The paper's Table 1 (`experiments/paper-table1.csv`, citing its source in its header).
const PAPER_TABLE: &str = include_str!("../../experiments/paper-table1.csv");

/// One online run of the report.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReportRun {
    /// The method (`relce`, `adaptive-bc`, …: `pipeline::METHODS`).
    pub method: String,
    pub task: String,
    pub seed: u64,
    /// The online run's directory.
    pub dir: PathBuf,
}

impl ReportRun {
    /// The online run at `dir`, as its `config.toml` names it (`run.algo`: the method whose online
    /// job it is; `run.task`; `run.seed`).
    pub fn of_dir(dir: &Path) -> Result<ReportRun> {
        let file = dir.join(CONFIG_FILE);
        if !file.is_file() {
            return Err(Error::Input(format!(
                "{}: not a run directory (no {CONFIG_FILE}); give online run directories or an experiment file",
                dir.display()
            )));
        }
        let src = crate::run::config::ConfigSource::read(&file)?;
        let algo = src.algo()?;
        let Some(method) = METHODS.iter().find(|m| m.online.algo == algo) else {
            let jobs: Vec<&str> = METHODS.iter().map(|m| m.online.algo).collect();
            return Err(Error::Input(format!(
                "{}: a run of `{algo}`, not an online run; `relce-gpu report` reads the runs of the online jobs ({})",
                dir.display(),
                jobs.join(", ")
            )));
        };
        let config: toml::Value = crate::run::config::resolve_plain(&src)?;
        let run = config.get("run");
        let task = run.and_then(|r| r.get("task")).and_then(|t| t.as_str());
        let Some(task) = task else {
            return Err(Error::Input(format!("{}: `run.task` is missing or not a string", file.display())));
        };
        let seed = match run.and_then(|r| r.get("seed")) {
            None => 0,
            Some(s) => s.as_integer().and_then(|s| u64::try_from(s).ok()).ok_or_else(|| {
                Error::Input(format!("{}: `run.seed` = {s} is not a non-negative integer", file.display()))
            })?,
        };
        Ok(ReportRun { method: method.name.into(), task: task.into(), seed, dir: dir.to_path_buf() })
    }

    /// What the report calls the run: `ReLCE on hopper-medium, seed 0 (DIR)`.
    pub fn describe(&self) -> String {
        format!("{} on {}, seed {} ({})", label(&self.method), self.task, self.seed, self.dir.display())
    }
}

/// The column label of a method (`ReLCE`), its name where it is none of `METHODS`.
pub fn label(method: &str) -> String {
    crate::pipeline::method(method)
        .ok()
        .and_then(|m| Labels::of(m.online.algo))
        .map_or_else(|| method.to_string(), |l| l.online.to_string())
}

/// Where a run's table score comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// Its final evaluation (`final_eval.csv`).
    Final,
    /// Its last periodic evaluation (`eval.csv`), at this step: a run without a final one (older, or not
    /// finished).
    LastEvaluation(u64),
    /// No evaluation after step 0: the reason.
    Missing(String),
}

/// One run as the report reads it.
#[derive(Clone, Debug)]
pub struct RunResult {
    pub run: ReportRun,
    /// Mean score of the episodes of its final (else last) evaluation; `None` when missing.
    pub score: Option<f64>,
    /// Episodes that score is the mean of.
    pub episodes: usize,
    pub source: Source,
    /// Its periodic evaluations (`eval.csv`), step 0 (the offline or untrained policy) first.
    pub evaluations: Vec<Score>,
    /// The range of mass and damping ratios its periodic evaluations met (the training range).
    pub trained: [Option<(f64, f64)>; 2],
    /// Its out-of-distribution sweeps (`ood_<factor>.csv` of `relce-gpu eval --sweep`).
    pub ood: Vec<OodEpisode>,
}

/// One episode of an out-of-distribution sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct OodEpisode {
    pub factor: String,
    pub value: f64,
    /// The online job's name (`relce`, …) or `offline`.
    pub policy: String,
    pub normalized: f64,
}

/// The header of `ood_<factor>.csv` (`crate::eval::sweep`).
const OOD_HEADER: &str = "factor,value,policy,episode,return,normalized,length";

/// The episodes of the run's `ood_<factor>.csv` files (the newest checkpoint's sweeps).
fn read_ood(dir: &Path) -> Result<Vec<OodEpisode>> {
    let mut episodes = Vec::new();
    for factor in crate::eval::FACTORS {
        let path = dir.join(format!("ood_{factor}.csv"));
        if !path.is_file() {
            continue;
        }
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io("reading", &path, e))?;
        let mut lines = text.lines();
        if lines.next() != Some(OOD_HEADER) {
            return Err(Error::Input(format!("{}: expected the header `{OOD_HEADER}`", path.display())));
        }
        for (n, line) in lines.enumerate() {
            let bad = |what: &str| Error::Input(format!("{} line {}: {what}", path.display(), n + 2));
            let f: Vec<&str> = line.split(',').collect();
            let [factor, value, policy, _, _, normalized, _] = f[..] else { return Err(bad("expected 7 fields")) };
            let num = |s: &str| s.parse::<f64>().map_err(|_| bad(&format!("`{s}` is not a number")));
            let (value, normalized) = (num(value)?, num(normalized)?);
            episodes.push(OodEpisode { factor: factor.into(), value, policy: policy.into(), normalized });
        }
    }
    Ok(episodes)
}

impl RunResult {
    /// Reads the run's `final_eval.csv` and `eval.csv`.
    pub fn read(run: ReportRun) -> Result<RunResult> {
        let eval_path = run.dir.join(EVAL_CSV);
        let rows = if eval_path.is_file() { read_eval_csv(&eval_path)? } else { Vec::new() };
        let evaluations = scores(&rows);
        let range = |ratio: fn(&crate::run::log::EvalEpisode) -> Option<f64>| {
            rows.iter()
                .filter_map(|(_, e)| ratio(e))
                .fold(None, |r: Option<(f64, f64)>, v| Some(r.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v)))))
        };
        let trained = [range(|e| e.mass_ratio), range(|e| e.damping_ratio)];
        let final_path = run.dir.join(FINAL_EVAL_CSV);
        let (score, episodes, source) = if final_path.is_file() {
            let rows = read_eval_csv(&final_path)?;
            if rows.is_empty() {
                (None, 0, Source::Missing(format!("{FINAL_EVAL_CSV} has no episodes")))
            } else {
                let values: Vec<f64> = rows.iter().map(|(_, e)| score(e)).collect();
                (Some(stats::mean(&values)), values.len(), Source::Final)
            }
        } else {
            match evaluations.last().filter(|s| s.step > 0) {
                Some(last) => (Some(last.mean), last.episodes, Source::LastEvaluation(last.step)),
                None if eval_path.is_file() => (
                    None,
                    0,
                    Source::Missing(format!("no {FINAL_EVAL_CSV}, and {EVAL_CSV} has no evaluation after step 0")),
                ),
                None if !run.dir.is_dir() => (None, 0, Source::Missing("not run (no directory)".into())),
                None => (None, 0, Source::Missing(format!("neither {FINAL_EVAL_CSV} nor {EVAL_CSV}"))),
            }
        };
        let ood = read_ood(&run.dir)?;
        Ok(RunResult { run, score, episodes, source, evaluations, trained, ood })
    }
}

/// One number of the paper's Table 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaperScore {
    pub mean: f64,
    pub std: f64,
}

/// The paper's Table 1: (task, method, score) in its row and column order.
pub fn paper_table() -> Result<Vec<(String, String, PaperScore)>> {
    let bad = |n: usize, what: &str| Error::Input(format!("experiments/paper-table1.csv line {}: {what}", n + 1));
    let mut rows = Vec::new();
    let mut lines = PAPER_TABLE.lines().enumerate().filter(|(_, l)| !l.starts_with('#') && !l.trim().is_empty());
    if lines.next().map(|(_, l)| l) != Some("task,paper_task,method,mean,std") {
        return Err(bad(0, "expected the header `task,paper_task,method,mean,std`"));
    }
    for (n, line) in lines {
        let f: Vec<&str> = line.split(',').collect();
        let [task, _, method, mean, std] = f[..] else { return Err(bad(n, "expected 5 fields")) };
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad(n, &format!("`{s}` is not a number")));
        rows.push((task.to_string(), method.to_string(), PaperScore { mean: num(mean)?, std: num(std)? }));
    }
    Ok(rows)
}

/// One task × method of the table.
#[derive(Clone, Debug)]
pub struct Cell {
    pub task: String,
    pub method: String,
    /// The runs' scores, by seed.
    pub scores: Vec<f64>,
    pub mean: f64,
    /// Sample std over seeds; `None` for one seed.
    pub std: Option<f64>,
    pub iqm: f64,
    /// IQM's stratified-bootstrap interval.
    pub ci: Interval,
    pub paper: Option<PaperScore>,
}

impl Cell {
    /// Our mean minus the paper's.
    pub fn diff(&self) -> Option<f64> {
        self.paper.map(|p| self.mean - p.mean)
    }
}

/// A method's IQM over all its task × seed scores.
#[derive(Clone, Debug)]
pub struct Aggregate {
    pub method: String,
    pub tasks: usize,
    pub scores: usize,
    pub iqm: f64,
    pub ci: Interval,
}

/// Probability that ReLCE's score exceeds a baseline's: on one task, or averaged over the tasks both
/// have (`task: None`).
#[derive(Clone, Debug)]
pub struct Improvement {
    pub baseline: String,
    pub task: Option<String>,
    pub p: f64,
    pub ci: Interval,
    /// Seeds of ReLCE and of the baseline (summed over tasks for the average).
    pub seeds: (usize, usize),
}

/// What the statistics need besides the runs.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Bootstrap replications per interval.
    pub reps: usize,
    /// Seed of every bootstrap stream.
    pub seed: u64,
}

impl Default for Options {
    fn default() -> Self {
        Options { reps: stats::DEFAULT_REPS, seed: 0 }
    }
}

/// Everything the report shows.
#[derive(Clone, Debug)]
pub struct Report {
    /// Every run, scored or missing, in task, method, seed order.
    pub runs: Vec<RunResult>,
    /// Rows and columns: the paper's order, then others as they appear.
    pub tasks: Vec<String>,
    pub methods: Vec<String>,
    /// The cells with at least one scored run, task-major.
    pub cells: Vec<Cell>,
    pub aggregates: Vec<Aggregate>,
    /// Per baseline: each task, then the average over tasks.
    pub improvements: Vec<Improvement>,
    /// The paper's Table 1 ([`paper_table`]).
    pub paper: Vec<(String, String, PaperScore)>,
    pub options: Options,
}

impl Report {
    /// The cell of `task` × `method`, if any run of it was scored.
    pub fn cell(&self, task: &str, method: &str) -> Option<&Cell> {
        self.cells.iter().find(|c| c.task == task && c.method == method)
    }

    /// The paper's number for `task` × `method`.
    pub fn paper(&self, task: &str, method: &str) -> Option<PaperScore> {
        self.paper.iter().find(|(t, m, _)| t == task && m == method).map(|p| p.2)
    }

    /// The runs scored from their last periodic evaluation (no final evaluation).
    pub fn without_final(&self) -> impl Iterator<Item = &RunResult> {
        self.runs.iter().filter(|r| matches!(r.source, Source::LastEvaluation(_)))
    }

    /// The runs with no score.
    pub fn missing(&self) -> impl Iterator<Item = &RunResult> {
        self.runs.iter().filter(|r| r.score.is_none())
    }

    /// The runs of `task` × `method`.
    pub fn runs_of<'a>(&'a self, task: &'a str, method: &'a str) -> impl Iterator<Item = &'a RunResult> {
        self.runs.iter().filter(move |r| r.run.task == task && r.run.method == method)
    }
}

/// Reads every run and computes the report; an `Error::Input` for no runs or two runs of the same
/// method, task and seed.
pub fn build(runs: Vec<ReportRun>, options: Options) -> Result<Report> {
    if runs.is_empty() {
        return Err(Error::Input(
            "no runs to report: give an experiment file (.toml) or online run directories".into(),
        ));
    }
    if options.reps == 0 {
        return Err(Error::Input("--reps 0: the intervals need at least one bootstrap replication".into()));
    }
    for (i, a) in runs.iter().enumerate() {
        if let Some(b) = runs[..i].iter().find(|b| (&b.method, &b.task, b.seed) == (&a.method, &a.task, a.seed)) {
            return Err(Error::Input(format!(
                "two runs of {} on {} with seed {}: {} and {}; give one",
                a.method,
                a.task,
                a.seed,
                b.dir.display(),
                a.dir.display()
            )));
        }
    }
    let paper = paper_table()?;
    let order = |mut known: Vec<String>, given: Vec<&String>| {
        known.retain(|k| given.contains(&k));
        for g in given {
            if !known.contains(g) {
                known.push(g.clone());
            }
        }
        known
    };
    let mut paper_tasks: Vec<String> = paper.iter().map(|r| r.0.clone()).collect();
    paper_tasks.dedup();
    let mut paper_methods: Vec<String> = Vec::new();
    for (_, m, _) in &paper {
        if !paper_methods.contains(m) {
            paper_methods.push(m.clone());
        }
    }
    let tasks = order(paper_tasks, runs.iter().map(|r| &r.task).collect());
    let methods = order(paper_methods, runs.iter().map(|r| &r.method).collect());
    let mut results = runs.into_iter().map(RunResult::read).collect::<Result<Vec<_>>>()?;
    let position = |list: &[String], x: &str| list.iter().position(|t| t == x);
    results.sort_by_key(|r| (position(&tasks, &r.run.task), position(&methods, &r.run.method), r.run.seed));

    let scores_of = |task: &str, method: &str| -> Vec<f64> {
        results.iter().filter(|r| r.run.task == task && r.run.method == method).filter_map(|r| r.score).collect()
    };
    let (reps, seed) = (options.reps, options.seed);
    let mut cells = Vec::new();
    for task in &tasks {
        for method in &methods {
            let scores = scores_of(task, method);
            if scores.is_empty() {
                continue;
            }
            let (iqm, ci) = stats::iqm_interval(&scores, reps, seed, &format!("report.iqm.{task}.{method}"));
            let paper = paper.iter().find(|p| (&p.0, &p.1) == (task, method)).map(|p| p.2);
            let (mean, std) = (stats::mean(&scores), stats::sample_std(&scores));
            cells.push(Cell { task: task.clone(), method: method.clone(), scores, mean, std, iqm, ci, paper });
        }
    }
    let strata =
        |method: &str, tasks: &[&String]| -> Vec<Vec<f64>> { tasks.iter().map(|t| scores_of(t, method)).collect() };
    let mut aggregates = Vec::new();
    for method in &methods {
        let with: Vec<&String> = tasks.iter().filter(|t| !scores_of(t, method).is_empty()).collect();
        if with.is_empty() {
            continue;
        }
        let s = strata(method, &with);
        let (iqm, ci) = stats::aggregate_iqm_interval(&s, reps, seed, &format!("report.iqm.all.{method}"));
        let n = s.iter().map(Vec::len).sum();
        aggregates.push(Aggregate { method: method.clone(), tasks: with.len(), scores: n, iqm, ci });
    }
    let mut improvements = Vec::new();
    for baseline in methods.iter().filter(|m| *m != OURS) {
        let both: Vec<&String> =
            tasks.iter().filter(|t| !scores_of(t, OURS).is_empty() && !scores_of(t, baseline).is_empty()).collect();
        for task in &both {
            let (x, y) = (vec![scores_of(task, OURS)], vec![scores_of(task, baseline)]);
            let (p, ci) = stats::poi_interval(&x, &y, reps, seed, &format!("report.poi.{task}.{baseline}"));
            let seeds = (x[0].len(), y[0].len());
            improvements.push(Improvement { baseline: baseline.clone(), task: Some((*task).clone()), p, ci, seeds });
        }
        if !both.is_empty() {
            let (x, y) = (strata(OURS, &both), strata(baseline, &both));
            let (p, ci) = stats::poi_interval(&x, &y, reps, seed, &format!("report.poi.all.{baseline}"));
            let seeds = (x.iter().map(Vec::len).sum(), y.iter().map(Vec::len).sum());
            improvements.push(Improvement { baseline: baseline.clone(), task: None, p, ci, seeds });
        }
    }
    Ok(Report { runs: results, tasks, methods, cells, aggregates, improvements, paper, options })
}

/// Writes the report into `out` (created if missing): `table.csv`, `poi.csv`, `table.md`,
/// `table.tex`, the learning curves, the out-of-distribution box plots and `report.html`; returns
/// the files written.
pub fn write(report: &Report, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| Error::io("creating directory", out, e))?;
    let mut written = Vec::new();
    let mut text = |name: &str, contents: String| -> Result<()> {
        let path = out.join(name);
        crate::files::write_atomic(&path, contents)?;
        written.push(path);
        Ok(())
    };
    text("table.csv", super::tables::table_csv(report))?;
    text("poi.csv", super::tables::poi_csv(report))?;
    text("table.md", super::tables::markdown(report))?;
    text("table.tex", super::tables::latex(report))?;
    let curves = super::figures::learning_curves(report, out)?;
    let ood = super::figures::ood_plots(report, out)?;
    let sections: [(&str, &[super::figures::Figure]); 2] =
        [("Learning curves", &curves), ("Out-of-distribution dynamics", &ood)];
    text("report.html", super::html::page(report, &sections)?)?;
    written.extend(curves.iter().chain(&ood).flat_map(|f| [f.svg.clone(), f.png.clone()]));
    Ok(written)
}

/// The online runs of the experiment file `file` (`crate::experiment`), whether they ran or not:
/// those that did not are listed as missing.
pub fn runs_of_experiment(file: &Path) -> Result<Vec<ReportRun>> {
    let exp = crate::experiment::read(file)?;
    let plan = crate::experiment::plan(&exp)?;
    Ok(plan
        .runs
        .iter()
        .map(|r| ReportRun {
            method: r.method.clone(),
            task: r.task.clone(),
            seed: r.seed,
            dir: plan.online_dir(r).to_path_buf(),
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_table_has_ten_tasks_by_six_methods() {
        let rows = paper_table().expect("the shipped table parses");
        assert_eq!(rows.len(), 60);
        let mut tasks: Vec<&str> = rows.iter().map(|r| r.0.as_str()).collect();
        tasks.dedup();
        assert_eq!(tasks.len(), 10);
        assert_eq!(tasks[0], "hopper-medium");
        // Every method is one of ours, so its column finds our runs.
        assert!(rows.iter().all(|r| crate::pipeline::method(&r.1).is_ok()), "{rows:?}");
        let cell = |t: &str, m: &str| rows.iter().find(|r| r.0 == t && r.1 == m).map(|r| r.2);
        assert_eq!(cell("walker2d-expert", "relce"), Some(PaperScore { mean: 104.37, std: 3.04 }));
        assert_eq!(cell("invertedpendulum-replay", "pearl"), Some(PaperScore { mean: 74.73, std: 16.85 }));
    }
}
