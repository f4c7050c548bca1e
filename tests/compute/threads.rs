//! The cpu backend's two threads. A product of at least 2¹⁸ multiply-adds is split into two halves
//! of its output (rows or columns) that may run on different threads, and so is a long element-wise
//! pass (the convs' copies among them): split work must give the f64 reference's values, forward
//! and gradients, and the same bits on one thread as on two.
//! A program whose tail falls into two groups sharing no written buffer runs them side by side
//! (`compute::schedule`): it must give the bits of the program's order.

use relce_gpu::compute::schedule::plan_fork;
use relce_gpu::compute::{Accumulate, Activation, Device, DeviceChoice, Kernel, ReduceOp, Tensor};

use super::reference as refr;
use super::util::{ConvCase, Tolerance, assert_close, conv1d_with_gradients, device, random, read, stream, upload};

/// y = x·W + b, dx = g·Wᵀ and dW = xᵀ·g for each of `e` members, x (e, rows, i), on the cpu
/// backend, as f32. Also returns the inputs x, W, b and g.
fn linear_with_gradients((e, rows, i, o): Shape) -> ([Vec<f32>; 3], [Vec<f64>; 4]) {
    let mut s = stream(&format!("split {e}x({rows}x{i}->{o})"));
    let (x, w, b, g) = (
        random(&mut s, e * rows * i, -1.0, 1.0),
        random(&mut s, e * i * o, -0.5, 0.5),
        random(&mut s, e * o, -0.5, 0.5),
        random(&mut s, e * rows * o, -1.0, 1.0),
    );
    let mut dev = device(DeviceChoice::Cpu);
    let (xt, wt, bt, gt) = (
        upload(&mut dev, "x", &[e, rows, i], &x),
        upload(&mut dev, "w", &[e, i, o], &w),
        upload(&mut dev, "b", &[e, o], &b),
        upload(&mut dev, "g", &[e, rows, o], &g),
    );
    let y = dev.tensor("y", &[e, rows, o]).unwrap();
    let dx = dev.tensor("dx", &[e, rows, i]).unwrap();
    let dw = dev.tensor("dw", &[e, i, o]).unwrap();
    let program = dev
        .program("split", |p| {
            p.linear(xt, wt, Some(bt), y, None, Activation::Identity)?;
            p.linear_backward_input(gt, wt, dx, Accumulate::Overwrite)?;
            p.linear_backward_weight(xt, gt, dw, Accumulate::Overwrite)
        })
        .unwrap();
    dev.run(&program).unwrap();
    ([read(&mut dev, y), read(&mut dev, dx), read(&mut dev, dw)], [x, w, b, g])
}

/// Members, rows, inputs, outputs of a linear layer.
type Shape = (usize, usize, usize, usize);

/// Each shape's forward and two gradient products are ≥ 2¹⁸ multiply-adds per member; the first
/// splits its output rows, the second its columns, none at a multiple of 8; the twin ensemble
/// runs one member on each thread.
const SHAPES: [Shape; 3] = [(1, 301, 129, 37), (1, 37, 129, 301), (2, 301, 129, 37)];

#[test]
fn split_products_match_the_reference() {
    for (e, rows, i, o) in SHAPES {
        assert!(rows * i * o >= 1 << 18, "the shape must be large enough to split");
        let ([y, dx, dw], [x, w, b, g]) = linear_with_gradients((e, rows, i, o));
        let name = format!("split {e}x({rows}x{i}->{o})");
        let (y_ref, _) = refr::linear(&x, e, &w, Some(&b), e, rows, i, o, Activation::Identity);
        let mut dx_ref = vec![0.0; e * rows * i];
        let mut dw_ref = vec![0.0; e * i * o];
        for m in 0..e {
            for r in 0..rows {
                for k in 0..i {
                    for c in 0..o {
                        let (xi, wi, gi) = ((m * rows + r) * i + k, (m * i + k) * o + c, (m * rows + r) * o + c);
                        dx_ref[xi] += g[gi] * w[wi];
                        dw_ref[wi] += x[xi] * g[gi];
                    }
                }
            }
        }
        assert_close(&format!("{name}: y"), &y, &y_ref, Tolerance::FORWARD);
        assert_close(&format!("{name}: dx"), &dx, &dx_ref, Tolerance::FORWARD);
        // dW sums 301 or 37 products of unit-scale values.
        assert_close(&format!("{name}: dw"), &dw, &dw_ref, Tolerance { abs: 1e-4, rel: 2e-4 });
    }
}

