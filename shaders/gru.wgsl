// gru: the GRU recurrence over whole sequences, gate order r, z, n (ops/gru.rs `GruSequence`,
// `GruSequenceBackward`). B = batch, T = steps, H = hidden; rows are b-major, row i = b·T + t.
// xi: (B·T, 3H) input projections, w: (H, 3H), bias: (3H), h0: (B, H), mask: (B·T), y and h_prev:
// (B·T, H), gates: (B·T, 4H) = [r, z, n, gh_n], dy: (B·T, H), d_xi and d_gh: (B·T, 3H).
//   gru_sequence:          per step gh = s·w + bias (k increasing), r = σ(xi_r + gh_r),
//                          z = σ(xi_z + gh_z), n = tanh(xi_n + r·gh_n), h = (1 − z)·n + z·s;
//                          a valid step sets s ← h, y = h; a masked step (mask = 0) keeps s, y = 0.
//   gru_sequence_backward: t from T − 1 down, ds carried: dh = dy + ds, the gate gradients, and
//                          ds ← dh·z + d_gh·wᵀ (c increasing); masked steps write zeros, keep ds.
// One WG-wide workgroup per sequence (b = wid.y·nwg.x + wid.x), invocations striding over hidden
// units; the state (forward: two copies, read one, write the other) and the backward's d_gh live
// in workgroup memory, a barrier between steps. Forward reads of w are coalesced (row k, units j).

override WG: u32 = 64u;

// ops/gru.rs GRU_MAX_HIDDEN.
const MAX_H: u32 = 512u;

const FLAG_H0: u32 = 1u;
const FLAG_MASK: u32 = 2u;
const FLAG_SAVED: u32 = 4u;

struct GruParams {
    batch: u32,
    steps: u32,
    hidden: u32,
    // FLAG_H0 | FLAG_MASK | FLAG_SAVED (the backward: FLAG_MASK)
    flags: u32,
}

// ---------------------------------------------------------------------------------------------
// gru_sequence
// ---------------------------------------------------------------------------------------------

@group(0) @binding(0) var<uniform> fwd_p: GruParams;
@group(0) @binding(1) var<storage, read> fwd_xi: array<f32>;
@group(0) @binding(2) var<storage, read> fwd_w: array<f32>;
@group(0) @binding(3) var<storage, read> fwd_bias: array<f32>;
@group(0) @binding(4) var<storage, read> fwd_h0: array<f32>;
@group(0) @binding(5) var<storage, read> fwd_mask: array<f32>;
@group(0) @binding(6) var<storage, read_write> fwd_y: array<f32>;
@group(0) @binding(7) var<storage, read_write> fwd_gates: array<f32>;
@group(0) @binding(8) var<storage, read_write> fwd_h_prev: array<f32>;

// Step t reads the state from half t % 2 and writes the other half.
var<workgroup> fwd_s: array<f32, 2u * MAX_H>;

@compute @workgroup_size(WG)
fn gru_sequence(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let b = wid.y * nwg.x + wid.x;
    if b >= fwd_p.batch {
        return;
    }
    let h = fwd_p.hidden;
    let h3 = 3u * h;
    let steps = fwd_p.steps;
    let saved = (fwd_p.flags & FLAG_SAVED) != 0u;
    for (var j = lid.x; j < h; j += WG) {
        var v = 0.0;
        if (fwd_p.flags & FLAG_H0) != 0u {
            v = fwd_h0[b * h + j];
        }
        fwd_s[j] = v;
    }
    workgroupBarrier();
    for (var t = 0u; t < steps; t++) {
        let cur = (t % 2u) * MAX_H;
        let next = MAX_H - cur;
        let i = b * steps + t;
        var valid = true;
        if (fwd_p.flags & FLAG_MASK) != 0u {
            valid = fwd_mask[i] != 0.0;
        }
        for (var j = lid.x; j < h; j += WG) {
            let s = fwd_s[cur + j];
            if saved {
                fwd_h_prev[i * h + j] = s;
            }
            if valid {
                var gr = 0.0;
                var gz = 0.0;
                var gn = 0.0;
                for (var k = 0u; k < h; k++) {
                    let sk = fwd_s[cur + k];
                    let row = k * h3;
                    gr = fma(sk, fwd_w[row + j], gr);
                    gz = fma(sk, fwd_w[row + h + j], gz);
                    gn = fma(sk, fwd_w[row + 2u * h + j], gn);
                }
                let x = i * h3;
                let r = sigmoid(fwd_xi[x + j] + (gr + fwd_bias[j]));
                let z = sigmoid(fwd_xi[x + h + j] + (gz + fwd_bias[h + j]));
                let gh_n = gn + fwd_bias[2u * h + j];
                let n = tanh_f(fwd_xi[x + 2u * h + j] + r * gh_n);
                let hn = (1.0 - z) * n + z * s;
                fwd_s[next + j] = hn;
                fwd_y[i * h + j] = hn;
                if saved {
                    let g = i * 4u * h;
                    fwd_gates[g + j] = r;
                    fwd_gates[g + h + j] = z;
                    fwd_gates[g + 2u * h + j] = n;
                    fwd_gates[g + 3u * h + j] = gh_n;
                }
            } else {
                fwd_s[next + j] = s;
                fwd_y[i * h + j] = 0.0;
                if saved {
                    let g = i * 4u * h;
                    fwd_gates[g + j] = 0.0;
                    fwd_gates[g + h + j] = 0.0;
                    fwd_gates[g + 2u * h + j] = 0.0;
                    fwd_gates[g + 3u * h + j] = 0.0;
                }
            }
        }
        workgroupBarrier();
    }
}

