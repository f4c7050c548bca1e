//! What an online method's run (ReLCE, Adaptive BC, PEX) reports, read back from its `eval.csv`: the
//! score table (the offline policy alone at step 0 against the method at its last evaluation, both
//! under the run's perturbations, by mass and damping ratio where those vary, the method's best
//! evaluation where the run ended below it, and its score at every evaluation, so that a dip before
//! the end shows) and the learning curve with the offline score as a reference line. The experiment
//! report over many runs (`relce-gpu report`) lives in the submodules: its runs and table
//! ([`experiment`]), statistics ([`stats`]), tables as text ([`tables`]), figures ([`figures`]) and
//! page ([`html`]).

pub mod experiment;
pub mod figures;
pub mod html;
pub mod stats;
pub mod tables;

use std::path::{Path, PathBuf};

use crate::Result;
use crate::plot::{HLine, LineChart, Series, line_chart};
use crate::run::log::{EVAL_CSV, EvalEpisode, read_eval_csv};

/// The normalised scores of one evaluation: mean, sample std and count of its episodes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Score {
    pub step: u64,
    pub mean: f64,
    pub std: f64,
    pub episodes: usize,
}

/// An episode's score: the D4RL-normalised one, else its return.
pub(crate) fn score(e: &EvalEpisode) -> f64 {
    e.normalized.unwrap_or(e.ret)
}

/// Every evaluation of the run at `dir`, in step order.
pub fn evaluations(dir: &Path) -> Result<Vec<Score>> {
    Ok(scores(&read_eval_csv(&dir.join(EVAL_CSV))?))
}

/// The evaluations among `eval.csv`'s rows, in step order.
fn scores(rows: &[(u64, EvalEpisode)]) -> Vec<Score> {
    rows.chunk_by(|a, b| a.0 == b.0)
        .map(|evaluation| {
            let values: Vec<f64> = evaluation.iter().map(|(_, e)| score(e)).collect();
            let n = values.len() as f64;
            let mean = values.iter().sum::<f64>() / n;
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
            Score { step: evaluation[0].0, mean, std: var.sqrt(), episodes: values.len() }
        })
        .collect()
}

/// What the table and plot call the two policies of a run: the one at step 0 (the offline one, `COMBO`) and the online
/// method (`ReLCE`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Labels {
    /// The offline policy the method starts from (`COMBO`); none for a method trained from scratch
    /// online, whose step 0 evaluates its untrained policy.
    pub offline: Option<&'static str>,
    pub online: &'static str,
}

impl Labels {
    /// The labels of runs of the online job `algo` (`relce`, `adaptive-bc`, `pex`), if it is one.
    pub fn of(algo: &str) -> Option<Labels> {
        let method = crate::pipeline::METHODS.iter().find(|m| m.online.algo == algo)?;
        Some(Labels { offline: method.offline.as_ref().map(|j| j.label), online: method.online.label })
    }

    /// The policy evaluated at step 0, as the score table names it.
    pub fn start(&self) -> String {
        match self.offline {
            Some(offline) => format!("offline policy ({offline})"),
            None => "untrained policy (step 0)".into(),
        }
    }

    /// The step-0 line of the learning curve.
    fn start_line(&self) -> String {
        match self.offline {
            Some(offline) => format!("offline policy alone ({offline}, step 0)"),
            None => self.start(),
        }
    }
}

