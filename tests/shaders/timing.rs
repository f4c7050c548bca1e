//! Ad-hoc timings on the software adapter (ignored by default; the real benchmarks are
//! `relce-gpu bench kernels` and `benches/`). Run with
//! `cargo test --test integration timing -- --ignored --nocapture`, optionally under
//! `LP_NUM_THREADS=0` or with `RELCE_WGPU_MATMUL_WG=16x8`.

use std::time::Instant;

use relce_gpu::compute::{Activation, Device, UnaryOp};

use super::{input, software};

fn time_runs(d: &mut Device, p: &relce_gpu::compute::Program, runs: usize) -> f64 {
    d.run(p).unwrap();
    d.sync().unwrap();
    let t = Instant::now();
    for _ in 0..runs {
        d.run(p).unwrap();
    }
    d.sync().unwrap();
    t.elapsed().as_secs_f64() / runs as f64
}

#[test]
#[ignore]
fn timing_linear_forward_256() {
    let Some(mut d) = software() else { return };
    for (b, i, o, e) in [(256, 256, 256, 1), (1024, 1024, 1024, 1), (256, 200, 200, 7)] {
        let x = input(&mut d, "x", &[e, b, i], -1.0, 1.0);
        let w = input(&mut d, "w", &[e, i, o], -1.0, 1.0);
        let bias = input(&mut d, "b", &[e, o], -1.0, 1.0);
        let y = d.tensor("y", &[e, b, o]).unwrap();
        let reps = if b >= 1024 { 2 } else { 10 };
        let p = d
            .program("bench", |r| {
                for _ in 0..reps {
                    r.linear(x, w, Some(bias), y, None, Activation::Relu)?;
                }
                Ok(())
            })
            .unwrap();
        let s = time_runs(&mut d, &p, 3) / reps as f64;
        let flops = 2.0 * (e * b * i * o) as f64;
        println!(
            "{}: linear fwd {e}×({b}×{i}→{o}) relu+bias: {:.3} ms, {:.2} GFLOP/s",
            d.info().adapter,
            s * 1e3,
            flops / s / 1e9
        );
    }
}

#[test]
#[ignore]
fn timing_dispatch_overhead() {
    let Some(mut d) = software() else { return };
    let x = input(&mut d, "x", &[64], -1.0, 1.0);
    let y = d.tensor("y", &[64]).unwrap();
    let one = d.program("one", |r| r.unary(x, y, UnaryOp::Exp, 0.0, 0.0, false)).unwrap();
    let many = d
        .program("many", |r| {
            for _ in 0..200 {
                r.unary(x, y, UnaryOp::Exp, 0.0, 0.0, false)?;
            }
            Ok(())
        })
        .unwrap();
    let t1 = time_runs(&mut d, &one, 50);
    let t200 = time_runs(&mut d, &many, 20);
    // Run + wait round trip of a one-kernel program.
    let t = Instant::now();
    for _ in 0..50 {
        d.run(&one).unwrap();
        d.sync().unwrap();
    }
    let rt = t.elapsed().as_secs_f64() / 50.0;
    println!(
        "{} (LP_NUM_THREADS={:?}): one-kernel run {:.1} µs (submit+wait {:.1} µs); per extra dispatch in one pass {:.2} µs",
        d.info().adapter,
        std::env::var("LP_NUM_THREADS").ok(),
        t1 * 1e6,
        rt * 1e6,
        (t200 - t1) / 199.0 * 1e6
    );
}
