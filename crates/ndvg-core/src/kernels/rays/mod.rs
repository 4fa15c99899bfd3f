//! Ray batches, sample placement, empty-space filtering and compaction (`shaders/rays.wgsl`).
//!
//! One call of [`RaySampler::sample`] turns a list of (camera, pixel) requests into the
//! surviving samples of those rays, packed so that later kernels touch only them, each with
//! its ray id, position and distance, plus every ray's [start, end) segment.
//!
//! [`RaySampler::sample_in_parts`] runs a request list of any length in parts whose
//! candidates and surviving samples each fit one storage binding: the survivors are counted
//! on the GPU, and a part with too many is split at ray boundaries by its rays' measured
//! sample counts and sampled again, so per-sample buffers never outgrow the device.

use std::sync::Arc;

use crate::data::{Aabb, Camera};
use crate::gpu::{groups_1d, ComputeKernel, DeviceRows, GpuContext, GpuTensor, KernelSpec, Rows};
use crate::kernels::uniforms::rays::Params;
use crate::kernels::{Compaction, RowCounter, Scan};
use crate::{NdvgError, Result};

/// Floats per ray record on the GPU (origin, t_min, dir, t_max, jitter, padding).
pub const RAY_FLOATS: usize = crate::shared::rows::RAY_FLOATS as usize;

mod cameras;
mod parts;

pub use cameras::{camera_records, upload_cameras, NO_RAY};
pub use parts::{split_by_samples, PartsSummary};

/// A binary occupancy grid (one u32 per voxel, z fastest) over a box, looked up by nearest
/// voxel: the mask caches of the fine stage.
pub struct OccupancyMask {
    pub res: [u32; 3],
    pub bounds: Aabb,
    pub data: GpuTensor,
}

impl OccupancyMask {
    /// A copy of this mask, recorded into `enc` (GPU to GPU).
    pub fn duplicate(&self, ctx: &GpuContext, enc: &mut wgpu::CommandEncoder) -> Result<Self> {
        Ok(Self {
            res: self.res,
            bounds: self.bounds,
            data: self.data.duplicate(ctx, enc, &self.data.label)?,
        })
    }

    pub fn from_host(
        ctx: &GpuContext,
        res: [u32; 3],
        bounds: Aabb,
        occupied: &[bool],
    ) -> Result<Self> {
        let n = res.iter().map(|&r| r as usize).product::<usize>();
        if occupied.len() != n || res.iter().any(|&r| r < 2) {
            return Err(NdvgError::invalid(
                "OccupancyMask",
                format!("{} values for a {res:?} grid", occupied.len()),
            ));
        }
        let v: Vec<u32> = occupied.iter().map(|&o| o as u32).collect();
        Ok(Self {
            res,
            bounds,
            data: GpuTensor::from_slice(ctx, "occupancy mask", &v)?,
        })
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

/// Which rays to sample and how: `requests` are (camera, pixel) pairs against the uploaded
/// `cameras`; with a `mask`, only samples in its occupied voxels survive.
#[derive(Clone, Copy)]
pub struct SampleRequest<'a> {
    pub cameras: &'a GpuTensor,
    pub requests: &'a [[u32; 2]],
    pub settings: &'a SampleSettings,
    pub mask: Option<&'a OccupancyMask>,
}

/// Buffers of one batch, reused across calls (sized for `max_rays` x `steps_per_ray`).
pub struct SampleBatch {
    pub max_rays: u32,
    pub steps_per_ray: u32,
    pub n_rays: u32,
    /// Surviving samples after filtering; where the count stayed on the device
    /// ([`RaySampler::filter_on_device`]), the most there can be (see [`Self::rows`]).
    pub n_samples: u32,
    /// Index of the batch's first ray in the request list it is part of.
    pub first_ray: u32,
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
    /// The survivors' count on the device, for [`RaySampler::filter_on_device`] (made by
    /// [`Self::count_on_device`]).
    pub counted: Option<DeviceRows>,
    /// Whether the last filtering left its count on the device.
    on_device: bool,
}

/// Bytes per candidate sample in the largest candidate-sized buffer (`sample_geom`, a vec4).
const CANDIDATE_BYTES: u64 = 16;

impl SampleBatch {
    /// The most rays of `steps_per_ray` candidates each that one batch holds on this device.
    pub fn rays_that_fit(ctx: &GpuContext, steps_per_ray: u32) -> u32 {
        let by_binding = ctx.max_binding_bytes() / (CANDIDATE_BYTES * steps_per_ray.max(1) as u64);
        let by_index = (u32::MAX / 2) as u64 / steps_per_ray.max(1) as u64;
        by_binding.min(by_index).min(u32::MAX as u64) as u32
    }

