//! The GRU: the `nn::Gru` layer's output and every gradient against an f64 recurrence written here
//! and its central differences (masked steps in the middle and a padded tail, with and without h0),
//! exact zeros at masked steps, acting one step at a time with a carried state, the orthogonal
//! init, and the ops' shape errors.

use relce_gpu::Error;
use relce_gpu::compute::rng::{HostStream, orthogonal};
use relce_gpu::compute::schedule::plan_fork;
use relce_gpu::compute::{Device, DeviceChoice, Tensor};
use relce_gpu::nn::{Gru, GruActivations, ParamGrads};

use super::util::{Tolerance, assert_close, device, dot, finite_difference, random, read, stream, upload};
use crate::on_every_backend;

/// B sequences of T steps, d_in inputs, H hidden units.
#[derive(Clone, Copy)]
struct Case {
    b: usize,
    t: usize,
    d_in: usize,
    h: usize,
}

const CASE: Case = Case { b: 3, t: 7, d_in: 5, h: 6 };

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// y (B·T, H) of PyTorch's GRU equations in f64; params = [w_ih (d_in, 3H), b_ih, w_hh (H, 3H),
/// b_hh]. A masked step keeps the state and outputs zeros.
fn reference(x: &[f64], params: &[Vec<f64>], h0: Option<&[f64]>, mask: Option<&[f64]>, c: Case) -> Vec<f64> {
    let (w_ih, b_ih, w_hh, b_hh) = (&params[0], &params[1], &params[2], &params[3]);
    let h3 = 3 * c.h;
    let mut y = vec![0.0; c.b * c.t * c.h];
    for b in 0..c.b {
        let mut s: Vec<f64> = h0.map_or(vec![0.0; c.h], |h0| h0[b * c.h..(b + 1) * c.h].to_vec());
        for t in 0..c.t {
            let i = b * c.t + t;
            if mask.is_some_and(|m| m[i] == 0.0) {
                continue;
            }
            let xi: Vec<f64> = (0..h3)
                .map(|o| b_ih[o] + (0..c.d_in).map(|k| x[i * c.d_in + k] * w_ih[k * h3 + o]).sum::<f64>())
                .collect();
            let gh: Vec<f64> =
                (0..h3).map(|o| b_hh[o] + (0..c.h).map(|k| s[k] * w_hh[k * h3 + o]).sum::<f64>()).collect();
            for j in 0..c.h {
                let r = sigmoid(xi[j] + gh[j]);
                let z = sigmoid(xi[c.h + j] + gh[c.h + j]);
                let n = (xi[2 * c.h + j] + r * gh[2 * c.h + j]).tanh();
                y[i * c.h + j] = (1.0 - z) * n + z * s[j];
            }
            s.copy_from_slice(&y[i * c.h..(i + 1) * c.h]);
        }
    }
    y
}

/// Sequence 0 all valid, sequence 1 masked in the middle (t = 3), sequence 2 masked at t = 0 and
/// padded at its tail (t = 5, 6).
fn mask_of(c: Case) -> Vec<f64> {
    (0..c.b * c.t)
        .map(|i| {
            let (b, t) = (i / c.t, i % c.t);
            let masked = (b == 1 && t == 3) || (b == 2 && (t == 0 || t >= 5));
            if masked { 0.0 } else { 1.0 }
        })
        .collect()
}

fn read64(dev: &mut Device, t: Tensor) -> Vec<f64> {
    read(dev, t).into_iter().map(f64::from).collect()
}

/// A trained GRU with orthogonal weights and random biases (zero biases would hide bias errors).
fn gru(dev: &mut Device, c: Case, name: &str) -> Gru {
    let gru = Gru::new(dev, name, c.d_in, c.h, &mut HostStream::new(3, name)).unwrap();
    let mut s = stream(&format!("{name} biases"));
    for p in [&gru.b_ih, &gru.b_hh] {
        let values: Vec<f32> = random(&mut s, p.len(), -0.5, 0.5).iter().map(|&v| v as f32).collect();
        dev.write(p.value, &values).unwrap();
    }
    gru
}