#[test]
fn split_products_are_bit_identical_on_one_thread_and_two() {
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let two_threads = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    for shape in SHAPES {
        let (one, _) = one_thread.install(|| linear_with_gradients(shape));
        let (two, _) = two_threads.install(|| linear_with_gradients(shape));
        for (what, (a, b)) in ["y", "dx", "dw"].iter().zip(one.iter().zip(&two)) {
            let same = a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "{shape:?} {what}: one thread and two threads differ");
        }
    }
}

#[test]
fn split_conv_matches_the_reference_on_one_thread_and_two() {
    // The encoder's first conv at its training batch (256 windows): 4.5M multiply-adds per
    // product, and im2col copies, activation backward and col2im passes long enough to split.
    let (batch, c_in, c_out, len, k) = (256, 16, 16, 20, 4);
    let l_out = len - k + 1;
    let mut s = stream("split conv");
    let x = random(&mut s, batch * c_in * len, -1.0, 1.0);
    let w = random(&mut s, c_out * c_in * k, -0.5, 0.5);
    let bias = random(&mut s, c_out, -0.5, 0.5);
    let g = random(&mut s, batch * c_out * l_out, -1.0, 1.0);
    let case = ConvCase { batch, c_in, c_out, len, k };
    let run = || conv1d_with_gradients(DeviceChoice::Cpu, case, &x, &w, Some(&bias), &g, Activation::Relu);
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(run);
    for (what, (a, b)) in ["y", "pre", "dpre", "dx", "dw", "db"].iter().zip(one.iter().zip(&two)) {
        assert!(a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits()), "{what}: one thread and two threads differ");
    }
    let y_ref = refr::conv1d(&x, &w, Some(&bias), batch, c_in, c_out, len, k, Activation::Relu);
    let pre_ref = refr::conv1d(&x, &w, Some(&bias), batch, c_in, c_out, len, k, Activation::Identity);
    let dpre: Vec<f64> = g.iter().zip(&y_ref).map(|(&g, &y)| if y > 0.0 { g } else { 0.0 }).collect();
    let (mut dx_ref, mut dw_ref) = (vec![0.0; x.len()], vec![0.0; w.len()]);
    for b in 0..batch {
        for o in 0..c_out {
            for t in 0..l_out {
                let d = dpre[(b * c_out + o) * l_out + t];
                for i in 0..c_in {
                    for j in 0..k {
                        dx_ref[(b * c_in + i) * len + t + j] += d * w[(o * c_in + i) * k + j];
                        dw_ref[(o * c_in + i) * k + j] += d * x[(b * c_in + i) * len + t + j];
                    }
                }
            }
        }
    }
    let db_ref: Vec<f64> = (0..c_out)
        .map(|o| (0..batch).flat_map(|b| (0..l_out).map(move |t| (b * c_out + o) * l_out + t)).map(|i| dpre[i]).sum())
        .collect();
    assert_close("split conv y", &two[0], &y_ref, Tolerance::FORWARD);
    assert_close("split conv pre", &two[1], &pre_ref, Tolerance::FORWARD);
    assert_close("split conv dx", &two[3], &dx_ref, Tolerance::FORWARD);
    // dW and db sum 256·17 products of unit-scale values.
    assert_close("split conv dw", &two[4], &dw_ref, Tolerance { abs: 1e-3, rel: 2e-4 });
    assert_close("split conv db", &two[5], &db_ref, Tolerance { abs: 1e-3, rel: 2e-4 });
}

#[test]
fn twin_members_give_the_bits_of_the_same_products_split_in_halves() {
    // A twin ensemble runs each member's product whole on its own thread; the same member as a
    // one-member layer is split in halves (rows for the first shape, columns for the second):
    // forward and weight gradient must agree bit for bit.
    for (rows, i, o) in [(301, 129, 37), (37, 129, 301)] {
        let mut s = stream(&format!("twins {rows}x{i}->{o}"));
        let (x, w, g) = (
            random(&mut s, 2 * rows * i, -1.0, 1.0),
            random(&mut s, 2 * i * o, -0.5, 0.5),
            random(&mut s, 2 * rows * o, -1.0, 1.0),
        );
        let mut dev = device(DeviceChoice::Cpu);
        let mut layer = |e: usize, x: &[f64], w: &[f64], g: &[f64]| {
            let (xt, wt, gt) = (
                upload(&mut dev, "x", &[e, rows, i], x),
                upload(&mut dev, "w", &[e, i, o], w),
                upload(&mut dev, "g", &[e, rows, o], g),
            );
            let (y, dw) = (dev.tensor("y", &[e, rows, o]).unwrap(), dev.tensor("dw", &[e, i, o]).unwrap());
            let program = dev
                .program("layer", |p| {
                    p.linear(xt, wt, None, y, None, Activation::Identity)?;
                    p.linear_backward_weight(xt, gt, dw, Accumulate::Overwrite)
                })
                .unwrap();
            dev.run(&program).unwrap();
            [read(&mut dev, y), read(&mut dev, dw)]
        };
        let twins = layer(2, &x, &w, &g);
        let (xs, ws, gs) = (x.split_at(rows * i), w.split_at(i * o), g.split_at(rows * o));
        let first = layer(1, xs.0, ws.0, gs.0);
        let second = layer(1, xs.1, ws.1, gs.1);
        for (what, k) in [("y", 0), ("dw", 1)] {
            let alone: Vec<f32> = first[k].iter().chain(&second[k]).copied().collect();
            let same = twins[k].iter().zip(&alone).all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "{rows}x{i}->{o} {what}: twin members differ from the same products split in halves");
        }
    }
}

