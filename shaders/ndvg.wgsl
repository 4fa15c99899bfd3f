// NDVG's per-sample glue between the generic kernels, forward and backward side by side.
//
// Layouts: geom [n][4] = (x, y, z, distance) from rays.wgsl; deform [n][4] = the
// deformation MLP's output (dx, occlusion logit); warped [n][3] = x' = x + dx; comp
// [n][6] = the compositor's input (density, w_occ, rgb, distance); comp_grad [n][5] its
// gradient (density, w_occ, rgb).
#import common
#import occupancy

const WG: u32 = 64u;

struct Params {
    n: u32,           // samples
    occlusion: u32,   // warp kernels: 1 where w_occ = sigmoid(logit), 0 where it is 1
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> geom: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> sample_ray: array<u32>;
@group(0) @binding(3) var<storage, read> ray_time: array<f32>;
@group(0) @binding(4) var<storage, read_write> sample_time: array<f32>;
@group(0) @binding(5) var<storage, read> deform: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> warped: array<f32>;
@group(0) @binding(7) var<storage, read_write> comp: array<f32>;
@group(0) @binding(8) var<storage, read> comp_grad: array<f32>;
@group(0) @binding(9) var<storage, read> grad_warped: array<f32>;
@group(0) @binding(10) var<storage, read_write> grad_deform: array<vec4<f32>>;
@group(0) @binding(11) var<storage, read_write> grad_color_raw: array<f32>;
@group(0) @binding(16) var<storage, read> sample_time_in: array<f32>;

fn sigmoid(x: f32) -> f32 {
    let e = exp(-abs(x));
    return select(e / (1.0 + e), 1.0 / (1.0 + e), x >= 0.0);
}

// Each sample's time is its ray's time.
@compute @workgroup_size(WG)
fn gather_time(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    sample_time[s] = ray_time[sample_ray[s]];
}

// x' = x + dx (dx forced to 0 at the canonical time t == 0); w_occ = sigmoid(logit), or 1
// with the occlusion weights off (the logit is then unused); the distance column of the
// compositor input.
@compute @workgroup_size(WG)
fn warp_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    let g = geom[s];
    let d = deform[s];
    let dx = select(d.xyz, vec3<f32>(0.0), sample_time_in[s] == 0.0);
    let x = g.xyz + dx;
    warped[3u * s] = x.x;
    warped[3u * s + 1u] = x.y;
    warped[3u * s + 2u] = x.z;
    comp[SAMPLE_IN * s + 1u] = select(1.0, sigmoid(d.w), P.occlusion != 0u);
    comp[SAMPLE_IN * s + 5u] = g.w;
}

// A model without a deformation module (a static scene), or rendered in canonical space:
// x' = x, w_occ = 1; the distance column of the compositor input.
@compute @workgroup_size(WG)
fn identity_warp(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    let g = geom[s];
    warped[3u * s] = g.x;
    warped[3u * s + 1u] = g.y;
    warped[3u * s + 2u] = g.z;
    comp[SAMPLE_IN * s + 1u] = 1.0;
    comp[SAMPLE_IN * s + 5u] = g.w;
}

@compute @workgroup_size(WG)
fn warp_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    let occ = sigmoid(deform[s].w);
    let gx = vec3<f32>(grad_warped[3u * s], grad_warped[3u * s + 1u], grad_warped[3u * s + 2u]);
    let gdx = select(gx, vec3<f32>(0.0), sample_time_in[s] == 0.0);
    let gocc = select(0.0, comp_grad[SAMPLE_GRAD * s + 1u] * occ * (1.0 - occ), P.occlusion != 0u);
    grad_deform[s] = vec4<f32>(gdx, gocc);
}

// Colour columns of the compositor input hold the raw colour grid values; squash them.
@compute @workgroup_size(WG)
fn color_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    for (var c = 2u; c < 5u; c++) { comp[SAMPLE_IN * s + c] = sigmoid(comp[SAMPLE_IN * s + c]); }
}

@compute @workgroup_size(WG)
fn color_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    for (var c = 0u; c < 3u; c++) {
        let v = comp[SAMPLE_IN * s + 2u + c];
        grad_color_raw[3u * s + c] = comp_grad[SAMPLE_GRAD * s + 2u + c] * v * (1.0 - v);
    }
}

// Unit viewing direction of each sample, from its ray (rays.wgsl's 12-float records).
@group(0) @binding(21) var<storage, read> rays: array<f32>;
@group(0) @binding(22) var<storage, read_write> view_dir: array<f32>;

@compute @workgroup_size(WG)
fn view_dirs(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    let r = RAY_FLOATS * sample_ray[s];
    let d = normalize(vec3<f32>(rays[r + 4u], rays[r + 5u], rays[r + 6u]));
    view_dir[3u * s] = d.x;
    view_dir[3u * s + 1u] = d.y;
    view_dir[3u * s + 2u] = d.z;
}

