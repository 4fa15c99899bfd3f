//! A stage's sizes: grid levels of progressive scaling, what a run needs of the device, and
//! how its model samples and composites rays (step, interval, near and far).

use super::*;

/// Grid sizes at one level of progressive scaling.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridLevel {
    pub radiance: [u32; 3],
    pub deform: [u32; 3],
    /// The deformation grid's voxel edge (samples are spaced on it).
    pub deform_voxel: f32,
}

/// The levels of progressive scaling over `bounds`, the full budgets last. With k scaling
/// steps every grid starts at 1/2^k of its voxel budget and doubles at each step: the
/// reference scales the deformation grid along with the radiance grids, so early fine steps
/// also take fewer, longer samples per ray.
pub fn grid_levels(bounds: &Aabb, cfg: &StageConfig) -> Vec<GridLevel> {
    let k = cfg.scaling_steps.len() as u32;
    (0..=k)
        .map(|i| {
            level_for(
                bounds,
                (cfg.radiance_voxels >> (k - i)).max(8),
                (cfg.deform_voxels >> (k - i)).max(8),
            )
        })
        .collect()
}

/// Both grids' sizes for their voxel budgets over `bounds`.
pub(super) fn level_for(bounds: &Aabb, radiance_voxels: u64, deform_voxels: u64) -> GridLevel {
    let (radiance, _) = grid_for_budget(bounds, radiance_voxels);
    let (deform, deform_voxel) = grid_for_budget(bounds, deform_voxels);
    GridLevel {
        radiance,
        deform,
        deform_voxel,
    }
}

/// What a run needs of the device at most (bytes), before it starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DeviceNeeds {
    /// Parameters, gradients and both Adam moments of the coarse and the fine model (the
    /// coarse one is alive while the fine one is built from it).
    pub parameters: u64,
    /// The candidate buffers of both stages' ray batches, and the masks.
    pub fixed: u64,
    /// Per-step buffers of both stages, sized as if every candidate sample of every ray
    /// survived the filters (where they do not, the run takes less).
    pub batches: u64,
    /// Bytes of step buffers per sample one batch holds.
    pub per_sample: u64,
    pub total: u64,
}

/// The fewest samples a batch may be split down to before a run is refused for memory.
pub const MIN_BATCH_SAMPLES: u64 = 1 << 14;

/// Estimates [`DeviceNeeds`] for `cfg` on `scene`: the parameter counts from the voxel
/// budgets over the scene's box, and the bytes per sample and per candidate measured by
/// allocating small step buffers and batches on `ctx` (so the estimate follows the code).
pub fn device_needs(
    ctx: &GpuContext,
    scene: &Scene,
    cfg: &crate::train::TrainConfig,
) -> Result<DeviceNeeds> {
    let held = || ctx.tensor_bytes().0;
    let kernels = ModelKernels::new(ctx)?;
    let (samples, rays) = (4096u64, 64u32);
    let before = held();
    let motion = cfg.effects.motion_on();
    let view_dependent = cfg.effects.view_dependent_on();
    // The larger of the two stages' buffers: the fine stage's, with its colour MLP.
    let bufs = kernels.buffers(
        ctx,
        samples as u32,
        rays,
        BufferParts {
            motion,
            color_mlp: view_dependent,
        },
    )?;
    let per_sample = held().saturating_sub(before).div_ceil(samples);
    drop(bufs);
    let before = held();
    let batch = SampleBatch::new(ctx, rays, 64)?;
    let per_candidate = held().saturating_sub(before).div_ceil(rays as u64 * 64);
    drop(batch);
    let bounds = scene.frustum_box();
    let (mut parameters, mut fixed, mut batches) = (0u64, 0u64, 0u64);
    for (s, fine) in [(&cfg.coarse, false), (&cfg.fine, true)] {
        let level = level_for(&bounds, s.radiance_voxels, s.deform_voxels);
        let count = |r: [u32; 3]| r.iter().map(|&v| v as u64).product::<u64>();
        let (nd, nr) = (count(level.deform), count(level.radiance));
        let (colour_channels, colour_mlp) = if fine && view_dependent {
            (FEATURE_CHANNELS as u64, MlpShape::COLOR.n_params() as u64)
        } else {
            (3, 0)
        };
        let deformation = if motion {
            nd * DEFORM_CHANNELS as u64 + MlpShape::DEFORMATION.n_params() as u64
        } else {
            0
        };
        let params = nr * (1 + colour_channels) + deformation + colour_mlp;
        parameters += params * 4 * 4;
        let steps = steps_per_ray(level.deform, s.stepsize);
        let candidates = s.rays.min(SampleBatch::rays_that_fit(ctx, steps)) as u64 * steps as u64;
        let survivors = (s.rays as u64 * steps as u64).min(ModelKernels::max_samples(ctx) as u64);
        // The masks: one word per vertex of each grid.
        fixed += candidates * per_candidate + (nd + nr) * 4;
        batches += survivors * per_sample;
    }
    Ok(DeviceNeeds {
        parameters,
        fixed,
        batches,
        per_sample,
        total: parameters + fixed + batches,
    })
}

/// How a stage's model at grid `level` samples and composites its rays over `bounds`
/// between the scene's `near` and `far` planes (no jitter: rendering).
pub(crate) fn geometry_at(
    cfg: &StageConfig,
    bounds: &Aabb,
    level: GridLevel,
    near: f32,
    far: f32,
    background: f32,
) -> RenderGeometry {
    RenderGeometry {
        sampling: SampleSettings {
            bounds: *bounds,
            near,
            far,
            step_dist: cfg.stepsize * level.deform_voxel,
            steps_per_ray: steps_per_ray(level.deform, cfg.stepsize),
            jitter_seed: None,
        },
        composite: CompositeSettings {
            shift: alpha_shift(cfg.alpha_init),
            interval: interval(cfg.stepsize, level.deform_voxel, voxel_base(bounds, cfg)),
            bg: background as f64,
            far: far as f64,
            t_stop: 0.0,
        },
        color_thres: cfg.fast_color_thres,
    }
}

/// The voxel the compositing interval is measured against: that of the stage's
/// `deform_voxels_base` budget over its box (the reference's deform_num_voxels_base).
pub(super) fn voxel_base(bounds: &Aabb, cfg: &StageConfig) -> f32 {
    grid_for_budget(bounds, cfg.deform_voxels_base.unwrap_or(cfg.deform_voxels)).1
}

/// The radiance grid's voxel-size ratio at the stage's full budget: its voxel over that of
/// `radiance_voxels_base` (the interval the fine-stage masks activate coarse density over).
pub fn radiance_voxel_ratio(bounds: &Aabb, cfg: &StageConfig) -> f64 {
    let voxel = |n: u64| grid_for_budget(bounds, n).1 as f64;
    voxel(cfg.radiance_voxels) / voxel(cfg.radiance_voxels_base.unwrap_or(cfg.radiance_voxels))
}

/// The compositing interval: stepsize x the deformation grid's voxel-size ratio (its voxel
/// against the base budget's; with the base at the stage's own budget, 1 outside
/// progressive scaling).
pub(super) fn interval(stepsize: f32, voxel: f32, voxel_base: f32) -> f64 {
    stepsize as f64 * (voxel as f64 / voxel_base as f64)
}
