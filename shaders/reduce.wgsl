// reduce: reductions and row-wise normalisations with fixed summation order (deterministic: one
// invocation owns one output and loops in increasing index; no atomics). ops/reduce.rs `Reduce`,
// `ReduceBackward`, `LogSumExp`, `LogSumExpBackward`, `L2Normalize`, `L2NormalizeBackward`.
//   reduce:          x viewed as (outer, n, inner): y[o·inner + j] (+)= op_{k<n} x[(o·n + k)·inner + j]
//                    one invocation per (o, j); op: 0 sum, 1 mean, 2 max, 3 min.
//   reduce_backward: one invocation per (o, j), writes dx[(o·n + k)·inner + j] for every k.
//   logsumexp:       x (rows, cols) → y (rows) = T·ln Σ_j exp(x[r,j]/T − max/T); one invocation per row.
//   logsumexp_backward: dx[r,j] (+)= dy[r]·exp((x[r,j] − y[r])/T); one invocation per element.
//   l2_normalize:    y[r] = x[r] / max(‖x[r]‖, 1e-12); one invocation per row.
//   l2_normalize_backward: dx[r] (+)= (dy[r] − y[r]·(y[r]·dy[r])) / ‖x[r]‖ (or dy / 1e-12 when
//                    ‖x[r]‖ ≤ 1e-12); one invocation per row.
// Dispatch as in elementwise.wgsl: 2-D grid of WG-wide groups over the invocation count.

override WG: u32 = 64u;

const L2_EPS: f32 = 1e-12;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid.x;
}

// ---------------------------------------------------------------------------------------------
// reduce, reduce_backward
// ---------------------------------------------------------------------------------------------

struct ReduceParams {
    outer: u32,
    n: u32,
    inner: u32,
    op: u32,
    accumulate: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> red_p: ReduceParams;
@group(0) @binding(1) var<storage, read> red_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> red_y: array<f32>;
@group(0) @binding(3) var<uniform> red_inst: Instances;

@compute @workgroup_size(WG)
fn reduce(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let t = flat_index(wid, nwg, lid);
    if t >= red_p.outer * red_p.inner {
        return;
    }
    let o = t / red_p.inner;
    let j = t % red_p.inner;
    let base = instance_base(red_inst, wid.z, 1u) + o * red_p.n * red_p.inner + j;
    let y = instance_base(red_inst, wid.z, 2u) + t;
    var acc = red_x[base];
    for (var k = 1u; k < red_p.n; k++) {
        let v = red_x[base + k * red_p.inner];
        switch red_p.op {
            case 2u: { acc = max(acc, v); }
            case 3u: { acc = min(acc, v); }
            default: { acc = acc + v; }
        }
    }
    if red_p.op == 1u {
        acc = acc / f32(red_p.n);
    }
    if red_p.accumulate != 0u {
        acc += red_y[y];
    }
    red_y[y] = acc;
}

@group(0) @binding(0) var<uniform> redb_p: ReduceParams;
@group(0) @binding(1) var<storage, read> redb_x: array<f32>;
@group(0) @binding(2) var<storage, read> redb_y: array<f32>;
@group(0) @binding(3) var<storage, read> redb_dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> redb_dx: array<f32>;
@group(0) @binding(5) var<uniform> redb_inst: Instances;

@compute @workgroup_size(WG)
fn reduce_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let t = flat_index(wid, nwg, lid);
    if t >= redb_p.outer * redb_p.inner {
        return;
    }
    let o = t / redb_p.inner;
    let j = t % redb_p.inner;
    let x0 = instance_base(redb_inst, wid.z, 1u);
    let dx0 = instance_base(redb_inst, wid.z, 4u);
    let base = o * redb_p.n * redb_p.inner + j;
    let up = redb_dy[instance_base(redb_inst, wid.z, 3u) + t];
    // Max/min: the gradient goes to the first k where x equals the reduced value.
    var chosen = redb_p.n;
    if redb_p.op >= 2u {
        let target_value = redb_y[instance_base(redb_inst, wid.z, 2u) + t];
        for (var k = 0u; k < redb_p.n; k++) {
            if redb_x[x0 + base + k * redb_p.inner] == target_value {
                chosen = k;
                break;
            }
        }
    }
    for (var k = 0u; k < redb_p.n; k++) {
        var v: f32;
        switch redb_p.op {
            case 0u: { v = up; }
            case 1u: { v = up / f32(redb_p.n); }
            default: { v = select(0.0, up, k == chosen); }
        }
        let idx = dx0 + base + k * redb_p.inner;
        if redb_p.accumulate != 0u {
            v += redb_dx[idx];
        }
        redb_dx[idx] = v;
    }
}

// ---------------------------------------------------------------------------------------------
// logsumexp, logsumexp_backward
// ---------------------------------------------------------------------------------------------

struct RowParams {
    rows: u32,
    cols: u32,
    temperature: f32,
    accumulate: u32,
}

