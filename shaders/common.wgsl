// common: math shared by every kernel file; the shader registry (src/compute/shaders.rs) prepends
// this file to each of them (WGSL has no include). Only functions, structs and the one override
// `COPIES` here: no bindings.
// Activation codes (kernel.rs `Activation::code`): 0 identity, 1 relu, 2 swish, 3 tanh.

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// ln(1 + y) without losing the small-y digits (WGSL has no log1p).
fn log1p(y: f32) -> f32 {
    let u = 1.0 + y;
    if u == 1.0 {
        return y;
    }
    return log(u) * (y / (u - 1.0));
}

fn softplus(x: f32) -> f32 {
    return max(x, 0.0) + log1p(exp(-abs(x)));
}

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

// A dispatch over several seeds' copies of its tensors (src/compute/shared.rs): grid axis z is the
// copy (matmul folds it into its member axis), and storage binding b (1, 2, …) of copy z starts at
// word z · stride(b). A plain dispatch has count 1 and zero strides. Entries that take it bind it
// right after their outputs. The pipelines of plain dispatches have `COPIES` false, so the offsets
// compile away (lavapipe pays for every uniform load).
struct Instances {
    count: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    strides: array<vec4<u32>, 4>,
}

override COPIES: bool = false;

// The first word of storage binding `binding` in copy z.
fn instance_base(inst: Instances, z: u32, binding: u32) -> u32 {
    if !COPIES {
        return 0u;
    }
    let k = binding - 1u;
    return z * inst.strides[k / 4u][k % 4u];
}
