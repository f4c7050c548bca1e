//! Every kernel on the software adapter against the cpu backend (the executable definition), on
//! awkward shapes (37×17×5, E = 7, lengths not a multiple of the workgroup size).

use relce_gpu::compute::kernel::{GRU_MAX_HIDDEN, Matmul};
use relce_gpu::compute::{Accumulate, Activation, AdamConfig, BinaryOp, Distribution, Kernel, ReduceOp, UnaryOp};

use super::{Tolerance, cpu_vs_software, input};

const ACTS: [Activation; 4] = [Activation::Identity, Activation::Relu, Activation::Swish, Activation::Tanh];

#[test]
fn linear_forward_should_match_cpu() {
    for (e, shared_x) in [(1, false), (7, false), (7, true), (2, true)] {
        for act in ACTS {
            for with_bias in [true, false] {
                let case = format!("linear e={e} shared_x={shared_x} {act:?} bias={with_bias}");
                cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                    let (b, i, o) = (37, 17, 5);
                    let x =
                        if shared_x { input(d, "x", &[b, i], -2.0, 2.0) } else { input(d, "x", &[e, b, i], -2.0, 2.0) };
                    let w = input(d, "w", &[e, i, o], -0.5, 0.5);
                    let bias = with_bias.then(|| input(d, "b", &[e, o], -0.5, 0.5));
                    let y = d.tensor("y", &[e, b, o])?;
                    let pre = d.tensor("pre", &[e, b, o])?;
                    let p = d.program("t", |r| r.linear(x, w, bias, y, Some(pre), act))?;
                    d.run(&p)?;
                    Ok(vec![y, pre])
                });
            }
        }
    }
}

#[test]
fn linear_backward_should_match_cpu() {
    for (e, shared_x) in [(1, false), (7, false), (7, true)] {
        for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
            let case = format!("linear backward e={e} shared_x={shared_x} acc={accumulate:?}");
            cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                let (b, i, o) = (37, 17, 5);
                let xs: &[usize] = if shared_x { &[b, i] } else { &[e, b, i] };
                let x = input(d, "x", xs, -2.0, 2.0);
                let w = input(d, "w", &[e, i, o], -0.5, 0.5);
                let dy = input(d, "dy", &[e, b, o], -1.0, 1.0);
                let dx = input(d, "dx", xs, -1.0, 1.0);
                let dw = input(d, "dw", &[e, i, o], -1.0, 1.0);
                let db = input(d, "db", &[e, o], -1.0, 1.0);
                let p = d.program("t", |r| {
                    r.linear_backward_input(dy, w, dx, accumulate)?;
                    r.linear_backward_weight(x, dy, dw, accumulate)?;
                    r.bias_backward(dy, db, accumulate)
                })?;
                d.run(&p)?;
                Ok(vec![dx, dw, db])
            });
        }
    }
}

