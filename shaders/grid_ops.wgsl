// Whole-grid operations on one chunk, its channels contiguous per voxel (see grid_sample.wgsl):
// trilinear resampling to a new resolution with corners aligned (PyTorch's
// interpolate(mode='trilinear', align_corners=True)), and 3x3x3 max-pooling with stride 1
// and padding 1 (padded cells never win), as used to dilate the mask caches.
#import common

const WG: u32 = 256u;

struct Params {
    src_res: vec3<u32>,
    channels: u32,
    dst_res: vec3<u32>,
    n_out: u32,   // channels * dst voxels
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

// Channel and voxel of flat index i = ((x * ny + y) * nz + z) * channels + c.
fn unflatten(i: u32, res: vec3<u32>) -> vec4<u32> {
    let c = i % P.channels;
    let v = i / P.channels;
    let z = v % res.z;
    let y = (v / res.z) % res.y;
    let x = (v / (res.z * res.y)) % res.x;
    return vec4<u32>(c, x, y, z);
}

fn src_at(c: u32, v: vec3<u32>) -> f32 {
    return src[((v.x * P.src_res.y + v.y) * P.src_res.z + v.z) * P.channels + c];
}

@compute @workgroup_size(WG)
fn resample(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= P.n_out { return; }
    let d = unflatten(i, P.dst_res);
    // Corner-aligned map of destination voxel to source coordinate; a 1-voxel axis maps to 0.
    let num = vec3<f32>(P.src_res - vec3<u32>(1u));
    let den = vec3<f32>(max(P.dst_res, vec3<u32>(2u)) - vec3<u32>(1u));
    let u = vec3<f32>(d.yzw) * num / den;
    let hi = P.src_res - vec3<u32>(1u);
    let i0 = min(vec3<u32>(floor(u)), hi);
    let i1 = min(i0 + vec3<u32>(1u), hi);
    let t = u - vec3<f32>(i0);
    var acc = 0.0;
    for (var k = 0u; k < 8u; k++) {
        let o = vec3<u32>(k & 1u, (k >> 1u) & 1u, (k >> 2u) & 1u) == vec3<u32>(1u);
        let w = select(vec3<f32>(1.0) - t, t, o);
        acc += w.x * w.y * w.z * src_at(d.x, select(i0, i1, o));
    }
    dst[i] = acc;
}

@compute @workgroup_size(WG)
fn max_pool3(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_index(gid, nwg, WG);
    if i >= P.n_out { return; }
    let d = unflatten(i, P.dst_res);
    let v = vec3<i32>(d.yzw);
    let res = vec3<i32>(P.src_res);
    var best = src_at(d.x, d.yzw);
    for (var k = 0u; k < 27u; k++) {
        let n = v + vec3<i32>(i32(k % 3u) - 1, i32((k / 3u) % 3u) - 1, i32(k / 9u) - 1);
        if all(n >= vec3<i32>(0)) && all(n < res) {
            best = max(best, src_at(d.x, vec3<u32>(n)));
        }
    }
    dst[i] = best;
}