// ---------------------------------------------------------------------------------------------
// gru_sequence_backward
// ---------------------------------------------------------------------------------------------

@group(0) @binding(0) var<uniform> bwd_p: GruParams;
@group(0) @binding(1) var<storage, read> bwd_dy: array<f32>;
@group(0) @binding(2) var<storage, read> bwd_w: array<f32>;
@group(0) @binding(3) var<storage, read> bwd_gates: array<f32>;
@group(0) @binding(4) var<storage, read> bwd_h_prev: array<f32>;
@group(0) @binding(5) var<storage, read> bwd_mask: array<f32>;
@group(0) @binding(6) var<storage, read_write> bwd_d_xi: array<f32>;
@group(0) @binding(7) var<storage, read_write> bwd_d_gh: array<f32>;

// ds[j] is only ever touched by the invocation that owns unit j; d_gh of the step is shared.
var<workgroup> bwd_ds: array<f32, MAX_H>;
var<workgroup> bwd_dgh: array<f32, 3u * MAX_H>;

@compute @workgroup_size(WG)
fn gru_sequence_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_id) lid: vec3<u32>) {
    let b = wid.y * nwg.x + wid.x;
    if b >= bwd_p.batch {
        return;
    }
    let h = bwd_p.hidden;
    let h3 = 3u * h;
    let steps = bwd_p.steps;
    for (var j = lid.x; j < h; j += WG) {
        bwd_ds[j] = 0.0;
    }
    for (var back = 0u; back < steps; back++) {
        let i = b * steps + steps - 1u - back;
        var valid = true;
        if (bwd_p.flags & FLAG_MASK) != 0u {
            valid = bwd_mask[i] != 0.0;
        }
        let x = i * h3;
        for (var j = lid.x; j < h; j += WG) {
            if valid {
                let g = i * 4u * h;
                let r = bwd_gates[g + j];
                let z = bwd_gates[g + h + j];
                let n = bwd_gates[g + 2u * h + j];
                let gh_n = bwd_gates[g + 3u * h + j];
                let dh = bwd_dy[i * h + j] + bwd_ds[j];
                let d_n = dh * (1.0 - z) * (1.0 - n * n);
                let d_z = dh * (bwd_h_prev[i * h + j] - n) * z * (1.0 - z);
                let d_r = d_n * gh_n * r * (1.0 - r);
                bwd_d_xi[x + j] = d_r;
                bwd_d_xi[x + h + j] = d_z;
                bwd_d_xi[x + 2u * h + j] = d_n;
                bwd_d_gh[x + j] = d_r;
                bwd_d_gh[x + h + j] = d_z;
                bwd_d_gh[x + 2u * h + j] = d_n * r;
                bwd_dgh[j] = d_r;
                bwd_dgh[h + j] = d_z;
                bwd_dgh[2u * h + j] = d_n * r;
                bwd_ds[j] = dh * z;
            } else {
                bwd_d_xi[x + j] = 0.0;
                bwd_d_xi[x + h + j] = 0.0;
                bwd_d_xi[x + 2u * h + j] = 0.0;
                bwd_d_gh[x + j] = 0.0;
                bwd_d_gh[x + h + j] = 0.0;
                bwd_d_gh[x + 2u * h + j] = 0.0;
            }
        }
        workgroupBarrier();
        if valid {
            for (var k = lid.x; k < h; k += WG) {
                var acc = 0.0;
                let row = k * h3;
                for (var c = 0u; c < h3; c++) {
                    acc = fma(bwd_dgh[c], bwd_w[row + c], acc);
                }
                bwd_ds[k] += acc;
            }
        }
        workgroupBarrier();
    }
}
