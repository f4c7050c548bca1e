// conv1d: stride 1, no padding, channels first (ops/conv1d.rs `Conv1d`, `Conv1dBackwardInput`,
// `Conv1dBackwardWeight`). B = batch, Ci = c_in, Co = c_out, L = len_in, K = kernel,
// Lo = L − K + 1. x: (B, Ci, L), w: (Co, Ci, K), bias: (Co), y and pre: (B, Co, Lo).
//   conv1d:                 y[b,o,l] = act(Σ_{i,k} x[b,i,l+k]·w[o,i,k] + bias[o]); i then k increasing;
//                           one invocation per output element.
//   conv1d_backward_input:  dx[b,i,l] (+)= Σ_{o,k: 0 ≤ l−k < Lo} dy[b,o,l−k]·w[o,i,k]; one per dx element.
//   conv1d_backward_weight: dw[o,i,k] (+)= Σ_{b,l} dy[b,o,l]·x[b,i,l+k] (b then l increasing), one per
//                           dw element; invocations Co·Ci·K … Co·Ci·K + Co − 1 compute d_bias[o] when
//                           the flag is set.
// Dispatch as in elementwise.wgsl: 2-D grid of WG-wide groups over the invocation count.

override WG: u32 = 64u;

const FLAG_BIAS: u32 = 1u;
const FLAG_PRE: u32 = 2u;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid.x;
}

struct ConvParams {
    batch: u32,
    c_in: u32,
    c_out: u32,
    len_in: u32,
    kernel: u32,
    act: u32,
    // conv1d: FLAG_BIAS | FLAG_PRE; backward_weight: FLAG_BIAS (d_bias present)
    flags: u32,
    accumulate: u32,
}

// ---------------------------------------------------------------------------------------------
// conv1d
// ---------------------------------------------------------------------------------------------

@group(0) @binding(0) var<uniform> fwd_p: ConvParams;
@group(0) @binding(1) var<storage, read> fwd_x: array<f32>;
@group(0) @binding(2) var<storage, read> fwd_w: array<f32>;
@group(0) @binding(3) var<storage, read> fwd_bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> fwd_y: array<f32>;
@group(0) @binding(5) var<storage, read_write> fwd_pre: array<f32>;
@group(0) @binding(6) var<uniform> fwd_inst: Instances;

@compute @workgroup_size(WG)
fn conv1d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let idx = flat_index(wid, nwg, lid);
    let l_out = fwd_p.len_in - fwd_p.kernel + 1u;
    if idx >= fwd_p.batch * fwd_p.c_out * l_out {
        return;
    }
    let l = idx % l_out;
    let o = (idx / l_out) % fwd_p.c_out;
    let b = idx / (l_out * fwd_p.c_out);
    let x0 = instance_base(fwd_inst, wid.z, 1u);
    let w0 = instance_base(fwd_inst, wid.z, 2u);
    var acc = 0.0;
    for (var i = 0u; i < fwd_p.c_in; i++) {
        let xb = x0 + (b * fwd_p.c_in + i) * fwd_p.len_in + l;
        let wb = w0 + (o * fwd_p.c_in + i) * fwd_p.kernel;
        for (var k = 0u; k < fwd_p.kernel; k++) {
            acc = fma(fwd_x[xb + k], fwd_w[wb + k], acc);
        }
    }
    if (fwd_p.flags & FLAG_BIAS) != 0u {
        acc += fwd_bias[instance_base(fwd_inst, wid.z, 3u) + o];
    }
    if (fwd_p.flags & FLAG_PRE) != 0u {
        fwd_pre[instance_base(fwd_inst, wid.z, 5u) + idx] = acc;
    }
    fwd_y[instance_base(fwd_inst, wid.z, 4u) + idx] = activate(fwd_p.act, acc);
}

// ---------------------------------------------------------------------------------------------
// conv1d_backward_input
// ---------------------------------------------------------------------------------------------

