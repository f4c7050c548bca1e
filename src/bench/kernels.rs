//! The kernel benchmark table: named ops at RL shapes, each timed as a compiled program run many
//! times with a device sync before the clock stops (so wgpu's asynchronous submits are measured
//! as executed work, not as queued commands). Used by `relce-gpu bench kernels` and by criterion.

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::Result;
use crate::compute::device::KernelTime;
use crate::compute::rng::HostStream;
use crate::compute::{Activation, AdamConfig, Device, Program};
use crate::nn::{Conv1dStack, Gru, Init, Mlp, ParamGrads};

/// One op at one shape.
#[derive(Clone, Debug)]
pub struct Case {
    /// `linear_fwd`, `linear_fwd_bwd`, `conv1d_encoder_fwd_bwd`, `gru_fwd`, `gru_fwd_bwd`, `adam`,
    /// `dispatch`.
    pub op: &'static str,
    /// Human-readable shape, e.g. `7x(256x200->200)`.
    pub shape: String,
    kind: CaseKind,
}

#[derive(Clone, Copy, Debug)]
enum CaseKind {
    Linear {
        members: usize,
        batch: usize,
        d_in: usize,
        d_out: usize,
        backward: bool,
    },
    ConvEncoder {
        batch: usize,
    },
    /// `nn::Gru` over `batch` sequences of `steps` steps (no input gradient).
    Gru {
        batch: usize,
        steps: usize,
        d_in: usize,
        hidden: usize,
        backward: bool,
    },
    Adam {
        params: usize,
    },
    /// `kernels` one-element fills in one program: the per-dispatch cost.
    Dispatch {
        kernels: usize,
    },
}

/// A measured case.
#[derive(Clone, Debug, Serialize)]
pub struct Record {
    pub op: String,
    pub shape: String,
    pub backend: String,
    pub adapter: String,
    /// Floating-point operations per run (0 where it is not a meaningful figure).
    pub flops: f64,
    /// Mean microseconds per run.
    pub us: f64,
    pub gflops: f64,
    /// How many runs the mean is over.
    pub runs: usize,
}

fn linear(op: &'static str, members: usize, batch: usize, d_in: usize, d_out: usize, backward: bool) -> Case {
    let shape =
        if members == 1 { format!("{batch}x{d_in}->{d_out}") } else { format!("{members}x({batch}x{d_in}->{d_out})") };
    Case { op, shape, kind: CaseKind::Linear { members, batch, d_in, d_out, backward } }
}

/// The benchmark table: linear layers at the SAC/COMBO/ReLCE shapes (batch 256 and 64), the
/// 7-member dynamics ensemble, 1024², the context encoder's conv stack, the GRU at RNN SAC's shapes
/// (64 sequences of 64 steps, 48 inputs, 128 hidden units), Adam over 100k parameters and the
/// per-dispatch overhead.
pub fn cases() -> Vec<Case> {
    let mut cases = Vec::new();
    for backward in [false, true] {
        let op = if backward { "linear_fwd_bwd" } else { "linear_fwd" };
        for batch in [256, 64] {
            for (d_in, d_out) in [(11, 256), (256, 256), (256, 1), (23, 256)] {
                cases.push(linear(op, 1, batch, d_in, d_out, backward));
            }
        }
        cases.push(linear(op, 7, 256, 200, 200, backward));
        cases.push(linear(op, 1, 1024, 1024, 1024, backward));
    }
    cases.push(Case {
        op: "conv1d_encoder_fwd_bwd",
        shape: "256x16x20,k4-2-1".into(),
        kind: CaseKind::ConvEncoder { batch: 256 },
    });
    for (op, backward) in [("gru_fwd", false), ("gru_fwd_bwd", true)] {
        let (batch, steps, d_in, hidden) = (64, 64, 48, 128);
        let shape = format!("{batch}x{steps}x{d_in}->{hidden}");
        cases.push(Case { op, shape, kind: CaseKind::Gru { batch, steps, d_in, hidden, backward } });
    }
    cases.push(Case { op: "adam", shape: "100000".into(), kind: CaseKind::Adam { params: 100_000 } });
    cases.push(Case { op: "dispatch", shape: "1 kernel".into(), kind: CaseKind::Dispatch { kernels: 1 } });
    cases.push(Case { op: "dispatch", shape: "101 kernels".into(), kind: CaseKind::Dispatch { kernels: 101 } });
    cases
}

