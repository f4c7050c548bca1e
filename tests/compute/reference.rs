//! f64 reference implementations of the ops, written from their mathematical definitions (not
//! from either backend). Gradients are checked against central differences of these functions.

use relce_gpu::compute::{Activation, ReduceOp};

pub fn act(a: Activation, x: f64) -> f64 {
    match a {
        Activation::Identity => x,
        Activation::Relu => x.max(0.0),
        Activation::Swish => x / (1.0 + (-x).exp()),
        Activation::Tanh => x.tanh(),
    }
}

/// y (E, B, O) and pre for x (Ex, B, I), w (E, I, O), b (E, O).
#[allow(clippy::too_many_arguments)]
pub fn linear(
    x: &[f64],
    x_members: usize,
    w: &[f64],
    b: Option<&[f64]>,
    e: usize,
    bsz: usize,
    i: usize,
    o: usize,
    a: Activation,
) -> (Vec<f64>, Vec<f64>) {
    let mut pre = vec![0.0; e * bsz * o];
    for m in 0..e {
        let xm = if x_members == 1 { 0 } else { m };
        for r in 0..bsz {
            for c in 0..o {
                let mut s = b.map_or(0.0, |b| b[m * o + c]);
                for k in 0..i {
                    s += x[(xm * bsz + r) * i + k] * w[(m * i + k) * o + c];
                }
                pre[(m * bsz + r) * o + c] = s;
            }
        }
    }
    let y = pre.iter().map(|&v| act(a, v)).collect();
    (y, pre)
}

/// y (B, C_out, L − K + 1) for x (B, C_in, L), w (C_out, C_in, K).
#[allow(clippy::too_many_arguments)]
pub fn conv1d(
    x: &[f64],
    w: &[f64],
    b: Option<&[f64]>,
    batch: usize,
    c_in: usize,
    c_out: usize,
    len: usize,
    k: usize,
    a: Activation,
) -> Vec<f64> {
    let l_out = len - k + 1;
    let mut y = vec![0.0; batch * c_out * l_out];
    for n in 0..batch {
        for o in 0..c_out {
            for l in 0..l_out {
                let mut s = b.map_or(0.0, |b| b[o]);
                for c in 0..c_in {
                    for t in 0..k {
                        s += x[(n * c_in + c) * len + l + t] * w[(o * c_in + c) * k + t];
                    }
                }
                y[(n * c_out + o) * l_out + l] = act(a, s);
            }
        }
    }
    y
}

pub fn reduce(x: &[f64], outer: usize, n: usize, inner: usize, op: ReduceOp) -> Vec<f64> {
    let mut y = Vec::with_capacity(outer * inner);
    for o in 0..outer {
        for j in 0..inner {
            let vals = (0..n).map(|k| x[(o * n + k) * inner + j]);
            y.push(match op {
                ReduceOp::Sum => vals.sum(),
                ReduceOp::Mean => vals.sum::<f64>() / n as f64,
                ReduceOp::Max => vals.fold(f64::NEG_INFINITY, f64::max),
                ReduceOp::Min => vals.fold(f64::INFINITY, f64::min),
            });
        }
    }
    y
}

/// (action, log_prob) of the tanh-Gaussian with head = [mean | raw log-std] per row.
pub fn tanh_gaussian(
    head: &[f64],
    noise: &[f64],
    rows: usize,
    cols: usize,
    ls_min: f64,
    ls_max: f64,
) -> (Vec<f64>, Vec<f64>) {
    let mut action = vec![0.0; rows * cols];
    let mut log_prob = vec![0.0; rows];
    for r in 0..rows {
        for j in 0..cols {
            let mean = head[r * 2 * cols + j];
            let ls = head[r * 2 * cols + cols + j].clamp(ls_min, ls_max);
            let eps = noise[r * cols + j];
            let u = mean + ls.exp() * eps;
            let a = u.tanh();
            action[r * cols + j] = a;
            // log N(u; mean, σ) − ln(1 − a² + 1e-6)
            let z = (u - mean) / ls.exp();
            log_prob[r] += -0.5 * z * z - ls - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - a * a + 1e-6).ln();
        }
    }
    (action, log_prob)
}

fn softplus(x: f64) -> f64 {
    if x > 30.0 { x } else { x.exp().ln_1p() }
}

pub fn soft_clamp(x: &[f64], lo: &[f64], hi: &[f64], cols: usize) -> Vec<f64> {
    x.iter()
        .enumerate()
        .map(|(i, &v)| {
            let (l, h) = (lo[i % cols], hi[i % cols]);
            let t = h - softplus(h - v);
            l + softplus(t - l)
        })
        .collect()
}

pub fn gaussian_nll(mean: &[f64], logvar: &[f64], target: &[f64]) -> Vec<f64> {
    mean.iter()
        .zip(logvar)
        .enumerate()
        .map(|(i, (&m, &lv))| {
            let d = m - target[i % target.len()];
            d * d / lv.exp() + lv
        })
        .collect()
}

/// T·ln Σ exp(x/T) per row, shifted by the row max (the logits in tests reach ±100).
pub fn logsumexp(x: &[f64], rows: usize, cols: usize, t: f64) -> Vec<f64> {
    (0..rows)
        .map(|r| {
            let row = &x[r * cols..(r + 1) * cols];
            let m = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            m + t * row.iter().map(|v| ((v - m) / t).exp()).sum::<f64>().ln()
        })
        .collect()
}

pub fn l2_normalize(x: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut y = x.to_vec();
    for r in 0..rows {
        let row = &mut y[r * cols..(r + 1) * cols];
        let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        row.iter_mut().for_each(|v| *v /= norm);
    }
    y
}

/// Σ_j [−(a − μ)²/(2σ²) − ln σ − ln(2π)/2] per row, σ = e^clamp(log_std) shared by every row.
pub fn gaussian_log_prob(
    mean: &[f64],
    log_std: &[f64],
    action: &[f64],
    cols: usize,
    (ls_min, ls_max): (f64, f64),
) -> Vec<f64> {
    mean.chunks(cols)
        .zip(action.chunks(cols))
        .map(|(m, a)| {
            (0..cols)
                .map(|j| {
                    let l = log_std[j].clamp(ls_min, ls_max);
                    let sigma = l.exp();
                    -(a[j] - m[j]).powi(2) / (2.0 * sigma * sigma) - l - 0.5 * (2.0 * std::f64::consts::PI).ln()
                })
                .sum()
        })
        .collect()
}
