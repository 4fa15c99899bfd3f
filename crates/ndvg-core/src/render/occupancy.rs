//! Render-time occupancy by time: for each of a few time buckets over [0, 1], which world-space
//! voxels can hold density at some moment of the bucket under the trained deformation. The
//! renderer skips samples in empty voxels of their time's bucket, so the deformation MLP (most
//! of a view's cost) runs only where something is.
//!
//! The training masks cannot do this: the deformation mask comes from the coarse model on the
//! coarse grid (a few voxels across the fine box) and covers everything that moves at any
//! time. These masks are built from the trained model itself, on the fine deformation grid's
//! vertices (those the deformation mask keeps; a coarser grid where that has over 2^18), at `times_per_bucket + 1` evenly spaced times
//! per bucket (its two ends included): a vertex is occupied when alpha at its deformed
//! position exceeds `alpha_thres` at any of them, and a 3x3x3 max-pool then dilates the
//! result by one voxel (for samples between vertices and motion between the times). It is
//! an approximation, measured against rendering without it.

use crate::gpu::GpuContext;
use crate::kernels::{DenseGrid, GridOps, OccupancyMask};
use crate::model::ModelKernels;
use crate::render::probe::PointProbe;
use crate::render::RenderModel;
use crate::shared::grid_vertex as vertex;
use crate::Result;

/// How the time masks are built.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimeMaskSettings {
    /// Equal buckets over [0, 1].
    pub buckets: u32,
    /// Intervals per bucket: alpha is evaluated at this many + 1 times per bucket.
    pub times_per_bucket: u32,
    /// A vertex is occupied above this alpha (density activated over the rendering interval).
    pub alpha_thres: f64,
}

impl Default for TimeMaskSettings {
    fn default() -> Self {
        // Measured on the tiny bouncingballs model at 80x80: 30% of vertices occupied, a
        // third of the samples, every test view within 45 dB of the unmasked render.
        Self {
            buckets: 8,
            times_per_bucket: 2,
            alpha_thres: 5e-3,
        }
    }
}

/// One world-space occupancy mask per time bucket.
pub struct TimeMasks {
    pub settings: TimeMaskSettings,
    pub buckets: Vec<OccupancyMask>,
    /// Occupied share of each bucket's vertices.
    pub occupied: Vec<f64>,
}

impl TimeMasks {
    /// The mask of the bucket holding time `t` (clamped to [0, 1]).
    pub fn at(&self, t: f32) -> &OccupancyMask {
        let b = self.buckets.len();
        let k = ((t.clamp(0.0, 1.0) * b as f32) as usize).min(b - 1);
        &self.buckets[k]
    }

    /// Builds the masks of `m` (its deformation grid's vertices over its box).
    pub fn build(
        ctx: &GpuContext,
        kernels: &ModelKernels,
        m: &RenderModel,
        settings: &TimeMaskSettings,
    ) -> Result<Self> {
        if settings.buckets == 0
            || settings.times_per_bucket == 0
            || settings.alpha_thres.is_nan()
            || settings.alpha_thres < 0.0
        {
            return Err(crate::NdvgError::invalid("TimeMasks", format!("{settings:?}: buckets and times per bucket must be at least 1 and the threshold at least 0")));
        }
        let bounds = m.model.bounds;
        // The deformation grid's resolution (the sampling's), or the density's for a static model.
        let res = mask_resolution(
            m.model
                .deformation
                .as_ref()
                .map_or(m.model.density.res, |d| d.grid.res),
        );
        let n = res.iter().map(|&r| r as usize).product::<usize>();
        let vertices: Vec<glam::Vec3> = (0..n).map(|i| vertex(&bounds, res, i)).collect();
        // Vertices the deformation mask drops are never sampled: they stay empty.
        let kept = PointProbe::kept(ctx, m, &vertices)?;
        let keep: Vec<usize> = (0..n).filter(|&i| kept[i]).collect();
        let steps = settings.buckets * settings.times_per_bucket;
        let probe = PointProbe::new(ctx, kernels)?;
        // Alpha per time step and vertex.
        let alpha = (0..=steps)
            .map(|i| probe.alpha(ctx, m, &vertices, i as f32 / steps as f32))
            .collect::<Result<Vec<_>>>()?;
        let ops = GridOps::new(ctx)?;
        let (mut buckets, mut occupied) = (Vec::new(), Vec::new());
        for b in 0..settings.buckets as usize {
            let per = settings.times_per_bucket as usize;
            let max: Vec<f32> = (0..n)
                .map(|i| {
                    (b * per..=(b + 1) * per)
                        .map(|ti| alpha[ti][i])
                        .fold(0.0, f32::max)
                })
                .collect();
            let grid = DenseGrid::from_data(ctx, "bucket alpha", 1, res, bounds, Some(&max), None)?;
            let pooled = ops
                .max_pool3(ctx, &grid, "pooled bucket alpha")?
                .read(ctx)?;
            // Occupied after dilation, and never where the deformation mask drops samples.
            let mut bits = vec![false; n];
            for &i in &keep {
                bits[i] = pooled[i] as f64 > settings.alpha_thres;
            }
            occupied.push(bits.iter().filter(|&&o| o).count() as f64 / n.max(1) as f64);
            buckets.push(OccupancyMask::from_host(ctx, res, bounds, &bits)?);
        }
        Ok(Self {
            settings: *settings,
            buckets,
            occupied,
        })
    }
}

/// Most vertices a mask has: the deformation grid's, or a coarser grid over the same box
/// where that has more (the build evaluates the deformation MLP at every vertex and time).
const MAX_MASK_VERTICES: f64 = (1 << 18) as f64;

fn mask_resolution(deform: [u32; 3]) -> [u32; 3] {
    let n: f64 = deform.iter().map(|&r| r as f64).product();
    let scale = (MAX_MASK_VERTICES / n).cbrt().min(1.0);
    deform.map(|r| ((r as f64 * scale).floor() as u32).max(2))
}
