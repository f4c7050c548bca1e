// losses: the policy head and loss kernels (ops/losses.rs `TanhGaussian`, `TanhGaussianBackward`,
// `SoftClamp`, `SoftClampBackward`, `GaussianNll`, `GaussianNllBackward`, `GaussianLogProb`,
// `GaussianLogProbBackward`). R = rows, C = cols.
//   tanh_gaussian:          head (R, 2C) = [mean | raw log-std], noise ε (R, C); ls = clamp(raw, ls_min, ls_max),
//                           action = tanh(mean + e^ls·ε) (R, C), log_prob (R) = Σ_j [−ε²/2 − ls − ln(2π)/2
//                           − ln(1 − action² + 1e-6)], j increasing, with 1 − action² computed as
//                           sech²(u) = 4e^{−2|u|}/(1 + e^{−2|u|})² (stable where 1 − tanh² rounds to 0);
//                           one invocation per row.
//   tanh_gaussian_backward: d_head (R, 2C) from d_action (R, C) and d_log_prob (R), either optional
//                           (flags 1 and 2); one invocation per (r, j).
//   soft_clamp:             x (R, C), lo/hi (C): y = lo + softplus(hi − softplus(hi − x) − lo); one per element.
//   soft_clamp_backward:    dx (R, C), dlo/dhi (C) summed over rows in increasing order; one per column.
//   gaussian_nll:           loss[i] = (mean[i] − target[i % Tl])²·e^{−logvar[i]} + logvar[i]; one per element.
//   gaussian_nll_backward:  d_mean, d_logvar given d_loss[i % Dl]; one per element.
//   gaussian_log_prob:      mean (R, C), log_std (C), action (R, C); ls = clamp(log_std, ls_min, ls_max),
//                           log_prob (R) = Σ_j [−((a − μ)e^{−ls})²/2 − ls − ln(2π)/2], j increasing; one per row.
//   gaussian_log_prob_backward: d_mean (R, C) = g·z·e^{−ls} with z = (a − μ)e^{−ls}, one per element; then
//                           d_log_std (C) = Σ_r g_r·(z² − 1), r increasing, 0 outside (ls_min, ls_max), one per column.
// Dispatch as in elementwise.wgsl: 2-D grid of WG-wide groups over the invocation count.

override WG: u32 = 64u;

const HALF_LN_TAU: f32 = 0.9189385;
const TANH_EPS: f32 = 1e-6;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid.x;
}

// 1 − tanh²(u) = 4e^{−2|u|}/(1 + e^{−2|u|})², exact where 1 − tanh(u)² in f32 rounds to 0.
fn one_minus_tanh_squared(u: f32) -> f32 {
    let e = exp(-2.0 * abs(u));
    return 4.0 * e / ((1.0 + e) * (1.0 + e));
}

// ---------------------------------------------------------------------------------------------
// tanh_gaussian, tanh_gaussian_backward
// ---------------------------------------------------------------------------------------------

