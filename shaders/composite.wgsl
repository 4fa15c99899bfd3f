// Volume compositing, segmented per ray over compacted samples, forward and backward.
//
// Per sample (row of `samples`, 6 floats): raw density, occlusion weight w_occ, rgb, and
// the distance used for depth. Then
//   alpha = w_occ * (1 - exp(-softplus(density + shift) * interval))
//   T_1 = 1, T_{i+1} = T_i * max(1 - alpha_i, 1e-10), w_i = alpha_i T_i
//   C = clamp(sum w_i w_occ_i rgb_i + T_end * bg, 0, 1), depth = sum w_i dist_i + T_end * far.
// With t_stop > 0 a ray stops before the first sample at which T < t_stop (the reference
// CUDA behaviour); the backward differentiates exactly the samples the forward used.
//
// Outputs: per sample (alpha, T, w); per ray (r, g, b, depth, T_end, samples used).
// Backward inputs per ray: dL/d(r, g, b, depth, T_end); optionally dL/dw per sample.
// Backward output per sample: dL/d(density, w_occ, r, g, b).
#import common

const WG: u32 = 64u;
const MIN_TRANSMIT: f32 = 1e-10;

struct Params {
    n_rays: u32,
    use_grad_weights: u32,
    shift: f32,
    interval: f32,
    bg: f32,
    far: f32,
    t_stop: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> samples: array<f32>;          // [n][6]
@group(0) @binding(2) var<storage, read> segments: array<vec2<u32>>;   // [rays]
@group(0) @binding(3) var<storage, read_write> sample_out: array<f32>; // [n][3]
@group(0) @binding(4) var<storage, read_write> ray_out: array<f32>;    // [rays][6]
@group(0) @binding(5) var<storage, read> sample_fwd: array<f32>;       // [n][3]
@group(0) @binding(6) var<storage, read> ray_fwd: array<f32>;          // [rays][6]
@group(0) @binding(7) var<storage, read> ray_grad: array<f32>;         // [rays][5]
@group(0) @binding(8) var<storage, read> grad_weights: array<f32>;     // [n]
@group(0) @binding(9) var<storage, read_write> sample_grad: array<f32>; // [n][5]

fn softplus(x: f32) -> f32 {
    // max(x, 0) + log1p(exp(-|x|)), with an accurate log1p.
    let e = exp(-abs(x));
    let u = 1.0 + e;
    let l = select(log(u) * e / (u - 1.0), e, u == 1.0);
    return max(x, 0.0) + l;
}

fn sigmoid(x: f32) -> f32 {
    let e = exp(-abs(x));
    return select(e / (1.0 + e), 1.0 / (1.0 + e), x >= 0.0);
}

// exp(-softplus(density + shift) * interval): one minus the alpha before occlusion.
fn raw_transmit(density: f32) -> f32 {
    return exp(-softplus(density + P.shift) * P.interval);
}

fn rgb_of(s: u32) -> vec3<f32> {
    return vec3<f32>(samples[SAMPLE_IN * s + 2u], samples[SAMPLE_IN * s + 3u], samples[SAMPLE_IN * s + 4u]);
}

@compute @workgroup_size(WG)
fn forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= P.n_rays { return; }
    let seg = segments[r];
    var t = 1.0;
    var rgb = vec3<f32>(0.0);
    var depth = 0.0;
    var used = 0u;
    var stopped = false;
    for (var s = seg.x; s < seg.y; s++) {
        if !stopped && P.t_stop > 0.0 && t < P.t_stop { stopped = true; }
        if stopped {
            sample_out[SAMPLE_OUT * s] = 0.0;
            sample_out[SAMPLE_OUT * s + 1u] = t;
            sample_out[SAMPLE_OUT * s + 2u] = 0.0;
            continue;
        }
        let occ = samples[SAMPLE_IN * s + 1u];
        let a = occ * (1.0 - raw_transmit(samples[SAMPLE_IN * s]));
        let w = a * t;
        rgb += w * occ * rgb_of(s);
        depth += w * samples[SAMPLE_IN * s + 5u];
        sample_out[SAMPLE_OUT * s] = a;
        sample_out[SAMPLE_OUT * s + 1u] = t;
        sample_out[SAMPLE_OUT * s + 2u] = w;
        t *= max(1.0 - a, MIN_TRANSMIT);
        used++;
    }
    let c = clamp(rgb + t * P.bg, vec3<f32>(0.0), vec3<f32>(1.0));
    ray_out[RAY_OUT * r] = c.x;
    ray_out[RAY_OUT * r + 1u] = c.y;
    ray_out[RAY_OUT * r + 2u] = c.z;
    ray_out[RAY_OUT * r + 3u] = depth + t * P.far;
    ray_out[RAY_OUT * r + 4u] = t;
    ray_out[RAY_OUT * r + 5u] = f32(used);
}

