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
    n: u32,           // samples (or rays for the loss)
    n_rays: u32,
    bg_weight: f32,   // weight of the background-entropy loss
    loss_rays: u32,   // rays the losses are means over (the whole step's, when run in parts)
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
@group(0) @binding(12) var<storage, read> ray_out: array<f32>;     // [rays][6]
@group(0) @binding(13) var<storage, read> target_rgb: array<f32>;   // [rays][3]
@group(0) @binding(14) var<storage, read_write> ray_grad: array<f32>; // [rays][5]
@group(0) @binding(15) var<storage, read_write> ray_loss: array<f32>; // [rays][2] (photo, bg)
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

// x' = x + dx (dx forced to 0 at the canonical time t == 0); w_occ = sigmoid(logit);
// the distance column of the compositor input.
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
    comp[6u * s + 1u] = sigmoid(d.w);
    comp[6u * s + 5u] = g.w;
}

@compute @workgroup_size(WG)
fn warp_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    let occ = sigmoid(deform[s].w);
    let gx = vec3<f32>(grad_warped[3u * s], grad_warped[3u * s + 1u], grad_warped[3u * s + 2u]);
    let gdx = select(gx, vec3<f32>(0.0), sample_time_in[s] == 0.0);
    grad_deform[s] = vec4<f32>(gdx, comp_grad[5u * s + 1u] * occ * (1.0 - occ));
}

// Colour columns of the compositor input hold the raw colour grid values; squash them.
@compute @workgroup_size(WG)
fn color_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    for (var c = 2u; c < 5u; c++) { comp[6u * s + c] = sigmoid(comp[6u * s + c]); }
}

@compute @workgroup_size(WG)
fn color_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    for (var c = 0u; c < 3u; c++) {
        let v = comp[6u * s + 2u + c];
        grad_color_raw[3u * s + c] = comp_grad[5u * s + 2u + c] * v * (1.0 - v);
    }
}

// Photometric MSE over rays and channels, plus the background-entropy term on T_end:
// per-ray gradients for the compositor and per-ray loss shares for the log.
@compute @workgroup_size(WG)
fn ray_losses(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= P.n_rays { return; }
    let inv = 1.0 / f32(P.loss_rays);
    var photo = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let d = ray_out[6u * r + c] - target_rgb[3u * r + c];
        photo += d * d;
        ray_grad[5u * r + c] = 2.0 * d * inv / 3.0;
    }
    ray_grad[5u * r + 3u] = 0.0;
    let t_raw = ray_out[6u * r + 4u];
    let t = clamp(t_raw, 1e-6, 1.0 - 1e-6);
    let entropy = -(t * log(t) + (1.0 - t) * log(1.0 - t));
    let inside = t_raw > 1e-6 && t_raw < 1.0 - 1e-6;
    ray_grad[5u * r + 4u] = select(0.0, P.bg_weight * inv * (log(1.0 - t) - log(t)), inside);
    ray_loss[2u * r] = photo * inv / 3.0;
    ray_loss[2u * r + 1u] = P.bg_weight * entropy * inv;
}

// Deformation regularisers, gradient and loss share per sample:
//   d_norm = mean |dx| over every candidate slot of every ray (dx is forced to 0 at t = 0,
//            and dropped samples count as 0),
//   can    = mean |dx| over the slots of the rays at t == 0 (before dx is zeroed there),
// both as means over slots x 3 components, as the reference's dense [rays, N_max, 3]
// tensors. n_rays is the step's ray count and canonical_rays how many of them are at t = 0
// (counted on the host, which draws the rays).
@group(0) @binding(19) var<storage, read_write> reg_loss: array<f32>;

struct RegParams {
    n: u32,
    n_rays: u32,
    slots_per_ray: u32,
    canonical_rays: u32,
    norm_weight: f32,
    can_weight: f32,
    _pad1: vec2<u32>,
}
@group(0) @binding(20) var<uniform> R: RegParams;

@compute @workgroup_size(WG)
fn deform_reg_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= R.n { return; }
    let dx = deform[s].xyz;
    let canonical = sample_time_in[s] == 0.0;
    let rays = select(f32(R.n_rays), f32(max(R.canonical_rays, 1u)), canonical);
    let count = rays * f32(R.slots_per_ray);
    let w = select(R.norm_weight, R.can_weight, canonical) / (3.0 * count);
    grad_deform[s] += vec4<f32>(w * sign(dx), 0.0);
    reg_loss[s] = w * (abs(dx.x) + abs(dx.y) + abs(dx.z));
}

