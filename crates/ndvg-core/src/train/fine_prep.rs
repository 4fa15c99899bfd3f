//! What the fine stage takes from the coarse model (ALGORITHM.md section 5): the tight box
//! of everything ever occupied, and the two mask caches.

use crate::data::Aabb;
use crate::gpu::{GpuContext, GpuTensor};
use crate::kernels::{DenseGrid, GridOps};
use crate::model::{Model, ModelKernels};
use crate::shared::softplus;
use crate::Result;

/// A boolean occupancy grid over a box (z fastest), corners aligned.
#[derive(Clone, Debug)]
pub struct OccupancyGrid {
    pub res: [u32; 3],
    pub bounds: Aabb,
    pub occupied: Vec<bool>,
}

impl OccupancyGrid {
    /// Nearest-vertex lookup, exactly as the shaders' `occupancy_at` (rounding half to
    /// even); points outside the grid are empty.
    pub fn occupied_at(&self, p: glam::Vec3) -> bool {
        crate::shared::nearest_vertex(&self.bounds, self.res, p).is_some_and(|i| self.occupied[i])
    }

    pub fn fraction(&self) -> f64 {
        self.occupied.iter().filter(|&&o| o).count() as f64 / self.occupied.len().max(1) as f64
    }
}

#[derive(Clone, Debug)]
pub struct FinePrep {
    /// The fine stage's box: vertices ever occupied, enlarged by 5%.
    pub bounds: Aabb,
    /// World-space samples outside it are dropped before any MLP runs.
    pub deform_mask: OccupancyGrid,
    /// Warped samples outside it are dropped before the canonical module.
    pub canonical_mask: OccupancyGrid,
}

impl FinePrep {
    /// No filtering: the coarse box, and masks that keep everything (the fine stage's
    /// "without the filters" ablation, and the fallback for an empty coarse model).
    pub fn unfiltered(bounds: Aabb, deform_res: [u32; 3], radiance_res: [u32; 3]) -> Self {
        let full = |res: [u32; 3]| OccupancyGrid {
            res,
            bounds,
            occupied: vec![true; res.iter().map(|&r| r as usize).product()],
        };
        Self {
            bounds,
            deform_mask: full(deform_res),
            canonical_mask: full(radiance_res),
        }
    }
}

/// How the coarse density becomes the fine stage's masks: alpha = 1 - exp(-softplus(raw +
/// shift) x interval), a voxel occupied where its (pooled) alpha reaches `threshold`.
#[derive(Clone, Copy, Debug)]
pub struct MaskAlpha {
    pub shift: f64,
    pub interval: f64,
    pub threshold: f64,
}

/// Alpha of a raw density at the coarse stage's shift over `interval`: the reference's mask
/// cache and box search activate density over the coarse radiance grid's voxel-size ratio
/// (1 when its base budget is its own), not over the rendering interval (stepsize x ratio).
fn alpha(raw: f64, shift: f64, interval: f64) -> f64 {
    1.0 - (-softplus(raw + shift) * interval).exp()
}

fn vertex(bounds: &Aabb, res: [u32; 3], i: usize) -> [f32; 3] {
    crate::shared::grid_vertex(bounds, res, i).to_array()
}

/// Pools (3x3x3, stride 1, the grid_ops kernel) and thresholds an alpha grid.
fn mask(
    ctx: &GpuContext,
    res: [u32; 3],
    bounds: Aabb,
    alpha: &[f64],
    thres: f64,
) -> Result<OccupancyGrid> {
    let values: Vec<f32> = alpha.iter().map(|&a| a as f32).collect();
    let grid = DenseGrid::from_data(ctx, "alpha", 1, res, bounds, Some(&values), None)?;
    let pooled = GridOps::new(ctx)?
        .max_pool3(ctx, &grid, "pooled alpha")?
        .read(ctx)?;
    Ok(OccupancyGrid {
        res,
        bounds,
        occupied: pooled.iter().map(|&a| a as f64 >= thres).collect(),
    })
}

/// Deforms every vertex of the coarse deformation grid at every training time and
/// evaluates the coarse alpha there.
pub fn prepare_fine(
    ctx: &GpuContext,
    kernels: &ModelKernels,
    model: &Model,
    deform_res: [u32; 3],
    times: &[f32],
    masks: MaskAlpha,
) -> Result<FinePrep> {
    let MaskAlpha {
        shift,
        interval,
        threshold: thres,
    } = masks;
    let bounds = model.bounds;
    let n = deform_res.iter().map(|&r| r as usize).product::<usize>();
    // Vertices per pass: at most what one batch's buffers hold on this device.
    let chunk = n
        .min(1 << 16)
        .min(ModelKernels::max_samples(ctx) as usize)
        .max(1);
    let motion = model.deformation.is_some();
    let bufs = kernels.buffers(ctx, chunk as u32, 1, model.parts())?;
    // A static model looks the same at every time.
    let times = if motion {
        times
    } else {
        &times[..times.len().min(1)]
    };
    let geom = GpuTensor::empty(ctx, "grid vertices", chunk * 4)?;
    let mut max_alpha = vec![0.0f64; n];
    for start in (0..n).step_by(chunk) {
        let m = chunk.min(n - start);
        let g: Vec<f32> = (start..start + m)
            .flat_map(|i| {
                let v = vertex(&bounds, deform_res, i);
                [v[0], v[1], v[2], 0.0]
            })
            .collect();
        geom.write(ctx, &g)?;
        for &t in times {
            if motion {
                bufs.motion.sample_time.write(ctx, &vec![t; m])?;
            }
            let mut enc = ctx.encoder("deformed alpha");
            kernels.deform_and_density(ctx, &mut enc, model, &geom, m as u32, &bufs)?;
            ctx.submit("deformed alpha", enc)?;
            let comp = bufs.composite.comp.read_f32(ctx)?;
            for k in 0..m {
                let a = alpha(comp[6 * k] as f64, shift, interval);
                if a > max_alpha[start + k] {
                    max_alpha[start + k] = a;
                }
            }
        }
    }
    let mut fine = Aabb::empty();
    for (i, &a) in max_alpha.iter().enumerate() {
        if a > thres {
            fine.grow(vertex(&bounds, deform_res, i).into());
        }
    }
    if !fine.min.x.is_finite() {
        // Nothing is occupied yet (a very short coarse stage): filter nothing rather than everything.
        log::warn!("the coarse model is empty everywhere (alpha <= {thres}); the fine stage keeps the coarse box and no masks");
        return Ok(FinePrep::unfiltered(bounds, deform_res, model.density.res));
    }
    let density = model.density.read(ctx)?;
    let canonical_alpha: Vec<f64> = density
        .iter()
        .map(|&d| alpha(d as f64, shift, interval))
        .collect();
    Ok(FinePrep {
        bounds: fine.scaled(1.05),
        deform_mask: mask(ctx, deform_res, bounds, &max_alpha, thres)?,
        canonical_mask: mask(ctx, model.density.res, bounds, &canonical_alpha, thres)?,
    })
}
