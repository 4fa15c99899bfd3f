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
    _pad: u32,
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
    let inv = 1.0 / f32(P.n_rays);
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
//   d_norm = mean |dx| over the samples of non-canonical time (dx is forced to 0 at t = 0),
//   can    = mean |dx| over the samples at t == 0 (before dx is zeroed there),
// both as means over samples x 3 components. count_canonical must run first.
@group(0) @binding(17) var<storage, read_write> canonical_count: array<atomic<u32>>;
@group(0) @binding(18) var<storage, read> canonical_count_in: array<u32>;
@group(0) @binding(19) var<storage, read_write> reg_loss: array<f32>;

struct RegParams {
    n: u32,
    _pad: u32,
    norm_weight: f32,
    can_weight: f32,
}
@group(0) @binding(20) var<uniform> R: RegParams;

@compute @workgroup_size(WG)
fn count_canonical(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= R.n { return; }
    if sample_time_in[s] == 0.0 { atomicAdd(&canonical_count[0], 1u); }
}

@compute @workgroup_size(WG)
fn deform_reg_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= R.n { return; }
    let dx = deform[s].xyz;
    let canonical = sample_time_in[s] == 0.0;
    let count = select(f32(R.n), f32(max(canonical_count_in[0], 1u)), canonical);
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