/// The generic strided matmul, raw: transposes, offsets, padded leading dimensions, broadcast
/// members, accumulate, and tiles that do not divide any size. Aligned offsets and padded strides
/// exercise the vec4 load paths (A_MODE/B_MODE 1 and 2), odd ones the element path.
#[test]
fn strided_matmul_should_match_cpu() {
    // (batch, rows, cols, depth, a transposed, b transposed, a broadcast, accumulate)
    let shapes = [
        (1, 37, 5, 17, false, false, false, false),
        (3, 37, 17, 5, true, false, false, true),
        (7, 9, 33, 40, false, true, true, false),
        (2, 64, 64, 64, true, true, false, true),
        (1, 1, 1, 1, false, false, false, false),
        (1, 130, 67, 3, false, false, false, false),
        (2, 36, 20, 44, false, false, false, false),
        (2, 36, 20, 44, true, true, false, false),
        (3, 38, 22, 45, true, false, true, true),
    ];
    for (batch, m, n, k, a_t, b_t, a_bcast, accumulate) in shapes {
        for (pad, offsets) in [(false, [3u32, 5, 2]), (true, [4, 8, 0]), (true, [0, 0, 0]), (false, [0, 0, 0])] {
            let case = format!(
                "matmul {batch}×({m}×{n}×{k}) a_t={a_t} b_t={b_t} bcast={a_bcast} acc={accumulate:?} pad={pad} off={offsets:?}"
            );
            cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                let [a_off, b_off, c_off] = offsets;
                let up = |v: u32| if pad { v.div_ceil(4) * 4 } else { v };
                // Leading dimension (padded when `pad`), then the member stride.
                let (a_sm, a_sk, a_se) = if a_t { (1, up(m), up(m) * k) } else { (up(k), 1, m * up(k)) };
                let (b_sk, b_sn, b_se) = if b_t { (1, up(k), n * up(k)) } else { (up(n), 1, k * up(n)) };
                let a_members = if a_bcast { 1 } else { batch };
                let a = input(d, "a", &[(a_off + a_members * a_se) as usize], -1.0, 1.0);
                let b = input(d, "b", &[(b_off + batch * b_se) as usize], -1.0, 1.0);
                let c = input(d, "c", &[(c_off + batch * m * n) as usize], -1.0, 1.0);
                let kernel = Kernel::Matmul(Matmul {
                    a: a.id(),
                    b: b.id(),
                    bias: None,
                    c: c.id(),
                    pre: None,
                    batch,
                    rows: m,
                    cols: n,
                    depth: k,
                    a_off,
                    a_se: if a_bcast { 0 } else { a_se },
                    a_sm,
                    a_sk,
                    b_off,
                    b_se,
                    b_sk,
                    b_sn,
                    c_off,
                    c_se: m * n,
                    act: Activation::Identity,
                    accumulate: if accumulate { Accumulate::Add } else { Accumulate::Overwrite },
                });
                let p = d.compile("t", vec![kernel])?;
                d.run(&p)?;
                Ok(vec![c])
            });
        }
    }
}

/// Linear layers at shapes whose strides take the vec4 paths, with bias and activation epilogue.
#[test]
fn aligned_linear_should_match_cpu() {
    for (e, b, i, o) in [(1, 37, 16, 8), (7, 13, 20, 12), (2, 64, 32, 36)] {
        for act in ACTS {
            cpu_vs_software(&format!("aligned linear {e}×({b}×{i}→{o}) {act:?}"), Tolerance::DEFAULT, |d| {
                let x = input(d, "x", &[e, b, i], -2.0, 2.0);
                let w = input(d, "w", &[e, i, o], -0.5, 0.5);
                let bias = input(d, "b", &[e, o], -0.5, 0.5);
                let y = d.tensor("y", &[e, b, o])?;
                let pre = d.tensor("pre", &[e, b, o])?;
                let dy = input(d, "dy", &[e, b, o], -1.0, 1.0);
                let dx = d.tensor("dx", &[e, b, i])?;
                let dw = d.tensor("dw", &[e, i, o])?;
                let p = d.program("t", |r| {
                    r.linear(x, w, Some(bias), y, Some(pre), act)?;
                    r.linear_backward_input(dy, w, dx, Accumulate::Overwrite)?;
                    r.linear_backward_weight(x, dy, dw, Accumulate::Overwrite)
                })?;
                d.run(&p)?;
                Ok(vec![y, pre, dx, dw])
            });
        }
    }
}

#[test]
fn unary_should_match_cpu() {
    let ops = [
        (UnaryOp::Affine, -3.0, 3.0),
        (UnaryOp::Exp, -10.0, 10.0),
        (UnaryOp::Log, 1e-3, 100.0),
        (UnaryOp::Tanh, -20.0, 20.0),
        (UnaryOp::Relu, -1.0, 1.0),
        (UnaryOp::Sigmoid, -30.0, 30.0),
        (UnaryOp::Softplus, -30.0, 30.0),
        (UnaryOp::Clamp, -2.0, 2.0),
        (UnaryOp::Abs, -2.0, 2.0),
        (UnaryOp::Sqrt, 0.0, 100.0),
        (UnaryOp::Square, -5.0, 5.0),
    ];
    for (op, lo, hi) in ops {
        for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
            let case = format!("unary {op:?} acc={accumulate:?}");
            cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                let x = input(d, "x", &[37, 17, 5], lo, hi);
                let y = input(d, "y", &[37, 17, 5], -1.0, 1.0);
                let (p0, p1) = if op == UnaryOp::Clamp { (-0.3, 0.7) } else { (0.7, -0.3) };
                let p = d.program("t", |r| r.unary(x, y, op, p0, p1, accumulate))?;
                d.run(&p)?;
                Ok(vec![y])
            });
        }
    }
}