struct TanhGaussianParams {
    rows: u32,
    cols: u32,
    ls_min: f32,
    ls_max: f32,
    // backward: 1 = d_action present, 2 = d_log_prob present
    flags: u32,
    accumulate: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> tg_p: TanhGaussianParams;
@group(0) @binding(1) var<storage, read> tg_head: array<f32>;
@group(0) @binding(2) var<storage, read> tg_noise: array<f32>;
@group(0) @binding(3) var<storage, read_write> tg_action: array<f32>;
@group(0) @binding(4) var<storage, read_write> tg_log_prob: array<f32>;
@group(0) @binding(5) var<uniform> tg_inst: Instances;

@compute @workgroup_size(WG)
fn tanh_gaussian(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    let r = flat_index(wid, nwg, lid);
    if r >= tg_p.rows {
        return;
    }
    let c = tg_p.cols;
    let head = instance_base(tg_inst, wid.z, 1u) + r * 2u * c;
    let noise = instance_base(tg_inst, wid.z, 2u) + r * c;
    let action = instance_base(tg_inst, wid.z, 3u) + r * c;
    var sum = 0.0;
    for (var j = 0u; j < c; j++) {
        let mean = tg_head[head + j];
        let ls = clamp(tg_head[head + c + j], tg_p.ls_min, tg_p.ls_max);
        let eps = tg_noise[noise + j];
        let u = mean + exp(ls) * eps;
        tg_action[action + j] = tanh_f(u);
        sum += -0.5 * eps * eps - ls - HALF_LN_TAU - log(one_minus_tanh_squared(u) + TANH_EPS);
    }
    tg_log_prob[instance_base(tg_inst, wid.z, 4u) + r] = sum;
}

@group(0) @binding(0) var<uniform> tgb_p: TanhGaussianParams;
@group(0) @binding(1) var<storage, read> tgb_head: array<f32>;
@group(0) @binding(2) var<storage, read> tgb_noise: array<f32>;
@group(0) @binding(3) var<storage, read> tgb_action: array<f32>;
@group(0) @binding(4) var<storage, read> tgb_d_action: array<f32>;
@group(0) @binding(5) var<storage, read> tgb_d_log_prob: array<f32>;
@group(0) @binding(6) var<storage, read_write> tgb_d_head: array<f32>;
@group(0) @binding(7) var<uniform> tgb_inst: Instances;

@compute @workgroup_size(WG)
fn tanh_gaussian_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    let c = tgb_p.cols;
    if i >= tgb_p.rows * c {
        return;
    }
    let r = i / c;
    let j = i % c;
    let head = instance_base(tgb_inst, wid.z, 1u) + r * 2u * c;
    var g_lp = 0.0;
    if (tgb_p.flags & 2u) != 0u {
        g_lp = tgb_d_log_prob[instance_base(tgb_inst, wid.z, 5u) + r];
    }
    var g_a = 0.0;
    if (tgb_p.flags & 1u) != 0u {
        g_a = tgb_d_action[instance_base(tgb_inst, wid.z, 4u) + i];
    }
    let raw = tgb_head[head + c + j];
    let ls = clamp(raw, tgb_p.ls_min, tgb_p.ls_max);
    let eps = tgb_noise[instance_base(tgb_inst, wid.z, 2u) + i];
    let t = tgb_action[instance_base(tgb_inst, wid.z, 3u) + i];
    let one_minus = one_minus_tanh_squared(tgb_head[head + j] + exp(ls) * eps);
    // d/du of −ln(1 − tanh²u + ε) = 2t(1 − t²)/(1 − t² + ε)
    let du = g_a * one_minus + g_lp * 2.0 * t * one_minus / (one_minus + TANH_EPS);
    var dls = 0.0;
    if raw > tgb_p.ls_min && raw < tgb_p.ls_max {
        dls = du * eps * exp(ls) - g_lp;
    }
    let im = instance_base(tgb_inst, wid.z, 6u) + r * 2u * c + j;
    let is = im + c;
    if tgb_p.accumulate != 0u {
        tgb_d_head[im] += du;
        tgb_d_head[is] += dls;
    } else {
        tgb_d_head[im] = du;
        tgb_d_head[is] = dls;
    }
}

// ---------------------------------------------------------------------------------------------
// soft_clamp, soft_clamp_backward
// ---------------------------------------------------------------------------------------------

struct SoftClampParams {
    rows: u32,
    cols: u32,
    accumulate: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> sc_p: SoftClampParams;
@group(0) @binding(1) var<storage, read> sc_x: array<f32>;
@group(0) @binding(2) var<storage, read> sc_lo: array<f32>;
@group(0) @binding(3) var<storage, read> sc_hi: array<f32>;
@group(0) @binding(4) var<storage, read_write> sc_y: array<f32>;
@group(0) @binding(5) var<uniform> sc_inst: Instances;

@compute @workgroup_size(WG)
fn soft_clamp(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let x_at = instance_base(sc_inst, wid.z, 1u);
    let lo_at = instance_base(sc_inst, wid.z, 2u);
    let hi_at = instance_base(sc_inst, wid.z, 3u);
    let y_at = instance_base(sc_inst, wid.z, 4u);
    let i = flat_index(wid, nwg, lid);
    if i >= sc_p.rows * sc_p.cols {
        return;
    }
    let lo = sc_lo[lo_at + i % sc_p.cols];
    let hi = sc_hi[hi_at + i % sc_p.cols];
    let t = hi - softplus(hi - sc_x[x_at + i]);
    sc_y[y_at + i] = lo + softplus(t - lo);
}

@group(0) @binding(0) var<uniform> scb_p: SoftClampParams;
@group(0) @binding(1) var<storage, read> scb_x: array<f32>;
@group(0) @binding(2) var<storage, read> scb_lo: array<f32>;
@group(0) @binding(3) var<storage, read> scb_hi: array<f32>;
@group(0) @binding(4) var<storage, read> scb_dy: array<f32>;
@group(0) @binding(5) var<storage, read_write> scb_dx: array<f32>;
@group(0) @binding(6) var<storage, read_write> scb_dlo: array<f32>;
@group(0) @binding(7) var<storage, read_write> scb_dhi: array<f32>;
@group(0) @binding(8) var<uniform> scb_inst: Instances;

@compute @workgroup_size(WG)
fn soft_clamp_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_id) lid: vec3<u32>) {
    let x_at = instance_base(scb_inst, wid.z, 1u);
    let lo_at = instance_base(scb_inst, wid.z, 2u);
    let hi_at = instance_base(scb_inst, wid.z, 3u);
    let dy_at = instance_base(scb_inst, wid.z, 4u);
    let dx_at = instance_base(scb_inst, wid.z, 5u);
    let dlo_at = instance_base(scb_inst, wid.z, 6u);
    let dhi_at = instance_base(scb_inst, wid.z, 7u);
    let j = flat_index(wid, nwg, lid);
    let c = scb_p.cols;
    if j >= c {
        return;
    }
    let lo = scb_lo[lo_at + j];
    let hi = scb_hi[hi_at + j];
    var sum_lo = 0.0;
    var sum_hi = 0.0;
    for (var r = 0u; r < scb_p.rows; r++) {
        let i = r * c + j;
        let dy = scb_dy[dy_at + i];
        let t = hi - softplus(hi - scb_x[x_at + i]);
        let s_outer = sigmoid(t - lo);
        let s_inner = sigmoid(hi - scb_x[x_at + i]);
        let dt = dy * s_outer;
        var dx = dt * s_inner;
        if scb_p.accumulate != 0u {
            dx += scb_dx[dx_at + i];
        }
        scb_dx[dx_at + i] = dx;
        sum_lo += dy * (1.0 - s_outer);
        sum_hi += dt * (1.0 - s_inner);
    }
    if scb_p.accumulate != 0u {
        sum_lo += scb_dlo[dlo_at + j];
        sum_hi += scb_dhi[dhi_at + j];
    }
    scb_dlo[dlo_at + j] = sum_lo;
    scb_dhi[dhi_at + j] = sum_hi;
}

