//! Error paths: bad shapes, dtypes, aliasing, writes and device choices give errors that name
//! the op, the tensors and their shapes — never a panic.

use relce_gpu::Error;
use relce_gpu::compute::{Accumulate, Activation, Device, DeviceChoice, Distribution};

fn cpu() -> Device {
    Device::new(DeviceChoice::Cpu).unwrap()
}

#[test]
fn linear_shape_mismatch_names_op_labels_and_shapes() {
    let mut dev = cpu();
    let x = dev.tensor("obs", &[37, 11]).unwrap();
    let w = dev.tensor("actor.l0.weight", &[1, 12, 256]).unwrap();
    let y = dev.tensor("h0", &[37, 256]).unwrap();
    let err = dev.program("sac.update", |p| p.linear(x, w, None, y, None, Activation::Relu)).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, Error::Shape { .. }), "{err:?}");
    for needle in ["sac.update/linear", "`obs` [37, 11]", "`actor.l0.weight` [1, 12, 256]", "`h0` [37, 256]"] {
        assert!(msg.contains(needle), "message `{msg}` lacks `{needle}`");
    }
}

#[test]
fn swish_without_pre_activation_is_an_error() {
    let mut dev = cpu();
    let x = dev.tensor("x", &[4, 3]).unwrap();
    let w = dev.tensor("w", &[3, 2]).unwrap();
    let y = dev.tensor("y", &[4, 2]).unwrap();
    let err = dev.program("p", |p| p.linear(x, w, None, y, None, Activation::Swish)).unwrap_err();
    assert!(err.to_string().contains("pre-activation"), "{err}");
}

#[test]
fn conv_and_reduce_shape_errors() {
    let mut dev = cpu();
    let x = dev.tensor("tokens", &[8, 16, 3]).unwrap();
    let w = dev.tensor("conv.weight", &[16, 16, 4]).unwrap();
    let y = dev.tensor("out", &[8, 16, 1]).unwrap();
    let err = dev.program("enc", |p| p.conv1d(x, w, None, y, None, Activation::Relu)).unwrap_err();
    assert!(err.to_string().contains("K ≤ L"), "{err}");
    let r = dev.tensor("r", &[5]).unwrap();
    let err = dev
        .program("enc", |p| p.reduce(x, 3, r, relce_gpu::compute::ReduceOp::Sum, Accumulate::Overwrite))
        .unwrap_err();
    assert!(err.to_string().contains("axis 3 out of range"), "{err}");
}

#[test]
fn clamp_with_inverted_bounds_is_rejected() {
    let mut dev = cpu();
    let x = dev.tensor("alpha", &[1]).unwrap();
    let y = dev.tensor("alpha_clamped", &[1]).unwrap();
    let err = dev
        .program("p", |p| p.unary(x, y, relce_gpu::compute::UnaryOp::Clamp, 1.0, 0.0, Accumulate::Overwrite))
        .unwrap_err();
    assert!(err.to_string().contains("lo ≤ hi, got [1, 0]"), "{err}");
}

#[test]
fn output_aliasing_an_input_is_rejected() {
    let mut dev = cpu();
    let x = dev.tensor("x", &[4, 4]).unwrap();
    let w = dev.tensor("w", &[4, 4]).unwrap();
    let err = dev.program("p", |p| p.linear(x, w, None, x, None, Activation::Identity)).unwrap_err();
    assert!(err.to_string().contains("both an input and an output"), "{err}");
}

#[test]
fn dtype_and_write_errors() {
    let mut dev = cpu();
    let f = dev.tensor("values", &[3]).unwrap();
    let counter = dev.tensor("counter_f32", &[1]).unwrap();
    let err =
        dev.program("p", |p| p.random(f, counter, 0, "s", Distribution::Uniform { lo: 0.0, hi: 1.0 })).unwrap_err();
    assert!(err.to_string().contains("`counter_f32` [1] is F32, expected U32"), "{err}");
    let err = dev.write_at(f, 2, &[1.0, 2.0]).unwrap_err();
    assert!(err.to_string().contains("overruns shape [3]"), "{err}");
    assert!(dev.read_u32(f).is_err());
    assert!(dev.tensor("empty", &[0, 3]).is_err());
}

#[test]
fn unknown_device_is_an_error() {
    let err = "tpu".parse::<DeviceChoice>().unwrap_err();
    assert!(err.to_string().contains("unknown device `tpu`"), "{err}");
    assert_eq!("software".parse::<DeviceChoice>().unwrap(), DeviceChoice::Software);
}

#[test]
fn gpu_without_hardware_adapter_is_a_clear_error() {
    // CI machines have only lavapipe: `gpu` must refuse with a message, `auto` must fall back to cpu.
    match Device::new(DeviceChoice::Gpu) {
        Ok(dev) => assert!(!dev.info().software, "`gpu` chose a software adapter: {}", dev.info()),
        Err(err) => {
            assert!(matches!(err, Error::Device(_)), "{err:?}");
            assert!(err.to_string().contains("--device"), "message should say what to do: {err}");
            let auto = Device::new(DeviceChoice::Auto).unwrap();
            assert_eq!(auto.info().backend, "cpu");
        }
    }
}

#[test]
fn software_device_reports_lavapipe() {
    let dev = Device::new(DeviceChoice::Software).unwrap();
    let info = dev.info();
    assert!(info.software && info.backend == "wgpu", "{info}");
    assert!(info.adapter.contains("llvmpipe"), "software adapter is `{}`, expected lavapipe's llvmpipe", info.adapter);
}

#[test]
fn program_from_another_device_is_rejected() {
    let mut a = cpu();
    let mut b = cpu();
    let t = a.tensor("t", &[2]).unwrap();
    let program = a.program("fill", |p| p.fill(t, 1.0)).unwrap();
    let _ = b.tensor("u", &[2]).unwrap();
    assert!(b.run(&program).is_err());
}