/// Tanh near zero keeps its relative accuracy (an exp-based formula would not).
#[test]
fn tanh_small_arguments_should_match_cpu() {
    cpu_vs_software("tanh small", Tolerance::loose(1e-9, 1e-5), |d| {
        let x = input(d, "x", &[1000], -1e-3, 1e-3);
        let y = d.tensor("y", &[1000])?;
        let p = d.program("t", |r| r.unary(x, y, UnaryOp::Tanh, 0.0, 0.0, Accumulate::Overwrite))?;
        d.run(&p)?;
        Ok(vec![y])
    });
}

#[test]
fn binary_should_match_cpu() {
    let ops = [
        BinaryOp::Add,
        BinaryOp::Sub,
        BinaryOp::Mul,
        BinaryOp::Div,
        BinaryOp::Min,
        BinaryOp::Max,
        BinaryOp::SquaredDiff,
        BinaryOp::Greater,
    ];
    // (a shape, b shape): same, scalar, row vector, column.
    let shapes: [(&[usize], &[usize]); 4] =
        [(&[37, 17], &[37, 17]), (&[37, 17], &[1]), (&[17], &[37, 17]), (&[37, 17], &[37, 1])];
    for op in ops {
        for (sa, sb) in shapes {
            for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
                let case = format!("binary {op:?} {sa:?} {sb:?} acc={accumulate:?}");
                cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                    let a = input(d, "a", sa, 0.5, 2.0);
                    let b = input(d, "b", sb, 0.5, 2.0);
                    let y = input(d, "y", &[37, 17], -1.0, 1.0);
                    let p = d.program("t", |r| r.binary(a, b, y, op, -1.5, accumulate))?;
                    d.run(&p)?;
                    Ok(vec![y])
                });
            }
        }
    }
}

#[test]
fn activation_backward_should_match_cpu() {
    for act in ACTS {
        for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
            let case = format!("activation_backward {act:?} acc={accumulate:?}");
            cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                let dy = input(d, "dy", &[37, 17], -1.0, 1.0);
                let saved = input(d, "saved", &[37, 17], -3.0, 3.0);
                let dx = input(d, "dx", &[37, 17], -1.0, 1.0);
                let p = d.program("t", |r| r.activation_backward(dy, saved, dx, act, accumulate))?;
                d.run(&p)?;
                Ok(vec![dx])
            });
        }
    }
}

#[test]
fn reduce_and_backward_should_match_cpu() {
    for op in [ReduceOp::Sum, ReduceOp::Mean, ReduceOp::Max, ReduceOp::Min] {
        for axis in 0..3 {
            for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
                let case = format!("reduce {op:?} axis={axis} acc={accumulate:?}");
                cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                    let shape = [7usize, 37, 5];
                    let x = input(d, "x", &shape, -2.0, 2.0);
                    let mut yshape = shape.to_vec();
                    yshape[axis] = 1;
                    let y = d.tensor("y", &yshape)?;
                    let dy = input(d, "dy", &yshape, -1.0, 1.0);
                    let dx = input(d, "dx", &shape, -1.0, 1.0);
                    let p = d.program("t", |r| {
                        r.reduce(x, axis, y, op, Accumulate::Overwrite)?;
                        r.reduce_backward(x, axis, y, dy, dx, op, accumulate)
                    })?;
                    d.run(&p)?;
                    Ok(vec![y, dx])
                });
            }
        }
    }
    cpu_vs_software("reduce_all sum", Tolerance::DEFAULT, |d| {
        let x = input(d, "x", &[5000], -1.0, 1.0);
        let y = d.tensor("y", &[1])?;
        let p = d.program("t", |r| r.reduce_all(x, y, ReduceOp::Sum, Accumulate::Overwrite))?;
        d.run(&p)?;
        Ok(vec![y])
    });
}

