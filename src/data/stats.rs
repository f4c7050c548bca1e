//! Episode statistics of a dataset: episodes are split after every row flagged `terminals | timeouts`;
//! rows after the last flag form one more, unfinished episode, which counts too (as D4RL users count
//! returns from the raw rewards). Pure functions of the three arrays; scores use `Task::normalized_score`.

use serde::Serialize;

use crate::env::Task;

/// Mean, standard deviation (population, numpy's default), minimum and maximum of some values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    /// Arithmetic mean.
    pub mean: f64,
    /// Population standard deviation (divides by n).
    pub std: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
}

impl Summary {
    /// The summary of `values`; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<Summary> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let min = values.iter().copied().fold(f64::INFINITY, f64::min);
        let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Some(Summary { mean, std: var.sqrt(), min, max })
    }

    /// The summary with every value mapped through the increasing affine map `f` (std scales by its slope).
    fn affine(&self, f: impl Fn(f64) -> f64) -> Summary {
        let slope = f(1.0) - f(0.0);
        Summary { mean: f(self.mean), std: self.std * slope.abs(), min: f(self.min), max: f(self.max) }
    }
}

/// Transitions, episodes and their returns.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeStats {
    /// Transitions (rows).
    pub transitions: usize,
    /// Episodes, the unfinished last one included.
    pub episodes: usize,
    /// Episodes that ended with a terminal row.
    pub terminated: usize,
    /// Episodes that ended with a timeout row (and no terminal).
    pub timed_out: usize,
    /// Whether the last episode is unfinished (rows after the last flag).
    pub unfinished_last: bool,
    /// Every episode's return (sum of its rewards), in order.
    #[serde(skip)]
    pub returns: Vec<f64>,
    /// Every episode's length, in order.
    #[serde(skip)]
    pub lengths: Vec<usize>,
    /// Summary of the returns; `None` for an empty dataset.
    pub r#return: Option<Summary>,
    /// Summary of the lengths; `None` for an empty dataset.
    pub length: Option<Summary>,
}

impl EpisodeStats {
    /// Statistics of `rewards` split at `terminals | timeouts` (all three of one length).
    pub fn compute(rewards: &[f32], terminals: &[bool], timeouts: &[bool]) -> EpisodeStats {
        let (mut returns, mut lengths) = (Vec::new(), Vec::new());
        let (mut terminated, mut timed_out) = (0, 0);
        let (mut ret, mut len) = (0.0f64, 0usize);
        for ((&r, &term), &time) in rewards.iter().zip(terminals).zip(timeouts) {
            ret += f64::from(r);
            len += 1;
            if term || time {
                if term {
                    terminated += 1;
                } else {
                    timed_out += 1;
                }
                returns.push(ret);
                lengths.push(len);
                (ret, len) = (0.0, 0);
            }
        }
        let unfinished_last = len > 0;
        if unfinished_last {
            returns.push(ret);
            lengths.push(len);
        }
        let lengths_f: Vec<f64> = lengths.iter().map(|&l| l as f64).collect();
        EpisodeStats {
            transitions: rewards.len(),
            episodes: returns.len(),
            terminated,
            timed_out,
            unfinished_last,
            r#return: Summary::of(&returns),
            length: Summary::of(&lengths_f),
            returns,
            lengths,
        }
    }

    /// The returns' summary as D4RL-normalised scores of `task`: `100 · (return − min) / (max − min)`.
    pub fn normalized(&self, task: Task) -> Option<Summary> {
        self.r#return.map(|s| s.affine(|r| task.normalized_score(r)))
    }
}