// Unit viewing direction of each sample, from its ray (rays.wgsl's 12-float records).
@group(0) @binding(21) var<storage, read> rays: array<f32>;
@group(0) @binding(22) var<storage, read_write> view_dir: array<f32>;

@compute @workgroup_size(WG)
fn view_dirs(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= P.n { return; }
    let r = 12u * sample_ray[s];
    let d = normalize(vec3<f32>(rays[r + 4u], rays[r + 5u], rays[r + 6u]));
    view_dir[3u * s] = d.x;
    view_dir[3u * s + 1u] = d.y;
    view_dir[3u * s + 2u] = d.z;
}

// Canonical-space filtering: a warped sample in an empty voxel of the canonical mask gets a
// density so low that its alpha is exactly 0 (and its gradients are 0).
struct MaskParams {
    lo: vec3<f32>,
    n: u32,
    hi: vec3<f32>,
    _pad0: u32,
    res: vec3<u32>,
    _pad1: u32,
}
@group(0) @binding(23) var<uniform> M: MaskParams;
@group(0) @binding(24) var<storage, read> mask: array<u32>;
@group(0) @binding(25) var<storage, read> warped_in: array<f32>;

@compute @workgroup_size(WG)
fn mask_canonical(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= M.n { return; }
    let p = vec3<f32>(warped_in[3u * s], warped_in[3u * s + 1u], warped_in[3u * s + 2u]);
    if !occupancy_at(p, M.lo, M.hi, M.res) { comp[6u * s] = -1e30; }
}

// Colour only where it matters (fast_color_thres): the fine stage evaluates the colour
// branch on the samples whose weight w exceeds a threshold, packed by stream compaction.
// A dropped sample keeps its alpha (it still attenuates later samples) but contributes no
// colour, exactly as if its colour were 0. These kernels flag, gather and scatter rows
// between the full sample list and the packed one.
struct RowParams {
    n: u32,        // rows processed (all samples for flags/ptc, packed rows otherwise)
    width: u32,    // floats per row for gather / scatter
    value: f32,    // threshold (flags, ptc) or loss weight (ptc)
    scale: f32,    // ptc: weight / rays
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
    flags[s] = select(0u, 1u, sample_w[3u * s + 2u] > Q.value);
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
    for (var c = 2u; c < 5u; c++) { comp[6u * s + c] = 0.0; }
}

@compute @workgroup_size(WG)
fn scatter_color(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = linear_index(gid, nwg, WG);
    if j >= Q.n { return; }
    let i = rows_idx[j];
    for (var c = 0u; c < 3u; c++) { comp[6u * i + 2u + c] = sigmoid(rows_src[3u * j + c]); }
}

// Point-colour loss: ptc = sum over rays and kept samples of stopgrad(w_i) ||occ_i c_i -
// C_gt||^2, divided by the rays and weighted. The colour is the one the compositor uses,
// after occlusion (as the reference's raw_rgb), so the loss also reaches w_occ. Adds its
// gradient to the occlusion and colour columns of comp_grad and writes each sample's
// share to rows_dst (the per-sample ptc loss).
@group(0) @binding(32) var<storage, read_write> comp_grad_rw: array<f32>;

@compute @workgroup_size(WG)
fn ptc_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= Q.n { return; }
    let w = sample_w[3u * s + 2u];
    if !(w > Q.value) {
        rows_dst[s] = 0.0;
        return;
    }
    let r = sample_ray[s];
    let occ = comp[6u * s + 1u];
    var loss = 0.0;
    var g_occ = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let v = comp[6u * s + 2u + c];
        let d = occ * v - target_rgb[3u * r + c];
        loss += d * d;
        comp_grad_rw[5u * s + 2u + c] += 2.0 * Q.scale * w * d * occ;
        g_occ += 2.0 * Q.scale * w * d * v;
    }
    comp_grad_rw[5u * s + 1u] += g_occ;
    rows_dst[s] = Q.scale * w * loss;
}