#[test]
fn conv1d_and_backward_should_match_cpu() {
    for (batch, c_in, c_out, len, k) in [(5, 16, 16, 20, 4), (3, 7, 5, 11, 2), (37, 3, 2, 9, 1), (2, 4, 6, 5, 5)] {
        for act in ACTS {
            for with_bias in [true, false] {
                for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
                    let case = format!(
                        "conv1d b={batch} ci={c_in} co={c_out} l={len} k={k} {act:?} bias={with_bias} acc={accumulate:?}"
                    );
                    cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                        let lo = len - k + 1;
                        let x = input(d, "x", &[batch, c_in, len], -1.0, 1.0);
                        let w = input(d, "w", &[c_out, c_in, k], -0.5, 0.5);
                        let b = with_bias.then(|| input(d, "b", &[c_out], -0.5, 0.5));
                        let y = d.tensor("y", &[batch, c_out, lo])?;
                        let pre = d.tensor("pre", &[batch, c_out, lo])?;
                        let dy = input(d, "dy", &[batch, c_out, lo], -1.0, 1.0);
                        let dx = input(d, "dx", &[batch, c_in, len], -1.0, 1.0);
                        let dw = input(d, "dw", &[c_out, c_in, k], -1.0, 1.0);
                        let db = input(d, "db", &[c_out], -1.0, 1.0);
                        let p = d.program("t", |r| {
                            r.conv1d(x, w, b, y, Some(pre), act)?;
                            r.conv1d_backward_input(dy, w, dx, accumulate)?;
                            r.conv1d_backward_weight(dy, x, dw, with_bias.then_some(db), accumulate)
                        })?;
                        d.run(&p)?;
                        Ok(vec![y, pre, dx, dw, db])
                    });
                }
            }
        }
    }
}

#[test]
fn tanh_gaussian_and_backward_should_match_cpu() {
    for (with_da, with_dlp) in [(true, true), (true, false), (false, true)] {
        for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
            let case = format!("tanh_gaussian d_action={with_da} d_log_prob={with_dlp} acc={accumulate:?}");
            // 1 − tanh² is computed as sech²(u) on both backends, so saturated actions compare well.
            cpu_vs_software(&case, Tolerance::loose(1e-4, 1e-4), |d| {
                let (rows, cols) = (37, 5);
                let head = input(d, "head", &[rows, 2 * cols], -3.0, 3.0);
                let noise = input(d, "noise", &[rows, cols], -2.0, 2.0);
                let action = d.tensor("action", &[rows, cols])?;
                let log_prob = d.tensor("log_prob", &[rows])?;
                let da = input(d, "da", &[rows, cols], -1.0, 1.0);
                let dlp = input(d, "dlp", &[rows], -1.0, 1.0);
                let dh = input(d, "dh", &[rows, 2 * cols], -1.0, 1.0);
                let p = d.program("t", |r| {
                    r.tanh_gaussian(head, noise, action, log_prob, -2.0, 1.5)?;
                    r.tanh_gaussian_backward(
                        head,
                        noise,
                        action,
                        log_prob,
                        with_da.then_some(da),
                        with_dlp.then_some(dlp),
                        dh,
                        -2.0,
                        1.5,
                        accumulate,
                    )
                })?;
                d.run(&p)?;
                Ok(vec![action, log_prob, dh])
            });
        }
    }
}