    /// A batch for up to `max_rays` rays; an error where their candidates exceed one binding
    /// (see [`Self::rays_that_fit`]).
    pub fn new(ctx: &GpuContext, max_rays: u32, steps_per_ray: u32) -> Result<Self> {
        if max_rays > Self::rays_that_fit(ctx, steps_per_ray) {
            return Err(NdvgError::invalid(
                "SampleBatch",
                format!("{max_rays} rays x {steps_per_ray} steps is too many candidates for one batch on this device (at most {} rays); use fewer rays", Self::rays_that_fit(ctx, steps_per_ray)),
            ));
        }
        let cand = max_rays as u64 * steps_per_ray as u64;
        let c = cand as usize;
        Ok(Self {
            max_rays,
            steps_per_ray,
            n_rays: 0,
            n_samples: 0,
            first_ray: 0,
            requests: GpuTensor::empty(ctx, "ray requests", max_rays as usize * 2)?,
            rays: GpuTensor::empty(ctx, "rays", max_rays as usize * RAY_FLOATS)?,
            flags: GpuTensor::empty(ctx, "sample flags", c)?,
            prefix: GpuTensor::empty(ctx, "sample prefix", c)?,
            survivors: GpuTensor::empty(ctx, "survivors", c)?,
            count: GpuTensor::empty(ctx, "survivor count", 1)?,
            sample_ray: GpuTensor::empty(ctx, "sample ray", c)?,
            sample_geom: GpuTensor::empty(ctx, "sample geometry", c * 4)?,
            segments: GpuTensor::empty(ctx, "ray segments", max_rays as usize * 2)?,
            counted: None,
            on_device: false,
        })
    }

    /// The rows of the last filtering: its count from the host, or the device count.
    pub fn rows(&self) -> Rows<'_> {
        match (&self.counted, self.on_device) {
            (Some(d), true) => Rows::Device(d),
            _ => Rows::Host(self.n_samples),
        }
    }

    /// Gives the batch a device count of at most `capacity` survivors (what the buffers
    /// after sampling hold), with dispatch records for its consumers' `rows_per_group` and
    /// the sampler's own; kept where it already has those.
    pub fn count_on_device(
        &mut self,
        ctx: &GpuContext,
        capacity: u32,
        rows_per_group: &[u32],
    ) -> Result<()> {
        let mut sizes = rows_per_group.to_vec();
        sizes.push(WG);
        sizes.sort_unstable();
        sizes.dedup();
        if self
            .counted
            .as_ref()
            .is_some_and(|d| d.capacity == capacity && d.rows_per_group == sizes)
        {
            return Ok(());
        }
        self.counted = None;
        self.on_device = false;
        self.counted = Some(DeviceRows::new(
            ctx,
            "surviving samples (device count)",
            capacity,
            &sizes,
        )?);
        Ok(())
    }

    /// Fraction of candidate samples that survived the last filtering.
    pub fn kept_fraction(&self) -> f64 {
        self.n_samples as f64 / (self.n_rays as f64 * self.steps_per_ray as f64).max(1.0)
    }

    /// Surviving samples of each ray of the last sampling (from the segments, read back).
    pub fn samples_per_ray(&self, ctx: &GpuContext) -> Result<Vec<u32>> {
        let seg = self.segments.read_u32(ctx)?;
        Ok(seg[..2 * self.n_rays as usize]
            .chunks(2)
            .map(|s| s[1].saturating_sub(s[0]))
            .collect())
    }
}