/// A case prepared on a device: its program and how many flops one run does.
pub struct Prepared {
    pub program: Program,
    pub flops: f64,
}

/// Allocates the tensors of a case and compiles its program.
pub fn prepare(device: &mut Device, case: &Case) -> Result<Prepared> {
    let mut init = HostStream::new(0, "bench.init");
    match case.kind {
        CaseKind::Linear { members, batch, d_in, d_out, backward } => {
            let mlp = Mlp::new(
                device,
                "bench",
                members,
                &[d_in, d_out],
                Activation::Relu,
                Activation::Relu,
                true,
                Init::UniformFanIn,
                &mut init,
            )?;
            let x = device.tensor_from(
                "bench.x",
                &[members, batch, d_in],
                &init_data(&mut init, members * batch * d_in),
            )?;
            let acts = mlp.activations(device, "bench.acts", x, batch, backward)?;
            let program = device.program(&format!("bench/{}/{}", case.op, case.shape), |p| {
                mlp.forward(p, &acts)?;
                if backward {
                    mlp.backward(p, &acts, ParamGrads::Overwrite)?;
                }
                Ok(())
            })?;
            let forward = 2.0 * (members * batch * d_in * d_out) as f64;
            Ok(Prepared { program, flops: if backward { 3.0 * forward } else { forward } })
        }
        CaseKind::ConvEncoder { batch } => {
            let stack = Conv1dStack::new(
                device,
                "bench.enc",
                &[16, 16, 16, 16],
                &[4, 2, 1],
                Activation::Relu,
                false,
                Init::UniformFanIn,
                &mut init,
            )?;
            let x = device.tensor_from("bench.tokens", &[batch, 16, 20], &init_data(&mut init, batch * 16 * 20))?;
            let acts = stack.activations(device, "bench.enc.acts", x, true)?;
            let program = device.program("bench/conv1d_encoder", |p| {
                stack.forward(p, &acts)?;
                stack.backward(p, &acts, ParamGrads::Overwrite)
            })?;
            // Forward 2·B·C_out·L_out·C_in·K per layer; backward twice that.
            let per_layer = |l_out: usize, k: usize| 2.0 * (batch * 16 * l_out * 16 * k) as f64;
            let flops = 3.0 * (per_layer(17, 4) + per_layer(16, 2) + per_layer(16, 1));
            Ok(Prepared { program, flops })
        }
        CaseKind::Gru { batch, steps, d_in, hidden, backward } => {
            let gru = Gru::new(device, "bench.gru", d_in, hidden, &mut init)?;
            let rows = batch * steps;
            let x = device.tensor_from("bench.seq", &[rows, d_in], &init_data(&mut init, rows * d_in))?;
            let acts = gru.activations(device, "bench.gru.acts", x, steps, None, None, backward, false)?;
            device.write(acts.d_output, &init_data(&mut init, rows * hidden))?;
            let program = device.program(&format!("bench/{}/{}", case.op, case.shape), |p| {
                gru.forward(p, &acts)?;
                if backward {
                    gru.backward(p, &acts, ParamGrads::Overwrite)?;
                }
                Ok(())
            })?;
            // 2 flops per multiply-add over the products (the gate math is not counted). Forward:
            // x·W_ih (B·T × d_in × 3H) and per step s·W_hh (B·T × H × 3H) in all. Backward:
            // d_gh·W_hhᵀ, h_prevᵀ·d_gh and xᵀ·d_xi, 2·B·T·3H·(2H + d_in).
            let forward = 2.0 * (rows * 3 * hidden * (d_in + hidden)) as f64;
            let backward_flops = 2.0 * (rows * 3 * hidden * (2 * hidden + d_in)) as f64;
            Ok(Prepared { program, flops: if backward { forward + backward_flops } else { forward } })
        }
        CaseKind::Adam { params } => {
            let p = crate::nn::Param::new(device, "bench.param", &[params], &init_data(&mut init, params))?;
            let slots = p.slots()?;
            device.write(slots.grad, &init_data(&mut init, params))?;
            let step = device.tensor_u32("bench.adam.step", &[1])?;
            let program = device.program("bench/adam", |b| {
                b.increment(step)?;
                b.adam(p.value, slots.grad, slots.m, slots.v, step, AdamConfig::new(1e-4))
            })?;
            Ok(Prepared { program, flops: 0.0 })
        }
        CaseKind::Dispatch { kernels } => {
            let t = device.tensor("bench.scalar", &[1])?;
            let program = device.program("bench/dispatch", |b| (0..kernels).try_for_each(|k| b.fill(t, k as f32)))?;
            Ok(Prepared { program, flops: 0.0 })
        }
    }
}

