// copy: data movement (ops/copy.rs `CopyColumns`, `GatherRows`). R = rows.
//   copy_columns: y[r·y_stride + y_off + j] (+)= x[r·x_stride + x_off + j] for r < R, j < width
//                 (column blocks: concat, split and their gradients); one invocation per (r, j).
//   gather_rows:  y[r, j] = x[index[r], j] for r < R, j < cols; index u32, an index ≥ x_rows gives 0;
//                 one invocation per (r, j).
// Dispatch as in elementwise.wgsl: 2-D grid of WG-wide groups over the invocation count.

override WG: u32 = 64u;

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * WG + lid.x;
}

struct CopyColumnsParams {
    rows: u32,
    width: u32,
    x_stride: u32,
    x_off: u32,
    y_stride: u32,
    y_off: u32,
    accumulate: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> cc_p: CopyColumnsParams;
@group(0) @binding(1) var<storage, read> cc_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> cc_y: array<f32>;
@group(0) @binding(3) var<uniform> cc_inst: Instances;

@compute @workgroup_size(WG)
fn copy_columns(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= cc_p.rows * cc_p.width {
        return;
    }
    let r = i / cc_p.width;
    let j = i % cc_p.width;
    var v = cc_x[instance_base(cc_inst, wid.z, 1u) + r * cc_p.x_stride + cc_p.x_off + j];
    let dst = instance_base(cc_inst, wid.z, 2u) + r * cc_p.y_stride + cc_p.y_off + j;
    if cc_p.accumulate != 0u {
        v += cc_y[dst];
    }
    cc_y[dst] = v;
}

struct GatherRowsParams {
    rows: u32,
    cols: u32,
    x_rows: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> gr_p: GatherRowsParams;
@group(0) @binding(1) var<storage, read> gr_x: array<f32>;
@group(0) @binding(2) var<storage, read> gr_index: array<u32>;
@group(0) @binding(3) var<storage, read_write> gr_y: array<f32>;
@group(0) @binding(4) var<uniform> gr_inst: Instances;

@compute @workgroup_size(WG)
fn gather_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_index(wid, nwg, lid);
    if i >= gr_p.rows * gr_p.cols {
        return;
    }
    let r = i / gr_p.cols;
    let j = i % gr_p.cols;
    let src = gr_index[instance_base(gr_inst, wid.z, 2u) + r];
    var v = 0.0;
    if src < gr_p.x_rows {
        v = gr_x[instance_base(gr_inst, wid.z, 1u) + src * gr_p.cols + j];
    }
    gr_y[instance_base(gr_inst, wid.z, 3u) + i] = v;
}
