//! The experiment report's tables as text: `table.csv` (long format, one row per task × method and
//! one per method over all tasks), `poi.csv` (probability of improvement), the Markdown report
//! (`table.md`: Table 1's layout, rows tasks and columns methods, then the IQMs, the probabilities of
//! improvement and the notes) and `table.tex` (a LaTeX tabular of Table 1's layout).

use std::fmt::Write as _;

use crate::report::experiment::{Report, Source, label};
use crate::run::log::csv_f64;

/// The header of `table.csv`.
pub const TABLE_HEADER: &str = "task,method,seeds,mean,std,iqm,ci_low,ci_high,paper,diff";

/// The header of `poi.csv`.
pub const POI_HEADER: &str = "baseline,task,p,ci_low,ci_high,relce_seeds,baseline_seeds";

/// The task name of the rows over all tasks.
pub const ALL_TASKS: &str = "all";

fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, csv_f64)
}

/// `table.csv`: per task × method the seeds scored, mean, sample std, IQM with its interval, the
/// paper's mean and ours minus it; then per method the IQM over all its task × seed scores
/// (task `all`, `seeds` counting every score).
pub fn table_csv(report: &Report) -> String {
    let mut out = format!("{TABLE_HEADER}\n");
    for c in &report.cells {
        let (ci, paper) = (c.ci, c.paper.map(|p| p.mean));
        let row = [
            c.task.clone(),
            c.method.clone(),
            c.scores.len().to_string(),
            csv_f64(c.mean),
            opt(c.std),
            csv_f64(c.iqm),
            csv_f64(ci.low),
            csv_f64(ci.high),
            opt(paper),
            opt(c.diff()),
        ];
        writeln!(out, "{}", row.join(",")).expect("writing to a string");
    }
    for a in &report.aggregates {
        let (iqm, lo, hi) = (csv_f64(a.iqm), csv_f64(a.ci.low), csv_f64(a.ci.high));
        writeln!(out, "{ALL_TASKS},{},{},,,{iqm},{lo},{hi},,", a.method, a.scores).expect("writing to a string");
    }
    out
}

/// `poi.csv`: per baseline, P(ReLCE > baseline) on each task, then averaged over tasks (task `all`).
pub fn poi_csv(report: &Report) -> String {
    let mut out = format!("{POI_HEADER}\n");
    for i in &report.improvements {
        let task = i.task.as_deref().unwrap_or(ALL_TASKS);
        let (p, lo, hi) = (csv_f64(i.p), csv_f64(i.ci.low), csv_f64(i.ci.high));
        writeln!(out, "{},{task},{p},{lo},{hi},{},{}", i.baseline, i.seeds.0, i.seeds.1).expect("writing to a string");
    }
    out
}

/// A cell of Table 1's layout: ours (`mean ± std`, `–` without runs) and the paper's mean (empty
/// where the paper has none).
fn cell_text(report: &Report, task: &str, method: &str) -> (String, String) {
    let paper = report.paper(task, method).map_or_else(String::new, |p| format!("{:.1}", p.mean));
    let ours = report.cell(task, method).map_or_else(
        || "–".to_string(),
        |c| format!("{:.1}{}", c.mean, c.std.map_or_else(String::new, |s| format!(" ± {s:.1}"))),
    );
    (ours, paper)
}