pub struct RaySampler {
    generate: Arc<ComputeKernel>,
    flag: Arc<ComputeKernel>,
    gather: Arc<ComputeKernel>,
    segments: Arc<ComputeKernel>,
    scan: Scan,
    /// Bound where no occupancy mask filters (made once, not per dispatch).
    no_mask: GpuTensor,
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
            no_mask: GpuTensor::empty(ctx, "no mask", 1)?,
        })
    }

    /// Generates the rays of `requests` ((camera, pixel j * W + i) pairs), filters their
    /// candidate samples by the box and `mask`, and packs the survivors into `batch`.
    /// Waits for the GPU once to learn the number of survivors.
    pub fn sample(
        &self,
        ctx: &GpuContext,
        batch: &mut SampleBatch,
        cameras: &GpuTensor,
        requests: &[[u32; 2]],
        s: &SampleSettings,
        mask: Option<&OccupancyMask>,
    ) -> Result<()> {
        let request = SampleRequest {
            cameras,
            requests,
            settings: s,
            mask,
        };
        self.sample_range(ctx, batch, &request, 0)
    }

    /// Runs `each(batch, range)` over `requests` in consecutive ranges of rays, with `batch`
    /// holding the samples of `requests[range]` each time, such that no part has more than
    /// `batch.max_rays` rays or `max_samples` surviving samples. Each ray's jitter is the one
    /// it gets when the whole list is sampled at once. A part over `max_samples` is split by
    /// its rays' measured sample counts and sampled again (one extra sampling per split part).
    pub fn sample_in_parts(
        &self,
        ctx: &GpuContext,
        batch: &mut SampleBatch,
        request: &SampleRequest<'_>,
        max_samples: u32,
        mut each: impl FnMut(&mut SampleBatch, std::ops::Range<usize>) -> Result<()>,
    ) -> Result<PartsSummary> {
        let (requests, s) = (request.requests, request.settings);
        let mut summary = PartsSummary::default();
        let step = (batch.max_rays as usize).max(1);
        for start in (0..requests.len()).step_by(step) {
            let end = (start + step).min(requests.len());
            let part = SampleRequest {
                requests: &requests[start..end],
                ..*request
            };
            self.sample_range(ctx, batch, &part, start as u32)?;
            summary.samples += batch.n_samples as u64;
            summary.candidates += (end - start) as u64 * s.steps_per_ray as u64;
            if batch.n_samples <= max_samples {
                summary.parts += 1;
                each(batch, start..end)?;
                continue;
            }
            let counts = batch.samples_per_ray(ctx)?;
            let parts = split_by_samples(&counts, max_samples).ok_or_else(|| {
                NdvgError::invalid(&self.gather.name, format!("a ray keeps {} samples, more than the {max_samples} one pass holds on this device", counts.iter().max().copied().unwrap_or(0)))
            })?;
            for part in parts {
                let range = start + part.start..start + part.end;
                let part = SampleRequest {
                    requests: &requests[range.clone()],
                    ..*request
                };
                self.sample_range(ctx, batch, &part, range.start as u32)?;
                summary.parts += 1;
                each(batch, range)?;
            }
        }
        Ok(summary)
    }

    /// [`Self::sample`] for requests that start at index `first_ray` of a longer list (the
    /// jitter hash counts rays from the list's start).
    pub fn sample_range(
        &self,
        ctx: &GpuContext,
        batch: &mut SampleBatch,
        request: &SampleRequest<'_>,
        first_ray: u32,
    ) -> Result<()> {
        let SampleRequest {
            cameras,
            requests,
            settings: s,
            mask,
        } = *request;
        if s.steps_per_ray != batch.steps_per_ray {
            return Err(NdvgError::invalid(
                &self.generate.name,
                format!(
                    "{} steps per ray for a batch of {} steps",
                    s.steps_per_ray, batch.steps_per_ray
                ),
            ));
        }
        self.generate(ctx, batch, cameras, requests, first_ray, s)?;
        self.filter_window(ctx, batch, s, mask, 0)
    }

    /// Generates the rays of `requests` into `batch.rays` (and clears its samples): the first
    /// half of [`Self::sample_range`], for callers that then filter the rays window by window.
    pub fn generate(
        &self,
        ctx: &GpuContext,
        batch: &mut SampleBatch,
        cameras: &GpuTensor,
        requests: &[[u32; 2]],
        first_ray: u32,
        s: &SampleSettings,
    ) -> Result<()> {
        let n_rays = requests.len() as u32;
        if n_rays > batch.max_rays {
            return Err(NdvgError::invalid(
                &self.generate.name,
                format!("{n_rays} rays for a batch of {}", batch.max_rays),
            ));
        }
        // Written so that a NaN distance fails too.
        if s.step_dist.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return Err(NdvgError::invalid(
                &self.generate.name,
                format!("step distance {} must be positive", s.step_dist),
            ));
        }
        let n_cams = (cameras.len / 16) as u32;
        if let Some(bad) = requests.iter().find(|r| r[0] >= n_cams) {
            return Err(NdvgError::invalid(
                &self.generate.name,
                format!("request for camera {} of {n_cams}", bad[0]),
            ));
        }
        batch.n_rays = n_rays;
        batch.n_samples = 0;
        batch.on_device = false;
        batch.first_ray = first_ray;
        if n_rays == 0 {
            return Ok(());
        }
        batch.requests.write(ctx, requests)?;
        let p = self.params(batch, s, None, 0);
        let u = crate::gpu_uniform(ctx, &p);
        let mut enc = ctx.encoder("ray generation");
        self.generate.dispatch(
            ctx,
            &mut enc,
            &[
                ("P", u.binding()),
                ("cameras", cameras.binding()),
                ("requests", batch.requests.binding()),
                ("rays_out", batch.rays.binding()),
            ],
            groups_1d(n_rays as u64, WG),
        )?;
        ctx.submit("ray generation", enc)
    }

    fn params(
        &self,
        batch: &SampleBatch,
        s: &SampleSettings,
        mask: Option<&OccupancyMask>,
        step_offset: u32,
    ) -> Params {
        let (mask_res, mask_bounds) = match mask {
            Some(m) => (m.res, m.bounds),
            None => ([2, 2, 2], s.bounds),
        };
        Params {
            box_min: s.bounds.min.to_array(),
            n_rays: batch.n_rays,
            box_max: s.bounds.max.to_array(),
            steps_per_ray: batch.steps_per_ray,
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
            ray_offset: batch.first_ray,
            step_offset,
            step_limit: s.steps_per_ray,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    /// Filters the candidates of steps `step_offset .. step_offset + batch.steps_per_ray` (below
    /// `s.steps_per_ray`) of the rays already in `batch` by the box and `mask`, and packs the
    /// survivors with their segments. Waits for the GPU once to learn the number of survivors.
    pub fn filter_window(
        &self,
        ctx: &GpuContext,
        batch: &mut SampleBatch,
        s: &SampleSettings,
        mask: Option<&OccupancyMask>,
        step_offset: u32,
    ) -> Result<()> {
        batch.n_samples = 0;
        batch.on_device = false;
        let n_rays = batch.n_rays;
        if n_rays == 0 {
            return Ok(());
        }
        let mask_buf = mask.map_or(&self.no_mask, |m| &m.data);
        let mut p = self.params(batch, s, mask, step_offset);
        let n_cand = n_rays * batch.steps_per_ray;
        let mut enc = ctx.encoder("ray sampling");
        let u = crate::gpu_uniform(ctx, &p);
        self.flag.dispatch(
            ctx,
            &mut enc,
            &[
                ("P", u.binding()),
                ("rays", batch.rays.binding()),
                ("mask", mask_buf.binding()),
                ("flags", batch.flags.binding()),
            ],
            groups_1d(n_cand as u64, WG),
        )?;
        self.scan.compact(
            ctx,
            &mut enc,
            n_cand,
            Compaction {
                flags: &batch.flags,
                prefix: &batch.prefix,
                indices: &batch.survivors,
                count: &batch.count,
            },
        )?;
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
                &[
                    ("P", u.binding()),
                    ("rays", batch.rays.binding()),
                    ("survivors", batch.survivors.binding()),
                    ("sample_ray", batch.sample_ray.binding()),
                    ("sample_geom", batch.sample_geom.binding()),
                ],
                groups_1d(batch.n_samples as u64, WG),
            )?;
            self.segments.dispatch(
                ctx,
                &mut enc,
                &[
                    ("P", u.binding()),
                    ("sample_ray_in", batch.sample_ray.binding()),
                    ("segments", batch.segments.binding()),
                ],
                groups_1d(batch.n_samples as u64, WG),
            )?;
        }
        ctx.submit("sample gather", enc)
    }
}