#[test]
fn soft_clamp_and_backward_should_match_cpu() {
    for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
        cpu_vs_software(&format!("soft_clamp acc={accumulate:?}"), Tolerance::DEFAULT, |d| {
            let (rows, cols) = (37, 17);
            let x = input(d, "x", &[rows, cols], -15.0, 5.0);
            let lo = input(d, "lo", &[cols], -10.0, -5.0);
            let hi = input(d, "hi", &[cols], -1.0, 1.0);
            let y = d.tensor("y", &[rows, cols])?;
            let dy = input(d, "dy", &[rows, cols], -1.0, 1.0);
            let dx = input(d, "dx", &[rows, cols], -1.0, 1.0);
            let dlo = input(d, "dlo", &[cols], -1.0, 1.0);
            let dhi = input(d, "dhi", &[cols], -1.0, 1.0);
            let p = d.program("t", |r| {
                r.soft_clamp(x, lo, hi, y)?;
                r.soft_clamp_backward(x, lo, hi, dy, dx, dlo, dhi, accumulate)
            })?;
            d.run(&p)?;
            Ok(vec![y, dx, dlo, dhi])
        });
    }
}

#[test]
fn gaussian_nll_and_backward_should_match_cpu() {
    for (target_shape, dloss_shape) in [(&[7usize, 37, 5][..], &[7usize, 37, 5][..]), (&[37, 5][..], &[1][..])] {
        for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
            let case = format!("gaussian_nll target={target_shape:?} d_loss={dloss_shape:?} acc={accumulate:?}");
            cpu_vs_software(&case, Tolerance::DEFAULT, |d| {
                let shape = [7usize, 37, 5];
                let mean = input(d, "mean", &shape, -2.0, 2.0);
                let logvar = input(d, "logvar", &shape, -5.0, 2.0);
                let target = input(d, "target", target_shape, -2.0, 2.0);
                let loss = d.tensor("loss", &shape)?;
                let dl = input(d, "dl", dloss_shape, -1.0, 1.0);
                let dm = input(d, "dm", &shape, -1.0, 1.0);
                let dlv = input(d, "dlv", &shape, -1.0, 1.0);
                let p = d.program("t", |r| {
                    r.gaussian_nll(mean, logvar, target, loss)?;
                    r.gaussian_nll_backward(mean, logvar, target, dl, dm, dlv, accumulate)
                })?;
                d.run(&p)?;
                Ok(vec![loss, dm, dlv])
            });
        }
    }
}

#[test]
fn logsumexp_and_l2_normalize_should_match_cpu() {
    for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
        cpu_vs_software(&format!("logsumexp/l2 acc={accumulate:?}"), Tolerance::DEFAULT, |d| {
            let (rows, cols) = (37, 17);
            let x = input(d, "x", &[rows, cols], -20.0, 20.0);
            let y = d.tensor("y", &[rows])?;
            let dy = input(d, "dy", &[rows], -1.0, 1.0);
            let dx = input(d, "dx", &[rows, cols], -1.0, 1.0);
            let n = d.tensor("n", &[rows, cols])?;
            let dn = input(d, "dn", &[rows, cols], -1.0, 1.0);
            let dxn = input(d, "dxn", &[rows, cols], -1.0, 1.0);
            let p = d.program("t", |r| {
                r.logsumexp(x, y, 0.7)?;
                r.logsumexp_backward(x, y, dy, dx, 0.7, accumulate)?;
                r.l2_normalize(x, n)?;
                r.l2_normalize_backward(x, n, dn, dxn, accumulate)
            })?;
            d.run(&p)?;
            Ok(vec![y, dx, n, dxn])
        });
    }
    cpu_vs_software("l2_normalize of zero rows", Tolerance::DEFAULT, |d| {
        let x = d.tensor("x", &[3, 4])?;
        let n = d.tensor("n", &[3, 4])?;
        let dn = input(d, "dn", &[3, 4], -1e-13, 1e-13);
        let dx = d.tensor("dx", &[3, 4])?;
        let p = d.program("t", |r| {
            r.l2_normalize(x, n)?;
            r.l2_normalize_backward(x, n, dn, dx, Accumulate::Overwrite)
        })?;
        d.run(&p)?;
        Ok(vec![n, dx])
    });
}

