// matmul: the generic strided batched matrix product with a fused epilogue (ops/matmul.rs `Matmul`).
//   for e < batch, m < rows, n < cols:
//   c[c_off + e·c_se + m·cols + n] (+)= act(Σ_{k<depth} a[a_off + e·a_se + m·a_sm + k·a_sk]
//                                           · b[b_off + e·b_se + k·b_sk + n·b_sn] + bias[e·cols + n])
// E = batch (ensemble members), M = rows, N = cols, K = depth. Strides express transposes and
// broadcasting (a_se = 0 feeds one a to every member). k is summed in increasing order.
// Epilogue: + bias (flag 1), store the pre-activation into `pre` (flag 2), activation `act`,
// or accumulate into c (flag 4; only with identity and no bias).
// Each invocation computes a 4×4 tile of c in registers (no shared memory: barriers and workgroup
// memory are slow on lavapipe). Dispatch (ceil(N / 4·WG_X), ceil(M / 4·WG_Y), E·copies), each axis
// capped at 65535 groups; the loops below stride over any remainder.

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
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var<storage, read_write> pre: array<f32>;
@group(0) @binding(6) var<uniform> inst: Instances;

override WG_X: u32 = 8u;
override WG_Y: u32 = 8u;

// Writes the 4×4 tile at (m0, n0) of member e of copy z through the epilogue, skipping the
// out-of-range part.
fn store_tile(z: u32, e: u32, m0: u32, n0: u32, acc: array<vec4<f32>, 4>) {
    let c_base = p.c_off + e * p.c_se;
    let c_copy = instance_base(inst, z, 4u);
    let bias_copy = instance_base(inst, z, 3u);
    let pre_copy = instance_base(inst, z, 5u);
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
                v += bias[bias_copy + e * p.cols + n];
            }
            if (p.flags & FLAG_PRE) != 0u {
                pre[pre_copy + idx] = v;
            }
            v = activate(p.act, v);
            if (p.flags & FLAG_ACCUMULATE) != 0u {
                v += c[c_copy + idx];
            }
            c[c_copy + idx] = v;
        }
    }
}

// a and b are bound as vec4 arrays (buffers are padded to 16 bytes) because lavapipe's cost is per
// load instruction, not per component: a vec4 load costs about what a scalar one does. Element
// i of a is a[i >> 2][i & 3]. How the 4×4 blocks of a and b are read is specialised per pipeline:
//   A_MODE 0: any strides, 16 element loads per block; 1: a_sk = 1, a row of 4 k is one vec4
//   (needs a_off, a_se, a_sm multiples of 4); 2: a_sm = 1, a column of 4 rows is one vec4
//   (needs a_off, a_se, a_sk multiples of 4).
//   B_MODE 0: any strides; 1: b_sn = 1, a row of 4 columns is one vec4 (needs b_off, b_se, b_sk
//   multiples of 4); 2: b_sk = 1, a column of 4 k is one vec4 (needs b_off, b_se, b_sn multiples of 4).
// Out-of-range rows and columns of an edge tile are clamped (mode 0, 1) or read from the padded
// tail of the vec4 that holds the last valid element (mode 2), and dropped by `store_tile`.
override A_MODE: u32 = 0u;
override B_MODE: u32 = 0u;

fn a_at(i: u32) -> f32 {
    return a[i >> 2u][i & 3u];
}

fn b_at(i: u32) -> f32 {
    return b[i >> 2u][i & 3u];
}

// blk[i][kk] = a(m0 + i, k + kk) for k a multiple of 4, k + 3 < depth. r = flat row starts, clamped.
fn a_block(a_base: u32, m0: u32, r: vec4<u32>, k: u32) -> array<vec4<f32>, 4> {
    var blk: array<vec4<f32>, 4>;
    if A_MODE == 1u {
        for (var i = 0u; i < 4u; i++) {
            blk[i] = a[(r[i] + k) >> 2u];
        }
    } else if A_MODE == 2u {
        let c0 = a[(a_base + m0 + k * p.a_sk) >> 2u];
        let c1 = a[(a_base + m0 + (k + 1u) * p.a_sk) >> 2u];
        let c2 = a[(a_base + m0 + (k + 2u) * p.a_sk) >> 2u];
        let c3 = a[(a_base + m0 + (k + 3u) * p.a_sk) >> 2u];
        for (var i = 0u; i < 4u; i++) {
            blk[i] = vec4<f32>(c0[i], c1[i], c2[i], c3[i]);
        }
    } else {
        for (var i = 0u; i < 4u; i++) {
            blk[i] = vec4<f32>(a_at(r[i] + k * p.a_sk), a_at(r[i] + (k + 1u) * p.a_sk),
                               a_at(r[i] + (k + 2u) * p.a_sk), a_at(r[i] + (k + 3u) * p.a_sk));
        }
    }
    return blk;
}

