//! Ray batches, sample placement, empty-space filtering and compaction (`shaders/rays.wgsl`).
//!
//! One call of [`RaySampler::sample`] turns a list of (camera, pixel) requests into the
//! surviving samples of those rays, packed so that later kernels touch only them, each with
//! its ray id, position and distance, plus every ray's [start, end) segment.

use std::sync::Arc;

use crate::data::{Aabb, Camera};
use crate::gpu::{groups_1d, ComputeKernel, GpuContext, GpuTensor, KernelSpec};
use crate::kernels::Scan;
use crate::{NdvgError, Result};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    box_min: [f32; 3],
    n_rays: u32,
    box_max: [f32; 3],
    steps_per_ray: u32,
    mask_min: [f32; 3],
    use_mask: u32,
    mask_max: [f32; 3],
    seed: u32,
    mask_res: [u32; 3],
    jitter: u32,
    near: f32,
    far: f32,
    step_dist: f32,
    n_samples: u32,
}

/// Floats per ray record on the GPU (origin, t_min, dir, t_max, jitter, padding).
pub const RAY_FLOATS: usize = 12;

/// Uploads cameras as 4 vec4 each: camera-to-world rows (rotation | origin), then
/// (focal, width, height, 0).
pub fn upload_cameras(ctx: &GpuContext, cameras: &[Camera]) -> Result<GpuTensor> {
    let mut data = Vec::with_capacity(cameras.len() * 16);
    for c in cameras {
        for r in 0..3 {
            let row = c.rotation.row(r);
            data.extend([row.x, row.y, row.z, c.origin[r]]);
        }
        data.extend([c.focal, c.width as f32, c.height as f32, 0.0]);
    }
    GpuTensor::from_slice(ctx, "cameras", &data)
}

/// A binary occupancy grid (one u32 per voxel, z fastest) over a box, looked up by nearest
/// voxel: the mask caches of the fine stage.
pub struct OccupancyMask {
    pub res: [u32; 3],
    pub bounds: Aabb,
    pub data: GpuTensor,
}

impl OccupancyMask {
    pub fn from_host(ctx: &GpuContext, res: [u32; 3], bounds: Aabb, occupied: &[bool]) -> Result<Self> {
        let n = res.iter().map(|&r| r as usize).product::<usize>();
        if occupied.len() != n || res.iter().any(|&r| r < 2) {
            return Err(NdvgError::invalid("OccupancyMask", format!("{} values for a {res:?} grid", occupied.len())));
        }
        let v: Vec<u32> = occupied.iter().map(|&o| o as u32).collect();
        Ok(Self { res, bounds, data: GpuTensor::from_slice(ctx, "occupancy mask", &v)? })
    }
}

/// Where and how densely rays are sampled.
#[derive(Clone, Copy, Debug)]
pub struct SampleSettings {
    pub bounds: Aabb,
    pub near: f32,
    pub far: f32,
    /// World distance between consecutive samples (stepsize x voxel size).
    pub step_dist: f32,
    pub steps_per_ray: u32,
    /// Per-ray jitter seed (training); `None` places the first sample at t_min (rendering).
    pub jitter_seed: Option<u32>,
}

/// Buffers of one batch, reused across calls (sized for `max_rays` x `steps_per_ray`).
pub struct SampleBatch {
    pub max_rays: u32,
    pub steps_per_ray: u32,
    pub n_rays: u32,
    /// Surviving samples after filtering.
    pub n_samples: u32,
    pub requests: GpuTensor,
    pub rays: GpuTensor,
    flags: GpuTensor,
    prefix: GpuTensor,
    survivors: GpuTensor,
    count: GpuTensor,
    /// Ray id of each surviving sample.
    pub sample_ray: GpuTensor,
    /// Position (xyz) and distance from the ray origin of each surviving sample.
    pub sample_geom: GpuTensor,
    /// [start, end) of each ray's samples.
    pub segments: GpuTensor,
}

impl SampleBatch {
    pub fn new(ctx: &GpuContext, max_rays: u32, steps_per_ray: u32) -> Result<Self> {
        let cand = max_rays as u64 * steps_per_ray as u64;
        if cand > u32::MAX as u64 / 2 || cand * 4 > ctx.max_binding_bytes() || cand * 16 > ctx.max_binding_bytes() {
            return Err(NdvgError::invalid("SampleBatch", format!("{max_rays} rays x {steps_per_ray} steps is too many candidates for one batch; use fewer rays")));
        }
        let c = cand as usize;
        Ok(Self {
            max_rays,
            steps_per_ray,
            n_rays: 0,
            n_samples: 0,
            requests: GpuTensor::empty(ctx, "ray requests", max_rays as usize * 2)?,
            rays: GpuTensor::empty(ctx, "rays", max_rays as usize * RAY_FLOATS)?,
            flags: GpuTensor::empty(ctx, "sample flags", c)?,
            prefix: GpuTensor::empty(ctx, "sample prefix", c)?,
            survivors: GpuTensor::empty(ctx, "survivors", c)?,
            count: GpuTensor::empty(ctx, "survivor count", 1)?,
            sample_ray: GpuTensor::empty(ctx, "sample ray", c)?,
            sample_geom: GpuTensor::empty(ctx, "sample geometry", c * 4)?,
            segments: GpuTensor::empty(ctx, "ray segments", max_rays as usize * 2)?,
        })
    }