// ---------------------------------------------------------------------------------------------
// gaussian_nll, gaussian_nll_backward
// ---------------------------------------------------------------------------------------------

struct NllParams {
    len: u32,
    target_len: u32,
    d_loss_len: u32,
    accumulate: u32,
}

@group(0) @binding(0) var<uniform> nll_p: NllParams;
@group(0) @binding(1) var<storage, read> nll_mean: array<f32>;
@group(0) @binding(2) var<storage, read> nll_logvar: array<f32>;
@group(0) @binding(3) var<storage, read> nll_target: array<f32>;
@group(0) @binding(4) var<storage, read_write> nll_loss: array<f32>;
@group(0) @binding(5) var<uniform> nll_inst: Instances;

@compute @workgroup_size(WG)
fn gaussian_nll(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let mean_at = instance_base(nll_inst, wid.z, 1u);
    let logvar_at = instance_base(nll_inst, wid.z, 2u);
    let target_at = instance_base(nll_inst, wid.z, 3u);
    let loss_at = instance_base(nll_inst, wid.z, 4u);
    let i = flat_index(wid, nwg, lid);
    if i >= nll_p.len {
        return;
    }
    let diff = nll_mean[mean_at + i] - nll_target[target_at + i % nll_p.target_len];
    let lv = nll_logvar[logvar_at + i];
    nll_loss[loss_at + i] = diff * diff * exp(-lv) + lv;
}

@group(0) @binding(0) var<uniform> nllb_p: NllParams;
@group(0) @binding(1) var<storage, read> nllb_mean: array<f32>;
@group(0) @binding(2) var<storage, read> nllb_logvar: array<f32>;
@group(0) @binding(3) var<storage, read> nllb_target: array<f32>;
@group(0) @binding(4) var<storage, read> nllb_d_loss: array<f32>;
@group(0) @binding(5) var<storage, read_write> nllb_d_mean: array<f32>;
@group(0) @binding(6) var<storage, read_write> nllb_d_logvar: array<f32>;
@group(0) @binding(7) var<uniform> nllb_inst: Instances;

@compute @workgroup_size(WG)
fn gaussian_nll_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_id) lid: vec3<u32>) {
    let mean_at = instance_base(nllb_inst, wid.z, 1u);
    let logvar_at = instance_base(nllb_inst, wid.z, 2u);
    let target_at = instance_base(nllb_inst, wid.z, 3u);
    let d_loss_at = instance_base(nllb_inst, wid.z, 4u);
    let d_mean_at = instance_base(nllb_inst, wid.z, 5u);
    let d_logvar_at = instance_base(nllb_inst, wid.z, 6u);
    let i = flat_index(wid, nwg, lid);
    if i >= nllb_p.len {
        return;
    }
    let diff = nllb_mean[mean_at + i] - nllb_target[target_at + i % nllb_p.target_len];
    let inv_var = exp(-nllb_logvar[logvar_at + i]);
    let up = nllb_d_loss[d_loss_at + i % nllb_p.d_loss_len];
    var dm = 2.0 * diff * inv_var * up;
    var dlv = (1.0 - diff * diff * inv_var) * up;
    if nllb_p.accumulate != 0u {
        dm += nllb_d_mean[d_mean_at + i];
        dlv += nllb_d_logvar[d_logvar_at + i];
    }
    nllb_d_mean[d_mean_at + i] = dm;
    nllb_d_logvar[d_logvar_at + i] = dlv;
}