/// Forward and backward of the layer in one program; returns the activations.
fn run_layer(
    dev: &mut Device,
    gru: &Gru,
    c: Case,
    x: &[f64],
    g: &[f64],
    h0: Option<&[f64]>,
    mask: Option<&[f64]>,
) -> GruActivations {
    let xt = upload(dev, "x", &[c.b * c.t, c.d_in], x);
    let h0t = h0.map(|h0| upload(dev, "h0", &[c.b, c.h], h0));
    let mt = mask.map(|m| upload(dev, "mask", &[c.b * c.t], m));
    let acts = gru.activations(dev, "gru.b3", xt, c.t, mt, h0t, true, true).unwrap();
    dev.write(acts.d_output, &g.iter().map(|&v| v as f32).collect::<Vec<_>>()).unwrap();
    let program = dev
        .program("gru", |p| {
            gru.forward(p, &acts)?;
            gru.backward(p, &acts, ParamGrads::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    acts
}

fn layer_case(choice: DeviceChoice, with_h0: bool, with_mask: bool) {
    let c = CASE;
    let name = format!("gru h0={with_h0} mask={with_mask}");
    let mut dev = device(choice);
    let gru = gru(&mut dev, c, "gru");
    let mut s = stream(&name);
    let x = random(&mut s, c.b * c.t * c.d_in, -1.0, 1.0);
    let g = random(&mut s, c.b * c.t * c.h, -1.0, 1.0);
    let h0 = with_h0.then(|| random(&mut s, c.b * c.h, -0.8, 0.8));
    let mask = with_mask.then(|| mask_of(c));
    let acts = run_layer(&mut dev, &gru, c, &x, &g, h0.as_deref(), mask.as_deref());
    let params: Vec<Vec<f64>> = gru.params().map(|p| read64(&mut dev, p.value)).collect();
    let forward = |x: &[f64], params: &[Vec<f64>]| reference(x, params, h0.as_deref(), mask.as_deref(), c);
    assert_close(&format!("{name}: y"), &read(&mut dev, acts.output), &forward(&x, &params), Tolerance::FORWARD);
    let fd = finite_difference(|v| dot(&g, &forward(v, &params)), &x);
    assert_close(&format!("{name}: d input"), &read(&mut dev, acts.d_input.unwrap()), &fd, Tolerance::GRADIENT);
    for (k, p) in gru.params().enumerate() {
        let fd = finite_difference(
            |v| {
                let mut ps = params.clone();
                ps[k] = v.to_vec();
                dot(&g, &forward(&x, &ps))
            },
            &params[k],
        );
        assert!(fd.iter().any(|v| v.abs() > 1e-3), "{name}: the loss should depend on {}", p.name);
        assert_close(&format!("{name}: d {}", p.name), &read(&mut dev, p.grad().unwrap()), &fd, Tolerance::GRADIENT);
    }
    if let Some(mask) = &mask {
        let d_in = read(&mut dev, acts.d_input.unwrap());
        for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m == 0.0) {
            assert!(d_in[i * c.d_in..(i + 1) * c.d_in].iter().all(|&v| v == 0.0), "{name}: d input row {i} is masked");
        }
    }
}

fn layer_masked_without_h0(choice: DeviceChoice) {
    layer_case(choice, false, true);
}

fn layer_masked_with_h0(choice: DeviceChoice) {
    layer_case(choice, true, true);
}

fn layer_unmasked_with_h0(choice: DeviceChoice) {
    layer_case(choice, true, false);
}

/// The ops alone: d_xi and d_gh rows of masked steps are exactly zero, and what xi holds at a
/// masked step changes nothing at all (outputs, saved state, gradients bit-identical).
fn masked_steps_are_skipped_exactly(choice: DeviceChoice) {
    let c = CASE;
    let (rows, h) = (c.b * c.t, c.h);
    let mask = mask_of(c);
    let run = |xi_masked: f64| {
        let mut dev = device(choice);
        let mut s = stream("masked ops");
        let mut xi = random(&mut s, rows * 3 * h, -1.0, 1.0);
        for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m == 0.0) {
            xi[i * 3 * h..(i + 1) * 3 * h].fill(xi_masked);
        }
        let xit = upload(&mut dev, "xi", &[rows, 3 * h], &xi);
        let w = upload(&mut dev, "w_hh", &[h, 3 * h], &random(&mut s, h * 3 * h, -0.5, 0.5));
        let bias = upload(&mut dev, "b_hh", &[3 * h], &random(&mut s, 3 * h, -0.5, 0.5));
        let dy = upload(&mut dev, "dy", &[rows, h], &random(&mut s, rows * h, -1.0, 1.0));
        let mt = upload(&mut dev, "mask", &[rows], &mask);
        let [y, h_prev] = ["y", "h_prev"].map(|n| dev.tensor(n, &[rows, h]).unwrap());
        let gates = dev.tensor("gates", &[rows, 4 * h]).unwrap();
        let [d_xi, d_gh] = ["d_xi", "d_gh"].map(|n| dev.tensor(n, &[rows, 3 * h]).unwrap());
        let program = dev
            .program("gru ops", |p| {
                p.gru_sequence(xit, w, bias, None, Some(mt), y, Some((gates, h_prev)), c.t)?;
                p.gru_sequence_backward(dy, w, (gates, h_prev), Some(mt), d_xi, d_gh, c.t)
            })
            .unwrap();
        dev.run(&program).unwrap();
        [y, gates, h_prev, d_xi, d_gh].map(|t| read(&mut dev, t))
    };
    let [y, gates, h_prev, d_xi, d_gh] = run(0.3);
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m == 0.0) {
        for (name, values, width) in
            [("y", &y, h), ("gates", &gates, 4 * h), ("d_xi", &d_xi, 3 * h), ("d_gh", &d_gh, 3 * h)]
        {
            assert!(values[i * width..(i + 1) * width].iter().all(|&v| v == 0.0), "{name} row {i} is masked");
        }
    }
    assert!(d_xi.iter().any(|&v| v != 0.0), "valid steps have gradients");
    let other = run(-7.0);
    for (name, (a, b)) in
        ["y", "gates", "h_prev", "d_xi", "d_gh"].iter().zip([y, gates, h_prev, d_xi, d_gh].iter().zip(&other))
    {
        assert!(a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits()), "{name} depends on masked inputs");
    }
}