    /// Fraction of candidate samples that survived the last filtering.
    pub fn kept_fraction(&self) -> f64 {
        self.n_samples as f64 / (self.n_rays as f64 * self.steps_per_ray as f64).max(1.0)
    }
}

pub struct RaySampler {
    generate: Arc<ComputeKernel>,
    flag: Arc<ComputeKernel>,
    gather: Arc<ComputeKernel>,
    segments: Arc<ComputeKernel>,
    scan: Scan,
}

const WG: u32 = 64;

impl RaySampler {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            generate: ctx.kernel(&KernelSpec::new("rays", "generate"))?,
            flag: ctx.kernel(&KernelSpec::new("rays", "flag_samples"))?,
            gather: ctx.kernel(&KernelSpec::new("rays", "gather_samples"))?,
            segments: ctx.kernel(&KernelSpec::new("rays", "ray_segments"))?,
            scan: Scan::new(ctx)?,
        })
    }

    /// Generates the rays of `requests` ((camera, pixel j * W + i) pairs), filters their
    /// candidate samples by the box and `mask`, and packs the survivors into `batch`.
    /// Waits for the GPU once to learn the number of survivors.
    pub fn sample(&self, ctx: &GpuContext, batch: &mut SampleBatch, cameras: &GpuTensor, requests: &[[u32; 2]], s: &SampleSettings, mask: Option<&OccupancyMask>) -> Result<()> {
        let n_rays = requests.len() as u32;
        if n_rays > batch.max_rays || s.steps_per_ray != batch.steps_per_ray {
            return Err(NdvgError::invalid(&self.generate.name, format!("{n_rays} rays x {} steps for a batch of {} x {}", s.steps_per_ray, batch.max_rays, batch.steps_per_ray)));
        }
        if !(s.step_dist > 0.0) {
            return Err(NdvgError::invalid(&self.generate.name, format!("step distance {} must be positive", s.step_dist)));
        }
        let n_cams = (cameras.len / 16) as u32;
        if let Some(bad) = requests.iter().find(|r| r[0] >= n_cams) {
            return Err(NdvgError::invalid(&self.generate.name, format!("request for camera {} of {n_cams}", bad[0])));
        }
        batch.n_rays = n_rays;
        let unused_mask;
        let (mask_buf, mask_res, mask_bounds) = match mask {
            Some(m) => (&m.data, m.res, m.bounds),
            None => {
                unused_mask = GpuTensor::empty(ctx, "no mask", 1)?;
                (&unused_mask, [2, 2, 2], s.bounds)
            }
        };
        let mut p = Params {
            box_min: s.bounds.min.to_array(),
            n_rays,
            box_max: s.bounds.max.to_array(),
            steps_per_ray: s.steps_per_ray,
            mask_min: mask_bounds.min.to_array(),
            use_mask: mask.is_some() as u32,
            mask_max: mask_bounds.max.to_array(),
            seed: s.jitter_seed.unwrap_or(0),
            mask_res,
            jitter: s.jitter_seed.is_some() as u32,
            near: s.near,
            far: s.far,
            step_dist: s.step_dist,
            n_samples: 0,
        };
        if n_rays == 0 {
            batch.n_samples = 0;
            return Ok(());
        }
        batch.requests.write(ctx, requests)?;
        let n_cand = n_rays * s.steps_per_ray;
        let mut enc = ctx.encoder("ray sampling");
        let u = crate::gpu_uniform(ctx, &p);
        self.generate.dispatch(
            ctx,
            &mut enc,
            &[(0, u.as_entire_binding()), (1, cameras.binding()), (2, batch.requests.binding()), (3, batch.rays.binding())],
            groups_1d(n_rays as u64, WG),
        )?;
        self.flag.dispatch(
            ctx,
            &mut enc,
            &[(0, u.as_entire_binding()), (4, batch.rays.binding()), (5, mask_buf.binding()), (6, batch.flags.binding())],
            groups_1d(n_cand as u64, WG),
        )?;
        self.scan.compact(ctx, &mut enc, &batch.flags, n_cand, &batch.prefix, &batch.survivors, &batch.count)?;
        ctx.submit("ray sampling", enc)?;
        batch.n_samples = batch.count.read_u32(ctx)?[0];

        p.n_samples = batch.n_samples;
        let u = crate::gpu_uniform(ctx, &p);
        let mut enc = ctx.encoder("sample gather");
        enc.clear_buffer(&batch.segments.buffer, 0, None);
        if batch.n_samples > 0 {
            self.gather.dispatch(
                ctx,
                &mut enc,
                &[(0, u.as_entire_binding()), (4, batch.rays.binding()), (7, batch.survivors.binding()), (8, batch.sample_ray.binding()), (9, batch.sample_geom.binding())],
                groups_1d(batch.n_samples as u64, WG),
            )?;
            self.segments.dispatch(
                ctx,
                &mut enc,
                &[(0, u.as_entire_binding()), (10, batch.sample_ray.binding()), (11, batch.segments.binding())],
                groups_1d(batch.n_samples as u64, WG),
            )?;
        }
        ctx.submit("sample gather", enc)
    }
}
