//! Console progress: an indicatif bar with rate and ETA when stderr is a terminal, and plain periodic
//! lines (`step 1200/10000 (12.0%) 345 steps/s ETA 0:00:25 | losses/critic=0.12`) when it is not, as in
//! Slurm logs, where indicatif would hide its bar. Uses the real clock; nothing here reaches the log
//! files.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// The console reporter of one run.
pub struct Progress {
    bar: Option<ProgressBar>,
    total: u64,
    start_step: u64,
    started: Instant,
    last_line: Option<Instant>,
    interval: Duration,
    /// The run's name in a group (`s3`): its lines start with it, and it has no bar.
    label: Option<String>,
}

impl Progress {
    /// A reporter for steps `start_step..=total`; plain lines at most every `interval_s` seconds, after
    /// `label` if given (the runs of a group share the console, where bars would overwrite each other).
    pub fn new(start_step: u64, total: u64, interval_s: f64, label: Option<String>) -> Self {
        let bar = (std::io::stderr().is_terminal() && label.is_none()).then(|| {
            let bar = ProgressBar::new(total);
            let style =
                ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {per_sec} ETA {eta} {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("=> ");
            bar.set_style(style);
            bar.set_position(start_step);
            bar.reset_eta();
            bar
        });
        Self {
            bar,
            total,
            start_step,
            started: Instant::now(),
            last_line: None,
            interval: Duration::from_secs_f64(interval_s),
            label,
        }
    }

    /// Step `step` finished.
    pub fn step(&mut self, step: u64) {
        if let Some(bar) = &self.bar {
            bar.set_position(step);
        }
    }

    /// A log row was written: update the bar's message, or print a plain line if one is due.
    pub fn logged(&mut self, step: u64, summary: &str) {
        if let Some(bar) = &self.bar {
            bar.set_message(summary.to_string());
            return;
        }
        let now = Instant::now();
        if self.last_line.is_some_and(|t| now.duration_since(t) < self.interval) && step < self.total {
            return;
        }
        self.last_line = Some(now);
        eprintln!("{}", self.line(step, summary));
    }

    /// Prints a message without breaking the bar.
    pub fn println(&self, text: &str) {
        match (&self.bar, &self.label) {
            (Some(bar), _) => bar.println(text),
            (None, Some(label)) => eprintln!("{label}: {text}"),
            (None, None) => eprintln!("{text}"),
        }
    }

    /// Ends the bar.
    pub fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish();
        }
    }

    fn line(&self, step: u64, summary: &str) -> String {
        let elapsed = self.started.elapsed().as_secs_f64();
        let done = step.saturating_sub(self.start_step) as f64;
        let rate = if elapsed > 0.0 { done / elapsed } else { 0.0 };
        let pct = if self.total > 0 { 100.0 * step as f64 / self.total as f64 } else { 100.0 };
        let eta = if rate > 0.0 { hms((self.total.saturating_sub(step)) as f64 / rate) } else { "?".to_string() };
        let sep = if summary.is_empty() { "" } else { " | " };
        let label = self.label.as_ref().map_or(String::new(), |l| format!("{l}: "));
        format!("{label}step {step}/{} ({pct:.1}%) {rate:.1} steps/s ETA {eta}{sep}{summary}", self.total)
    }
}

fn hms(secs: f64) -> String {
    let s = secs.round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}
