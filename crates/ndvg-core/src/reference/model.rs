//! Twin of the coarse chain in `model` (and `shaders/ndvg.wgsl`), composed from the other
//! references, for end-to-end gradient checks.

use super::encoding::positional_encoding;
use super::grid::{grid_sample, GridShape};
use super::mlp::{mlp_forward, MlpShape};
use super::render::{composite, sigmoid, CompositeSettings, Sample};
use super::total_variation::total_variation;

/// The coarse model's parameters in f64.
#[derive(Clone, Debug)]
pub struct ModelParams {
    /// Whether the deformation module is used; without it (a static model) x' = x, w_occ = 1,
    /// and its regularisers are zero (`deform_grid` and `deform_mlp` are ignored).
    pub motion: bool,
    /// With motion: whether w_occ = sigmoid(logit) (else 1, and the logit is unused).
    pub occlusion: bool,
    pub deform_shape: GridShape,
    pub radiance_shape: GridShape,
    pub deform_grid: Vec<f64>,
    pub deform_mlp: Vec<f64>,
    pub density: Vec<f64>,
    /// Coarse: the 3-channel colour grid. Fine: the 12-channel feature grid k0.
    pub color: Vec<f64>,
    /// Fine only: the colour MLP (72-128-128-3).
    pub color_mlp: Option<Vec<f64>>,
    /// Warped points in empty voxels of this mask get alpha 0 (the GPU's `mask_canonical`,
    /// nearest-vertex lookup), as do those outside the radiance grid's box, mask or not.
    pub canonical_mask: Option<CanonicalMask>,
}

/// An occupancy grid over a box (z fastest, corners aligned), as the canonical mask.
#[derive(Clone, Debug)]
pub struct CanonicalMask {
    pub res: [u32; 3],
    pub bounds: crate::data::Aabb,
    pub occupied: Vec<bool>,
}

impl CanonicalMask {
    fn empty_at(&self, p: [f64; 3]) -> bool {
        let q = glam::Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32);
        !crate::shared::nearest_vertex(&self.bounds, self.res, q).is_some_and(|i| self.occupied[i])
    }
}

/// The batch as the sampler produced it.
pub struct ModelBatch<'a> {
    /// [n][4]: xyz, distance.
    pub geom: &'a [f64],
    pub sample_ray: &'a [u32],
    /// [rays][2]: start, end.
    pub segments: &'a [u32],
    pub ray_time: &'a [f64],
    /// [rays][4]: r, g, b, alpha.
    pub target: &'a [f64],
    /// [n][3] unit view directions (used by the fine model).
    pub view_dir: &'a [f64],
    /// Candidate sample slots per ray (the sampler's steps): the regularisers' means run
    /// over rays x slots.
    pub slots_per_ray: usize,
}

/// Loss weights, as in `model::LossWeights`.
#[derive(Clone, Copy, Debug)]
pub struct Weights {
    pub bg: f64,
    /// Silhouette: mean (1 - T_end - alpha)^2.
    pub alpha: f64,
    pub tv: f64,
    pub norm: f64,
    pub can: f64,
    pub ptc: f64,
    /// Fine model: colour only for samples of weight above this.
    pub color_thres: f64,
}

/// Total loss: photometric MSE + bg * mean entropy(T_end) + alpha * mean (1 - T_end - alpha_gt)^2
/// + tv * TV(deformation grid)
/// + norm * mean |dx| (over all rays' candidate slots, t != 0 samples only non-zero)
/// + can * mean |dx| (over the slots of the t == 0 rays)
/// + ptc * sum of w_i |occ_i c_i - C_gt|^2 / rays.
///
/// The point-colour loss stops the gradient through its weights w_i, and the fine model's
/// choice of coloured samples (w_i > color_thres) is not differentiable either: both use
/// `frozen_weights` when given (the per-sample weights at the point of linearisation, from
/// [`sample_weights`]), so central differences of this function match the GPU gradient.
pub fn model_loss(
    p: &ModelParams,
    b: &ModelBatch,
    s: &CompositeSettings,
    w: &Weights,
    frozen_weights: Option<&[f64]>,
) -> f64 {
    evaluate(p, b, s, w, frozen_weights).0
}