fn init_data(stream: &mut HostStream, len: usize) -> Vec<f32> {
    (0..len).map(|_| stream.uniform(-1.0, 1.0)).collect()
}

/// Runs a prepared case for at least `budget` (and at least 3 runs) after warm-up.
pub fn time(device: &mut Device, prepared: &Prepared, budget: Duration) -> Result<(f64, usize)> {
    for _ in 0..2 {
        device.run(&prepared.program)?;
    }
    device.sync()?;
    let start = Instant::now();
    let mut runs = 0;
    while runs < 3 || start.elapsed() < budget {
        device.run(&prepared.program)?;
        runs += 1;
        if runs % 8 == 0 {
            device.sync()?; // keep the queue short so the budget check means something
        }
    }
    device.sync()?;
    Ok((start.elapsed().as_secs_f64() * 1e6 / runs as f64, runs))
}

/// Measures every case whose op or shape contains `filter` (all when empty).
pub fn run_all(device: &mut Device, filter: &str, budget: Duration) -> Result<Vec<Record>> {
    let info = device.info();
    let mut records = Vec::new();
    for case in cases().into_iter().filter(|c| c.op.contains(filter) || c.shape.contains(filter)) {
        let prepared = prepare(device, &case)?;
        let (us, runs) = time(device, &prepared, budget)?;
        records.push(Record {
            op: case.op.to_string(),
            shape: case.shape.clone(),
            backend: info.backend.clone(),
            adapter: info.adapter.clone(),
            flops: prepared.flops,
            us,
            gflops: if prepared.flops > 0.0 { prepared.flops / us / 1e3 } else { 0.0 },
            runs,
        });
    }
    Ok(records)
}

/// A profile's kernels grouped by one key (kind and sizes, or program), largest total first.
#[derive(Clone, Debug, Serialize)]
pub struct ProfileRow {
    /// The kernel summary or program label the row groups.
    pub name: String,
    /// Kernels in the group, counted once per run.
    pub calls: u64,
    pub seconds: f64,
    /// Share of all profiled kernel time.
    pub share: f64,
}

/// Groups `times` (from `Device::profile`) by `key`: `|t| &t.kernel` or `|t| &t.program`.
pub fn profile_rows(times: &[KernelTime], key: fn(&KernelTime) -> &str) -> Vec<ProfileRow> {
    let total: f64 = times.iter().map(|t| t.seconds).sum();
    let mut rows: Vec<ProfileRow> = Vec::new();
    for t in times {
        match rows.iter_mut().find(|r| r.name == key(t)) {
            Some(row) => {
                row.calls += t.runs;
                row.seconds += t.seconds;
            }
            None => rows.push(ProfileRow { name: key(t).to_string(), calls: t.runs, seconds: t.seconds, share: 0.0 }),
        }
    }
    for row in &mut rows {
        row.share = if total > 0.0 { row.seconds / total } else { 0.0 };
    }
    rows.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    rows
}