/// A table as text cells: the header, then the rows.
pub struct Grid {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

fn header(report: &Report, first: &str) -> Vec<String> {
    std::iter::once(first.to_string()).chain(report.methods.iter().map(|m| label(m))).collect()
}

/// Table 1's layout: per task, per method `mean ± std (paper: x)`.
pub fn table1(report: &Report) -> Grid {
    let rows = report
        .tasks
        .iter()
        .map(|task| {
            let cells = report.methods.iter().map(|method| {
                let (ours, paper) = cell_text(report, task, method);
                if paper.is_empty() { ours } else { format!("{ours} (paper: {paper})") }
            });
            std::iter::once(task.clone()).chain(cells).collect()
        })
        .collect();
    Grid { header: header(report, "task"), rows }
}

/// Per task, per method `IQM [low, high]`; last, the IQM over all tasks.
pub fn iqm_table(report: &Report) -> Grid {
    let mut rows: Vec<Vec<String>> = report
        .tasks
        .iter()
        .map(|task| {
            let cells = report.methods.iter().map(|method| {
                report
                    .cell(task, method)
                    .map_or("–".into(), |c| format!("{:.1} [{:.1}, {:.1}]", c.iqm, c.ci.low, c.ci.high))
            });
            std::iter::once(task.clone()).chain(cells).collect()
        })
        .collect();
    let all =
        report.methods.iter().map(|method| {
            report.aggregates.iter().find(|a| &a.method == method).map_or("–".into(), |a| {
                format!("{:.1} [{:.1}, {:.1}] ({} tasks)", a.iqm, a.ci.low, a.ci.high, a.tasks)
            })
        });
    rows.push(std::iter::once("all tasks".to_string()).chain(all).collect());
    Grid { header: header(report, "task"), rows }
}

/// Per baseline and task (then averaged over tasks): P(ReLCE > baseline) with its interval.
pub fn poi_table(report: &Report) -> Grid {
    let rows = report
        .improvements
        .iter()
        .map(|i| {
            let task = i.task.clone().unwrap_or_else(|| "average over tasks".into());
            let p = format!("{:.2} [{:.2}, {:.2}]", i.p, i.ci.low, i.ci.high);
            vec![label(&i.baseline), task, p, format!("{} vs {}", i.seeds.0, i.seeds.1)]
        })
        .collect();
    let header = ["baseline", "task", "P(ReLCE > baseline) [95 % interval]", "seeds (ReLCE vs baseline)"];
    Grid { header: header.map(String::from).to_vec(), rows }
}

/// Section titles of the report, shared by the Markdown and the HTML.
pub const TABLE1_TITLE: &str = "Table 1: final evaluation score, mean ± std over seeds (paper's mean)";
pub const IQM_TITLE: &str = "Interquartile mean with 95 % stratified-bootstrap interval";
pub const POI_TITLE: &str = "Probability that ReLCE's score exceeds the baseline's";
/// What the probability section says without a pair to compare.
pub const NO_POI: &str = "No task has runs of ReLCE and of a baseline: nothing to compare.";

fn markdown_grid(grid: &Grid) -> String {
    let row = |cells: &[String]| format!("| {} |\n", cells.join(" | "));
    let mut out = row(&grid.header);
    out.push_str(&row(&vec!["---".to_string(); grid.header.len()]));
    for r in &grid.rows {
        out.push_str(&row(r));
    }
    out
}

/// `table.md`: Table 1's layout, the IQMs, the probabilities of improvement and the notes.
pub fn markdown(report: &Report) -> String {
    let mut out = format!("# Experiment report\n\n{}\n\n", protocol(report));
    write!(out, "## {TABLE1_TITLE}\n\n{}\n", markdown_grid(&table1(report))).expect("writing to a string");
    write!(out, "## {IQM_TITLE}\n\n{}\n", markdown_grid(&iqm_table(report))).expect("writing to a string");
    write!(out, "## {POI_TITLE}\n\n").expect("writing to a string");
    if report.improvements.is_empty() {
        writeln!(out, "{NO_POI}").expect("writing to a string");
    } else {
        out.push_str(&markdown_grid(&poi_table(report)));
    }
    let notes = notes(report);
    if !notes.is_empty() {
        out.push_str("\n## Notes\n\n");
        for n in notes {
            writeln!(out, "- {n}").expect("writing to a string");
        }
    }
    out
}

/// The protocol paragraph: what the scores are, how many seeds, how the statistics are computed.
pub fn protocol(report: &Report) -> String {
    let scored = report.runs.iter().filter(|r| r.score.is_some()).count();
    let mut seeds: Vec<u64> = report.runs.iter().map(|r| r.run.seed).collect();
    seeds.sort_unstable();
    seeds.dedup();
    let finals = report.runs.iter().filter(|r| r.source == Source::Final).count();
    format!(
        "{} runs ({scored} scored, {} missing) of {} methods on {} tasks, seeds {}. A run's score is the mean \
         D4RL-normalised score (the return where the task has no normalisation) of its final evaluation: at the \
         end of every run, 100 episodes spread evenly over the training MDPs (4 for each of the 25 (mass, \
         damping) pairs; the pendulum's masses evenly), drawn from an evaluation stream that depends on the seed \
         only, so that all methods of a seed meet the same MDPs. {finals} runs have one; {} runs without \
         it (older runs, or runs not finished) are scored by their last periodic evaluation (named in the notes). Mean ± sample std (n − 1) over seeds; \
         interquartile mean as scipy's trim_mean(x, 0.25) (⌊n/4⌋ cut from each end), per task and over all \
         task × seed scores; 95 % percentile intervals from {} stratified-bootstrap replications (seeds resampled \
         with replacement within each task; bootstrap seed {}); probability of improvement as rliable defines it \
         (Mann–Whitney U / (n·m) per task, ties ½, averaged over tasks), its interval resampling the two methods \
         independently.",
        report.runs.len(),
        report.runs.len() - scored,
        report.methods.len(),
        report.tasks.len(),
        seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", "),
        report.without_final().count(),
        report.options.reps,
        report.options.seed,
    )
}