/// Acting: B environments one step per run, h0 = a state tensor the program refreshes from the
/// output, reproduces the whole sequence processed at once.
fn acting_carries_the_state(choice: DeviceChoice) {
    let c = Case { b: 4, t: 5, d_in: 5, h: 6 };
    let mut dev = device(choice);
    let gru = gru(&mut dev, c, "gru");
    let mut s = stream("acting");
    let x = random(&mut s, c.b * c.t * c.d_in, -1.0, 1.0);
    let start = random(&mut s, c.b * c.h, -0.5, 0.5);
    let g = vec![0.0; c.b * c.t * c.h];
    let whole = run_layer(&mut dev, &gru, c, &x, &g, Some(&start), None).output;
    let whole = read(&mut dev, whole);
    let state = upload(&mut dev, "state", &[c.b, c.h], &start);
    let obs = dev.tensor("obs", &[c.b, c.d_in]).unwrap();
    let acts = gru.activations(&mut dev, "gru.act", obs, 1, None, Some(state), false, false).unwrap();
    let program = dev
        .program("act", |p| {
            gru.forward(p, &acts)?;
            p.copy(acts.output, state)
        })
        .unwrap();
    for t in 0..c.t {
        let step: Vec<f32> =
            (0..c.b).flat_map(|b| x[(b * c.t + t) * c.d_in..][..c.d_in].iter().map(|&v| v as f32)).collect();
        dev.write(obs, &step).unwrap();
        dev.run(&program).unwrap();
        let want: Vec<f64> =
            (0..c.b).flat_map(|b| whole[(b * c.t + t) * c.h..][..c.h].iter().map(|&v| f64::from(v))).collect();
        assert_close(&format!("acting step {t}"), &read(&mut dev, acts.output), &want, Tolerance::FORWARD);
    }
}