/// The table printed at the end of `relce-gpu train`.
pub fn score_table(dir: &Path, perturbation: &str, labels: &Labels) -> Result<String> {
    let rows = read_eval_csv(&dir.join(EVAL_CSV))?;
    let scores = scores(&rows);
    let line = |label: &str, s: Option<&Score>| match s {
        Some(s) => {
            format!("  {label:<24} {:>6.1} ± {:<5.1} (step {}, {} episodes)\n", s.mean, s.std, s.step, s.episodes)
        }
        None => format!("  {label:<24} not evaluated\n"),
    };
    let offline = scores.iter().find(|s| s.step == 0);
    let last = scores.last().filter(|s| s.step > 0);
    let mut text = format!("\nnormalised score under perturbation `{perturbation}`:\n");
    text.push_str(&line(&labels.start(), offline));
    text.push_str(&line(labels.online, last));
    // The best evaluation's state is kept (`best/`); worth a line when the run ended below it.
    let best_step = crate::run::checkpoint::best(&dir.join(crate::run::dir::BEST_DIR))?.map(|(step, _, _)| step);
    if let Some(best) = scores.iter().find(|s| Some(s.step) == best_step)
        && last.is_some_and(|l| best.mean > l.mean)
    {
        text.push_str(&line(&format!("{}, best evaluation", labels.online), Some(best)));
        text.push_str(&format!(
            "    kept in {}: `relce-gpu eval --run {} --checkpoint best --episodes 10` evaluates it\n",
            dir.join(crate::run::dir::BEST_DIR).display(),
            dir.display()
        ));
    }
    if let Some(last) = last {
        let at = |step: u64| -> Vec<&EvalEpisode> { rows.iter().filter(|r| r.0 == step).map(|r| &r.1).collect() };
        let (first, final_rows) = (at(0), at(last.step));
        let ratios: [(&str, Ratio); 2] = [("mass", |e| e.mass_ratio), ("damping", |e| e.damping_ratio)];
        for (factor, ratio) in ratios {
            text.push_str(&by_ratio(factor, ratio, &first, &final_rows, labels.online));
        }
    }
    let curve: Vec<String> =
        scores.iter().filter(|s| s.step > 0).map(|s| format!("{} {:.1}", steps(s.step), s.mean)).collect();
    if !curve.is_empty() {
        text.push_str(&format!("  {} at each evaluation (step score):\n", labels.online));
        for row in curve.chunks(10) {
            text.push_str(&format!("    {}\n", row.join(", ")));
        }
    }
    let stem = dir.join(LEARNING_CURVE);
    text.push_str(&format!("plots: {}.png (and .svg)\n", stem.display()));
    Ok(text)
}

/// One perturbation ratio of an evaluation episode.
type Ratio = fn(&EvalEpisode) -> Option<f64>;

/// The mean score of the offline policy (step 0) and of the online method (`label`, its last
/// evaluation) at each value of one perturbation ratio, with the method's episode count; empty when
/// the ratio takes one value or none at the last evaluation.
fn by_ratio(factor: &str, ratio: Ratio, offline: &[&EvalEpisode], relce: &[&EvalEpisode], label: &str) -> String {
    let mut values: Vec<f64> = relce.iter().filter_map(|e| ratio(e)).collect();
    values.sort_by(f64::total_cmp);
    values.dedup();
    if values.len() < 2 {
        return String::new();
    }
    let mean = |episodes: &[&EvalEpisode], value: f64| -> Option<(f64, usize)> {
        let scores: Vec<f64> = episodes.iter().filter(|e| ratio(e) == Some(value)).map(|e| score(e)).collect();
        (!scores.is_empty()).then(|| (scores.iter().sum::<f64>() / scores.len() as f64, scores.len()))
    };
    let mut text = format!("  {:<23} {:>8} {:>8} {:>9}\n", format!("by {factor} ratio"), "offline", label, "episodes");
    for value in values {
        let offline = mean(offline, value).map_or("–".to_string(), |(m, _)| format!("{m:.1}"));
        let (relce, n) = mean(relce, value).expect("a value of these episodes");
        text.push_str(&format!("    ×{value:<20} {offline:>8} {relce:>8.1} {n:>9}\n"));
    }
    text
}

/// A step count as the table prints it: `25k` for whole thousands.
fn steps(step: u64) -> String {
    if step.is_multiple_of(1000) { format!("{}k", step / 1000) } else { step.to_string() }
}

/// Stem of the learning-curve plot in the run directory.
pub const LEARNING_CURVE: &str = "learning_curve";

/// Writes `learning_curve.svg` and `.png`: the method's evaluations after step 0, and the step-0
/// score (the offline policy's, or the untrained one's) as a dashed line.
pub fn learning_curve(dir: &Path, labels: &Labels) -> Result<Vec<PathBuf>> {
    let scores = evaluations(dir)?;
    let points: Vec<(f64, f64)> = scores.iter().filter(|s| s.step > 0).map(|s| (s.step as f64, s.mean)).collect();
    let hlines = scores
        .iter()
        .find(|s| s.step == 0)
        .map(|s| HLine { label: labels.start_line(), y: s.mean })
        .into_iter()
        .collect();
    let chart = LineChart {
        title: format!("{} under perturbed dynamics: evaluation score", labels.online),
        x_label: "environment steps".into(),
        y_label: "normalised score (mean of evaluation episodes)".into(),
        series: vec![Series { label: labels.online.into(), points }],
        hlines,
    };
    Ok(line_chart(&dir.join(LEARNING_CURVE), &chart)?.to_vec())
}