/// The notes: runs scored without a final evaluation, and missing runs.
pub fn notes(report: &Report) -> Vec<String> {
    let mut notes = Vec::new();
    for r in report.without_final() {
        if let Source::LastEvaluation(step) = r.source {
            notes.push(format!(
                "{}: no final evaluation; scored by its last evaluation (step {step}, {} episodes).",
                r.run.describe(),
                r.episodes
            ));
        }
    }
    for r in report.missing() {
        if let Source::Missing(why) = &r.source {
            notes.push(format!("missing: {} — {why}.", r.run.describe()));
        }
    }
    notes
}

/// Escapes LaTeX's special characters in text.
pub fn latex_escape(text: &str) -> String {
    let mut out = String::new();
    for c in text.chars() {
        match c {
            '_' | '%' | '&' | '#' | '$' | '{' | '}' => {
                out.push('\\');
                out.push(c);
            }
            '\\' => out.push_str("\\textbackslash{}"),
            '^' => out.push_str("\\textasciicircum{}"),
            '~' => out.push_str("\\textasciitilde{}"),
            '±' => out.push_str("$\\pm$"),
            _ => out.push(c),
        }
    }
    out
}

/// `table.tex`: a `tabular` of Table 1's layout; each cell `mean ± std` with the paper's mean in
/// grey parentheses (needs `xcolor` for `\textcolor`).
pub fn latex(report: &Report) -> String {
    let n = report.methods.len();
    let mut out = String::from("% relce-gpu report: final evaluation score, mean ± std over seeds (paper's mean).\n");
    writeln!(out, "\\begin{{tabular}}{{l|{}}}\n\\hline", "c".repeat(n)).expect("writing to a string");
    let header: Vec<String> =
        std::iter::once("Task".to_string()).chain(report.methods.iter().map(|m| latex_escape(&label(m)))).collect();
    writeln!(out, "{} \\\\ \\hline", header.join(" & ")).expect("writing to a string");
    for task in &report.tasks {
        let mut row = vec![latex_escape(task)];
        for method in &report.methods {
            let (ours, paper) = cell_text(report, task, method);
            let ours = if ours == "–" { "--".to_string() } else { format!("${}$", ours.replace('±', "\\pm")) };
            row.push(if paper.is_empty() { ours } else { format!("{ours} \\textcolor{{gray}}{{({paper})}}") });
        }
        writeln!(out, "{} \\\\", row.join(" & ")).expect("writing to a string");
    }
    out.push_str("\\hline\n\\end{tabular}\n");
    out
}

#[cfg(test)]
mod tests {
    use super::latex_escape;

    #[test]
    fn latex_escape_covers_the_special_characters() {
        assert_eq!(latex_escape("a_b%c&d#e"), "a\\_b\\%c\\&d\\#e");
        assert_eq!(latex_escape("{x}$^~\\"), "\\{x\\}\\$\\textasciicircum{}\\textasciitilde{}\\textbackslash{}");
        assert_eq!(latex_escape("TD3+BC"), "TD3+BC");
    }
}