#[test]
fn copy_columns_and_gather_rows_should_match_cpu() {
    for accumulate in [Accumulate::Overwrite, Accumulate::Add] {
        cpu_vs_software(&format!("copy_columns acc={accumulate:?}"), Tolerance::DEFAULT, |d| {
            let x = input(d, "x", &[37, 17], -1.0, 1.0);
            let y = input(d, "y", &[37, 23], -1.0, 1.0);
            let p = d.program("t", |r| r.copy_columns(x, 3, y, 11, 9, accumulate))?;
            d.run(&p)?;
            Ok(vec![y])
        });
    }
    cpu_vs_software("gather_rows", Tolerance::DEFAULT, |d| {
        let x = input(d, "x", &[50, 17], -1.0, 1.0);
        let index = d.tensor_u32("index", &[37])?;
        let idx: Vec<u32> = (0..37u32).map(|i| (i * 7919) % 53).collect(); // some ≥ 50: zeros
        d.write_u32(index, &idx)?;
        let y = input(d, "y", &[37, 17], -1.0, 1.0);
        let p = d.program("t", |r| r.gather_rows(x, index, y))?;
        d.run(&p)?;
        Ok(vec![y])
    });
}

/// Uniform indices bit-identical; normal and uniform floats within rounding; the counter advances
/// on the device between runs.
#[test]
fn random_should_match_cpu() {
    cpu_vs_software("random", Tolerance::loose(2e-5, 1e-5), |d| {
        let counter = d.tensor_u32("counter", &[1])?;
        d.write_u32(counter, &[41])?;
        let normal = d.tensor("normal", &[1001])?;
        let uniform = d.tensor("uniform", &[1001])?;
        let index = d.tensor_u32("index", &[1001])?;
        let index2 = d.tensor_u32("index2", &[70])?;
        let p = d.program("t", |r| {
            r.increment(counter)?;
            r.random(normal, counter, 0x1234_5678_9abc_def0, "noise", Distribution::Normal { mean: 0.5, std: 2.0 })?;
            r.random(uniform, counter, 3, "act", Distribution::Uniform { lo: -1.0, hi: 1.0 })?;
            r.random(index, counter, 3, "batch", Distribution::Index { n: 1_000_003 })?;
            r.random(index2, counter, u64::MAX, "batch", Distribution::Index { n: u32::MAX })
        })?;
        d.run(&p)?;
        d.run(&p)?;
        Ok(vec![counter, normal, uniform, index, index2])
    });
}

#[test]
fn adam_polyak_fill_should_match_cpu() {
    cpu_vs_software("adam", Tolerance::DEFAULT, |d| {
        let n = 1000;
        let param = input(d, "param", &[n], -1.0, 1.0);
        let grad = input(d, "grad", &[n], -1.0, 1.0);
        let m = d.tensor("m", &[n])?;
        let v = d.tensor("v", &[n])?;
        let step = d.tensor_u32("step", &[1])?;
        let target = input(d, "target", &[n], -1.0, 1.0);
        let p = d.program("t", |r| {
            r.increment(step)?;
            r.adam(param, grad, m, v, step, AdamConfig::new(3e-4))?;
            r.polyak(target, param, 0.005)
        })?;
        for _ in 0..5 {
            d.run(&p)?;
        }
        Ok(vec![param, m, v, step, target])
    });
    cpu_vs_software("fill", Tolerance::DEFAULT, |d| {
        let y = input(d, "y", &[37, 17], -1.0, 1.0);
        let u = d.tensor_u32("u", &[70])?;
        let p = d.program("t", |r| {
            r.fill(y, -2.5)?;
            r.fill_u32(u, 0xdead_beef)
        })?;
        d.run(&p)?;
        Ok(vec![y, u])
    });
}

