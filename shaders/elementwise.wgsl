// elementwise: one invocation per element i < len, for ops/elementwise.rs `Unary`, `Binary`,
// `ActivationBackward` and `Fill`.
//   unary:               y[i] (+)= f(x[i]; p0, p1)
//   binary:              y[i] (+)= scale · f(a[(i / a_div) % a_len], b[(i / b_div) % b_len])
//   activation_backward: dx[i] (+)= dy[i] · act'(saved[i])  (saved = pre-activation for swish, else y)
//   fill:                y[i] = bits  (raw 32-bit words: f32 bits or u32 values)
// Dispatch (min(G, 65535), ceil(G / 65535)) workgroups with G = ceil(len / WG); the flat index is
// rebuilt from both axes so lengths above 65535·WG work.

override WG: u32 = 64u;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid.x;
}

// ---------------------------------------------------------------------------------------------
// unary
// ---------------------------------------------------------------------------------------------

struct UnaryParams {
    len: u32,
    op: u32,
    p0: f32,
    p1: f32,
    accumulate: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> unary_p: UnaryParams;
@group(0) @binding(1) var<storage, read> unary_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> unary_y: array<f32>;
@group(0) @binding(3) var<uniform> unary_inst: Instances;

fn unary_f(op: u32, x: f32, p0: f32, p1: f32) -> f32 {
    switch op {
        case 0u: { return p0 * x + p1; }
        case 1u: { return exp(x); }
        case 2u: { return log(x); }
        case 3u: { return tanh_f(x); }
        case 4u: { return max(x, 0.0); }
        case 5u: { return sigmoid(x); }
        case 6u: { return softplus(x); }
        case 7u: { return min(max(x, p0), p1); }
        case 8u: { return abs(x); }
        case 9u: { return sqrt(x); }
        case 10u: { return x * x; }
        default: { return x; }
    }
}

@compute @workgroup_size(WG)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= unary_p.len {
        return;
    }
    let x = instance_base(unary_inst, wid.z, 1u) + i;
    let y = instance_base(unary_inst, wid.z, 2u) + i;
    var v = unary_f(unary_p.op, unary_x[x], unary_p.p0, unary_p.p1);
    if unary_p.accumulate != 0u {
        v += unary_y[y];
    }
    unary_y[y] = v;
}

// ---------------------------------------------------------------------------------------------
// binary
// ---------------------------------------------------------------------------------------------

struct BinaryParams {
    len: u32,
    op: u32,
    scale: f32,
    accumulate: u32,
    a_div: u32,
    a_len: u32,
    b_div: u32,
    b_len: u32,
}

@group(0) @binding(0) var<uniform> binary_p: BinaryParams;
@group(0) @binding(1) var<storage, read> binary_a: array<f32>;
@group(0) @binding(2) var<storage, read> binary_b: array<f32>;
@group(0) @binding(3) var<storage, read_write> binary_y: array<f32>;
@group(0) @binding(4) var<uniform> binary_inst: Instances;

fn binary_f(op: u32, a: f32, b: f32) -> f32 {
    switch op {
        case 0u: { return a + b; }
        case 1u: { return a - b; }
        case 2u: { return a * b; }
        case 3u: { return a / b; }
        case 4u: { return min(a, b); }
        case 5u: { return max(a, b); }
        case 6u: { return (a - b) * (a - b); }
        case 7u: { return select(0.0, 1.0, a > b); }
        default: { return a; }
    }
}

@compute @workgroup_size(WG)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= binary_p.len {
        return;
    }
    let av = binary_a[instance_base(binary_inst, wid.z, 1u) + (i / binary_p.a_div) % binary_p.a_len];
    let bv = binary_b[instance_base(binary_inst, wid.z, 2u) + (i / binary_p.b_div) % binary_p.b_len];
    let y = instance_base(binary_inst, wid.z, 3u) + i;
    var v = binary_p.scale * binary_f(binary_p.op, av, bv);
    if binary_p.accumulate != 0u {
        v += binary_y[y];
    }
    binary_y[y] = v;
}

// ---------------------------------------------------------------------------------------------
// activation_backward
// ---------------------------------------------------------------------------------------------

struct ActivationBackwardParams {
    len: u32,
    act: u32,
    accumulate: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> actb_p: ActivationBackwardParams;
@group(0) @binding(1) var<storage, read> actb_dy: array<f32>;
@group(0) @binding(2) var<storage, read> actb_saved: array<f32>;
@group(0) @binding(3) var<storage, read_write> actb_dx: array<f32>;
@group(0) @binding(4) var<uniform> actb_inst: Instances;

fn activation_derivative(act: u32, saved: f32) -> f32 {
    switch act {
        case 1u: { return select(0.0, 1.0, saved > 0.0); }
        case 2u: {
            let s = sigmoid(saved);
            return s + saved * s * (1.0 - s);
        }
        case 3u: { return 1.0 - saved * saved; }
        default: { return 1.0; }
    }
}

@compute @workgroup_size(WG)
fn activation_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= actb_p.len {
        return;
    }
    let dy = instance_base(actb_inst, wid.z, 1u) + i;
    let saved = instance_base(actb_inst, wid.z, 2u) + i;
    let dx = instance_base(actb_inst, wid.z, 3u) + i;
    var v = actb_dy[dy] * activation_derivative(actb_p.act, actb_saved[saved]);
    if actb_p.accumulate != 0u {
        v += actb_dx[dx];
    }
    actb_dx[dx] = v;
}

// ---------------------------------------------------------------------------------------------
// fill
// ---------------------------------------------------------------------------------------------

struct FillParams {
    len: u32,
    bits: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> fill_p: FillParams;
@group(0) @binding(1) var<storage, read_write> fill_y: array<u32>;
@group(0) @binding(2) var<uniform> fill_inst: Instances;

@compute @workgroup_size(WG)
fn fill(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= fill_p.len {
        return;
    }
    fill_y[instance_base(fill_inst, wid.z, 1u) + i] = fill_p.bits;
}
