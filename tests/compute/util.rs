//! Shared helpers of the compute tests: devices, random data, the named tolerance and finite
//! differences in f64.

use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Accumulate, Activation, Device, DeviceChoice, Tensor};

/// Opens a device, failing loudly (never skipping) when it is unavailable: CI has lavapipe.
pub fn device(choice: DeviceChoice) -> Device {
    Device::new(choice).unwrap_or_else(|e| panic!("cannot open {choice:?} device: {e}"))
}

/// Values uniform in [lo, hi), rounded to f32 so the reference sees exactly what the device sees.
pub fn random(stream: &mut HostStream, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..n).map(|_| f64::from(stream.uniform(lo as f32, hi as f32))).collect()
}

pub fn stream(name: &str) -> HostStream {
    HostStream::new(20_261_213, name)
}

pub fn upload(device: &mut Device, label: &str, shape: &[usize], data: &[f64]) -> Tensor {
    let values: Vec<f32> = data.iter().map(|&v| v as f32).collect();
    device.tensor_from(label, shape, &values).expect("upload")
}

pub fn read(device: &mut Device, t: Tensor) -> Vec<f32> {
    device.read(t).expect("read back")
}

/// |got − want| ≤ abs + rel·|want| for every element.
#[derive(Clone, Copy, Debug)]
pub struct Tolerance {
    pub abs: f64,
    pub rel: f64,
}

impl Tolerance {
    /// f32 forward math against f64 (a few hundred ulps of accumulation).
    pub const FORWARD: Tolerance = Tolerance { abs: 2e-5, rel: 2e-4 };
    /// f32 gradients against f64 central differences.
    pub const GRADIENT: Tolerance = Tolerance { abs: 1e-4, rel: 1e-3 };
    /// Transcendental functions that may differ by a few ulps across backends.
    pub const TRANSCENDENTAL: Tolerance = Tolerance { abs: 1e-5, rel: 1e-4 };
}

/// Asserts closeness and on failure prints the worst element, its index and how many failed.
pub fn assert_close(name: &str, got: &[f32], want: &[f64], tol: Tolerance) {
    assert_eq!(got.len(), want.len(), "{name}: length {} vs reference {}", got.len(), want.len());
    let mut worst: Option<(usize, f64)> = None;
    let mut failures = 0;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (f64::from(g) - w).abs();
        let allowed = tol.abs + tol.rel * w.abs();
        if err > allowed || !g.is_finite() {
            failures += 1;
            let excess = if g.is_finite() { err / allowed } else { f64::INFINITY };
            if worst.is_none_or(|(_, e)| excess > e) {
                worst = Some((i, excess));
            }
        }
    }
    if let Some((i, excess)) = worst {
        panic!(
            "{name}: {failures} of {} elements outside {tol:?}; worst at [{i}]: got {} want {} (error {:.3e}, {excess:.1}× allowed)",
            got.len(),
            got[i],
            want[i],
            (f64::from(got[i]) - want[i]).abs()
        );
    }
}

/// Central finite difference of a scalar function w.r.t. every element of `x`.
pub fn finite_difference(f: impl Fn(&[f64]) -> f64, x: &[f64]) -> Vec<f64> {
    let mut probe = x.to_vec();
    (0..x.len())
        .map(|i| {
            let h = 1e-6 * x[i].abs().max(1.0);
            probe[i] = x[i] + h;
            let up = f(&probe);
            probe[i] = x[i] - h;
            let down = f(&probe);
            probe[i] = x[i];
            (up - down) / (2.0 * h)
        })
        .collect()
}

/// Σ g·y: the scalar whose gradient w.r.t. y is g (the upstream gradient fed to backward kernels).
pub fn dot(g: &[f64], y: &[f64]) -> f64 {
    g.iter().zip(y).map(|(a, b)| a * b).sum()
}

/// Declares `cpu` and `software` tests for each check function `fn name(choice: DeviceChoice)`.
#[macro_export]
macro_rules! on_every_backend {
    ($($name:ident),* $(,)?) => {
        $(
            mod $name {
                #[test]
                fn cpu() {
                    super::$name(relce_gpu::compute::DeviceChoice::Cpu)
                }
                #[test]
                fn software() {
                    super::$name($crate::wgpu_choice())
                }
            }
        )*
    };
}

/// Conv1d sizes of a test case: x (batch, c_in, len), w (c_out, c_in, k).
#[derive(Clone, Copy)]
pub struct ConvCase {
    pub batch: usize,
    pub c_in: usize,
    pub c_out: usize,
    pub len: usize,
    pub k: usize,
}

/// One program: y = act(conv1d(x, w) + b) keeping the pre-activation, then from the upstream
/// gradient g the pre-activation gradient, dx, dw and db. Returns [y, pre, dpre, dx, dw, db]
/// (db is zeros without a bias).
pub fn conv1d_with_gradients(
    choice: DeviceChoice,
    c: ConvCase,
    x: &[f64],
    w: &[f64],
    b: Option<&[f64]>,
    g: &[f64],
    act: Activation,
) -> [Vec<f32>; 6] {
    let out = [c.batch, c.c_out, c.len - c.k + 1];
    let mut dev = device(choice);
    let xt = upload(&mut dev, "x", &[c.batch, c.c_in, c.len], x);
    let wt = upload(&mut dev, "w", &[c.c_out, c.c_in, c.k], w);
    let bt = b.map(|b| upload(&mut dev, "b", &[c.c_out], b));
    let gt = upload(&mut dev, "g", &out, g);
    let [y, pre, dpre] = ["y", "pre", "dpre"].map(|name| dev.tensor(name, &out).unwrap());
    let dx = dev.tensor("dx", &[c.batch, c.c_in, c.len]).unwrap();
    let dw = dev.tensor("dw", &[c.c_out, c.c_in, c.k]).unwrap();
    let db = dev.tensor("db", &[c.c_out]).unwrap();
    let program = dev
        .program("conv", |p| {
            p.conv1d(xt, wt, bt, y, Some(pre), act)?;
            p.activation_backward(
                gt,
                if act.backward_needs_pre() { pre } else { y },
                dpre,
                act,
                Accumulate::Overwrite,
            )?;
            p.conv1d_backward_input(dpre, wt, dx, Accumulate::Overwrite)?;
            p.conv1d_backward_weight(dpre, xt, dw, bt.map(|_| db), Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    [y, pre, dpre, dx, dw, db].map(|t| read(&mut dev, t))
}