@compute @workgroup_size(WG)
fn backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= P.n_rays { return; }
    let seg = segments[r];
    let used = u32(ray_fwd[RAY_OUT * r + 5u]);
    let t_end = ray_fwd[RAY_OUT * r + 4u];
    let end = seg.x + used;

    // The clamp passes gradient only where the unclamped colour lies in [0, 1].
    var c_raw = vec3<f32>(t_end * P.bg);
    for (var s = seg.x; s < end; s++) {
        c_raw += sample_fwd[SAMPLE_OUT * s + 2u] * samples[SAMPLE_IN * s + 1u] * rgb_of(s);
    }
    let inside = (c_raw >= vec3<f32>(0.0)) & (c_raw <= vec3<f32>(1.0));
    let g_rgb = select(vec3<f32>(0.0), vec3<f32>(ray_grad[RAY_GRAD * r], ray_grad[RAY_GRAD * r + 1u], ray_grad[RAY_GRAD * r + 2u]), inside);
    let g_depth = ray_grad[RAY_GRAD * r + 3u];
    let g_t_end = ray_grad[RAY_GRAD * r + 4u];

    // S = sum over later samples of w_j v_j, plus T_end v_end, where v is what one unit of
    // weight is worth to the loss.
    var later = t_end * (dot(g_rgb, vec3<f32>(P.bg)) + g_depth * P.far + g_t_end);
    for (var k = end; k > seg.x; k--) {
        let s = k - 1u;
        let density = samples[SAMPLE_IN * s];
        let occ = samples[SAMPLE_IN * s + 1u];
        let rgb = rgb_of(s);
        let a = sample_fwd[SAMPLE_OUT * s];
        let t = sample_fwd[SAMPLE_OUT * s + 1u];
        let w = sample_fwd[SAMPLE_OUT * s + 2u];
        var v = dot(g_rgb, occ * rgb) + g_depth * samples[SAMPLE_IN * s + 5u];
        if P.use_grad_weights != 0u { v += grad_weights[s]; }
        var g_a = t * v;
        if 1.0 - a >= MIN_TRANSMIT { g_a -= later / (1.0 - a); }
        later += w * v;
        let tr = raw_transmit(density);
        let ar = 1.0 - tr;
        let g_rgb_s = w * occ * g_rgb;
        sample_grad[SAMPLE_GRAD * s] = g_a * occ * tr * P.interval * sigmoid(density + P.shift);
        sample_grad[SAMPLE_GRAD * s + 1u] = g_a * ar + w * dot(g_rgb, rgb);
        sample_grad[SAMPLE_GRAD * s + 2u] = g_rgb_s.x;
        sample_grad[SAMPLE_GRAD * s + 3u] = g_rgb_s.y;
        sample_grad[SAMPLE_GRAD * s + 4u] = g_rgb_s.z;
    }
    for (var s = end; s < seg.y; s++) {
        for (var q = 0u; q < SAMPLE_GRAD; q++) { sample_grad[SAMPLE_GRAD * s + q] = 0.0; }
    }
}

