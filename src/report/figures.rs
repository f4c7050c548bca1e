//! The experiment report's figures: per task, every method's learning curve (its mean evaluation
//! score over seeds at each step, with a 95 % bootstrap interval band) and the offline policies'
//! step-0 scores as dashed lines; per task and swept factor, the out-of-distribution box plot (each
//! method's episodes over all its seeds at each value, methods side by side, the training range
//! shaded).

use std::path::{Path, PathBuf};

use crate::Result;
use crate::plot::{Band, BoxSeries, GroupedBoxPlot, HLine, LineChart, Series, banded_line_chart, grouped_box_plot};
use crate::report::Labels;
use crate::report::experiment::{Report, label};
use crate::report::stats;

/// A figure written into the output directory: what it shows and its two files.
#[derive(Clone, Debug)]
pub struct Figure {
    pub caption: String,
    pub svg: PathBuf,
    pub png: PathBuf,
}

/// The learning curve of `task` as drawn: the series, their bands and the step-0 lines; `None`
/// when no run of the task has an evaluation after step 0.
pub fn learning_curve(report: &Report, task: &str) -> Option<(LineChart, Vec<Band>)> {
    let (reps, seed) = (report.options.reps, report.options.seed);
    let (mut series, mut bands) = (Vec::new(), Vec::new());
    // Per offline policy (COMBO serves two methods): its step-0 scores over the runs.
    let mut offline: Vec<(String, Vec<f64>)> = Vec::new();
    for method in &report.methods {
        let runs: Vec<_> = report.runs_of(task, method).filter(|r| !r.evaluations.is_empty()).collect();
        let mut steps: Vec<u64> = runs.iter().flat_map(|r| r.evaluations.iter().map(|s| s.step)).collect();
        steps.sort_unstable();
        steps.dedup();
        let at = |step: u64| -> Vec<f64> {
            runs.iter().filter_map(|r| r.evaluations.iter().find(|s| s.step == step)).map(|s| s.mean).collect()
        };
        let offline_label =
            crate::pipeline::method(method).ok().and_then(|m| Labels::of(m.online.algo)).and_then(|l| l.offline);
        if let (Some(name), true) = (offline_label, steps.first() == Some(&0)) {
            let name = format!("{name} offline policy (step 0)");
            match offline.iter_mut().find(|(l, _)| *l == name) {
                Some((_, values)) => values.extend(at(0)),
                None => offline.push((name, at(0))),
            }
        }
        let line = format!("{} ({} seeds)", label(method), runs.len());
        let (mut points, mut band) = (Vec::new(), Vec::new());
        for &step in steps.iter().filter(|&&s| s > 0) {
            let values = at(step);
            let stream = format!("report.curve.{task}.{method}.{step}");
            let (mean, ci) = stats::mean_interval(&values, reps, seed, &stream);
            points.push((step as f64, mean));
            band.push((step as f64, ci.low, ci.high));
        }
        if !points.is_empty() {
            series.push(Series { label: line.clone(), points });
            bands.push(Band { label: line, points: band });
        }
    }
    if series.is_empty() {
        return None;
    }
    let hlines = offline.into_iter().map(|(label, values)| HLine { label, y: stats::mean(&values) }).collect();
    let chart = LineChart {
        title: format!("{task}: evaluation score during online training"),
        x_label: "environment steps".into(),
        y_label: "normalised score (mean over seeds, 95 % band)".into(),
        series,
        hlines,
    };
    Some((chart, bands))
}

/// Writes `curve_<task>.svg` and `.png` into `out` for every task with evaluations.
pub fn learning_curves(report: &Report, out: &Path) -> Result<Vec<Figure>> {
    let mut figures = Vec::new();
    for task in &report.tasks {
        let Some((chart, bands)) = learning_curve(report, task) else { continue };
        let [svg, png] = banded_line_chart(&out.join(format!("curve_{task}")), &chart, &bands)?;
        let caption = format!(
            "Learning curves on {task}: each method's mean evaluation score over its seeds (shaded: 95 % \
             bootstrap interval of the mean); dashed: the offline policies' scores at step 0."
        );
        figures.push(Figure { caption, svg, png });
    }
    Ok(figures)
}

/// The out-of-distribution box plot of `task` and `factor`: per method, the online policy's
/// episodes of every seed at each value; `None` without sweeps of that factor. The shaded range is
/// the one the runs trained under: the mass and damping ratios their periodic evaluations met,
/// nominal (1) for the factors not perturbed in training.
pub fn ood_plot(report: &Report, task: &str, factor: &str) -> Option<GroupedBoxPlot> {
    let runs: Vec<_> = report.runs.iter().filter(|r| r.run.task == task).collect();
    let mut values: Vec<f64> =
        runs.iter().flat_map(|r| r.ood.iter().filter(|e| e.factor == factor).map(|e| e.value)).collect();
    values.sort_by(f64::total_cmp);
    values.dedup();
    if values.is_empty() {
        return None;
    }
    let mut series = Vec::new();
    for method in &report.methods {
        let Ok(m) = crate::pipeline::method(method) else { continue };
        let with: Vec<_> =
            runs.iter().filter(|r| &r.run.method == method && r.ood.iter().any(|e| e.factor == factor)).collect();
        if with.is_empty() {
            continue;
        }
        let samples = values
            .iter()
            .map(|&v| {
                with.iter()
                    .flat_map(|r| r.ood.iter())
                    .filter(|e| e.factor == factor && e.value == v && e.policy == m.online.algo)
                    .map(|e| e.normalized)
                    .collect()
            })
            .collect();
        series.push(BoxSeries { label: format!("{} ({} seeds)", label(method), with.len()), samples });
    }
    let trained = match factor {
        "mass" | "damping" => {
            let i = usize::from(factor == "damping");
            runs.iter().filter_map(|r| r.trained[i]).reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)))
        }
        _ => Some((1.0, 1.0)),
    };
    let marked = trained.and_then(|(lo, hi)| {
        let first = values.iter().position(|&v| v >= lo - 1e-9)?;
        let end = values.iter().rposition(|&v| v <= hi + 1e-9)? + 1;
        (first < end).then_some(first..end)
    });
    Some(GroupedBoxPlot {
        title: format!("{task}: {factor} scaled (others nominal)"),
        x_label: format!("{factor} scale"),
        y_label: "normalised score (episodes of all seeds)".into(),
        categories: values.iter().map(|v| format!("{v}")).collect(),
        series,
        marked,
    })
}

/// Writes `ood_<task>_<factor>.svg` and `.png` into `out` for every task and factor swept.
pub fn ood_plots(report: &Report, out: &Path) -> Result<Vec<Figure>> {
    let mut figures = Vec::new();
    for task in &report.tasks {
        for factor in crate::eval::FACTORS {
            let Some(plot) = ood_plot(report, task, factor) else { continue };
            let [svg, png] = grouped_box_plot(&out.join(format!("ood_{task}_{factor}")), &plot)?;
            let caption = format!(
                "Out of distribution on {task}: {factor} scaled to each value (the other factors nominal), each \
                 method's online policy side by side over the episodes of all its seeds; shaded: the range it \
                 trained under."
            );
            figures.push(Figure { caption, svg, png });
        }
    }
    Ok(figures)
}