/// The deformation MLP's output rows (dx, dy, dz, occlusion logit) at points `xyz` [n][3]
/// and times `t` [n].
pub fn deformation_output(p: &ModelParams, xyz: &[f64], t: &[f64]) -> Vec<f64> {
    let n = t.len();
    let feat = grid_sample(&p.deform_shape, &p.deform_grid, xyz);
    let pe_f = positional_encoding(&feat, 4, 5);
    let pe_x = positional_encoding(xyz, 3, 5);
    let pe_t = positional_encoding(t, 1, 5);
    let mut mlp_in = Vec::with_capacity(n * 88);
    for i in 0..n {
        mlp_in.extend_from_slice(&pe_f[i * 44..(i + 1) * 44]);
        mlp_in.extend_from_slice(&pe_x[i * 33..(i + 1) * 33]);
        mlp_in.extend_from_slice(&pe_t[i * 11..(i + 1) * 11]);
    }
    mlp_forward(&MlpShape::DEFORMATION, &p.deform_mlp, &mlp_in)
}

/// The background-points term: `weight` x the mean |dx| over the points `xyz` [n][3] (at
/// times `t`) and the three axes.
pub fn background_points_loss(p: &ModelParams, xyz: &[f64], t: &[f64], weight: f64) -> f64 {
    let out = deformation_output(p, xyz, t);
    let sum: f64 = out
        .chunks_exact(4)
        .map(|r| r[0].abs() + r[1].abs() + r[2].abs())
        .sum();
    weight * sum / (3.0 * t.len() as f64)
}

/// Each sample's compositing weight w_i = alpha_i T_i under `p`.
pub fn sample_weights(
    p: &ModelParams,
    b: &ModelBatch,
    s: &CompositeSettings,
    w: &Weights,
) -> Vec<f64> {
    evaluate(p, b, s, w, None).1
}