// ---------------------------------------------------------------------------------------------
// gaussian_log_prob, gaussian_log_prob_backward (params: TanhGaussianParams)
// ---------------------------------------------------------------------------------------------

@group(0) @binding(0) var<uniform> glp_p: TanhGaussianParams;
@group(0) @binding(1) var<storage, read> glp_mean: array<f32>;
@group(0) @binding(2) var<storage, read> glp_log_std: array<f32>;
@group(0) @binding(3) var<storage, read> glp_action: array<f32>;
@group(0) @binding(4) var<storage, read_write> glp_log_prob: array<f32>;
@group(0) @binding(5) var<uniform> glp_inst: Instances;

@compute @workgroup_size(WG)
fn gaussian_log_prob(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_id) lid: vec3<u32>) {
    let mean_at = instance_base(glp_inst, wid.z, 1u);
    let log_std_at = instance_base(glp_inst, wid.z, 2u);
    let action_at = instance_base(glp_inst, wid.z, 3u);
    let log_prob_at = instance_base(glp_inst, wid.z, 4u);
    let r = flat_index(wid, nwg, lid);
    if r >= glp_p.rows {
        return;
    }
    let c = glp_p.cols;
    var sum = 0.0;
    for (var j = 0u; j < c; j++) {
        let l = clamp(glp_log_std[log_std_at + j], glp_p.ls_min, glp_p.ls_max);
        let z = (glp_action[action_at + r * c + j] - glp_mean[mean_at + r * c + j]) * exp(-l);
        sum += -0.5 * z * z - l - HALF_LN_TAU;
    }
    glp_log_prob[log_prob_at + r] = sum;
}

@group(0) @binding(0) var<uniform> glpb_p: TanhGaussianParams;
@group(0) @binding(1) var<storage, read> glpb_mean: array<f32>;
@group(0) @binding(2) var<storage, read> glpb_log_std: array<f32>;
@group(0) @binding(3) var<storage, read> glpb_action: array<f32>;
@group(0) @binding(4) var<storage, read> glpb_d_log_prob: array<f32>;
@group(0) @binding(5) var<storage, read_write> glpb_d_mean: array<f32>;
@group(0) @binding(6) var<storage, read_write> glpb_d_log_std: array<f32>;
@group(0) @binding(7) var<uniform> glpb_inst: Instances;

@compute @workgroup_size(WG)
fn gaussian_log_prob_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                              @builtin(local_invocation_id) lid: vec3<u32>) {
    let mean_at = instance_base(glpb_inst, wid.z, 1u);
    let log_std_at = instance_base(glpb_inst, wid.z, 2u);
    let action_at = instance_base(glpb_inst, wid.z, 3u);
    let d_log_prob_at = instance_base(glpb_inst, wid.z, 4u);
    let d_mean_at = instance_base(glpb_inst, wid.z, 5u);
    let d_log_std_at = instance_base(glpb_inst, wid.z, 6u);
    let i = flat_index(wid, nwg, lid);
    let c = glpb_p.cols;
    let n = glpb_p.rows * c;
    if i < n {
        let j = i % c;
        let inv_std = exp(-clamp(glpb_log_std[log_std_at + j], glpb_p.ls_min, glpb_p.ls_max));
        let z = (glpb_action[action_at + i] - glpb_mean[mean_at + i]) * inv_std;
        var dm = glpb_d_log_prob[d_log_prob_at + i / c] * z * inv_std;
        if glpb_p.accumulate != 0u {
            dm += glpb_d_mean[d_mean_at + i];
        }
        glpb_d_mean[d_mean_at + i] = dm;
        return;
    }
    if i >= n + c {
        return;
    }
    let j = i - n;
    let raw = glpb_log_std[log_std_at + j];
    let inv_std = exp(-clamp(raw, glpb_p.ls_min, glpb_p.ls_max));
    var sum = 0.0;
    for (var r = 0u; r < glpb_p.rows; r++) {
        let z = (glpb_action[action_at + r * c + j] - glpb_mean[mean_at + r * c + j]) * inv_std;
        sum += glpb_d_log_prob[d_log_prob_at + r] * (z * z - 1.0);
    }
    var dls = select(0.0, sum, raw > glpb_p.ls_min && raw < glpb_p.ls_max);
    if glpb_p.accumulate != 0u {
        dls += glpb_d_log_std[d_log_std_at + j];
    }
    glpb_d_log_std[d_log_std_at + j] = dls;
}
