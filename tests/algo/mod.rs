//! Algorithms: SAC's replay buffer and update program on both backends; the dynamics ensemble;
//! COMBO's gradient step; the ReLCE trajectory buffer, context encoder, residual agent and online job;
//! the `train` pipeline of all three jobs.

mod combo;
mod dynamics;
mod encoder;
mod offline;
mod pipeline;
mod relce;
mod sac;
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
