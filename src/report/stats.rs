//! The statistics of the experiment report, as rliable (Agarwal et al., "Deep reinforcement learning at
//! the edge of the statistical precipice", NeurIPS 2021) computes them: mean and sample standard
//! deviation over seeds, the interquartile mean, stratified-bootstrap percentile intervals and the
//! probability of improvement. Pure functions of the numbers given; the random draws come from one
//! named Philox stream per statistic, so a report is the same every time it is built.
//!
//! - IQM: `scipy.stats.trim_mean(x, 0.25)` (what `rliable.metrics.aggregate_iqm` calls): sort, cut
//!   ⌊n/4⌋ values from each end, average the rest. For n not divisible by 4 nothing is cut
//!   fractionally (n = 5, 6, 7 drop one value at each end, n = 10 two).
//! - Intervals: rliable's `get_interval_estimates` defaults (`method="percentile"`, size 0.95; its
//!   default is 50 000 replications, ours [`DEFAULT_REPS`]): the 2.5th and 97.5th percentiles of the
//!   statistic over bootstrap replications, numpy's linear interpolation. A replication resamples the
//!   values of each stratum (task) with replacement, independently per stratum; two samples compared
//!   (probability of improvement) are resampled independently of each other
//!   (`StratifiedIndependentBootstrap`).
//! - Probability of improvement of X over Y on one task: the Mann–Whitney U statistic over all pairs,
//!   `(#{x > y} + ½·#{x = y}) / (n_x·n_y)`; over tasks, the mean of the tasks' values
//!   (`rliable.metrics.probability_of_improvement`).

use crate::compute::rng::HostStream;
use crate::plot::quantile;

/// Bootstrap replications when the user names none (rliable's `get_interval_estimates` uses 50 000;
/// 2000, what rliable's own examples pass, keeps a 60-cell table under a second).
pub const DEFAULT_REPS: usize = 2000;

/// Coverage of every interval.
pub const CONFIDENCE: f64 = 0.95;

/// A confidence interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    pub low: f64,
    pub high: f64,
}

