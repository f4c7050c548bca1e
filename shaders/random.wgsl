// random: counter-based random numbers, word for word the same as src/compute/rng.rs
// (ops/random.rs `Random`, `Increment`).
//   random:    element i < len of y gets Philox4x32-10 of counter [i, counter[0], stream, 0] under
//              `key`, turned into dist 0 = normal(mean p0, std p1) (Box–Muller, cosine branch),
//              1 = uniform [p0, p1), 2 = u32 index in [0, n) (multiply-high), 3 = u32 index in
//              [0, bound[0]) (a count held on the device). y is written as raw 32-bit words (f32
//              bits or u32); one invocation per element.
//   increment: counter[0] += 1 (wrapping); one invocation.
// WGSL has no u64: the 32×32→64 products of Philox are built from 16-bit halves.
// Dispatch as in elementwise.wgsl: 2-D grid of WG-wide groups over the invocation count.

override WG: u32 = 64u;

const M0: u32 = 0xD2511F53u;
const M1: u32 = 0xCD9E8D57u;
const W0: u32 = 0x9E3779B9u;
const W1: u32 = 0xBB67AE85u;
const INV_2_24: f32 = 5.9604645e-8; // 2⁻²⁴, exact
const TAU: f32 = 6.2831855;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid.x;
}

// (high, low) words of the 64-bit product a·b.
fn mulhilo(a: u32, b: u32) -> vec2<u32> {
    let a_lo = a & 0xFFFFu;
    let a_hi = a >> 16u;
    let b_lo = b & 0xFFFFu;
    let b_hi = b >> 16u;
    let ll = a_lo * b_lo;
    let lh = a_lo * b_hi;
    let hl = a_hi * b_lo;
    let hh = a_hi * b_hi;
    let mid = (ll >> 16u) + (lh & 0xFFFFu) + (hl & 0xFFFFu);
    let hi = hh + (lh >> 16u) + (hl >> 16u) + (mid >> 16u);
    return vec2<u32>(hi, a * b);
}

fn philox4x32_10(counter: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = counter;
    var k = key;
    for (var round = 0u; round < 10u; round++) {
        if round > 0u {
            k = vec2<u32>(k.x + W0, k.y + W1);
        }
        let p0 = mulhilo(M0, c.x);
        let p1 = mulhilo(M1, c.z);
        c = vec4<u32>(p1.x ^ c.y ^ k.x, p1.y, p0.x ^ c.w ^ k.y, p0.y);
    }
    return c;
}

fn unit_f32(word: u32) -> f32 {
    return f32(word >> 8u) * INV_2_24;
}

fn normal_from_block(block: vec4<u32>) -> f32 {
    let u1 = f32((block.x >> 8u) + 1u) * INV_2_24; // (0, 1]: log never sees 0
    let u2 = unit_f32(block.y);
    return sqrt(-2.0 * log(u1)) * cos(TAU * u2);
}

struct RandomParams {
    len: u32,
    key0: u32,
    key1: u32,
    stream: u32,
    dist: u32,
    // normal: mean, std; uniform: lo, hi; index: p0 unused, n in `n`
    p0: f32,
    p1: f32,
    n: u32,
}

@group(0) @binding(0) var<uniform> rnd_p: RandomParams;
@group(0) @binding(1) var<storage, read> rnd_counter: array<u32>;
@group(0) @binding(2) var<storage, read> rnd_bound: array<u32>;
@group(0) @binding(3) var<storage, read_write> rnd_y: array<u32>;

@compute @workgroup_size(WG)
fn random(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= rnd_p.len {
        return;
    }
    let block = philox4x32_10(vec4<u32>(i, rnd_counter[0], rnd_p.stream, 0u),
                              vec2<u32>(rnd_p.key0, rnd_p.key1));
    var out: u32;
    switch rnd_p.dist {
        case 0u: { out = bitcast<u32>(rnd_p.p0 + rnd_p.p1 * normal_from_block(block)); }
        case 1u: { out = bitcast<u32>(rnd_p.p0 + (rnd_p.p1 - rnd_p.p0) * unit_f32(block.x)); }
        case 2u: { out = mulhilo(block.x, rnd_p.n).x; }
        default: { out = mulhilo(block.x, rnd_bound[0]).x; }
    }
    rnd_y[i] = out;
}

// Unused by the shader; binding 0 is bound anyway so every kernel has the same layout shape.
struct IncrementParams {
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    _pad3: u32,
}

@group(0) @binding(0) var<uniform> inc_p: IncrementParams;
@group(0) @binding(1) var<storage, read_write> inc_counter: array<u32>;
@group(0) @binding(2) var<uniform> inc_inst: Instances;

@compute @workgroup_size(1)
fn increment(@builtin(workgroup_id) wid: vec3<u32>) {
    let c = instance_base(inc_inst, wid.z, 1u);
    inc_counter[c] = inc_counter[c] + 1u;
}
