// optim: in-place parameter updates (ops/optim.rs `Adam`, `Polyak`); one invocation per element i < len.
//   adam:   t = step[0] (u32, ≥ 1); m = β1·m + (1−β1)·grad; v = β2·v + (1−β2)·grad²;
//           param −= lr·(m / (1 − β1ᵗ)) / (√(v / (1 − β2ᵗ)) + ε). βᵗ by repeated squaring, the same
//           as Rust's f32::powi (compiler-rt __powisf2), so both backends agree. With cosine_steps T > 0
//           the rate is lr·(1 + cos(π·(t − 1)/T))/2 (torch CosineAnnealingLR, η_min 0).
//   polyak: target = (1 − τ)·target + τ·source.
// Dispatch as in elementwise.wgsl: 2-D grid of WG-wide groups over the invocation count.

override WG: u32 = 64u;

const PI: f32 = 3.14159265358979;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid.x;
}

// a^b for b ≥ 0, multiplication order of compiler-rt's __powisf2.
fn powi(base: f32, exponent: u32) -> f32 {
    var a = base;
    var b = exponent;
    var r = 1.0;
    loop {
        if (b & 1u) != 0u {
            r *= a;
        }
        b = b / 2u;
        if b == 0u {
            break;
        }
        a *= a;
    }
    return r;
}

struct AdamParams {
    len: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    cosine_steps: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> adam_p: AdamParams;
@group(0) @binding(1) var<storage, read> adam_grad: array<f32>;
@group(0) @binding(2) var<storage, read> adam_step: array<u32>;
@group(0) @binding(3) var<storage, read_write> adam_param: array<f32>;
@group(0) @binding(4) var<storage, read_write> adam_m: array<f32>;
@group(0) @binding(5) var<storage, read_write> adam_v: array<f32>;
@group(0) @binding(6) var<uniform> adam_inst: Instances;

@compute @workgroup_size(WG)
fn adam(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= adam_p.len {
        return;
    }
    let t = adam_step[instance_base(adam_inst, wid.z, 2u)];
    let b1 = adam_p.beta1;
    let b2 = adam_p.beta2;
    let bc1 = 1.0 - powi(b1, t);
    let bc2 = 1.0 - powi(b2, t);
    var lr = adam_p.lr;
    if adam_p.cosine_steps > 0u {
        let phase = PI * f32(max(t, 1u) - 1u) / f32(adam_p.cosine_steps);
        lr = adam_p.lr * 0.5 * (1.0 + cos(phase));
    }
    let gi = instance_base(adam_inst, wid.z, 1u) + i;
    let pi = instance_base(adam_inst, wid.z, 3u) + i;
    let mi = instance_base(adam_inst, wid.z, 4u) + i;
    let vi = instance_base(adam_inst, wid.z, 5u) + i;
    let g = adam_grad[gi];
    let m = b1 * adam_m[mi] + (1.0 - b1) * g;
    let v = b2 * adam_v[vi] + (1.0 - b2) * g * g;
    adam_m[mi] = m;
    adam_v[vi] = v;
    adam_param[pi] = adam_param[pi] - lr * (m / bc1) / (sqrt(v / bc2) + adam_p.eps);
}

struct PolyakParams {
    len: u32,
    tau: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> polyak_p: PolyakParams;
@group(0) @binding(1) var<storage, read> polyak_source: array<f32>;
@group(0) @binding(2) var<storage, read_write> polyak_target: array<f32>;
@group(0) @binding(3) var<uniform> polyak_inst: Instances;

@compute @workgroup_size(WG)
fn polyak(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= polyak_p.len {
        return;
    }
    let s = instance_base(polyak_inst, wid.z, 1u) + i;
    let t = instance_base(polyak_inst, wid.z, 2u) + i;
    polyak_target[t] = (1.0 - polyak_p.tau) * polyak_target[t] + polyak_p.tau * polyak_source[s];
}