// Marching (rendering only): a ray's samples arrive in windows of steps, front to back, and
// its running state [rays][8] = (T, r, g, b, depth, samples used, sum w |dx|, 0) carries
// across windows, so rays that are opaque stop before their later samples are ever
// evaluated. With the same samples the result equals `forward` with the same t_stop.
//   march_weights: (alpha, T, w) of the window's samples from the ray's T (w decides which
//     samples get colour); samples past the stop get w = 0.
//   march_accumulate: adds the window's samples to the state (colour, depth, |dx| from
//     `deform` [n][4]); a ray whose T fell below t_stop gets t_max = -1 in `rays_rw` (the
//     12-float records of rays.wgsl), so no later window samples it.
//   march_finish: the state into ray_out [rays][6] as `forward` writes it.
@group(0) @binding(10) var<storage, read_write> state: array<f32>;
@group(0) @binding(11) var<storage, read_write> rays_rw: array<f32>;
@group(0) @binding(12) var<storage, read> deform: array<vec4<f32>>;

fn stop_here(t: f32) -> bool {
    return P.t_stop > 0.0 && t < P.t_stop;
}

@compute @workgroup_size(WG)
fn march_weights(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= P.n_rays { return; }
    let seg = segments[r];
    var t = state[MARCH_STATE * r];
    for (var s = seg.x; s < seg.y; s++) {
        if stop_here(t) {
            sample_out[SAMPLE_OUT * s] = 0.0;
            sample_out[SAMPLE_OUT * s + 1u] = t;
            sample_out[SAMPLE_OUT * s + 2u] = 0.0;
            continue;
        }
        let a = samples[SAMPLE_IN * s + 1u] * (1.0 - raw_transmit(samples[SAMPLE_IN * s]));
        sample_out[SAMPLE_OUT * s] = a;
        sample_out[SAMPLE_OUT * s + 1u] = t;
        sample_out[SAMPLE_OUT * s + 2u] = a * t;
        t *= max(1.0 - a, MIN_TRANSMIT);
    }
}

@compute @workgroup_size(WG)
fn march_accumulate(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= P.n_rays { return; }
    let seg = segments[r];
    let b = MARCH_STATE * r;
    var t = state[b];
    var rgb = vec3<f32>(state[b + 1u], state[b + 2u], state[b + 3u]);
    var depth = state[b + 4u];
    var used = state[b + 5u];
    var motion = state[b + 6u];
    for (var s = seg.x; s < seg.y; s++) {
        if stop_here(t) { break; }
        let occ = samples[SAMPLE_IN * s + 1u];
        let a = sample_out[SAMPLE_OUT * s];
        let w = a * t;
        rgb += w * occ * rgb_of(s);
        depth += w * samples[SAMPLE_IN * s + 5u];
        motion += w * length(deform[s].xyz);
        t *= max(1.0 - a, MIN_TRANSMIT);
        used += 1.0;
    }
    state[b] = t;
    state[b + 1u] = rgb.x;
    state[b + 2u] = rgb.y;
    state[b + 3u] = rgb.z;
    state[b + 4u] = depth;
    state[b + 5u] = used;
    state[b + 6u] = motion;
    if stop_here(t) { rays_rw[RAY_FLOATS * r + 7u] = -1.0; }
}

@compute @workgroup_size(WG)
fn march_finish(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_index(gid, nwg, WG);
    if r >= P.n_rays { return; }
    let b = MARCH_STATE * r;
    let t = state[b];
    let c = clamp(vec3<f32>(state[b + 1u], state[b + 2u], state[b + 3u]) + t * P.bg, vec3<f32>(0.0), vec3<f32>(1.0));
    ray_out[RAY_OUT * r] = c.x;
    ray_out[RAY_OUT * r + 1u] = c.y;
    ray_out[RAY_OUT * r + 2u] = c.z;
    ray_out[RAY_OUT * r + 3u] = state[b + 4u] + t * P.far;
    ray_out[RAY_OUT * r + 4u] = t;
    ray_out[RAY_OUT * r + 5u] = state[b + 5u];
}
