// NDVG's loss terms, each as its gradient and its per-ray or per-sample share of the loss
// (the log sums the shares). Every term is a mean over the whole step's rays (`loss_rays`,
// `n_rays` of RegParams), which a step run in parts passes to each part.
//
// ray_losses: photometric MSE over rays and channels, the background-entropy term on T_end
//   and the silhouette term, the squared difference of the opacity 1 - T_end and the
//   pixel's alpha (what keeps a white object on a white background: its colour tells the
//   photometric loss nothing): per-ray gradients for the compositor [rays][5] and loss
//   shares [rays][3].
// deform_reg_backward: d_norm = mean |dx| over every candidate slot of every ray (dx is
//   forced to 0 at t = 0, dropped samples count as 0) and can = mean |dx| over the slots
//   of the rays at t == 0 (before dx is zeroed there), both means over slots x 3
//   components as the reference's dense [rays, N_max, 3] tensors; canonical_rays is
//   counted on the host, which draws the rays. Adds to grad_deform [n][4].
// ptc_backward: the point-colour loss, sum over rays and samples of weight above the
//   threshold of stopgrad(w_i) ||occ_i c_i - C_gt||^2, divided by the rays and weighted.
//   The colour is the one the compositor uses, after occlusion (the reference's raw_rgb),
//   so the loss also reaches w_occ. Adds to the occlusion and colour columns of comp_grad.
#import common

const WG: u32 = 64u;

struct RayLossParams {
    n_rays: u32,      // rays of this batch
    loss_rays: u32,   // rays the means are over
    bg_weight: f32,
    alpha_weight: f32,
}
@group(0) @binding(0) var<uniform> L: RayLossParams;
@group(0) @binding(1) var<storage, read> ray_out: array<f32>;          // [rays][6]
@group(0) @binding(2) var<storage, read> target_rgb: array<f32>;       // [rays][4] (r, g, b, alpha)
@group(0) @binding(3) var<storage, read_write> ray_grad: array<f32>;   // [rays][5]
@group(0) @binding(4) var<storage, read_write> ray_loss: array<f32>;   // [rays][3] (photo, bg, alpha)

@compute @workgroup_size(WG)
fn ray_losses(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= L.n_rays { return; }
    let inv = 1.0 / f32(L.loss_rays);
    var photo = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let d = ray_out[RAY_OUT * r + c] - target_rgb[RAY_TARGET * r + c];
        photo += d * d;
        ray_grad[RAY_GRAD * r + c] = 2.0 * d * inv / 3.0;
    }
    ray_grad[RAY_GRAD * r + 3u] = 0.0;
    let t_raw = ray_out[RAY_OUT * r + 4u];
    let t = clamp(t_raw, 1e-6, 1.0 - 1e-6);
    let entropy = -(t * log(t) + (1.0 - t) * log(1.0 - t));
    let inside = t_raw > 1e-6 && t_raw < 1.0 - 1e-6;
    let g_entropy = select(0.0, L.bg_weight * inv * (log(1.0 - t) - log(t)), inside);
    // Silhouette: opacity 1 - T_end against alpha, so d/dT_end = -2 (1 - T_end - alpha).
    let miss = 1.0 - t_raw - target_rgb[RAY_TARGET * r + 3u];
    ray_grad[RAY_GRAD * r + 4u] = g_entropy - 2.0 * L.alpha_weight * inv * miss;
    ray_loss[RAY_LOSS * r] = photo * inv / 3.0;
    ray_loss[RAY_LOSS * r + 1u] = L.bg_weight * entropy * inv;
    ray_loss[RAY_LOSS * r + 2u] = L.alpha_weight * miss * miss * inv;
}

