//! Algorithms: SAC's replay buffer and update program on both backends; the dynamics ensemble;
//! COMBO's gradient step; the ReLCE trajectory buffer, context encoder, residual agent and online job;
//! PEX (IQL offline, policy expansion online); RNN SAC and Residual RNN SAC (sequence replay, recurrent update, jobs); the `train` pipeline of all three jobs; the online evaluation protocol (fresh periodic draws, the final grid); stop signals in every phase of the jobs.

mod adaptive_bc;
mod combo;
mod dynamics;
mod encoder;
mod group;
mod offline;
mod pearl;
mod pex;
mod pipeline;
mod protocol;
mod relce;
mod rnn_sac;
mod sac;
mod stops;
mod trajectory;

use relce_gpu::compute::Device;
use relce_gpu::nn::Mlp;

/// One layer read back in f64 for host references: (weight, bias, d_in, d_out).
pub type HostLayer = (Vec<f64>, Vec<f64>, usize, usize);

/// Every layer of `mlp` (all with biases) read back in f64.
pub fn read_layers(dev: &mut Device, mlp: &Mlp) -> Vec<HostLayer> {
    let f64s = |v: Vec<f32>| v.into_iter().map(f64::from).collect::<Vec<f64>>();
    mlp.layers
        .iter()
        .map(|l| {
            let w = f64s(dev.read(l.weight.value).unwrap());
            let b = f64s(dev.read(l.bias.as_ref().expect("a layer with a bias").value).unwrap());
            (w, b, l.d_in, l.d_out)
        })
        .collect()
}

/// |got − want| ≤ abs + rel·|want| everywhere, reporting the worst element.
pub fn assert_close(name: &str, got: &[f64], want: &[f64], abs: f64, rel: f64) {
    assert_eq!(got.len(), want.len(), "{name}: lengths");
    let worst = got
        .iter()
        .zip(want)
        .enumerate()
        .map(|(i, (g, w))| (i, (g - w).abs() / (abs + rel * w.abs())))
        .max_by(|x, y| x.1.total_cmp(&y.1))
        .expect("non-empty");
    assert!(
        worst.1 <= 1.0,
        "{name}: worst at [{}]: got {} want {} ({:.1}× allowed)",
        worst.0,
        got[worst.0],
        want[worst.0],
        worst.1
    );
}

/// An MLP's parameters read back: per layer (weight (E, I, O), bias (E, O), I, O).
pub struct HostMlp {
    pub layers: Vec<HostLayer>,
}

impl HostMlp {
    pub fn read(dev: &mut Device, mlp: &Mlp) -> HostMlp {
        HostMlp { layers: read_layers(dev, mlp) }
    }

    /// Member `e` on one input row: ReLU after every layer but the last.
    pub fn forward(&self, e: usize, x: &[f64]) -> Vec<f64> {
        let mut h = x.to_vec();
        for (k, (w, b, i, o)) in self.layers.iter().enumerate() {
            let last = k + 1 == self.layers.len();
            h = (0..*o)
                .map(|n| {
                    let z = b[e * o + n] + (0..*i).map(|m| h[m] * w[e * i * o + m * o + n]).sum::<f64>();
                    if last { z } else { z.max(0.0) }
                })
                .collect();
        }
        h
    }

    /// Every value, layer by layer, weight then bias (the order of `Mlp::params`).
    pub fn flat(&self) -> Vec<f64> {
        self.layers.iter().flat_map(|(w, b, _, _)| w.iter().chain(b).copied()).collect()
    }

    /// The same layout holding `values` (as [`HostMlp::flat`] orders them).
    pub fn with_flat(&self, values: &[f64]) -> HostMlp {
        let mut rest = values;
        let mut take = |n: usize| {
            let (head, tail) = rest.split_at(n);
            rest = tail;
            head.to_vec()
        };
        let layers = self.layers.iter().map(|(w, b, i, o)| (take(w.len()), take(b.len()), *i, *o)).collect();
        HostMlp { layers }
    }
}

/// tanh-Gaussian action and log π from the actor head [mean | log-std] and noise ε (SPEC §5.1).
pub fn tanh_gaussian(head: &[f64], noise: &[f64]) -> (Vec<f64>, f64) {
    let a = noise.len();
    let mut log_prob = 0.0;
    let action = (0..a)
        .map(|j| {
            let ls = head[a + j].clamp(-5.0, 2.0);
            let u = head[j] + ls.exp() * noise[j];
            let t = u.tanh();
            log_prob +=
                -0.5 * noise[j] * noise[j] - ls - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - t * t + 1e-6).ln();
            t
        })
        .collect();
    (action, log_prob)
}

/// The standard normals a device `Random` kernel draws into `len` elements at draw `draw` of `stream`.
pub fn device_normals(seed: u64, stream: &str, draw: u32, len: usize) -> Vec<f64> {
    use relce_gpu::compute::rng::{device_block, key_of_seed, normal_from_block, stream_id};
    (0..len as u32)
        .map(|i| f64::from(normal_from_block(device_block(key_of_seed(seed), stream_id(stream), draw, i))))
        .collect()
}