#[test]
fn split_bias_and_activation_pass_matches_the_reference_on_one_thread_and_two() {
    // 1001·37 outputs: the product (0.85M multiply-adds) and the bias + tanh + saved
    // pre-activation pass after it both split, the pass between rows.
    let (rows, i, o) = (1001, 23, 37);
    let mut s = stream("split epilogue");
    let (x, w, b) =
        (random(&mut s, rows * i, -1.0, 1.0), random(&mut s, i * o, -0.5, 0.5), random(&mut s, o, -0.5, 0.5));
    let run = || {
        let mut dev = device(DeviceChoice::Cpu);
        let (xt, wt, bt) = (
            upload(&mut dev, "x", &[rows, i], &x),
            upload(&mut dev, "w", &[i, o], &w),
            upload(&mut dev, "b", &[o], &b),
        );
        let (y, pre) = (dev.tensor("y", &[rows, o]).unwrap(), dev.tensor("pre", &[rows, o]).unwrap());
        let program = dev.program("epilogue", |p| p.linear(xt, wt, Some(bt), y, Some(pre), Activation::Tanh)).unwrap();
        dev.run(&program).unwrap();
        [read(&mut dev, y), read(&mut dev, pre)]
    };
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(run);
    for (what, (p, q)) in ["y", "pre"].iter().zip(one.iter().zip(&two)) {
        assert!(p.iter().zip(q).all(|(p, q)| p.to_bits() == q.to_bits()), "{what}: one thread and two threads differ");
    }
    let (y_ref, _) = refr::linear(&x, 1, &w, Some(&b), 1, rows, i, o, Activation::Tanh);
    let (pre_ref, _) = refr::linear(&x, 1, &w, Some(&b), 1, rows, i, o, Activation::Identity);
    assert_close("split epilogue y", &two[0], &y_ref, Tolerance::FORWARD);
    assert_close("split epilogue pre", &two[1], &pre_ref, Tolerance::FORWARD);
}

#[test]
fn split_reductions_match_the_reference_on_one_thread_and_two() {
    // 3·37 outputs over n = 1000: enough work to split, and the cut (output 55) falls inside the
    // second outer block, so a half starts and ends mid-row. Accumulated onto a start value too.
    let (outer, n, inner) = (3, 1000, 37);
    let mut s = stream("split reduce");
    let x = random(&mut s, outer * n * inner, -2.0, 2.0);
    let start = random(&mut s, outer * inner, -1.0, 1.0);
    for op in [ReduceOp::Sum, ReduceOp::Mean, ReduceOp::Max, ReduceOp::Min] {
        let run = || {
            let mut dev = device(DeviceChoice::Cpu);
            let xt = upload(&mut dev, "x", &[outer, n, inner], &x);
            let y = dev.tensor("y", &[outer * inner]).unwrap();
            let acc = upload(&mut dev, "acc", &[outer * inner], &start);
            let program = dev
                .program("reduce", |p| {
                    p.reduce(xt, 1, y, op, Accumulate::Overwrite)?;
                    p.reduce(xt, 1, acc, op, Accumulate::Add)
                })
                .unwrap();
            dev.run(&program).unwrap();
            [read(&mut dev, y), read(&mut dev, acc)]
        };
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(run);
        let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits());
        assert!(same(&one[0], &two[0]) && same(&one[1], &two[1]), "{op:?}: one thread and two threads differ");
        let want = refr::reduce(&x, outer, n, inner, op);
        let tolerance = Tolerance { abs: 1e-3, rel: 1e-5 };
        assert_close(&format!("split reduce {op:?}"), &two[0], &want, tolerance);
        let accumulated: Vec<f64> = want.iter().zip(&start).map(|(w, s)| w + s).collect();
        assert_close(&format!("split reduce {op:?} +="), &two[1], &accumulated, tolerance);
    }
}