@group(0) @binding(0) var<uniform> bwi_p: ConvParams;
@group(0) @binding(1) var<storage, read> bwi_dy: array<f32>;
@group(0) @binding(2) var<storage, read> bwi_w: array<f32>;
@group(0) @binding(3) var<storage, read_write> bwi_dx: array<f32>;
@group(0) @binding(4) var<uniform> bwi_inst: Instances;

@compute @workgroup_size(WG)
fn conv1d_backward_input(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_id) lid: vec3<u32>) {
    let idx = flat_index(wid, nwg, lid);
    let l_in = bwi_p.len_in;
    let kk = bwi_p.kernel;
    let l_out = l_in - kk + 1u;
    if idx >= bwi_p.batch * bwi_p.c_in * l_in {
        return;
    }
    let l = idx % l_in;
    let i = (idx / l_in) % bwi_p.c_in;
    let b = idx / (l_in * bwi_p.c_in);
    let g0 = instance_base(bwi_inst, wid.z, 1u);
    let w0 = instance_base(bwi_inst, wid.z, 2u);
    let dx = instance_base(bwi_inst, wid.z, 3u) + idx;
    var acc = 0.0;
    for (var o = 0u; o < bwi_p.c_out; o++) {
        let gb = g0 + (b * bwi_p.c_out + o) * l_out;
        let wb = w0 + (o * bwi_p.c_in + i) * kk;
        for (var k = 0u; k < kk; k++) {
            if l >= k && l - k < l_out {
                acc = fma(bwi_dy[gb + l - k], bwi_w[wb + k], acc);
            }
        }
    }
    if bwi_p.accumulate != 0u {
        acc += bwi_dx[dx];
    }
    bwi_dx[dx] = acc;
}

// ---------------------------------------------------------------------------------------------
// conv1d_backward_weight
// ---------------------------------------------------------------------------------------------

@group(0) @binding(0) var<uniform> bww_p: ConvParams;
@group(0) @binding(1) var<storage, read> bww_dy: array<f32>;
@group(0) @binding(2) var<storage, read> bww_x: array<f32>;
@group(0) @binding(3) var<storage, read_write> bww_dw: array<f32>;
@group(0) @binding(4) var<storage, read_write> bww_dbias: array<f32>;
@group(0) @binding(5) var<uniform> bww_inst: Instances;

@compute @workgroup_size(WG)
fn conv1d_backward_weight(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                          @builtin(local_invocation_id) lid: vec3<u32>) {
    let idx = flat_index(wid, nwg, lid);
    let ci = bww_p.c_in;
    let co = bww_p.c_out;
    let kk = bww_p.kernel;
    let l_in = bww_p.len_in;
    let l_out = l_in - kk + 1u;
    let n_w = co * ci * kk;
    let g0 = instance_base(bww_inst, wid.z, 1u);
    let x0 = instance_base(bww_inst, wid.z, 2u);
    if idx < n_w {
        let k = idx % kk;
        let i = (idx / kk) % ci;
        let o = idx / (kk * ci);
        var acc = 0.0;
        for (var b = 0u; b < bww_p.batch; b++) {
            let gb = g0 + (b * co + o) * l_out;
            let xb = x0 + (b * ci + i) * l_in + k;
            for (var l = 0u; l < l_out; l++) {
                acc = fma(bww_dy[gb + l], bww_x[xb + l], acc);
            }
        }
        let dw = instance_base(bww_inst, wid.z, 3u) + idx;
        if bww_p.accumulate != 0u {
            acc += bww_dw[dw];
        }
        bww_dw[dw] = acc;
    } else if idx < n_w + co && (bww_p.flags & FLAG_BIAS) != 0u {
        let o = idx - n_w;
        var acc = 0.0;
        for (var b = 0u; b < bww_p.batch; b++) {
            let gb = g0 + (b * co + o) * l_out;
            for (var l = 0u; l < l_out; l++) {
                acc += bww_dy[gb + l];
            }
        }
        let db = instance_base(bww_inst, wid.z, 4u) + o;
        if bww_p.accumulate != 0u {
            acc += bww_dbias[db];
        }
        bww_dbias[db] = acc;
    }
}
