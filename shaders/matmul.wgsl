// matmul: the generic strided batched matrix product with a fused epilogue (kernel.rs `Matmul`).
//   for e < batch, m < rows, n < cols:
//   c[c_off + e·c_se + m·cols + n] (+)= act(Σ_{k<depth} a[a_off + e·a_se + m·a_sm + k·a_sk]
//                                           · b[b_off + e·b_se + k·b_sk + n·b_sn] + bias[e·cols + n])
// E = batch (ensemble members), M = rows, N = cols, K = depth. Strides express transposes and
// broadcasting (a_se = 0 feeds one a to every member). k is summed in increasing order.
// Epilogue: + bias (flag 1), store the pre-activation into `pre` (flag 2), activation `act`,
// or accumulate into c (flag 4; only with identity and no bias).
// Each invocation computes a 4×4 tile of c in registers (no shared memory: barriers and workgroup
// memory are slow on lavapipe). Dispatch (ceil(N / 4·WG_X), ceil(M / 4·WG_Y), E), each axis capped
// at 65535 groups; the loops below stride over any remainder.

struct MatmulParams {
    rows: u32,
    cols: u32,
    depth: u32,
    batch: u32,
    a_off: u32,
    a_se: u32,
    a_sm: u32,
    a_sk: u32,
    b_off: u32,
    b_se: u32,
    b_sk: u32,
    b_sn: u32,
    c_off: u32,
    c_se: u32,
    act: u32,
    flags: u32,
}

const FLAG_BIAS: u32 = 1u;
const FLAG_PRE: u32 = 2u;
const FLAG_ACCUMULATE: u32 = 4u;

@group(0) @binding(0) var<uniform> p: MatmulParams;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var<storage, read_write> pre: array<f32>;

override WG_X: u32 = 8u;
override WG_Y: u32 = 8u;

// tanh with full relative accuracy near 0 (lavapipe's builtin loses ~3 digits there): Cephes tanhf,
// a minimax polynomial below 0.625 and 1 − 2/(e^{2|x|} + 1) above; saturates to ±1 past |x| = 15.
fn tanh_f(x: f32) -> f32 {
    let z = abs(x);
    if z >= 0.625 {
        let s = exp(2.0 * min(z, 15.0));
        return sign(x) * (1.0 - 2.0 / (s + 1.0));
    }
    let s = x * x;
    return ((((-5.70498872745e-3 * s + 2.06390887954e-2) * s - 5.37397155531e-2) * s
        + 1.33314422036e-1) * s - 3.33332819422e-1) * s * x + x;
}

fn activate(act: u32, x: f32) -> f32 {
    switch act {
        case 1u: { return max(x, 0.0); }
        case 2u: { return x / (1.0 + exp(-x)); }
        case 3u: { return tanh_f(x); }
        default: { return x; }
    }
}

// Writes the 4×4 tile at (m0, n0) of member e through the epilogue, skipping the out-of-range part.
fn store_tile(e: u32, m0: u32, n0: u32, acc: array<vec4<f32>, 4>) {
    let c_base = p.c_off + e * p.c_se;
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + i;
        if m >= p.rows {
            break;
        }
        let row = acc[i];
        for (var j = 0u; j < 4u; j++) {
            let n = n0 + j;
            if n >= p.cols {
                break;
            }
            let idx = c_base + m * p.cols + n;
            var v = row[j];
            if (p.flags & FLAG_BIAS) != 0u {
                v += bias[e * p.cols + n];
            }
            if (p.flags & FLAG_PRE) != 0u {
                pre[idx] = v;
            }
            v = activate(p.act, v);
            if (p.flags & FLAG_ACCUMULATE) != 0u {
                v += c[idx];
            }
            c[idx] = v;
        }
    }
}

// One 4×4 tile with scalar loads. Rows and columns past the edge are clamped to the last valid one
// (so every load is in range) and dropped by `store_tile`.
fn tile_scalar(e: u32, m0: u32, n0: u32) {
    let a_base = p.a_off + e * p.a_se;
    let b_base = p.b_off + e * p.b_se;
    let r0 = a_base + min(m0, p.rows - 1u) * p.a_sm;
    let r1 = a_base + min(m0 + 1u, p.rows - 1u) * p.a_sm;
    let r2 = a_base + min(m0 + 2u, p.rows - 1u) * p.a_sm;
    let r3 = a_base + min(m0 + 3u, p.rows - 1u) * p.a_sm;
    let c0 = b_base + min(n0, p.cols - 1u) * p.b_sn;
    let c1 = b_base + min(n0 + 1u, p.cols - 1u) * p.b_sn;
    let c2 = b_base + min(n0 + 2u, p.cols - 1u) * p.b_sn;
    let c3 = b_base + min(n0 + 3u, p.cols - 1u) * p.b_sn;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    var ka = 0u;
    var kb = 0u;
    for (var k = 0u; k < p.depth; k++) {
        let bv = vec4<f32>(b[c0 + kb], b[c1 + kb], b[c2 + kb], b[c3 + kb]);
        acc0 = fma(vec4<f32>(a[r0 + ka]), bv, acc0);
        acc1 = fma(vec4<f32>(a[r1 + ka]), bv, acc1);
        acc2 = fma(vec4<f32>(a[r2 + ka]), bv, acc2);
        acc3 = fma(vec4<f32>(a[r3 + ka]), bv, acc3);
        ka += p.a_sk;
        kb += p.b_sk;
    }
    store_tile(e, m0, n0, array<vec4<f32>, 4>(acc0, acc1, acc2, acc3));
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn matmul(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let tiles_n = (p.cols + 4u * WG_X - 1u) / (4u * WG_X);
    let tiles_m = (p.rows + 4u * WG_Y - 1u) / (4u * WG_Y);
    for (var e = wid.z; e < p.batch; e += nwg.z) {
        for (var tm = wid.y; tm < tiles_m; tm += nwg.y) {
            for (var tn = wid.x; tn < tiles_n; tn += nwg.x) {
                let m0 = (tm * WG_Y + lid.y) * 4u;
                let n0 = (tn * WG_X + lid.x) * 4u;
                if m0 < p.rows && n0 < p.cols {
                    tile_scalar(e, m0, n0);
                }
            }
        }
    }
}