/// More than 65535 workgroups in one dispatch: the 2-D grid covers every element exactly once.
#[test]
fn long_elementwise_dispatch_should_match_cpu() {
    cpu_vs_software("long unary", Tolerance::DEFAULT, |d| {
        let n = 65535 * 64 + 1000;
        let x = input(d, "x", &[n], -1.0, 1.0);
        let y = input(d, "y", &[n], -1.0, 1.0);
        let p = d.program("t", |r| r.affine(x, 2.0, 1.0, y, Accumulate::Add))?;
        d.run(&p)?;
        Ok(vec![y])
    });
}

/// A chain of dependent kernels in one program (one pass): each reads what the previous wrote.
#[test]
fn dependent_chain_in_one_pass_should_match_cpu() {
    cpu_vs_software("chain", Tolerance::loose(1e-4, 1e-4), |d| {
        let x = input(d, "x", &[64, 33], -1.0, 1.0);
        let w1 = input(d, "w1", &[33, 40], -0.3, 0.3);
        let w2 = input(d, "w2", &[40, 40], -0.3, 0.3);
        let h1 = d.tensor("h1", &[64, 40])?;
        let h2 = d.tensor("h2", &[64, 40])?;
        let s = d.tensor("s", &[1])?;
        let acc = d.tensor("acc", &[64, 40])?;
        let p = d.program("t", |r| {
            r.linear(x, w1, None, h1, None, Activation::Tanh)?;
            for _ in 0..10 {
                r.linear(h1, w2, None, h2, None, Activation::Tanh)?;
                r.binary(h2, h1, acc, BinaryOp::Add, 1.0, Accumulate::Add)?;
                r.linear(h2, w2, None, h1, None, Activation::Tanh)?;
            }
            r.reduce_all(acc, s, ReduceOp::Sum, Accumulate::Overwrite)
        })?;
        d.run(&p)?;
        Ok(vec![h1, acc, s])
    });
}

/// The GRU forward (saving the gates) and backward on awkward shapes: H below, above and not a
/// multiple of the workgroup size (5, 70, 130), T = 1, one sequence, the widest H the workgroup
/// memory holds, masks with a middle step and a padded tail, with and without h0.
#[test]
fn gru_sequence_should_match_cpu() {
    for (batch, steps, h) in [(3, 7, 5), (2, 4, 70), (5, 1, 130), (1, 9, 64), (1, 2, GRU_MAX_HIDDEN)] {
        for (with_h0, with_mask) in [(false, false), (true, true), (false, true)] {
            let case = format!("gru B={batch} T={steps} H={h} h0={with_h0} mask={with_mask}");
            cpu_vs_software(&case, Tolerance::loose(1e-5, 2e-4), |d| {
                let rows = batch * steps;
                let xi = input(d, "xi", &[rows, 3 * h], -1.5, 1.5);
                let w = input(d, "w_hh", &[h, 3 * h], -0.3, 0.3);
                let bias = input(d, "b_hh", &[3 * h], -0.5, 0.5);
                let h0 = with_h0.then(|| input(d, "h0", &[batch, h], -0.8, 0.8));
                let mask: Vec<f32> =
                    (0..rows).map(|i| if i % steps == steps / 2 || i % 7 == 6 { 0.0 } else { 1.0 }).collect();
                let mask = with_mask.then(|| d.tensor_from("mask", &[rows], &mask)).transpose()?;
                let dy = input(d, "dy", &[rows, h], -1.0, 1.0);
                let [y, h_prev] = ["y", "h_prev"].map(|n| d.tensor(n, &[rows, h]));
                let (y, h_prev) = (y?, h_prev?);
                let gates = d.tensor("gates", &[rows, 4 * h])?;
                let d_xi = input(d, "d_xi", &[rows, 3 * h], -1.0, 1.0);
                let d_gh = input(d, "d_gh", &[rows, 3 * h], -1.0, 1.0);
                let p = d.program("t", |r| {
                    r.gru_sequence(xi, w, bias, h0, mask, y, Some((gates, h_prev)), steps)?;
                    r.gru_sequence_backward(dy, w, (gates, h_prev), mask, d_xi, d_gh, steps)
                })?;
                d.run(&p)?;
                Ok(vec![y, gates, h_prev, d_xi, d_gh])
            });
        }
    }
}