// blk[kk][j] = b(k + kk, n0 + j). c = flat column starts, clamped.
fn b_block(b_base: u32, n0: u32, c: vec4<u32>, k: u32) -> array<vec4<f32>, 4> {
    var blk: array<vec4<f32>, 4>;
    if B_MODE == 1u {
        for (var kk = 0u; kk < 4u; kk++) {
            blk[kk] = b[(b_base + (k + kk) * p.b_sk + n0) >> 2u];
        }
    } else if B_MODE == 2u {
        let r0 = b[(c[0] + k) >> 2u];
        let r1 = b[(c[1] + k) >> 2u];
        let r2 = b[(c[2] + k) >> 2u];
        let r3 = b[(c[3] + k) >> 2u];
        for (var kk = 0u; kk < 4u; kk++) {
            blk[kk] = vec4<f32>(r0[kk], r1[kk], r2[kk], r3[kk]);
        }
    } else {
        for (var kk = 0u; kk < 4u; kk++) {
            let o = (k + kk) * p.b_sk;
            blk[kk] = vec4<f32>(b_at(c[0] + o), b_at(c[1] + o), b_at(c[2] + o), b_at(c[3] + o));
        }
    }
    return blk;
}

fn tile(z: u32, e: u32, m0: u32, n0: u32) {
    let a_base = instance_base(inst, z, 1u) + p.a_off + e * p.a_se;
    let b_base = instance_base(inst, z, 2u) + p.b_off + e * p.b_se;
    let last_m = p.rows - 1u;
    let last_n = p.cols - 1u;
    let r = vec4<u32>(a_base) + min(vec4<u32>(m0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(last_m)) * p.a_sm;
    let c = vec4<u32>(b_base) + min(vec4<u32>(n0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(last_n)) * p.b_sn;
    var acc: array<vec4<f32>, 4>;
    let k4 = p.depth & ~3u;
    for (var k = 0u; k < k4; k += 4u) {
        let ab = a_block(a_base, m0, r, k);
        let bb = b_block(b_base, n0, c, k);
        for (var kk = 0u; kk < 4u; kk++) {
            for (var i = 0u; i < 4u; i++) {
                acc[i] = fma(vec4<f32>(ab[i][kk]), bb[kk], acc[i]);
            }
        }
    }
    for (var k = k4; k < p.depth; k++) {
        let o = k * p.b_sk;
        let bv = vec4<f32>(b_at(c[0] + o), b_at(c[1] + o), b_at(c[2] + o), b_at(c[3] + o));
        for (var i = 0u; i < 4u; i++) {
            acc[i] = fma(vec4<f32>(a_at(r[i] + k * p.a_sk)), bv, acc[i]);
        }
    }
    store_tile(z, e, m0, n0, acc);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn matmul(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let tiles_n = (p.cols + 4u * WG_X - 1u) / (4u * WG_X);
    let tiles_m = (p.rows + 4u * WG_Y - 1u) / (4u * WG_Y);
    // Axis z runs over member e of copy z' as e' = z'·batch + e.
    for (var ez = wid.z; ez < p.batch * inst.count; ez += nwg.z) {
        let z = ez / p.batch;
        let e = ez % p.batch;
        for (var tm = wid.y; tm < tiles_m; tm += nwg.y) {
            for (var tn = wid.x; tn < tiles_n; tn += nwg.x) {
                let m0 = (tm * WG_Y + lid.y) * 4u;
                let n0 = (tn * WG_X + lid.x) * 4u;
                if m0 < p.rows && n0 < p.cols {
                    tile(z, e, m0, n0);
                }
            }
        }
    }
}