on_every_backend!(
    layer_masked_without_h0,
    layer_masked_with_h0,
    layer_unmasked_with_h0,
    masked_steps_are_skipped_exactly,
    acting_carries_the_state
);

/// Rows of a row-major (rows, cols) matrix are orthonormal.
fn assert_orthonormal_rows(name: &str, m: &[f32], rows: usize, cols: usize) {
    for a in 0..rows {
        for b in 0..rows {
            let d: f64 = (0..cols).map(|k| f64::from(m[a * cols + k]) * f64::from(m[b * cols + k])).sum();
            let want = if a == b { 1.0 } else { 0.0 };
            assert!((d - want).abs() < 1e-5, "{name}: rows {a}·{b} = {d}, want {want}");
        }
    }
}

#[test]
fn init_is_orthogonal_with_zero_biases() {
    let mut dev = device(DeviceChoice::Cpu);
    let (d_in, h) = (5, 6);
    let gru = Gru::new(&mut dev, "gru", d_in, h, &mut HostStream::new(9, "init")).unwrap();
    // PyTorch's weight_hh (3H, H) has orthonormal columns: the rows of our (H, 3H) transpose.
    assert_orthonormal_rows("w_hh", &read(&mut dev, gru.w_hh.value), h, 3 * h);
    assert_orthonormal_rows("w_ih", &read(&mut dev, gru.w_ih.value), d_in, 3 * h);
    for p in [&gru.b_ih, &gru.b_hh] {
        assert!(read(&mut dev, p.value).iter().all(|&v| v == 0.0), "{} starts at zero", p.name);
    }
    let names: Vec<&str> = gru.params().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["gru.w_ih", "gru.b_ih", "gru.w_hh", "gru.b_hh"]);
    // A wide matrix gets orthonormal rows; the same stream gives the same matrix.
    let wide = orthogonal(&mut HostStream::new(9, "wide"), 4, 11);
    assert_orthonormal_rows("wide", &wide, 4, 11);
    assert_eq!(wide, orthogonal(&mut HostStream::new(9, "wide"), 4, 11));
    assert_ne!(wide, orthogonal(&mut HostStream::new(10, "wide"), 4, 11));
}