// Canonical-space filtering: a warped sample outside the model's box (a deformation that
// carries it out), or in an empty voxel of the canonical mask where there is one, gets a
// density so low that its alpha is exactly 0 (and its gradients are 0). Without the box
// test such a sample would read raw density 0, which the alpha shift makes non-empty.
struct MaskParams {
    lo: vec3<f32>,
    n: u32,
    hi: vec3<f32>,
    has_mask: u32,
    res: vec3<u32>,
    _pad1: u32,
    box_lo: vec3<f32>,
    _pad2: u32,
    box_hi: vec3<f32>,
    _pad3: u32,
}
@group(0) @binding(23) var<uniform> M: MaskParams;
@group(0) @binding(24) var<storage, read> mask: array<u32>;
@group(0) @binding(25) var<storage, read> warped_in: array<f32>;

@compute @workgroup_size(WG)
fn mask_canonical(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= M.n { return; }
    let p = vec3<f32>(warped_in[3u * s], warped_in[3u * s + 1u], warped_in[3u * s + 2u]);
    let outside = any(p < M.box_lo) || any(p > M.box_hi);
    if outside || (M.has_mask != 0u && !occupancy_at(p, M.lo, M.hi, M.res)) { comp[SAMPLE_IN * s] = -1e30; }
}

// (The loss terms are in losses.wgsl.)

// Colour only where it matters (fast_color_thres): the fine stage evaluates the colour
// branch on the samples whose weight w exceeds a threshold, packed by stream compaction.
// A dropped sample keeps its alpha (it still attenuates later samples) but contributes no
// colour, exactly as if its colour were 0. These kernels flag, gather and scatter rows
// between the full sample list and the packed one.
struct RowParams {
    n: u32,        // rows processed (all samples for flags, packed rows otherwise)
    width: u32,    // floats per row for gather / scatter
    value: f32,    // threshold (flags)
    scale: f32,    // unused
}
@group(0) @binding(26) var<uniform> Q: RowParams;
@group(0) @binding(27) var<storage, read> sample_w: array<f32>;        // compositor's [n][3] (alpha, T, w)
@group(0) @binding(28) var<storage, read_write> flags: array<u32>;
@group(0) @binding(29) var<storage, read> rows_idx: array<u32>;
@group(0) @binding(30) var<storage, read> rows_src: array<f32>;
@group(0) @binding(31) var<storage, read_write> rows_dst: array<f32>;

@compute @workgroup_size(WG)
fn color_keep_flags(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= Q.n { return; }
    flags[s] = select(0u, 1u, sample_w[SAMPLE_OUT * s + 2u] > Q.value);
}

// dst[j] = src[idx[j]] for packed rows j.
@compute @workgroup_size(WG)
fn gather_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = linear_index(gid, nwg, WG);
    if j >= Q.n { return; }
    let i = rows_idx[j];
    for (var c = 0u; c < Q.width; c++) { rows_dst[Q.width * j + c] = rows_src[Q.width * i + c]; }
}

// dst[idx[j]] += src[j] (indices are distinct, so no atomics are needed).
@compute @workgroup_size(WG)
fn scatter_add_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = linear_index(gid, nwg, WG);
    if j >= Q.n { return; }
    let i = rows_idx[j];
    for (var c = 0u; c < Q.width; c++) { rows_dst[Q.width * i + c] += rows_src[Q.width * j + c]; }
}

// The compositor's colour columns: 0 for every sample, then sigmoid(raw) of the packed rows.
@compute @workgroup_size(WG)
fn clear_color(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= Q.n { return; }
    for (var c = 2u; c < 5u; c++) { comp[SAMPLE_IN * s + c] = 0.0; }
}

@compute @workgroup_size(WG)
fn scatter_color(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = linear_index(gid, nwg, WG);
    if j >= Q.n { return; }
    let i = rows_idx[j];
    for (var c = 0u; c < 3u; c++) { comp[SAMPLE_IN * i + 2u + c] = sigmoid(rows_src[3u * j + c]); }
}

// Columns between matrices: dst[r][dst_offset + c] = src[i][src_offset + c] for c < width,
// with i = rows_idx[r] where `gather` is set and i = r otherwise. Fills the raw input
// matrices that the MLP kernels encode as they load them.
struct CopyParams {
    n: u32,
    width: u32,
    src_stride: u32,
    src_offset: u32,
    dst_stride: u32,
    dst_offset: u32,
    gather: u32,
    _pad: u32,
}
@group(0) @binding(32) var<uniform> C: CopyParams;

@compute @workgroup_size(WG)
fn copy_columns(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= C.n { return; }
    var i = r;
    if C.gather != 0u { i = rows_idx[r]; }
    for (var c = 0u; c < C.width; c++) { rows_dst[r * C.dst_stride + C.dst_offset + c] = rows_src[i * C.src_stride + C.src_offset + c]; }
}