struct RegParams {
    n: u32,
    n_rays: u32,
    slots_per_ray: u32,
    canonical_rays: u32,
    norm_weight: f32,
    can_weight: f32,
    _pad1: vec2<u32>,
}
@group(0) @binding(5) var<uniform> R: RegParams;
@group(0) @binding(6) var<storage, read> sample_time: array<f32>;         // [n]
@group(0) @binding(7) var<storage, read> deform: array<vec4<f32>>;        // [n] (dx, logit)
@group(0) @binding(8) var<storage, read_write> grad_deform: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> reg_loss: array<f32>;      // [n]

@compute @workgroup_size(WG)
fn deform_reg_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= R.n { return; }
    let dx = deform[s].xyz;
    let canonical = sample_time[s] == 0.0;
    let rays = select(f32(R.n_rays), f32(max(R.canonical_rays, 1u)), canonical);
    let count = rays * f32(R.slots_per_ray);
    let w = select(R.norm_weight, R.can_weight, canonical) / (3.0 * count);
    grad_deform[s] += vec4<f32>(w * sign(dx), 0.0);
    reg_loss[s] = w * (abs(dx.x) + abs(dx.y) + abs(dx.z));
}

struct PtcParams {
    n: u32,           // samples
    threshold: f32,   // samples of weight at most this have no colour and no loss
    scale: f32,       // loss weight / rays the mean is over
    _pad: u32,
}
@group(0) @binding(10) var<uniform> Q: PtcParams;
@group(0) @binding(11) var<storage, read> sample_w: array<f32>;         // compositor's [n][3] (alpha, T, w)
@group(0) @binding(12) var<storage, read> sample_ray: array<u32>;       // [n]
@group(0) @binding(13) var<storage, read> comp: array<f32>;             // [n][6]
@group(0) @binding(14) var<storage, read_write> comp_grad: array<f32>;  // [n][5]
@group(0) @binding(15) var<storage, read_write> ptc_loss: array<f32>;   // [n]

@compute @workgroup_size(WG)
fn ptc_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_index(gid, nwg, WG);
    if s >= Q.n { return; }
    let w = sample_w[SAMPLE_OUT * s + 2u];
    if !(w > Q.threshold) {
        ptc_loss[s] = 0.0;
        return;
    }
    let r = sample_ray[s];
    let occ = comp[SAMPLE_IN * s + 1u];
    var loss = 0.0;
    var g_occ = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let v = comp[SAMPLE_IN * s + 2u + c];
        let d = occ * v - target_rgb[RAY_TARGET * r + c];
        loss += d * d;
        comp_grad[SAMPLE_GRAD * s + 2u + c] += 2.0 * Q.scale * w * d * occ;
        g_occ += 2.0 * Q.scale * w * d * v;
    }
    comp_grad[SAMPLE_GRAD * s + 1u] += g_occ;
    ptc_loss[s] = Q.scale * w * loss;
}

// The step's loss totals for the log, summed on the device so a logging step reads back a
// few numbers instead of every ray's and sample's share: workgroup w sums column w of an
// [n][width] matrix of shares into totals[slot + w]. One workgroup per column, so each
// total has one writer, and the parts of a step add to it in submission order.
struct SumParams {
    n: u32,
    width: u32,
    slot: u32,
    _pad: u32,
}
const SUM_WG: u32 = 256u;
@group(0) @binding(16) var<uniform> S: SumParams;
@group(0) @binding(17) var<storage, read> shares: array<f32>;
@group(0) @binding(18) var<storage, read_write> totals: array<f32>;
var<workgroup> partial: array<f32, SUM_WG>;

@compute @workgroup_size(SUM_WG)
fn sum_columns(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    var acc = 0.0;
    for (var i = lid; i < S.n; i += SUM_WG) {
        acc += shares[S.width * i + wid.x];
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var half = SUM_WG / 2u; half > 0u; half >>= 1u) {
        if lid < half {
            partial[lid] += partial[lid + half];
        }
        workgroupBarrier();
    }
    if lid == 0u {
        totals[S.slot + wid.x] += partial[0];
    }
}