impl RaySampler {
    /// [`Self::filter_window`] (all steps) recorded into `enc` without waiting: the
    /// survivors' count stays on the device, in the batch's device count
    /// ([`SampleBatch::count_on_device`]), which `counter` fills. The count is clamped to its
    /// capacity: a larger one raises the count's overflow flag, and only that many survivors
    /// are packed (the rays past them get short or empty segments). The gather and segment
    /// kernels run over the count by indirect dispatch; `batch.n_samples` becomes the
    /// capacity, and [`SampleBatch::rows`] the device count.
    pub fn filter_on_device(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        batch: &mut SampleBatch,
        s: &SampleSettings,
        mask: Option<&OccupancyMask>,
        counter: &RowCounter,
    ) -> Result<()> {
        if s.steps_per_ray != batch.steps_per_ray {
            return Err(NdvgError::invalid(
                &self.flag.name,
                format!(
                    "{} steps per ray for a batch of {} steps",
                    s.steps_per_ray, batch.steps_per_ray
                ),
            ));
        }
        let n_rays = batch.n_rays;
        let n_cand = n_rays * batch.steps_per_ray;
        let rows = batch.counted.as_ref().ok_or_else(|| {
            NdvgError::invalid(
                &self.gather.name,
                "the batch has no device count (SampleBatch::count_on_device)",
            )
        })?;
        // The packed samples' buffers hold every candidate, so the capacity bounds them too.
        let capacity = rows.capacity.min(n_cand);
        let mask_buf = mask.map_or(&self.no_mask, |m| &m.data);
        let mut p = self.params(batch, s, mask, 0);
        let u = crate::gpu_uniform(ctx, &p);
        self.flag.dispatch(
            ctx,
            enc,
            &[
                ("P", u.binding()),
                ("rays", batch.rays.binding()),
                ("mask", mask_buf.binding()),
                ("flags", batch.flags.binding()),
            ],
            groups_1d(n_cand.max(1) as u64, WG),
        )?;
        self.scan.compact(
            ctx,
            enc,
            n_cand,
            Compaction {
                flags: &batch.flags,
                prefix: &batch.prefix,
                indices: &batch.survivors,
                count: &batch.count,
            },
        )?;
        counter.record(ctx, enc, &batch.count, rows)?;
        p.n_samples = capacity;
        let u = crate::gpu_uniform(ctx, &p);
        enc.clear_buffer(&batch.segments.buffer, 0, None);
        let count_field = std::mem::offset_of!(Params, n_samples);
        let gather = [
            ("P", u.binding()),
            ("rays", batch.rays.binding()),
            ("survivors", batch.survivors.binding()),
            ("sample_ray", batch.sample_ray.binding()),
            ("sample_geom", batch.sample_geom.binding()),
        ];
        self.gather.dispatch_rows(
            ctx,
            enc,
            &gather,
            u.field(count_field),
            Rows::Device(rows),
            WG,
        )?;
        let segments = [
            ("P", u.binding()),
            ("sample_ray_in", batch.sample_ray.binding()),
            ("segments", batch.segments.binding()),
        ];
        self.segments.dispatch_rows(
            ctx,
            enc,
            &segments,
            u.field(count_field),
            Rows::Device(rows),
            WG,
        )?;
        batch.n_samples = capacity;
        batch.on_device = true;
        Ok(())
    }
}
