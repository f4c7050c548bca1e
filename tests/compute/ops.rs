//! Every op on every backend against the f64 reference, forward and every gradient, on awkward
//! shapes (37 rows, 17 inputs, 5 outputs, E = 7: nothing a multiple of a workgroup). Gradients
//! are compared with central differences (in f64) of the reference forward under the loss Σ g·y.

use relce_gpu::compute::{Accumulate, Activation, BinaryOp, DeviceChoice, Distribution, ReduceOp, UnaryOp};

use super::reference as refr;
use super::util::{
    ConvCase, Tolerance, assert_close, conv1d_with_gradients, device, dot, finite_difference, random, read, stream,
    upload,
};
use crate::on_every_backend;

const ACTIVATIONS: [Activation; 4] = [Activation::Identity, Activation::Relu, Activation::Swish, Activation::Tanh];

#[allow(clippy::too_many_arguments)]
fn linear_case(
    choice: DeviceChoice,
    e: usize,
    x_members: usize,
    bsz: usize,
    i: usize,
    o: usize,
    bias: bool,
    act: Activation,
) {
    let name = format!("linear E={e} Ex={x_members} {bsz}x{i}->{o} bias={bias} {act:?}");
    let mut s = stream(&name);
    let x = random(&mut s, x_members * bsz * i, -1.0, 1.0);
    let w = random(&mut s, e * i * o, -0.5, 0.5);
    let b = random(&mut s, e * o, -0.5, 0.5);
    let g = random(&mut s, e * bsz * o, -1.0, 1.0);
    let mut dev = device(choice);
    let xt = upload(&mut dev, "x", &[x_members, bsz, i], &x);
    let wt = upload(&mut dev, "w", &[e, i, o], &w);
    let bt = upload(&mut dev, "b", &[e, o], &b);
    let gt = upload(&mut dev, "g", &[e, bsz, o], &g);
    let y = dev.tensor("y", &[e, bsz, o]).unwrap();
    let pre = dev.tensor("pre", &[e, bsz, o]).unwrap();
    let dpre = dev.tensor("dpre", &[e, bsz, o]).unwrap();
    let dx = dev.tensor("dx", &[x_members, bsz, i]).unwrap();
    let dw = dev.tensor("dw", &[e, i, o]).unwrap();
    let db = dev.tensor("db", &[e, o]).unwrap();
    let bias_t = bias.then_some(bt);
    let program = dev
        .program("test", |p| {
            p.linear(xt, wt, bias_t, y, Some(pre), act)?;
            let saved = if act.backward_needs_pre() { pre } else { y };
            p.activation_backward(gt, saved, dpre, act, Accumulate::Overwrite)?;
            p.linear_backward_input(dpre, wt, dx, Accumulate::Overwrite)?;
            p.linear_backward_weight(xt, dpre, dw, Accumulate::Overwrite)?;
            p.bias_backward(dpre, db, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let bias_ref = bias.then_some(b.as_slice());
    let (y_ref, pre_ref) = refr::linear(&x, x_members, &w, bias_ref, e, bsz, i, o, act);
    assert_close(&format!("{name}: y"), &read(&mut dev, y), &y_ref, Tolerance::FORWARD);
    assert_close(&format!("{name}: pre"), &read(&mut dev, pre), &pre_ref, Tolerance::FORWARD);
    let loss =
        |x: &[f64], w: &[f64], b: Option<&[f64]>| dot(&g, &refr::linear(x, x_members, w, b, e, bsz, i, o, act).0);
    assert_close(
        &format!("{name}: dx"),
        &read(&mut dev, dx),
        &finite_difference(|v| loss(v, &w, bias_ref), &x),
        Tolerance::GRADIENT,
    );
    assert_close(
        &format!("{name}: dw"),
        &read(&mut dev, dw),
        &finite_difference(|v| loss(&x, v, bias_ref), &w),
        Tolerance::GRADIENT,
    );
    if bias {
        assert_close(
            &format!("{name}: db"),
            &read(&mut dev, db),
            &finite_difference(|v| loss(&x, &w, Some(v)), &b),
            Tolerance::GRADIENT,
        );
    }
}

fn linear_every_activation(choice: DeviceChoice) {
    for act in ACTIVATIONS {
        linear_case(choice, 1, 1, 37, 17, 5, true, act);
    }
}

fn linear_ensemble(choice: DeviceChoice) {
    linear_case(choice, 7, 7, 37, 17, 5, true, Activation::Swish);
    linear_case(choice, 2, 2, 33, 9, 1, true, Activation::Identity);
}

fn linear_broadcast_input(choice: DeviceChoice) {
    linear_case(choice, 7, 1, 37, 17, 5, true, Activation::Relu);
}

fn linear_without_bias(choice: DeviceChoice) {
    linear_case(choice, 3, 3, 21, 13, 8, false, Activation::Tanh);
}

/// A weight gradient over more rows than the CPU backend multiplies at once (it accumulates
/// 128-row pieces when the output is at least 64 × 64 after its two-thread split), accumulated onto
/// a filled dW, against Σ_r x·g in f64: E = 1 (split in two row halves) and E = 2 (one member per
/// thread), 1100 rows (not a multiple of 128).
fn linear_weight_gradient_over_many_rows(choice: DeviceChoice) {
    let (bsz, i, o) = (1100, 140, 66);
    for e in [1, 2] {
        let name = format!("dw E={e} {bsz}x{i}->{o}");
        let mut s = stream(&name);
        let x = random(&mut s, e * bsz * i, -1.0, 1.0);
        let g = random(&mut s, e * bsz * o, -1.0, 1.0);
        let before = random(&mut s, e * i * o, -1.0, 1.0);
        let mut dev = device(choice);
        let xt = upload(&mut dev, "x", &[e, bsz, i], &x);
        let gt = upload(&mut dev, "g", &[e, bsz, o], &g);
        let dw = upload(&mut dev, "dw", &[e, i, o], &before);
        let program = dev.program("dw", |p| p.linear_backward_weight(xt, gt, dw, Accumulate::Add)).unwrap();
        dev.run(&program).unwrap();
        let mut want = before.clone();
        for m in 0..e {
            for r in 0..bsz {
                let (xr, gr) = (&x[(m * bsz + r) * i..][..i], &g[(m * bsz + r) * o..][..o]);
                for (a, xa) in xr.iter().enumerate() {
                    let out = &mut want[(m * i + a) * o..][..o];
                    out.iter_mut().zip(gr).for_each(|(w, gb)| *w += xa * gb);
                }
            }
        }
        // A sum of 1100 products of magnitude ≤ 1: f32 accumulation error grows with the depth.
        assert_close(&name, &read(&mut dev, dw), &want, Tolerance { abs: 1e-3, rel: 1e-4 });
    }
}

fn linear_large_values(choice: DeviceChoice) {
    // ±1e4 inputs: the forward must keep relative accuracy far from unit scale.
    let mut s = stream("large");
    let (bsz, i, o) = (19, 23, 7);
    let x: Vec<f64> = random(&mut s, bsz * i, -1.0, 1.0).iter().map(|v| v.signum() * 1e4).collect();
    let w = random(&mut s, i * o, -1.0, 1.0);
    let mut dev = device(choice);
    let xt = upload(&mut dev, "x", &[bsz, i], &x);
    let wt = upload(&mut dev, "w", &[i, o], &w);
    let y = dev.tensor("y", &[bsz, o]).unwrap();
    let program = dev.program("large", |p| p.linear(xt, wt, None, y, None, Activation::Identity)).unwrap();
    dev.run(&program).unwrap();
    let (want, _) = refr::linear(&x, 1, &w, None, 1, bsz, i, o, Activation::Identity);
    assert_close("linear ±1e4", &read(&mut dev, y), &want, Tolerance { abs: 1e-1, rel: 1e-4 });
}

#[allow(clippy::too_many_arguments)]
fn conv1d_case(
    choice: DeviceChoice,
    batch: usize,
    c_in: usize,
    c_out: usize,
    len: usize,
    k: usize,
    bias: bool,
    act: Activation,
) {
    let name = format!("conv1d {batch}x{c_in}x{len} k={k} -> {c_out} bias={bias} {act:?}");
    let mut s = stream(&name);
    let x = random(&mut s, batch * c_in * len, -1.0, 1.0);
    let w = random(&mut s, c_out * c_in * k, -0.5, 0.5);
    let b = random(&mut s, c_out, -0.5, 0.5);
    let l_out = len - k + 1;
    let g = random(&mut s, batch * c_out * l_out, -1.0, 1.0);
    let bref = bias.then_some(b.as_slice());
    let case = ConvCase { batch, c_in, c_out, len, k };
    let [y, _, _, dx, dw, db] = conv1d_with_gradients(choice, case, &x, &w, bref, &g, act);
    assert_close(
        &format!("{name}: y"),
        &y,
        &refr::conv1d(&x, &w, bref, batch, c_in, c_out, len, k, act),
        Tolerance::FORWARD,
    );
    let loss =
        |x: &[f64], w: &[f64], b: Option<&[f64]>| dot(&g, &refr::conv1d(x, w, b, batch, c_in, c_out, len, k, act));
    assert_close(&format!("{name}: dx"), &dx, &finite_difference(|v| loss(v, &w, bref), &x), Tolerance::GRADIENT);
    assert_close(&format!("{name}: dw"), &dw, &finite_difference(|v| loss(&x, v, bref), &w), Tolerance::GRADIENT);
    if bias {
        assert_close(
            &format!("{name}: db"),
            &db,
            &finite_difference(|v| loss(&x, &w, Some(v)), &b),
            Tolerance::GRADIENT,
        );
    }
}

fn conv1d_encoder_kernels(choice: DeviceChoice) {
    // The ReLCE encoder: 16 channels, length 20 (2H tokens), kernels 4, 2, 1, no bias, ReLU.
    for k in [4, 2, 1] {
        conv1d_case(choice, 5, 16, 16, 20, k, false, Activation::Relu);
    }
}

fn conv1d_with_bias(choice: DeviceChoice) {
    conv1d_case(choice, 3, 5, 7, 13, 3, true, Activation::Tanh);
    conv1d_case(choice, 2, 3, 4, 6, 6, true, Activation::Swish);
}

fn reduce_every_axis(choice: DeviceChoice) {
    let shape = [7usize, 37, 5];
    let mut s = stream("reduce");
    let x = random(&mut s, 7 * 37 * 5, -2.0, 2.0);
    for op in [ReduceOp::Sum, ReduceOp::Mean, ReduceOp::Max, ReduceOp::Min] {
        for axis in 0..3 {
            let outer: usize = shape[..axis].iter().product();
            let inner: usize = shape[axis + 1..].iter().product();
            let n = shape[axis];
            let g = random(&mut s, outer * inner, -1.0, 1.0);
            let mut dev = device(choice);
            let xt = upload(&mut dev, "x", &shape, &x);
            let gt = upload(&mut dev, "g", &[outer * inner], &g);
            let y = dev.tensor("y", &[outer * inner]).unwrap();
            let dx = dev.tensor("dx", &shape).unwrap();
            let program = dev
                .program("reduce", |p| {
                    p.reduce(xt, axis, y, op, Accumulate::Overwrite)?;
                    p.reduce_backward(xt, axis, y, gt, dx, op, Accumulate::Overwrite)
                })
                .unwrap();
            dev.run(&program).unwrap();
            let name = format!("reduce {op:?} axis {axis}");
            assert_close(
                &format!("{name}: y"),
                &read(&mut dev, y),
                &refr::reduce(&x, outer, n, inner, op),
                Tolerance::FORWARD,
            );
            let fd = finite_difference(|v| dot(&g, &refr::reduce(v, outer, n, inner, op)), &x);
            assert_close(&format!("{name}: dx"), &read(&mut dev, dx), &fd, Tolerance::GRADIENT);
        }
    }
}

fn reduce_all_and_accumulate(choice: DeviceChoice) {
    let mut s = stream("reduce_all");
    let x = random(&mut s, 1001, -1.0, 1.0);
    let mut dev = device(choice);
    let xt = upload(&mut dev, "x", &[7, 11, 13], &x);
    let y = dev.tensor_from("y", &[1], &[0.5]).unwrap();
    let g = dev.tensor_from("g", &[1], &[2.0]).unwrap();
    let dx = dev.tensor("dx", &[7, 11, 13]).unwrap();
    let program = dev
        .program("mean_all", |p| {
            p.reduce_all(xt, y, ReduceOp::Mean, Accumulate::Add)?;
            p.reduce_all_backward(xt, y, g, dx, ReduceOp::Mean, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let mean = x.iter().sum::<f64>() / 1001.0;
    assert_close("mean of all, accumulated onto 0.5", &read(&mut dev, y), &[0.5 + mean], Tolerance::FORWARD);
    assert_close("d mean / dx", &read(&mut dev, dx), &vec![2.0 / 1001.0; 1001], Tolerance::FORWARD);
}

/// An op with its constants p0, p1, its f64 reference and the lowest input it is tested on.
type UnaryCase = (UnaryOp, f32, f32, fn(f64) -> f64, f64);

fn unary_every_op(choice: DeviceChoice) {
    let ops: [UnaryCase; 11] = [
        (UnaryOp::Affine, 1.5, -0.25, |x| 1.5 * x - 0.25, -3.0),
        (UnaryOp::Exp, 0.0, 0.0, f64::exp, -3.0),
        (UnaryOp::Log, 0.0, 0.0, f64::ln, 0.01),
        (UnaryOp::Tanh, 0.0, 0.0, f64::tanh, -3.0),
        (UnaryOp::Relu, 0.0, 0.0, |x| x.max(0.0), -3.0),
        (UnaryOp::Sigmoid, 0.0, 0.0, |x| 1.0 / (1.0 + (-x).exp()), -3.0),
        (UnaryOp::Softplus, 0.0, 0.0, |x| x.exp().ln_1p(), -3.0),
        (UnaryOp::Clamp, -0.5, 1.0, |x| x.clamp(-0.5, 1.0), -3.0),
        (UnaryOp::Abs, 0.0, 0.0, f64::abs, -3.0),
        (UnaryOp::Sqrt, 0.0, 0.0, f64::sqrt, 0.01),
        (UnaryOp::Square, 0.0, 0.0, |x| x * x, -3.0),
    ];
    let mut s = stream("unary");
    for (op, p0, p1, f, lo) in ops {
        let x = random(&mut s, 37 * 17, lo, 3.0);
        let acc = random(&mut s, 37 * 17, -1.0, 1.0);
        let mut dev = device(choice);
        let xt = upload(&mut dev, "x", &[37, 17], &x);
        let y = dev.tensor("y", &[37, 17]).unwrap();
        let ya = upload(&mut dev, "y_acc", &[37, 17], &acc);
        let program = dev
            .program("unary", |p| {
                p.unary(xt, y, op, p0, p1, Accumulate::Overwrite)?;
                p.unary(xt, ya, op, p0, p1, Accumulate::Add)
            })
            .unwrap();
        dev.run(&program).unwrap();
        let want: Vec<f64> = x.iter().map(|&v| f(v)).collect();
        assert_close(&format!("unary {op:?}"), &read(&mut dev, y), &want, Tolerance::TRANSCENDENTAL);
        let want_acc: Vec<f64> = want.iter().zip(&acc).map(|(a, b)| a + b).collect();
        assert_close(&format!("unary {op:?} accumulate"), &read(&mut dev, ya), &want_acc, Tolerance::TRANSCENDENTAL);
    }
}

/// An op with its f64 reference.
type BinaryCase = (BinaryOp, fn(f64, f64) -> f64);

fn binary_every_op_and_broadcast(choice: DeviceChoice) {
    let ops: [BinaryCase; 8] = [
        (BinaryOp::Add, |a, b| a + b),
        (BinaryOp::Sub, |a, b| a - b),
        (BinaryOp::Mul, |a, b| a * b),
        (BinaryOp::Div, |a, b| a / b),
        (BinaryOp::Min, f64::min),
        (BinaryOp::Max, f64::max),
        (BinaryOp::SquaredDiff, |a, b| (a - b) * (a - b)),
        (BinaryOp::Greater, |a, b| if a > b { 1.0 } else { 0.0 }),
    ];
    let (e, r, c) = (3, 37, 5);
    let mut s = stream("binary");
    let a = random(&mut s, e * r * c, -2.0, 2.0);
    // A second whole operand in [0.5, 2) (a safe divisor), and earlier values of an accumulated output.
    let whole = random(&mut s, e * r * c, 0.5, 2.0);
    let before = random(&mut s, e * r * c, -1.0, 1.0);
    // b in [0.5, 2): safe for Div; shapes: full, scalar, row vector (c), per-member rows (r, c), column (e, r, 1).
    let shapes: [&[usize]; 5] = [&[e, r, c], &[1], &[c], &[r, c], &[e, r, 1]];
    for (op, f) in ops {
        for shape in shapes {
            let n: usize = shape.iter().product();
            let b = random(&mut s, n, 0.5, 2.0);
            let mut dev = device(choice);
            let at = upload(&mut dev, "a", &[e, r, c], &a);
            let bt = upload(&mut dev, "b", shape, &b);
            let wt = upload(&mut dev, "whole", &[e, r, c], &whole);
            let y = dev.tensor("y", &[e, r, c]).unwrap();
            // The broadcast operand first, and an accumulated output.
            let y_first = dev.tensor("y_first", &[e, r, c]).unwrap();
            let y_acc = upload(&mut dev, "y_acc", &[e, r, c], &before);
            let program = dev
                .program("binary", |p| {
                    p.binary(at, bt, y, op, 0.5, Accumulate::Overwrite)?;
                    p.binary(bt, wt, y_first, op, 0.5, Accumulate::Overwrite)?;
                    p.binary(at, bt, y_acc, op, 0.5, Accumulate::Add)
                })
                .unwrap();
            dev.run(&program).unwrap();
            let bi = |i: usize| match shape.len() {
                _ if n == e * r * c => i,
                _ if n == 1 => 0,
                _ if shape == [e, r, 1] => i / c,
                _ => i % n,
            };
            let want: Vec<f64> = (0..e * r * c).map(|i| 0.5 * f(a[i], b[bi(i)])).collect();
            let want_first: Vec<f64> = (0..e * r * c).map(|i| 0.5 * f(b[bi(i)], whole[i])).collect();
            let want_acc: Vec<f64> = (0..e * r * c).map(|i| before[i] + 0.5 * f(a[i], b[bi(i)])).collect();
            assert_close(&format!("binary {op:?} b{shape:?}"), &read(&mut dev, y), &want, Tolerance::FORWARD);
            let first = read(&mut dev, y_first);
            assert_close(&format!("binary {op:?} a{shape:?} first"), &first, &want_first, Tolerance::FORWARD);
            let acc = read(&mut dev, y_acc);
            assert_close(&format!("binary {op:?} b{shape:?} accumulated"), &acc, &want_acc, Tolerance::FORWARD);
        }
    }
}

fn tanh_gaussian_forward_and_gradients(choice: DeviceChoice) {
    let (rows, cols) = (37, 3);
    let (ls_min, ls_max) = (-5.0, 2.0);
    let mut s = stream("tanh_gaussian");
    let mut head = random(&mut s, rows * 2 * cols, -1.5, 1.5);
    // A few raw log-stds beyond the clamp bounds, where the gradient must vanish.
    head[cols] = -7.0;
    head[2 * cols + cols + 1] = 3.0;
    let noise = random(&mut s, rows * cols, -2.0, 2.0);
    let ga = random(&mut s, rows * cols, -1.0, 1.0);
    let gl = random(&mut s, rows, -1.0, 1.0);
    let mut dev = device(choice);
    let ht = upload(&mut dev, "head", &[rows, 2 * cols], &head);
    let nt = upload(&mut dev, "noise", &[rows, cols], &noise);
    let gat = upload(&mut dev, "g_action", &[rows, cols], &ga);
    let glt = upload(&mut dev, "g_logp", &[rows], &gl);
    let action = dev.tensor("action", &[rows, cols]).unwrap();
    let logp = dev.tensor("logp", &[rows]).unwrap();
    let dh = dev.tensor("d_head", &[rows, 2 * cols]).unwrap();
    let program = dev
        .program("tanh_gaussian", |p| {
            p.tanh_gaussian(ht, nt, action, logp, ls_min, ls_max)?;
            p.tanh_gaussian_backward(
                ht,
                nt,
                action,
                logp,
                Some(gat),
                Some(glt),
                dh,
                ls_min,
                ls_max,
                Accumulate::Overwrite,
            )
        })
        .unwrap();
    dev.run(&program).unwrap();
    let (a_ref, lp_ref) = refr::tanh_gaussian(&head, &noise, rows, cols, f64::from(ls_min), f64::from(ls_max));
    assert_close("tanh_gaussian action", &read(&mut dev, action), &a_ref, Tolerance::TRANSCENDENTAL);
    assert_close("tanh_gaussian log_prob", &read(&mut dev, logp), &lp_ref, Tolerance::TRANSCENDENTAL);
    let fd = finite_difference(
        |h| {
            let (a, lp) = refr::tanh_gaussian(h, &noise, rows, cols, -5.0, 2.0);
            dot(&ga, &a) + dot(&gl, &lp)
        },
        &head,
    );
    assert_close("tanh_gaussian d_head", &read(&mut dev, dh), &fd, Tolerance::GRADIENT);
}

fn soft_clamp_forward_and_gradients(choice: DeviceChoice) {
    let (rows, cols) = (37, 5);
    let mut s = stream("soft_clamp");
    let x = random(&mut s, rows * cols, -12.0, 4.0);
    let lo = random(&mut s, cols, -10.0, -8.0);
    let hi = random(&mut s, cols, 0.0, 1.0);
    let g = random(&mut s, rows * cols, -1.0, 1.0);
    let mut dev = device(choice);
    let (xt, lt, ht, gt) = (
        upload(&mut dev, "x", &[rows, cols], &x),
        upload(&mut dev, "lo", &[1, cols], &lo),
        upload(&mut dev, "hi", &[1, cols], &hi),
        upload(&mut dev, "g", &[rows, cols], &g),
    );
    let y = dev.tensor("y", &[rows, cols]).unwrap();
    let dx = dev.tensor("dx", &[rows, cols]).unwrap();
    let dlo = dev.tensor("dlo", &[1, cols]).unwrap();
    let dhi = dev.tensor("dhi", &[1, cols]).unwrap();
    let program = dev
        .program("soft_clamp", |p| {
            p.soft_clamp(xt, lt, ht, y)?;
            p.soft_clamp_backward(xt, lt, ht, gt, dx, dlo, dhi, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    assert_close("soft_clamp y", &read(&mut dev, y), &refr::soft_clamp(&x, &lo, &hi, cols), Tolerance::TRANSCENDENTAL);
    let loss = |x: &[f64], lo: &[f64], hi: &[f64]| dot(&g, &refr::soft_clamp(x, lo, hi, cols));
    assert_close(
        "soft_clamp dx",
        &read(&mut dev, dx),
        &finite_difference(|v| loss(v, &lo, &hi), &x),
        Tolerance::GRADIENT,
    );
    assert_close(
        "soft_clamp dlo",
        &read(&mut dev, dlo),
        &finite_difference(|v| loss(&x, v, &hi), &lo),
        Tolerance::GRADIENT,
    );
    assert_close(
        "soft_clamp dhi",
        &read(&mut dev, dhi),
        &finite_difference(|v| loss(&x, &lo, v), &hi),
        Tolerance::GRADIENT,
    );
}

fn gaussian_nll_forward_and_gradients(choice: DeviceChoice) {
    // Ensemble layout: mean/logvar (E, B, D), target (B, D) shared by every member.
    let (e, b, d) = (7, 37, 5);
    let mut s = stream("nll");
    let mean = random(&mut s, e * b * d, -1.0, 1.0);
    let logvar = random(&mut s, e * b * d, -3.0, 1.0);
    let target = random(&mut s, b * d, -1.0, 1.0);
    let g = random(&mut s, e * b * d, -1.0, 1.0);
    let mut dev = device(choice);
    let (mt, lt, tt, gt) = (
        upload(&mut dev, "mean", &[e, b, d], &mean),
        upload(&mut dev, "logvar", &[e, b, d], &logvar),
        upload(&mut dev, "target", &[b, d], &target),
        upload(&mut dev, "g", &[e, b, d], &g),
    );
    let loss = dev.tensor("loss", &[e, b, d]).unwrap();
    let dm = dev.tensor("dm", &[e, b, d]).unwrap();
    let dl = dev.tensor("dl", &[e, b, d]).unwrap();
    let program = dev
        .program("nll", |p| {
            p.gaussian_nll(mt, lt, tt, loss)?;
            p.gaussian_nll_backward(mt, lt, tt, gt, dm, dl, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    assert_close("nll", &read(&mut dev, loss), &refr::gaussian_nll(&mean, &logvar, &target), Tolerance::TRANSCENDENTAL);
    let f = |m: &[f64], l: &[f64]| dot(&g, &refr::gaussian_nll(m, l, &target));
    assert_close("nll dmean", &read(&mut dev, dm), &finite_difference(|v| f(v, &logvar), &mean), Tolerance::GRADIENT);
    assert_close("nll dlogvar", &read(&mut dev, dl), &finite_difference(|v| f(&mean, v), &logvar), Tolerance::GRADIENT);
}

fn gaussian_log_prob_forward_and_gradients(choice: DeviceChoice) {
    let (rows, cols) = (37, 5);
    let bounds = (-5.0f32, 2.0f32);
    let mut s = stream("gaussian_log_prob");
    let mean = random(&mut s, rows * cols, -1.0, 1.0);
    // Two log-stds beyond the clamp (their gradient vanishes), the others inside.
    let mut log_std = random(&mut s, cols, -1.5, 1.0);
    log_std[1] = -6.0;
    log_std[3] = 2.5;
    let action = random(&mut s, rows * cols, -2.0, 2.0);
    let g = random(&mut s, rows, -1.0, 1.0);
    let mut dev = device(choice);
    let (mt, lt, at, gt) = (
        upload(&mut dev, "mean", &[rows, cols], &mean),
        upload(&mut dev, "log_std", &[cols], &log_std),
        upload(&mut dev, "action", &[rows, cols], &action),
        upload(&mut dev, "g", &[rows, 1], &g),
    );
    let lp = dev.tensor("log_prob", &[rows, 1]).unwrap();
    let dm = dev.tensor("d_mean", &[rows, cols]).unwrap();
    let dl = dev.tensor("d_log_std", &[cols]).unwrap();
    let program = dev
        .program("gaussian_log_prob", |p| {
            p.gaussian_log_prob(mt, lt, at, lp, bounds)?;
            p.gaussian_log_prob_backward(mt, lt, at, gt, dm, dl, bounds, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let b64 = (f64::from(bounds.0), f64::from(bounds.1));
    let want = refr::gaussian_log_prob(&mean, &log_std, &action, cols, b64);
    assert_close("gaussian_log_prob", &read(&mut dev, lp), &want, Tolerance::TRANSCENDENTAL);
    let f = |m: &[f64], l: &[f64]| dot(&g, &refr::gaussian_log_prob(m, l, &action, cols, b64));
    let fd_mean = finite_difference(|v| f(v, &log_std), &mean);
    assert_close("gaussian_log_prob d_mean", &read(&mut dev, dm), &fd_mean, Tolerance::GRADIENT);
    let fd_ls = finite_difference(|v| f(&mean, v), &log_std);
    assert_eq!((fd_ls[1], fd_ls[3]), (0.0, 0.0), "the reference is flat outside the clamp");
    assert_close("gaussian_log_prob d_log_std", &read(&mut dev, dl), &fd_ls, Tolerance::GRADIENT);
    // Accumulation adds to what is there.
    let program = dev
        .program("gaussian_log_prob_add", |p| {
            p.gaussian_log_prob_backward(mt, lt, at, gt, dm, dl, bounds, Accumulate::Add)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let twice: Vec<f64> = fd_ls.iter().map(|v| 2.0 * v).collect();
    assert_close("gaussian_log_prob d_log_std accumulated", &read(&mut dev, dl), &twice, Tolerance::GRADIENT);
}

fn adam_cosine_schedule(choice: DeviceChoice) {
    // 7 steps of a schedule over T = 5: the rate falls to 0 at t = 6 and rises again after
    // (torch's closed form is periodic), so every branch of the phase is covered.
    let (n, total, lr) = (1001, 5u32, 1e-2);
    let mut s = stream("adam_cosine");
    let p0 = random(&mut s, n, -1.0, 1.0);
    let grads: Vec<Vec<f64>> = (0..7).map(|_| random(&mut s, n, -1.0, 1.0)).collect();
    let mut dev = device(choice);
    let p = upload(&mut dev, "p", &[n], &p0);
    let g = dev.tensor("g", &[n]).unwrap();
    let (m, v) = (dev.tensor("m", &[n]).unwrap(), dev.tensor("v", &[n]).unwrap());
    let step = dev.tensor_u32("step", &[1]).unwrap();
    let config = relce_gpu::compute::AdamConfig::new(lr as f32).cosine(total);
    let program = dev
        .program("adam_cosine", |b| {
            b.increment(step)?;
            b.adam(p, g, m, v, step, config)
        })
        .unwrap();
    let (mut pr, mut mr, mut vr) = (p0.clone(), vec![0.0; n], vec![0.0; n]);
    for (t, grad) in grads.iter().enumerate() {
        let g32: Vec<f32> = grad.iter().map(|&x| x as f32).collect();
        dev.write(g, &g32).unwrap();
        dev.run(&program).unwrap();
        let rate = lr * (1.0 + (std::f64::consts::PI * t as f64 / f64::from(total)).cos()) / 2.0;
        let t = (t + 1) as i32;
        for i in 0..n {
            mr[i] = 0.9 * mr[i] + 0.1 * grad[i];
            vr[i] = 0.999 * vr[i] + 0.001 * grad[i] * grad[i];
            let (mh, vh) = (mr[i] / (1.0 - 0.9f64.powi(t)), vr[i] / (1.0 - 0.999f64.powi(t)));
            pr[i] -= rate * mh / (vh.sqrt() + 1e-8);
        }
        assert_close(&format!("cosine adam param after step {t}"), &read(&mut dev, p), &pr, Tolerance::FORWARD);
    }
    // The host twin of the rate matches the f64 formula, 0 at t = T + 1.
    for t in 1..=7u32 {
        let want = lr * (1.0 + (std::f64::consts::PI * f64::from(t - 1) / f64::from(total)).cos()) / 2.0;
        let got = f64::from(relce_gpu::compute::cosine_lr(lr as f32, t, total));
        assert!((got - want).abs() < 1e-8, "cosine_lr at t = {t}: {got}, expected {want}");
    }
}

fn mse_from_elementwise_ops(choice: DeviceChoice) {
    // MSE = mean((a − b)²); its gradient 2(a − b)/n via Sub scaled by 2/n.
    let n = 37 * 3;
    let mut s = stream("mse");
    let a = random(&mut s, n, -1.0, 1.0);
    let b = random(&mut s, n, -1.0, 1.0);
    let mut dev = device(choice);
    let (at, bt) = (upload(&mut dev, "a", &[37, 3], &a), upload(&mut dev, "b", &[37, 3], &b));
    let sq = dev.tensor("sq", &[37, 3]).unwrap();
    let mse = dev.tensor("mse", &[1]).unwrap();
    let da = dev.tensor("da", &[37, 3]).unwrap();
    let program = dev
        .program("mse", |p| {
            p.binary(at, bt, sq, BinaryOp::SquaredDiff, 1.0, Accumulate::Overwrite)?;
            p.reduce_all(sq, mse, ReduceOp::Mean, Accumulate::Overwrite)?;
            p.binary(at, bt, da, BinaryOp::Sub, 2.0 / n as f32, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let f = |a: &[f64]| a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>() / n as f64;
    assert_close("mse", &read(&mut dev, mse), &[f(&a)], Tolerance::FORWARD);
    assert_close("mse da", &read(&mut dev, da), &finite_difference(f, &a), Tolerance::GRADIENT);
}

fn logsumexp_forward_and_gradients(choice: DeviceChoice) {
    let (rows, cols) = (37, 31);
    let mut s = stream("lse");
    let x: Vec<f64> = random(&mut s, rows * cols, -5.0, 5.0).iter().map(|v| v * 20.0).collect(); // large logits: needs the max shift
    let g = random(&mut s, rows, -1.0, 1.0);
    for t in [1.0, 0.5] {
        let mut dev = device(choice);
        let xt = upload(&mut dev, "x", &[rows, cols], &x);
        let gt = upload(&mut dev, "g", &[rows], &g);
        let y = dev.tensor("y", &[rows]).unwrap();
        let dx = dev.tensor("dx", &[rows, cols]).unwrap();
        let program = dev
            .program("lse", |p| {
                p.logsumexp(xt, y, t as f32)?;
                p.logsumexp_backward(xt, y, gt, dx, t as f32, Accumulate::Overwrite)
            })
            .unwrap();
        dev.run(&program).unwrap();
        let lse = |x: &[f64]| refr::logsumexp(x, rows, cols, t);
        assert_close(&format!("logsumexp T={t}"), &read(&mut dev, y), &lse(&x), Tolerance::FORWARD);
        let fd = finite_difference(|v| dot(&g, &lse(v)), &x);
        assert_close(&format!("logsumexp T={t} dx"), &read(&mut dev, dx), &fd, Tolerance::GRADIENT);
    }
}

fn l2_normalize_and_cosine(choice: DeviceChoice) {
    let (rows, cols) = (37, 8);
    let mut s = stream("l2");
    let a = random(&mut s, rows * cols, -1.0, 1.0);
    let b = random(&mut s, rows * cols, -1.0, 1.0);
    let g = random(&mut s, rows, -1.0, 1.0);
    let mut dev = device(choice);
    let (at, bt, gt) = (
        upload(&mut dev, "a", &[rows, cols], &a),
        upload(&mut dev, "b", &[rows, cols], &b),
        upload(&mut dev, "g", &[rows, 1], &g),
    );
    let (na, nb) = (dev.tensor("na", &[rows, cols]).unwrap(), dev.tensor("nb", &[rows, cols]).unwrap());
    let prod = dev.tensor("prod", &[rows, cols]).unwrap();
    let cos = dev.tensor("cos", &[rows, 1]).unwrap();
    let dna = dev.tensor("dna", &[rows, cols]).unwrap();
    let da = dev.tensor("da", &[rows, cols]).unwrap();
    let program = dev
        .program("cosine", |p| {
            p.l2_normalize(at, na)?;
            p.l2_normalize(bt, nb)?;
            p.binary(na, nb, prod, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            p.reduce(prod, 1, cos, ReduceOp::Sum, Accumulate::Overwrite)?;
            // d cos / d na = g · nb (column broadcast of g), then through the normalisation.
            p.binary(nb, gt, dna, BinaryOp::Mul, 1.0, Accumulate::Overwrite)?;
            p.l2_normalize_backward(at, na, dna, da, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    assert_close("l2_normalize", &read(&mut dev, na), &refr::l2_normalize(&a, rows, cols), Tolerance::FORWARD);
    let cosine = |a: &[f64]| {
        let (na, nb) = (refr::l2_normalize(a, rows, cols), refr::l2_normalize(&b, rows, cols));
        (0..rows).map(|r| (0..cols).map(|j| na[r * cols + j] * nb[r * cols + j]).sum::<f64>()).collect::<Vec<_>>()
    };
    assert_close("cosine similarity", &read(&mut dev, cos), &cosine(&a), Tolerance::FORWARD);
    assert_close(
        "cosine d a",
        &read(&mut dev, da),
        &finite_difference(|v| dot(&g, &cosine(v)), &a),
        Tolerance::GRADIENT,
    );
}

fn copy_columns_and_gather(choice: DeviceChoice) {
    let mut s = stream("copy");
    let (rows, ca, cb) = (37, 11, 3);
    let a = random(&mut s, rows * ca, -1.0, 1.0);
    let b = random(&mut s, rows * cb, -1.0, 1.0);
    let table = random(&mut s, 50 * 4, -1.0, 1.0);
    let index: Vec<u32> = (0..rows as u32).map(|r| (r * 7 + 3) % 50).collect();
    let mut dev = device(choice);
    let (at, bt) = (upload(&mut dev, "a", &[rows, ca], &a), upload(&mut dev, "b", &[rows, cb], &b));
    let cat = dev.tensor("concat", &[rows, ca + cb]).unwrap();
    let back = dev.tensor("split_b", &[rows, cb]).unwrap();
    let tt = upload(&mut dev, "table", &[50, 4], &table);
    let it = dev.tensor_u32("index", &[rows]).unwrap();
    dev.write_u32(it, &index).unwrap();
    let gathered = dev.tensor("gathered", &[rows, 4]).unwrap();
    // copy_strided: b's rows stacked under a's elements, then every other 3-block of b interleaved.
    let stacked = dev.tensor("stacked", &[rows * (ca + cb)]).unwrap();
    let strided = dev.tensor("strided", &[rows * cb * 2]).unwrap();
    let program = dev
        .program("copy", |p| {
            p.copy_columns(at, 0, cat, 0, ca, Accumulate::Overwrite)?;
            p.copy_columns(bt, 0, cat, ca, cb, Accumulate::Overwrite)?;
            p.copy_columns(cat, ca, back, 0, cb, Accumulate::Overwrite)?;
            p.copy_columns(cat, ca, back, 0, cb, Accumulate::Add)?;
            p.copy_strided(at, (0, rows * ca), stacked, (0, rows * ca), 1, rows * ca, Accumulate::Overwrite)?;
            p.copy_strided(bt, (0, rows * cb), stacked, (rows * ca, rows * cb), 1, rows * cb, Accumulate::Overwrite)?;
            p.copy_strided(bt, (0, cb), strided, (cb, 2 * cb), rows, cb, Accumulate::Overwrite)?;
            p.gather_rows(tt, it, gathered)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let want_cat: Vec<f64> = (0..rows)
        .flat_map(|r| a[r * ca..(r + 1) * ca].iter().chain(&b[r * cb..(r + 1) * cb]).copied().collect::<Vec<_>>())
        .collect();
    assert_close("concat", &read(&mut dev, cat), &want_cat, Tolerance { abs: 0.0, rel: 0.0 });
    let twice: Vec<f64> = b.iter().map(|v| 2.0 * v).collect();
    assert_close("split + accumulate", &read(&mut dev, back), &twice, Tolerance { abs: 0.0, rel: 0.0 });
    let want_stacked: Vec<f64> = a.iter().chain(&b).copied().collect();
    assert_close("copy_strided stack", &read(&mut dev, stacked), &want_stacked, Tolerance { abs: 0.0, rel: 0.0 });
    let want_strided: Vec<f64> =
        (0..rows).flat_map(|r| std::iter::repeat_n(0.0, cb).chain(b[r * cb..(r + 1) * cb].iter().copied())).collect();
    assert_close("copy_strided interleave", &read(&mut dev, strided), &want_strided, Tolerance { abs: 0.0, rel: 0.0 });
    let want_g: Vec<f64> = index.iter().flat_map(|&i| table[i as usize * 4..i as usize * 4 + 4].to_vec()).collect();
    assert_close("gather_rows", &read(&mut dev, gathered), &want_g, Tolerance { abs: 0.0, rel: 0.0 });
}

fn adam_polyak_fill(choice: DeviceChoice) {
    // Long enough that the cpu backend updates it in two halves on two threads.
    let n = 70_001;
    let mut s = stream("adam");
    let p0 = random(&mut s, n, -1.0, 1.0);
    let grads: Vec<Vec<f64>> = (0..3).map(|_| random(&mut s, n, -1.0, 1.0)).collect();
    let src = random(&mut s, n, -1.0, 1.0);
    let lr = 1e-2;
    let mut dev = device(choice);
    let p = upload(&mut dev, "p", &[n], &p0);
    let g = dev.tensor("g", &[n]).unwrap();
    let (m, v) = (dev.tensor("m", &[n]).unwrap(), dev.tensor("v", &[n]).unwrap());
    let step = dev.tensor_u32("step", &[1]).unwrap();
    let target = upload(&mut dev, "target", &[n], &p0);
    let source = upload(&mut dev, "source", &[n], &src);
    let filled = dev.tensor("filled", &[n]).unwrap();
    let config = relce_gpu::compute::AdamConfig::new(lr as f32);
    let program = dev
        .program("adam", |b| {
            b.increment(step)?;
            b.adam(p, g, m, v, step, config)?;
            b.polyak(target, source, 0.005)?;
            b.fill(filled, -2.5)
        })
        .unwrap();
    let (mut pr, mut mr, mut vr) = (p0.clone(), vec![0.0; n], vec![0.0; n]);
    let mut tr = p0.clone();
    for (t, grad) in grads.iter().enumerate() {
        let g32: Vec<f32> = grad.iter().map(|&x| x as f32).collect();
        dev.write(g, &g32).unwrap();
        dev.run(&program).unwrap();
        let t = (t + 1) as i32;
        for i in 0..n {
            mr[i] = 0.9 * mr[i] + 0.1 * grad[i];
            vr[i] = 0.999 * vr[i] + 0.001 * grad[i] * grad[i];
            let (mh, vh) = (mr[i] / (1.0 - 0.9f64.powi(t)), vr[i] / (1.0 - 0.999f64.powi(t)));
            pr[i] -= lr * mh / (vh.sqrt() + 1e-8);
            tr[i] = 0.995 * tr[i] + 0.005 * src[i];
        }
    }
    assert_eq!(dev.read_u32(step).unwrap(), vec![3]);
    assert_close("adam param after 3 steps", &read(&mut dev, p), &pr, Tolerance::FORWARD);
    assert_close("adam m", &read(&mut dev, m), &mr, Tolerance::FORWARD);
    assert_close("adam v", &read(&mut dev, v), &vr, Tolerance::FORWARD);
    assert_close("polyak after 3 steps", &read(&mut dev, target), &tr, Tolerance::FORWARD);
    assert_close("fill", &read(&mut dev, filled), &vec![-2.5; n], Tolerance { abs: 0.0, rel: 0.0 });
}

fn random_distributions(choice: DeviceChoice) {
    let n = 40_000;
    let mut dev = device(choice);
    let counter = dev.tensor_u32("counter", &[1]).unwrap();
    let normal = dev.tensor("normal", &[n]).unwrap();
    let uniform = dev.tensor("uniform", &[n]).unwrap();
    let index = dev.tensor_u32("index", &[n]).unwrap();
    let program = dev
        .program("random", |p| {
            p.random(normal, counter, 7, "noise", Distribution::Normal { mean: 1.0, std: 2.0 })?;
            p.random(uniform, counter, 7, "actions", Distribution::Uniform { lo: -1.0, hi: 1.0 })?;
            p.random(index, counter, 7, "minibatch", Distribution::Index { n: 1000 })?;
            p.increment(counter)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let z = read(&mut dev, normal);
    let mean = z.iter().map(|&v| f64::from(v)).sum::<f64>() / n as f64;
    let var = z.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / n as f64;
    // 40k samples: the standard error of the mean is 0.01, of the std about 0.007.
    assert!(
        (mean - 1.0).abs() < 0.05 && (var.sqrt() - 2.0).abs() < 0.05,
        "normal(1, 2): mean {mean}, std {}",
        var.sqrt()
    );
    let u = read(&mut dev, uniform);
    assert!(u.iter().all(|&v| (-1.0..1.0).contains(&v)), "uniform values outside [-1, 1)");
    let u_mean = u.iter().map(|&v| f64::from(v)).sum::<f64>() / n as f64;
    assert!(u_mean.abs() < 0.02, "uniform mean {u_mean}");
    let idx = dev.read_u32(index).unwrap();
    assert!(idx.iter().all(|&i| i < 1000), "index ≥ n");
    let distinct = idx.iter().collect::<std::collections::HashSet<_>>().len();
    assert!(distinct > 990, "only {distinct} of 1000 indices drawn in 40k tries");
    // The next run draws new numbers (the counter advanced) …
    dev.run(&program).unwrap();
    assert_ne!(read(&mut dev, normal), z, "a second draw repeated the first");
    assert_eq!(dev.read_u32(counter).unwrap(), vec![2]);
}

fn random_index_below_device_count(choice: DeviceChoice) {
    let mut dev = device(choice);
    let counter = dev.tensor_u32("counter", &[1]).unwrap();
    let count = dev.tensor_u32("replay.filled", &[1]).unwrap();
    let idx = dev.tensor_u32("minibatch", &[4099]).unwrap();
    let program = dev.program("sample", |p| p.random_index_below(idx, counter, count, 11, "minibatch")).unwrap();
    for filled in [1u32, 37, 1_000_000] {
        dev.write_u32(count, &[filled]).unwrap();
        dev.run(&program).unwrap();
        let drawn = dev.read_u32(idx).unwrap();
        assert!(drawn.iter().all(|&i| i < filled), "an index ≥ the filled count {filled}");
        let wanted_distinct = (filled as usize).min(3000);
        let distinct = drawn.iter().collect::<std::collections::HashSet<_>>().len();
        assert!(distinct * 4 >= wanted_distinct, "only {distinct} distinct indices below {filled}");
    }
}

on_every_backend!(
    random_index_below_device_count,
    linear_every_activation,
    linear_ensemble,
    linear_weight_gradient_over_many_rows,
    linear_broadcast_input,
    linear_without_bias,
    linear_large_values,
    conv1d_encoder_kernels,
    conv1d_with_bias,
    reduce_every_axis,
    reduce_all_and_accumulate,
    unary_every_op,
    binary_every_op_and_broadcast,
    tanh_gaussian_forward_and_gradients,
    soft_clamp_forward_and_gradients,
    gaussian_nll_forward_and_gradients,
    gaussian_log_prob_forward_and_gradients,
    adam_cosine_schedule,
    mse_from_elementwise_ops,
    logsumexp_forward_and_gradients,
    l2_normalize_and_cosine,
    copy_columns_and_gather,
    adam_polyak_fill,
    random_distributions,
);
