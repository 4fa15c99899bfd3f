//! The view-count learning rate (the reference's `pervoxel_lr`, [`StageConfig::pervoxel_lr`]):
//! per voxel of the density grid, the number of training views that see it, where a view
//! sees a voxel when the trilinear weights of its ray samples there add up to more than 1.
//! The stage scales Adam's step on each density voxel by its count over the largest count,
//! and starts voxels seen by [`FEW_VIEWS`] views or fewer empty.
//!
//! Samples are placed as the reference places them for the count: from each ray's entry into
//! the box (clamped to near..far), one every stepsize x the grid's voxel, with no jitter;
//! those inside the box are splatted into the grid with the grid-sampling kernel's backward.
//!
//! [`StageConfig::pervoxel_lr`]: crate::train::StageConfig::pervoxel_lr

use crate::data::{Aabb, Camera};
use crate::gpu::{GpuContext, GpuTensor};
use crate::kernels::{
    DenseGrid, GridGrads, GridSample, MatrixView, RaySampler, SampleBatch, SampleRequest,
    SampleSettings,
};
use crate::train::steps_per_ray;
use crate::{NdvgError, Result};

/// Voxels seen by this many views or fewer start empty ([`EMPTY_DENSITY`]).
///
/// [`EMPTY_DENSITY`]: crate::train::empty_space::EMPTY_DENSITY
pub const FEW_VIEWS: u32 = 2;
/// Most rays one counting pass samples.
const RAYS_PER_PASS: u32 = 4096;

/// Per voxel (the grid's order), how many training views see it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ViewCounts {
    pub res: [u32; 3],
    pub counts: Vec<u32>,
}

impl ViewCounts {
    /// Each voxel's learning-rate factor: its count over the largest (1 everywhere where no
    /// view sees any voxel).
    pub fn lr_scale(&self) -> Vec<f32> {
        let max = self.counts.iter().copied().max().unwrap_or(0);
        if max == 0 {
            return vec![1.0; self.counts.len()];
        }
        self.counts
            .iter()
            .map(|&c| (c as f64 / max as f64) as f32)
            .collect()
    }

    /// Whether voxel i is seen by [`FEW_VIEWS`] views or fewer.
    pub fn seen_by_few(&self, i: usize) -> bool {
        self.counts[i] <= FEW_VIEWS
    }

    pub fn max(&self) -> u32 {
        self.counts.iter().copied().max().unwrap_or(0)
    }
}

/// The count's sampling over a grid of `res` voxels spanning `bounds`: steps of `stepsize` x
/// the grid's voxel ((volume / voxels)^(1/3)), [`steps_per_ray`] of them, none jittered.
pub fn count_sampling(
    bounds: &Aabb,
    res: [u32; 3],
    near: f32,
    far: f32,
    stepsize: f32,
) -> SampleSettings {
    let voxels: f64 = res.iter().map(|&r| r as f64).product();
    let voxel = (bounds.volume() as f64 / voxels.max(1.0)).cbrt() as f32;
    SampleSettings {
        bounds: *bounds,
        near,
        far,
        step_dist: stepsize * voxel,
        steps_per_ray: steps_per_ray(res, stepsize),
        jitter_seed: None,
    }
}

/// Counts, for every voxel of a one-channel grid of `res` over `s.bounds`, the views of
/// `cameras` (uploaded as `gpu_cameras`, in the same order) that see it, casting the ray of
/// every `downrate`-th pixel in each direction.
pub fn count_views(
    ctx: &GpuContext,
    cameras: &[Camera],
    gpu_cameras: &GpuTensor,
    s: &SampleSettings,
    res: [u32; 3],
    downrate: u32,
) -> Result<ViewCounts> {
    if downrate == 0 {
        return Err(NdvgError::invalid(
            "count_views",
            "the pixel stride must be at least 1",
        ));
    }
    let weights = DenseGrid::zeros(ctx, "view-count weights", 1, res, s.bounds)?;
    // The backward reads the grid it differentiates only for point gradients: a second
    // buffer of the same shape, never written.
    let shape = DenseGrid::zeros(ctx, "view-count grid", 1, res, s.bounds)?;
    let rays = RAYS_PER_PASS.min(SampleBatch::rays_that_fit(ctx, s.steps_per_ray).max(1));
    let mut batch = SampleBatch::new(ctx, rays, s.steps_per_ray)?;
    let most = rays as usize * s.steps_per_ray as usize;
    let ones = GpuTensor::from_slice(ctx, "view-count ones", &vec![1.0f32; most])?;
    let sampler = RaySampler::new(ctx)?;
    let splat = GridSample::new(ctx)?;
    let mut counts = vec![0u32; weights.voxels()];
    for (view, cam) in cameras.iter().enumerate() {
        let requests: Vec<[u32; 2]> = (0..cam.height)
            .step_by(downrate as usize)
            .flat_map(|j| {
                (0..cam.width)
                    .step_by(downrate as usize)
                    .map(move |i| [view as u32, j * cam.width + i])
            })
            .collect();
        sampler.sample_in_parts(
            ctx,
            &mut batch,
            &SampleRequest {
                cameras: gpu_cameras,
                requests: &requests,
                settings: s,
                mask: None,
            },
            most as u32,
            |batch, _| {
                if batch.n_samples == 0 {
                    return Ok(());
                }
                let mut enc = ctx.encoder("view-count splat");
                splat.backward(
                    ctx,
                    &mut enc,
                    &shape,
                    MatrixView::dense(&batch.sample_geom, 4),
                    batch.n_samples,
                    GridGrads {
                        values: MatrixView::dense(&ones, 1),
                        grid: &weights,
                        points: None,
                    },
                )?;
                ctx.submit("view-count splat", enc)
            },
        )?;
        for (count, w) in counts.iter_mut().zip(weights.read(ctx)?) {
            *count += (w > 1.0) as u32;
        }
        let mut enc = ctx.encoder("view-count clear");
        weights.clear(&mut enc);
        ctx.submit("view-count clear", enc)?;
    }
    Ok(ViewCounts { res, counts })
}