@group(0) @binding(0) var<uniform> lse_p: RowParams;
@group(0) @binding(1) var<storage, read> lse_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> lse_y: array<f32>;
@group(0) @binding(3) var<uniform> lse_inst: Instances;

@compute @workgroup_size(WG)
fn logsumexp(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let x_at = instance_base(lse_inst, wid.z, 1u);
    let y_at = instance_base(lse_inst, wid.z, 2u);
    let r = flat_index(wid, nwg, lid);
    if r >= lse_p.rows {
        return;
    }
    let base = r * lse_p.cols;
    let t = lse_p.temperature;
    var m = lse_x[x_at + base];
    for (var j = 1u; j < lse_p.cols; j++) {
        m = max(m, lse_x[x_at + base + j]);
    }
    m = m / t;
    var sum = 0.0;
    for (var j = 0u; j < lse_p.cols; j++) {
        sum += exp(lse_x[x_at + base + j] / t - m);
    }
    lse_y[y_at + r] = t * (m + log(sum));
}

@group(0) @binding(0) var<uniform> lseb_p: RowParams;
@group(0) @binding(1) var<storage, read> lseb_x: array<f32>;
@group(0) @binding(2) var<storage, read> lseb_y: array<f32>;
@group(0) @binding(3) var<storage, read> lseb_dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> lseb_dx: array<f32>;
@group(0) @binding(5) var<uniform> lseb_inst: Instances;

@compute @workgroup_size(WG)
fn logsumexp_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>) {
    let x_at = instance_base(lseb_inst, wid.z, 1u);
    let y_at = instance_base(lseb_inst, wid.z, 2u);
    let dy_at = instance_base(lseb_inst, wid.z, 3u);
    let dx_at = instance_base(lseb_inst, wid.z, 4u);
    let i = flat_index(wid, nwg, lid);
    if i >= lseb_p.rows * lseb_p.cols {
        return;
    }
    let r = i / lseb_p.cols;
    var v = lseb_dy[dy_at + r] * exp((lseb_x[x_at + i] - lseb_y[y_at + r]) / lseb_p.temperature);
    if lseb_p.accumulate != 0u {
        v += lseb_dx[dx_at + i];
    }
    lseb_dx[dx_at + i] = v;
}

// ---------------------------------------------------------------------------------------------
// l2_normalize, l2_normalize_backward
// ---------------------------------------------------------------------------------------------

@group(0) @binding(0) var<uniform> l2_p: RowParams;
@group(0) @binding(1) var<storage, read> l2_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> l2_y: array<f32>;
@group(0) @binding(3) var<uniform> l2_inst: Instances;

@compute @workgroup_size(WG)
fn l2_normalize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let r = flat_index(wid, nwg, lid);
    if r >= l2_p.rows {
        return;
    }
    let x = instance_base(l2_inst, wid.z, 1u) + r * l2_p.cols;
    let y = instance_base(l2_inst, wid.z, 2u) + r * l2_p.cols;
    var sq = 0.0;
    for (var j = 0u; j < l2_p.cols; j++) {
        let v = l2_x[x + j];
        sq += v * v;
    }
    let norm = max(sqrt(sq), L2_EPS);
    for (var j = 0u; j < l2_p.cols; j++) {
        l2_y[y + j] = l2_x[x + j] / norm;
    }
}

@group(0) @binding(0) var<uniform> l2b_p: RowParams;
@group(0) @binding(1) var<storage, read> l2b_x: array<f32>;
@group(0) @binding(2) var<storage, read> l2b_y: array<f32>;
@group(0) @binding(3) var<storage, read> l2b_dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> l2b_dx: array<f32>;
@group(0) @binding(5) var<uniform> l2b_inst: Instances;

@compute @workgroup_size(WG)
fn l2_normalize_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_id) lid: vec3<u32>) {
    let r = flat_index(wid, nwg, lid);
    if r >= l2b_p.rows {
        return;
    }
    let base = r * l2b_p.cols;
    let x = instance_base(l2b_inst, wid.z, 1u) + base;
    let y = instance_base(l2b_inst, wid.z, 2u) + base;
    let dy = instance_base(l2b_inst, wid.z, 3u) + base;
    let dx = instance_base(l2b_inst, wid.z, 4u) + base;
    var sq = 0.0;
    for (var j = 0u; j < l2b_p.cols; j++) {
        let v = l2b_x[x + j];
        sq += v * v;
    }
    let norm = sqrt(sq);
    var dot = 0.0;
    if norm > L2_EPS {
        for (var j = 0u; j < l2b_p.cols; j++) {
            dot += l2b_y[y + j] * l2b_dy[dy + j];
        }
    }
    for (var j = 0u; j < l2b_p.cols; j++) {
        var v: f32;
        if norm > L2_EPS {
            v = (l2b_dy[dy + j] - l2b_y[y + j] * dot) / norm;
        } else {
            v = l2b_dy[dy + j] / L2_EPS;
        }
        if l2b_p.accumulate != 0u {
            v += l2b_dx[dx + j];
        }
        l2b_dx[dx + j] = v;
    }
}
