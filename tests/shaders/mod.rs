//! Shader checks that need no GPU (naga parses and validates every file; the registry's params
//! structs and bindings match the WGSL), adapter selection, and cpu-vs-software comparisons of every
//! kernel on awkward shapes. The full per-op suite against an f64 reference lives in `tests/compute/`.

mod kernels;
mod validate;

use relce_gpu::Result;
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{DType, Device, DeviceChoice, Tensor};

/// The software device (or the GPU, see `wgpu_choice`), or `None` (with a note) when this machine
/// has no Vulkan at all and `RELCE_REQUIRE_SOFTWARE` is unset.
pub fn software() -> Option<Device> {
    open(crate::wgpu_choice())
}

/// The wgpu device `choice` names, or `None` as for [`software`].
pub fn open(choice: DeviceChoice) -> Option<Device> {
    match Device::new(choice) {
        Ok(d) => Some(d),
        Err(e) if std::env::var_os("RELCE_REQUIRE_SOFTWARE").is_none() => {
            eprintln!("skipping: no {choice:?} adapter ({e})");
            None
        }
        Err(e) => panic!("RELCE_REQUIRE_SOFTWARE is set but the {choice:?} adapter failed: {e}"),
    }
}

/// Values uniform in [lo, hi) from a named host stream.
pub fn data(name: &str, len: usize, lo: f32, hi: f32) -> Vec<f32> {
    let mut s = HostStream::new(7, name);
    (0..len).map(|_| s.uniform(lo, hi)).collect()
}

/// Creates an f32 tensor filled from `data(label, ..)`.
pub fn input(d: &mut Device, label: &str, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    let len = shape.iter().product();
    d.tensor_from(label, shape, &data(label, len, lo, hi)).expect("test tensors should be creatable")
}

/// |a − b| ≤ abs + rel·max(|a|, |b|) elementwise.
#[derive(Clone, Copy, Debug)]
pub struct Tolerance {
    pub abs: f32,
    pub rel: f32,
}

impl Tolerance {
    pub const DEFAULT: Tolerance = Tolerance { abs: 1e-5, rel: 1e-4 };

    pub fn loose(abs: f32, rel: f32) -> Tolerance {
        Tolerance { abs, rel }
    }
}

/// Runs `build` (create inputs, record, compile, run; return the tensors to compare) on the cpu
/// backend and on the software adapter, and compares every returned tensor: u32 exactly, f32 within
/// `tol`. Panics naming the case, the tensor and the worst element.
pub fn cpu_vs_software(case: &str, tol: Tolerance, build: impl Fn(&mut Device) -> Result<Vec<Tensor>>) {
    let Some(mut gpu) = software() else { return };
    let mut cpu = Device::new(DeviceChoice::Cpu).expect("cpu backend always opens");
    let outs_cpu = build(&mut cpu).unwrap_or_else(|e| panic!("{case} on cpu: {e}"));
    let outs_gpu = build(&mut gpu).unwrap_or_else(|e| panic!("{case} on software: {e}"));
    assert_eq!(outs_cpu.len(), outs_gpu.len());
    for (&tc, &tg) in outs_cpu.iter().zip(&outs_gpu) {
        let info = cpu.tensor_info(tc).clone();
        match info.dtype {
            DType::U32 => {
                let (a, b) = (cpu.read_u32(tc).unwrap(), gpu.read_u32(tg).unwrap());
                if let Some(i) = (0..a.len()).find(|&i| a[i] != b[i]) {
                    panic!(
                        "{case}: u32 tensor `{}` {:?} differs first at {i}: cpu {} vs software {}",
                        info.label, info.shape, a[i], b[i]
                    );
                }
            }
            DType::F32 => {
                let (a, b) = (cpu.read(tc).unwrap(), gpu.read(tg).unwrap());
                let mut worst: Option<(usize, f32)> = None;
                let mut bad = 0usize;
                for i in 0..a.len() {
                    let (x, y) = (a[i], b[i]);
                    let ok = (x.is_nan() && y.is_nan())
                        || x == y
                        || (x - y).abs() <= tol.abs + tol.rel * x.abs().max(y.abs());
                    if !ok {
                        bad += 1;
                        let excess = (x - y).abs() / (tol.abs + tol.rel * x.abs().max(y.abs()));
                        let excess = if excess.is_nan() { f32::INFINITY } else { excess };
                        if worst.is_none_or(|(_, w)| excess > w) {
                            worst = Some((i, excess));
                        }
                    }
                }
                if let Some((i, _)) = worst {
                    panic!(
                        "{case}: tensor `{}` {:?}: {bad} of {} elements outside {tol:?}; worst at {i}: cpu {} vs software {}",
                        info.label,
                        info.shape,
                        a.len(),
                        a[i],
                        b[i]
                    );
                }
            }
        }
    }
}