/// Mean of `x`; NaN for none.
pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample standard deviation (n − 1 in the denominator, numpy's `ddof=1`); `None` for fewer than two
/// values, where it is undefined.
pub fn sample_std(x: &[f64]) -> Option<f64> {
    (x.len() >= 2).then(|| {
        let m = mean(x);
        (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
    })
}

/// Interquartile mean: the mean of the values left after cutting ⌊n/4⌋ from each end of the sorted
/// sample (`scipy.stats.trim_mean(x, 0.25)`); NaN for none.
pub fn iqm(x: &[f64]) -> f64 {
    let mut sorted = x.to_vec();
    sorted.sort_by(f64::total_cmp);
    let cut = sorted.len() / 4;
    mean(&sorted[cut..sorted.len() - cut])
}

/// IQM of all values of all strata together (rliable's aggregate IQM over runs × tasks).
pub fn aggregate_iqm(strata: &[Vec<f64>]) -> f64 {
    iqm(&strata.concat())
}

/// Probability that a draw from `x` exceeds one from `y` (ties count ½): the Mann–Whitney U statistic
/// over `n_x·n_y`. NaN when either is empty.
pub fn probability_of_improvement(x: &[f64], y: &[f64]) -> f64 {
    let wins: f64 = x
        .iter()
        .flat_map(|a| {
            y.iter().map(move |b| {
                if a > b {
                    1.0
                } else if a == b {
                    0.5
                } else {
                    0.0
                }
            })
        })
        .sum();
    wins / (x.len() * y.len()) as f64
}

/// The probability of improvement averaged over tasks: `x[t]` and `y[t]` are task t's scores.
pub fn average_probability_of_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    let per_task: Vec<f64> = x.iter().zip(y).map(|(a, b)| probability_of_improvement(a, b)).collect();
    mean(&per_task)
}

/// One bootstrap replication of stratified data: each stratum's values drawn with replacement, as
/// many as it has.
pub fn resample(strata: &[Vec<f64>], rng: &mut HostStream) -> Vec<Vec<f64>> {
    strata.iter().map(|s| (0..s.len()).map(|_| s[rng.choose_index(s.len())]).collect()).collect()
}

/// The [`CONFIDENCE`] percentile interval of `statistic` over `reps` replications, each drawn from
/// the Philox stream `stream` of `seed` (named per statistic, so that one statistic's interval does
/// not depend on which others were computed before it).
pub fn bootstrap_interval(
    reps: usize,
    seed: u64,
    stream: &str,
    mut statistic: impl FnMut(&mut HostStream) -> f64,
) -> Interval {
    let mut rng = HostStream::new(seed, stream);
    let mut values: Vec<f64> = (0..reps).map(|_| statistic(&mut rng)).collect();
    percentile_interval(&mut values)
}

/// The [`CONFIDENCE`] percentile interval of bootstrap replications (sorted in place); NaN bounds
/// for none.
pub fn percentile_interval(values: &mut [f64]) -> Interval {
    values.sort_by(f64::total_cmp);
    let alpha = (1.0 - CONFIDENCE) / 2.0;
    let at = |q: f64| quantile(values, q).unwrap_or(f64::NAN);
    Interval { low: at(alpha), high: at(1.0 - alpha) }
}

/// Mean of `x` with its bootstrap interval (the band of a learning curve).
pub fn mean_interval(x: &[f64], reps: usize, seed: u64, stream: &str) -> (f64, Interval) {
    let strata = [x.to_vec()];
    (mean(x), bootstrap_interval(reps, seed, stream, |rng| mean(&resample(&strata, rng)[0])))
}

/// IQM of one task's seeds with its stratified-bootstrap interval (one stratum).
pub fn iqm_interval(x: &[f64], reps: usize, seed: u64, stream: &str) -> (f64, Interval) {
    aggregate_iqm_interval(&[x.to_vec()], reps, seed, stream)
}

/// Aggregate IQM over strata (tasks) with its stratified-bootstrap interval.
pub fn aggregate_iqm_interval(strata: &[Vec<f64>], reps: usize, seed: u64, stream: &str) -> (f64, Interval) {
    let ci = bootstrap_interval(reps, seed, stream, |rng| aggregate_iqm(&resample(strata, rng)));
    (aggregate_iqm(strata), ci)
}

/// Probability of improvement averaged over tasks, with its interval: `x` and `y` resampled
/// independently, each stratified by task.
pub fn poi_interval(x: &[Vec<f64>], y: &[Vec<f64>], reps: usize, seed: u64, stream: &str) -> (f64, Interval) {
    let ci = bootstrap_interval(reps, seed, stream, |rng| {
        let (a, b) = (resample(x, rng), resample(y, rng));
        average_probability_of_improvement(&a, &b)
    });
    (average_probability_of_improvement(x, y), ci)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn mean_and_sample_std_by_hand() {
        // mean 5; squared deviations 9 + 1 + 1 + 9 = 20; 20 / 3.
        let x = [2.0, 4.0, 6.0, 8.0];
        assert!(close(mean(&x), 5.0));
        assert!(close(sample_std(&x).unwrap(), (20.0f64 / 3.0).sqrt()));
        assert_eq!(sample_std(&[3.0]), None);
    }

    #[test]
    fn iqm_cuts_a_quarter_from_each_end_rounded_down() {
        // n = 4: cut 1 each end → mean(2, 3).
        assert!(close(iqm(&[4.0, 1.0, 3.0, 2.0]), 2.5));
        // n = 5: cut ⌊1.25⌋ = 1 → mean(2, 3, 10) = 5 (100 is cut, 10 is not).
        assert!(close(iqm(&[100.0, 3.0, 1.0, 10.0, 2.0]), 5.0));
        // n = 7: cut ⌊1.75⌋ = 1 → mean(1, 2, 3, 4, 50) = 12.
        assert!(close(iqm(&[0.0, 1.0, 2.0, 3.0, 4.0, 50.0, 1000.0]), 12.0));
        // n = 10: cut ⌊2.5⌋ = 2 → mean of the 3rd to 8th values: (3+4+5+6+7+8)/6 = 5.5.
        let x = [10.0, 9.0, 8.0, 7.0, 6.0, 5.0, 4.0, 3.0, -20.0, -30.0];
        assert!(close(iqm(&x), (8.0 + 7.0 + 6.0 + 5.0 + 4.0 + 3.0) / 6.0));
        // Fewer than 4: nothing cut.
        assert!(close(iqm(&[1.0, 2.0, 6.0]), 3.0));
    }

    #[test]
    fn aggregate_iqm_pools_the_strata() {
        // Pooled: 1, 2, 3, 4, 5, 100, 200, 300 (n = 8, cut 2) → mean(3, 4, 5, 100) = 28.
        let strata = vec![vec![1.0, 2.0, 3.0, 300.0], vec![4.0, 5.0, 100.0, 200.0]];
        assert!(close(aggregate_iqm(&strata), 28.0));
    }

    #[test]
    fn probability_of_improvement_counts_ties_as_half() {
        assert!(close(probability_of_improvement(&[2.0], &[1.0]), 1.0));
        assert!(close(probability_of_improvement(&[1.0], &[2.0]), 0.0));
        assert!(close(probability_of_improvement(&[1.0], &[1.0]), 0.5));
        // Pairs of (1, 3) against (1, 2): 1>1 tie ½, 1>2 no, 3>1 yes, 3>2 yes → 2.5 / 4.
        assert!(close(probability_of_improvement(&[1.0, 3.0], &[1.0, 2.0]), 0.625));
        // Identical samples: ½ by symmetry (rliable's special case).
        assert!(close(probability_of_improvement(&[1.0, 5.0, 2.0], &[1.0, 5.0, 2.0]), 0.5));
        // Over tasks: the mean of 1 and 0.625.
        let (x, y) = (vec![vec![2.0], vec![1.0, 3.0]], vec![vec![1.0], vec![1.0, 2.0]]);
        assert!(close(average_probability_of_improvement(&x, &y), 0.8125));
    }

    #[test]
    fn one_value_strata_give_a_zero_width_interval() {
        let strata = vec![vec![3.0], vec![7.0]];
        let (point, ci) = aggregate_iqm_interval(&strata, 200, 1, "test");
        assert!(close(point, 5.0));
        assert_eq!(ci, Interval { low: 5.0, high: 5.0 });
        let (p, ci) = poi_interval(&[vec![2.0]], &[vec![1.0]], 200, 1, "test");
        assert_eq!((p, ci), (1.0, Interval { low: 1.0, high: 1.0 }));
    }

    #[test]
    fn bootstrap_of_two_values_spans_them() {
        // The mean of two draws from {0, 1} is 0, ½ or 1 with probabilities ¼, ½, ¼: with 2000
        // replications both tails (2.5 %) lie on the extremes, so the interval is [0, 1].
        let ci = bootstrap_interval(2000, 7, "test", |rng| mean(&resample(&[vec![0.0, 1.0]], rng)[0]));
        assert_eq!(ci, Interval { low: 0.0, high: 1.0 });
    }

    #[test]
    fn bootstrap_is_deterministic_and_contains_the_estimate() {
        let x: Vec<f64> = (0..10).map(|i| f64::from(i * i)).collect();
        let (point, a) = iqm_interval(&x, 500, 3, "iqm");
        let (_, b) = iqm_interval(&x, 500, 3, "iqm");
        let (_, other) = iqm_interval(&x, 500, 4, "iqm");
        assert_eq!(a, b, "same seed and stream, same interval");
        assert_ne!(a, other, "another seed draws other replications");
        assert!(a.low <= point && point <= a.high, "{a:?} should contain {point}");
        assert!(a.low >= 0.0 && a.high <= 81.0 && a.low < a.high, "{a:?} lies within the data");
    }

    #[test]
    fn poi_interval_of_separated_samples_is_certain() {
        // Every x above every y: every replication gives 1.
        let (x, y) = (vec![vec![5.0, 6.0, 7.0], vec![9.0, 8.0]], vec![vec![1.0, 2.0], vec![0.0, 3.0, 4.0]]);
        assert_eq!(poi_interval(&x, &y, 300, 0, "poi"), (1.0, Interval { low: 1.0, high: 1.0 }));
        let (p, ci) = poi_interval(&[vec![1.0, 3.0]], &[vec![1.0, 2.0]], 2000, 0, "poi");
        assert!(close(p, 0.625));
        assert!(ci.low < p && p < ci.high && ci.low >= 0.0 && ci.high <= 1.0, "{ci:?}");
    }
}