#[test]
fn splitting_changes_no_value() {
    // The rows of a split product equal the same rows computed as a product too small to split:
    // where the split falls (and so the thread count) never changes a value.
    let (rows, head, i, o) = (301, 37, 129, 37);
    let mut s = stream("split rows");
    let (x, w) = (random(&mut s, rows * i, -1.0, 1.0), random(&mut s, i * o, -0.5, 0.5));
    let mut dev = device(DeviceChoice::Cpu);
    let (xt, wt) = (upload(&mut dev, "x", &[rows, i], &x), upload(&mut dev, "w", &[i, o], &w));
    let x_head = upload(&mut dev, "x_head", &[head, i], &x[..head * i]);
    let (y, y_head) = (dev.tensor("y", &[rows, o]).unwrap(), dev.tensor("y_head", &[head, o]).unwrap());
    let program = dev
        .program("split rows", |p| {
            p.linear(xt, wt, None, y, None, Activation::Identity)?;
            p.linear(x_head, wt, None, y_head, None, Activation::Identity)
        })
        .unwrap();
    dev.run(&program).unwrap();
    let (all, first) = (read(&mut dev, y), read(&mut dev, y_head));
    assert!(all[..head * o].iter().zip(&first).all(|(p, q)| p.to_bits() == q.to_bits()), "split rows differ");
}

/// A shared head h = relu(x·W0), then two chains, each y = relu(h·W), dW = hᵀ·y, W −= 0.01·dW;
/// with `crossed` the second chain's product uses the first chain's W (which that chain updates).
/// Returns the kernels and the tensors a run changes: h, then per chain y and W.
fn two_chains(dev: &mut Device, crossed: bool) -> (Vec<Kernel>, Vec<Tensor>) {
    let n = 256;
    let mut s = stream("two chains");
    let mut input = |dev: &mut Device, name: &str| upload(dev, name, &[n, n], &random(&mut s, n * n, -0.1, 0.1));
    let (x, w0, w_a, w_b) = (input(dev, "x"), input(dev, "w0"), input(dev, "w_a"), input(dev, "w_b"));
    let mut t = |name: &str| dev.tensor(name, &[n, n]).unwrap();
    let (h, y_a, y_b, dw_a, dw_b) = (t("h"), t("y_a"), t("y_b"), t("dw_a"), t("dw_b"));
    let mut b = dev.builder("two chains");
    b.linear(x, w0, None, h, None, Activation::Relu).unwrap();
    for (y, w, dw, w_in) in [(y_a, w_a, dw_a, w_a), (y_b, w_b, dw_b, if crossed { w_a } else { w_b })] {
        b.linear(h, w_in, None, y, None, Activation::Relu).unwrap();
        b.linear_backward_weight(h, y, dw, Accumulate::Overwrite).unwrap();
        b.add_scaled(dw, -0.01, w).unwrap();
    }
    (b.finish(), vec![h, y_a, w_a, y_b, w_b])
}

#[test]
fn independent_chains_run_side_by_side_with_the_bits_of_program_order() {
    let mut dev = device(DeviceChoice::Cpu);
    let (kernels, _) = two_chains(&mut dev, false);
    let fork = plan_fork(&kernels, |_| 1, |_| 0, 0.0).expect("two independent chains after a head fork");
    assert_eq!((fork.start, fork.main.as_slice(), fork.side.as_slice()), (1, &[1, 2, 3][..], &[4, 5, 6][..]));
    let (crossed, _) = two_chains(&mut device(DeviceChoice::Cpu), true);
    assert_eq!(plan_fork(&crossed, |_| 1, |_| 0, 0.0), None, "chains joined by a written buffer must not fork");

    // Three runs (the weights change every run, so a buffer the fork moves must come back),
    // forked on two threads or one, and in program order (a profiled run executes in order).
    let run = |serial: bool| {
        let mut dev = device(DeviceChoice::Cpu);
        let (kernels, outputs) = two_chains(&mut dev, false);
        let program = dev.compile("two chains", kernels).unwrap();
        if serial {
            dev.start_profile().unwrap();
        }
        for _ in 0..3 {
            dev.run(&program).unwrap();
        }
        outputs.into_iter().map(|t| read(&mut dev, t)).collect::<Vec<_>>()
    };
    let in_order = run(true);
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(|| run(false));
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| run(false));
    for (name, got) in [("two threads", &two), ("one thread", &one)] {
        for (what, (a, b)) in ["h", "y_a", "w_a", "y_b", "w_b"].iter().zip(got.iter().zip(&in_order)) {
            let same = a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "{what}: the forked run on {name} differs from program order");
        }
    }
    assert!(in_order[4].iter().any(|&v| v != 0.0), "the chains must change their weights");
}
