// Total variation of a grid as the deformation loss d_tv defines it (NDVG's reference):
//   L = (1/3) * sum over axes a of mean |v[i+1] - 2 v[i] + v[i-1]| along a,
// each mean over all channels and all stencil centres that have both neighbours on that axis.
// `add_grad` adds weight * dL/dv to a gradient buffer by gathering the (at most 9) stencils
// a voxel belongs to, so it needs no atomics. `value` writes per-workgroup partial sums of
// weight * |d| / count, which the host (or a later reduction) adds up.
#import common

const WG: u32 = 256u;

struct Params {
    res: vec3<u32>,
    n: u32,            // channels * voxels in this chunk
    // 1 / (3 * number of stencils along each axis over ALL channels of the grid), times the loss weight
    coef: vec3<f32>,
    channels: u32,     // channels in this chunk
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> grid: array<f32>;
@group(0) @binding(2) var<storage, read_write> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> partial_sums: array<f32>;

var<workgroup> scratch: array<f32, WG>;

// A chunk keeps each voxel's channels together (see grid_sample.wgsl): flat index
// ((x * ny + y) * nz + z) * channels + c, so a step along an axis skips whole voxels.
fn stride_of(axis: u32) -> u32 {
    switch axis {
        case 0u: { return P.res.y * P.res.z * P.channels; }
        case 1u: { return P.res.z * P.channels; }
        default: { return P.channels; }
    }
}

fn coord_of(i: u32, axis: u32) -> u32 {
    let v = i / P.channels;
    switch axis {
        case 0u: { return (v / (P.res.y * P.res.z)) % P.res.x; }
        case 1u: { return (v / P.res.z) % P.res.y; }
        default: { return v % P.res.z; }
    }
}

fn sign0(x: f32) -> f32 {
    return select(select(0.0, -1.0, x < 0.0), 1.0, x > 0.0);
}

// Second difference centred at flat index i along axis (caller checks the centre is interior).
fn second_diff(i: u32, s: u32) -> f32 {
    return grid[i + s] - 2.0 * grid[i] + grid[i - s];
}

@compute @workgroup_size(WG)
fn add_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= P.n { return; }
    var g = 0.0;
    for (var axis = 0u; axis < 3u; axis++) {
        let s = stride_of(axis);
        let x = coord_of(i, axis);
        let len = P.res[axis];
        // Stencil centred one before, at, and one after this voxel: coefficients +1, -2, +1.
        if x >= 2u { g += sign0(second_diff(i - s, s)) * P.coef[axis]; }
        if x >= 1u && x + 1u < len { g -= 2.0 * sign0(second_diff(i, s)) * P.coef[axis]; }
        if x + 2u < len { g += sign0(second_diff(i + s, s)) * P.coef[axis]; }
    }
    grad[i] += g;
}

@compute @workgroup_size(WG)
fn value(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) lid: u32,
         @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    var acc = 0.0;
    if i < P.n {
        for (var axis = 0u; axis < 3u; axis++) {
            let x = coord_of(i, axis);
            if x >= 1u && x + 1u < P.res[axis] {
                acc += abs(second_diff(i, stride_of(axis))) * P.coef[axis];
            }
        }
    }
    scratch[lid] = acc;
    workgroupBarrier();
    for (var step = WG / 2u; step > 0u; step >>= 1u) {
        if lid < step { scratch[lid] += scratch[lid + step]; }
        workgroupBarrier();
    }
    if lid == 0u { partial_sums[wid.x + wid.y * nwg.x] = scratch[0]; }
}