fn evaluate(
    p: &ModelParams,
    b: &ModelBatch,
    s: &CompositeSettings,
    w: &Weights,
    frozen_weights: Option<&[f64]>,
) -> (f64, Vec<f64>) {
    let n = b.sample_ray.len();
    let xyz: Vec<f64> = b
        .geom
        .chunks_exact(4)
        .flat_map(|g| [g[0], g[1], g[2]])
        .collect();
    let t: Vec<f64> = b
        .sample_ray
        .iter()
        .map(|&r| b.ray_time[r as usize])
        .collect();
    // The deformation output per sample (dx, occlusion logit); a static model's is dx = 0
    // with w_occ = 1.
    let out = if p.motion {
        deformation_output(p, &xyz, &t)
    } else {
        vec![0.0; 4 * n]
    };
    let occlusion = |i: usize| {
        if p.motion && p.occlusion {
            sigmoid(out[4 * i + 3])
        } else {
            1.0
        }
    };
    let warped: Vec<f64> = (0..n)
        .flat_map(|i| {
            let keep = if t[i] == 0.0 { 0.0 } else { 1.0 };
            [0, 1, 2].map(|a| xyz[3 * i + a] + keep * out[4 * i + a])
        })
        .collect();
    // Means over every candidate slot of the rays (dropped samples count as dx = 0).
    let slots = b.slots_per_ray as f64;
    let n_all = b.ray_time.len() as f64 * slots;
    let n0 = b.ray_time.iter().filter(|&&v| v == 0.0).count().max(1) as f64 * slots;
    let mut reg = 0.0;
    for i in 0..n {
        let l1: f64 = (0..3).map(|a| out[4 * i + a].abs()).sum();
        reg += if t[i] == 0.0 {
            w.can * l1 / (3.0 * n0)
        } else {
            w.norm * l1 / (3.0 * n_all)
        };
    }
    // Warped points outside the box, or in empty voxels of the canonical mask, are empty.
    let mut density = grid_sample(&p.radiance_shape, &p.density, &warped);
    let (lo, hi) = (p.radiance_shape.xyz_min, p.radiance_shape.xyz_max);
    for (i, d) in density.iter_mut().enumerate() {
        let x = [warped[3 * i], warped[3 * i + 1], warped[3 * i + 2]];
        let outside = (0..3).any(|a| x[a] < lo[a] || x[a] > hi[a]);
        if outside || p.canonical_mask.as_ref().is_some_and(|m| m.empty_at(x)) {
            *d = -1e30;
        }
    }
    let rgb = match &p.color_mlp {
        None => grid_sample(
            &GridShape {
                channels: 3,
                ..p.radiance_shape
            },
            &p.color,
            &warped,
        ),
        Some(mlp) => {
            let k0 = grid_sample(
                &GridShape {
                    channels: 12,
                    ..p.radiance_shape
                },
                &p.color,
                &warped,
            );
            let pe_w = positional_encoding(&warped, 3, 5);
            let pe_v = positional_encoding(b.view_dir, 3, 4);
            let mut input = Vec::with_capacity(n * 72);
            for i in 0..n {
                input.extend_from_slice(&k0[i * 12..(i + 1) * 12]);
                input.extend_from_slice(&pe_w[i * 33..(i + 1) * 33]);
                input.extend_from_slice(&pe_v[i * 27..(i + 1) * 27]);
            }
            mlp_forward(&MlpShape::COLOR, mlp, &input)
        }
    };
    let mut samples: Vec<Sample> = (0..n)
        .map(|i| {
            [
                density[i],
                occlusion(i),
                sigmoid(rgb[3 * i]),
                sigmoid(rgb[3 * i + 1]),
                sigmoid(rgb[3 * i + 2]),
                b.geom[4 * i + 3],
            ]
        })
        .collect();
    let n_rays = b.ray_time.len();
    let mut weights = vec![0.0; n];
    for r in 0..n_rays {
        let (a, e) = (b.segments[2 * r] as usize, b.segments[2 * r + 1] as usize);
        for (k, ps) in composite(&samples[a..e], s).per_sample.iter().enumerate() {
            weights[a + k] = ps[2];
        }
    }
    let frozen = frozen_weights.unwrap_or(&weights);
    let thres = if p.color_mlp.is_some() {
        w.color_thres
    } else {
        0.0
    };
    let mut ptc = 0.0;
    for (i, x) in samples.iter_mut().enumerate() {
        if frozen[i] > thres {
            let r = b.sample_ray[i] as usize;
            // The colour after occlusion, as the compositor uses it.
            ptc += frozen[i]
                * (0..3)
                    .map(|c| (x[1] * x[2 + c] - b.target[4 * r + c]).powi(2))
                    .sum::<f64>();
        } else if p.color_mlp.is_some() {
            x[2..5].fill(0.0);
        }
    }
    let mut loss = w.ptc * ptc / n_rays as f64;
    for r in 0..n_rays {
        let (a, e) = (b.segments[2 * r] as usize, b.segments[2 * r + 1] as usize);
        let res = composite(&samples[a..e], s);
        for c in 0..3 {
            loss += (res.rgb[c] - b.target[4 * r + c]).powi(2) / (3.0 * n_rays as f64);
        }
        loss += w.alpha * (1.0 - res.t_end - b.target[4 * r + 3]).powi(2) / n_rays as f64;
        let tt = res.t_end.clamp(1e-6, 1.0 - 1e-6);
        loss += w.bg * -(tt * tt.ln() + (1.0 - tt) * (1.0 - tt).ln()) / n_rays as f64;
    }
    let tv = if p.motion {
        w.tv * total_variation(4, p.deform_shape.res, &p.deform_grid)
    } else {
        0.0
    };
    (loss + reg + tv, weights)
}
