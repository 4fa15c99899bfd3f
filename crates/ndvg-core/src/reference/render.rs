//! Twin of `shaders/rays.wgsl` and `shaders/composite.wgsl`, in f64.

pub use crate::shared::{alpha_shift, sigmoid, softplus, CompositeSettings};

/// Ray through pixel (i, j) of a camera given by its rotation rows, origin and intrinsics.
pub fn camera_ray(
    rot: [[f64; 3]; 3],
    origin: [f64; 3],
    focal: f64,
    width: u32,
    height: u32,
    i: u32,
    j: u32,
) -> ([f64; 3], [f64; 3]) {
    let d_cam = [
        (i as f64 + 0.5 - width as f64 * 0.5) / focal,
        -(j as f64 + 0.5 - height as f64 * 0.5) / focal,
        -1.0,
    ];
    let d = [0, 1, 2].map(|r| rot[r][0] * d_cam[0] + rot[r][1] * d_cam[1] + rot[r][2] * d_cam[2]);
    (origin, d)
}

/// Slab test: (t_min, t_max) clamped to [near, far]; the ray hits the box iff t_max > t_min.
pub fn slab(
    o: [f64; 3],
    d: [f64; 3],
    min: [f64; 3],
    max: [f64; 3],
    near: f64,
    far: f64,
) -> (f64, f64) {
    let mut lo = f64::NEG_INFINITY;
    let mut hi = f64::INFINITY;
    for a in 0..3 {
        let v = if d[a] == 0.0 { 1e-6 } else { d[a] };
        let ra = (max[a] - o[a]) / v;
        let rb = (min[a] - o[a]) / v;
        lo = lo.max(ra.min(rb));
        hi = hi.min(ra.max(rb));
    }
    (lo.clamp(near, far), hi.clamp(near, far))
}

/// One sample of a ray: raw density, occlusion weight, rgb, distance.
pub type Sample = [f64; 6];

#[derive(Clone, Debug, PartialEq)]
pub struct RayResult {
    pub rgb: [f64; 3],
    pub depth: f64,
    pub t_end: f64,
    pub used: usize,
    /// Per sample (alpha, T, w).
    pub per_sample: Vec<[f64; 3]>,
}

pub fn composite(samples: &[Sample], s: &CompositeSettings) -> RayResult {
    let mut t = 1.0;
    let mut rgb = [0.0; 3];
    let mut depth = 0.0;
    let mut used = 0;
    let mut per_sample = Vec::with_capacity(samples.len());
    let mut stopped = false;
    for x in samples {
        if s.t_stop > 0.0 && t < s.t_stop {
            stopped = true;
        }
        if stopped {
            per_sample.push([0.0, t, 0.0]);
            continue;
        }
        let a = x[1] * (1.0 - (-softplus(x[0] + s.shift) * s.interval).exp());
        let w = a * t;
        for c in 0..3 {
            rgb[c] += w * x[1] * x[2 + c];
        }
        depth += w * x[5];
        per_sample.push([a, t, w]);
        t *= (1.0 - a).max(1e-10);
        used += 1;
    }
    RayResult {
        rgb: rgb.map(|c| (c + t * s.bg).clamp(0.0, 1.0)),
        depth: depth + t * s.far,
        t_end: t,
        used,
        per_sample,
    }
}

/// A scalar loss of one ray's outputs: g_rgb . C + g_depth D + g_t T_end + sum g_w_i w_i.
pub fn ray_loss(r: &RayResult, g: &[f64; 5], grad_weights: &[f64]) -> f64 {
    let mut l =
        g[0] * r.rgb[0] + g[1] * r.rgb[1] + g[2] * r.rgb[2] + g[3] * r.depth + g[4] * r.t_end;
    for (p, gw) in r.per_sample.iter().zip(grad_weights) {
        l += p[2] * gw;
    }
    l
}