#[test]
fn gru_shape_errors_name_the_op_and_tensors() {
    let mut dev = device(DeviceChoice::Cpu);
    let (h, rows, steps) = (6, 21, 7);
    let w = dev.tensor("w_hh", &[h, 3 * h]).unwrap();
    let bias = dev.tensor("b_hh", &[3 * h]).unwrap();
    let xi = dev.tensor("xi", &[rows, 3 * h]).unwrap();
    let narrow = dev.tensor("xi_narrow", &[rows, 2 * h]).unwrap();
    let y = dev.tensor("y", &[rows, h]).unwrap();
    let h0 = dev.tensor("h0_wrong", &[4, h]).unwrap();
    let big = dev.tensor("w_huge", &[600, 1800]).unwrap();
    let gates = dev.tensor("gates", &[rows, 4 * h]).unwrap();
    let h_prev = dev.tensor("h_prev", &[rows, h]).unwrap();
    let [d_xi, d_gh] = ["d_xi", "d_gh"].map(|n| dev.tensor(n, &[rows, 3 * h]).unwrap());
    let cases: Vec<(&str, Vec<&str>, relce_gpu::Result<relce_gpu::compute::Program>)> = vec![
        (
            "xi width",
            vec!["p/gru_sequence", "`xi_narrow` [21, 12]", "(21, 18)"],
            dev.program("p", |p| p.gru_sequence(narrow, w, bias, None, None, y, None, steps)),
        ),
        (
            "rows vs steps",
            vec!["p/gru_sequence", "`xi` [21, 18]", "steps = 4"],
            dev.program("p", |p| p.gru_sequence(xi, w, bias, None, None, y, None, 4)),
        ),
        (
            "h0 rows",
            vec!["p/gru_sequence", "`h0_wrong` [4, 6]", "(3, 6)"],
            dev.program("p", |p| p.gru_sequence(xi, w, bias, Some(h0), None, y, None, steps)),
        ),
        (
            "hidden too wide",
            vec!["p/gru_sequence", "`w_huge` [600, 1800]", "H ≤ 512"],
            dev.program("p", |p| p.gru_sequence(xi, big, bias, None, None, y, None, steps)),
        ),
        (
            "backward dy width",
            vec!["p/gru_sequence_backward", "dy `xi` [21, 18]", "(21, 6)"],
            dev.program("p", |p| p.gru_sequence_backward(xi, w, (gates, h_prev), None, d_xi, d_gh, steps)),
        ),
    ];
    for (case, needles, result) in cases {
        let err = result.expect_err(case);
        assert!(matches!(err, Error::Shape { .. }), "{case}: {err:?}");
        let msg = err.to_string();
        for needle in needles {
            assert!(msg.contains(needle), "{case}: message `{msg}` lacks `{needle}`");
        }
    }
    let x3 = dev.tensor("obs_seq", &[3, 7, 5]).unwrap();
    let gru = Gru::frozen(&mut dev, "gru", 5, h).unwrap();
    let err = gru.activations(&mut dev, "gru.b3", x3, steps, None, None, true, true).unwrap_err();
    assert!(err.to_string().contains("`obs_seq` [3, 7, 5]") && err.to_string().contains("(B·T, d_in)"), "{err}");
}

/// Two GRUs trained side by side in one program (an actor's and a critic's) at sizes whose per-step
/// products split across the cpu's two threads: the program forks into the two layers, and two
/// threads, one thread and program order (a profiled run) give the same bits.
#[test]
fn two_grus_fork_and_split_with_the_bits_of_program_order() {
    let c = Case { b: 32, t: 4, d_in: 8, h: 64 };
    let run = |serial: bool| {
        let mut dev = device(DeviceChoice::Cpu);
        let mut s = stream("two grus");
        let mut layers = Vec::new();
        let mut kernels = Vec::new();
        for name in ["actor.gru", "critic.gru"] {
            let gru = gru(&mut dev, c, name);
            let x = upload(&mut dev, "x", &[c.b * c.t, c.d_in], &random(&mut s, c.b * c.t * c.d_in, -1.0, 1.0));
            let acts = gru.activations(&mut dev, name, x, c.t, None, None, true, false).unwrap();
            let g: Vec<f32> = random(&mut s, c.b * c.t * c.h, -1.0, 1.0).iter().map(|&v| v as f32).collect();
            dev.write(acts.d_output, &g).unwrap();
            let mut b = dev.builder(name);
            gru.forward(&mut b, &acts).unwrap();
            gru.backward(&mut b, &acts, ParamGrads::Overwrite).unwrap();
            kernels.extend(b.finish());
            layers.push((gru, acts));
        }
        let fork = plan_fork(&kernels, |_| 1, |_| 0, 0.0).expect("two independent layers fork");
        assert_eq!(fork.start, 0, "nothing is shared");
        let program = dev.compile("two grus", kernels).unwrap();
        if serial {
            dev.start_profile().unwrap();
        }
        dev.run(&program).unwrap();
        let mut out = Vec::new();
        for (gru, acts) in &layers {
            out.push(read(&mut dev, acts.output));
            out.extend(gru.params().map(|p| read(&mut dev, p.grad().unwrap())));
        }
        out
    };
    let in_order = run(true);
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(|| run(false));
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| run(false));
    for (name, got) in [("two threads", &two), ("one thread", &one)] {
        for (k, (a, b)) in got.iter().zip(&in_order).enumerate() {
            assert!(a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits()), "tensor {k} on {name} differs");
        }
    }
    assert!(in_order[2].iter().any(|&v| v != 0.0), "the gradients are not trivial");
}
