//! The renderer: a trained model seen from a camera at a time, an inference path with no
//! optimiser, loss or gradient buffers.
//!
//! Rays are marched front to back in windows of [`RenderOptions::window`] steps. Per window
//! the surviving samples go through the deformation module and the density grid, the
//! marching compositor gives their weights from each ray's running transmittance, colour is
//! evaluated only where the weight exceeds the model's colour threshold, and the window is
//! added to the ray's state. A ray whose transmittance falls below
//! [`RenderOptions::t_stop`] is closed, so the samples behind a surface never reach either
//! MLP. Batches of rays are sized so that one window's samples always fit one storage
//! binding.
//!
//! [`TrainedModel`] is a model the renderer can own: loaded from a checkpoint
//! (`TrainedModel::from_checkpoint`) or copied on the GPU from a running stage
//! (`Stage::snapshot`), without gradient or optimiser buffers, and `Send + Sync`, so one
//! `Arc<TrainedModel>` can pass from a training thread to a viewer's renderer.

pub mod images;
pub mod occupancy;
pub mod probe;

pub use images::{Channel, ChannelScale};
pub use occupancy::{TimeMaskSettings, TimeMasks};

use crate::data::Camera;
use crate::gpu::{GpuContext, GpuTensor};
use crate::kernels::composite::{CompositeInput, MarchRays, MARCH_STATE};
use crate::kernels::rays::{upload_cameras, RAY_FLOATS};
use crate::kernels::{
    CompositeSettings, Marcher, OccupancyMask, RaySampler, SampleBatch, SampleSettings,
};
use crate::model::{BufferParts, Model, ModelKernels, StepBuffers};
use crate::Result;

/// Where a model's rays are sampled and how its samples composite: what rendering needs
/// besides the parameters (a stage's settings at its current grid level).
#[derive(Clone, Copy, Debug)]
pub struct RenderGeometry {
    pub sampling: SampleSettings,
    pub composite: CompositeSettings,
    /// Samples of weight at most this get no colour (the fine stage's fast_color_thres).
    pub color_thres: f32,
}

/// A trained model as the renderer reads it.
#[derive(Clone, Copy)]
pub struct RenderModel<'m> {
    pub model: &'m Model,
    /// World-space samples in empty voxels of this mask are skipped (fine stage).
    pub deform_mask: Option<&'m OccupancyMask>,
    /// Where present (and the deformation is on), samples are skipped in the empty voxels of
    /// their time's bucket instead: a tighter mask built from the trained model.
    pub time_masks: Option<&'m TimeMasks>,
    pub geometry: RenderGeometry,
    /// Where the model learned per-camera gains (`add_cam`): a scored view of a trained
    /// camera is compared times its camera's gain.
    pub camera_gains: Option<&'m crate::model::CameraGains>,
}

/// A trained model that owns its parameters: what a renderer needs and nothing a training
/// step needs (no gradients, optimiser state or scene).
pub struct TrainedModel {
    /// Parameters only ([`Model::grads`] is `None`).
    pub model: Model,
    pub deform_mask: Option<OccupancyMask>,
    /// Render-time occupancy by time ([`TrainedModel::build_time_masks`]).
    pub time_masks: Option<TimeMasks>,
    pub geometry: RenderGeometry,
    /// The stage ("coarse" or "fine") and iteration the parameters are from.
    pub stage: String,
    pub step: u32,
    /// Per-camera gains (`add_cam`), where the model learned them.
    pub camera_gains: Option<crate::model::CameraGains>,
}

// A viewer shares one model between its training thread and its renderer.
const _: () = {
    const fn shareable<T: Send + Sync>() {}
    shareable::<TrainedModel>()
};

impl std::fmt::Debug for TrainedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainedModel")
            .field("stage", &self.stage)
            .field("step", &self.step)
            .field("bounds", &self.model.bounds)
            .field("geometry", &self.geometry)
            .finish_non_exhaustive()
    }
}

impl TrainedModel {
    /// The model as [`Renderer::render`] reads it.
    pub fn view(&self) -> RenderModel<'_> {
        RenderModel {
            model: &self.model,
            deform_mask: self.deform_mask.as_ref(),
            time_masks: self.time_masks.as_ref(),
            geometry: self.geometry,
            camera_gains: self.camera_gains.as_ref(),
        }
    }

    /// Builds the render-time occupancy masks ([`TimeMasks`]) of this model; returns the
    /// seconds it took.
    pub fn build_time_masks(
        &mut self,
        ctx: &GpuContext,
        settings: &TimeMaskSettings,
    ) -> Result<f64> {
        let t0 = std::time::Instant::now();
        let masks = TimeMasks::build(ctx, &ModelKernels::new(ctx)?, &self.view(), settings)?;
        self.time_masks = Some(masks);
        Ok(t0.elapsed().as_secs_f64())
    }
}

/// Choices for one rendered view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Time in [0, 1].
    pub time: f32,
    /// With `false`, the canonical space: no deformation (x' = x) and no occlusion.
    pub deformation: bool,
    /// A ray stops once its transmittance is below this (0 marches every sample).
    pub t_stop: f32,
    /// Steps per marching window: smaller windows stop rays sooner, larger ones take
    /// fewer passes.
    pub window: u32,
}

impl RenderOptions {
    pub fn at(time: f32) -> Self {
        Self {
            time,
            deformation: true,
            t_stop: 1e-3,
            window: 32,
        }
    }
}

/// One rendered view: RGB (row-major, interleaved), depth, accumulated opacity and the
/// expected deformation magnitude (sum of w |dx|) per pixel.
#[derive(Clone, Debug)]
pub struct RenderedView {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<f32>,
    pub depth: Vec<f32>,
    pub opacity: Vec<f32>,
    pub motion: Vec<f32>,
    /// Samples that reached the model, over the whole view.
    pub samples: u64,
    /// Batches of samples the view took (windows of ray batches, or parts of them).
    pub parts: u32,
}

impl RenderedView {
    /// Samples that reached the model per pixel.
    pub fn samples_per_ray(&self) -> f64 {
        self.samples as f64 / (self.width as f64 * self.height as f64).max(1.0)
    }
}

/// One rendered frame with its scores against the frame's image.
#[derive(Clone, Debug)]
pub struct ScoredView {
    pub view: RenderedView,
    pub psnr: f64,
    /// NaN below SSIM's 11-pixel window.
    pub ssim: f64,
    /// The rendered opacity's silhouette against the frame's alpha
    /// ([`crate::metrics::silhouette_iou`]); `None` for an opaque frame (a real capture's),
    /// which has no silhouette to score.
    pub silhouette_iou: Option<f64>,
    /// Seconds spent rendering it.
    pub render_s: f64,
}

/// Most rays in one batch (fewer where a window of them would not fit one binding).
const MAX_BATCH_RAYS: u32 = 8192;

/// Renders views of trained models; owns its kernels and reusable buffers.
pub struct Renderer {
    kernels: ModelKernels,
    sampler: RaySampler,
    marcher: Marcher,
    /// Buffers sized for (rays per batch, window, model parts): rebuilt when one changes.
    work: Option<Work>,
    /// What [`Renderer::score_view`] renders with (its time is the frame's).
    defaults: RenderOptions,
    /// The last camera rendered, as the ray kernels read it: a lens camera's record holds
    /// every pixel's undistorted ray, worked out on the host, so the same camera again (a
    /// viewer scrubbing time) reuses it.
    last_camera: Option<(Camera, GpuTensor)>,
}

struct Work {
    rays: u32,
    window: u32,
    /// The parts of the model the buffers serve.
    parts: BufferParts,
    batch: SampleBatch,
    bufs: StepBuffers,
    state: GpuTensor,
    ray_time: GpuTensor,
}

impl Renderer {
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Self {
            kernels: ModelKernels::new(ctx)?,
            sampler: RaySampler::new(ctx)?,
            marcher: Marcher::new(ctx)?,
            work: None,
            defaults: RenderOptions::at(0.0),
            last_camera: None,
        })
    }

    /// The options [`Renderer::score_view`] uses (all but the time).
    pub fn with_options(mut self, defaults: RenderOptions) -> Self {
        self.defaults = defaults;
        self
    }

    fn work(&mut self, ctx: &GpuContext, window: u32, parts: BufferParts) -> Result<&mut Work> {
        let max_samples = ModelKernels::max_samples(ctx);
        let rays = MAX_BATCH_RAYS
            .min(max_samples / window)
            .min(SampleBatch::rays_that_fit(ctx, window));
        if rays == 0 {
            return Err(crate::NdvgError::invalid("Renderer", format!("a window of {window} steps does not fit one storage binding ({} bytes); use a smaller window", ctx.max_binding_bytes())));
        }
        if self
            .work
            .as_ref()
            .is_none_or(|w| w.rays != rays || w.window != window || w.parts != parts)
        {
            // The old buffers go first, so both sets are never alive at once.
            self.work = None;
            self.work = Some(Work {
                rays,
                window,
                parts,
                batch: SampleBatch::new(ctx, rays, window)?,
                bufs: self
                    .kernels
                    .inference_buffers(ctx, rays * window, rays, parts)?,
                state: GpuTensor::empty(ctx, "march state", (rays * MARCH_STATE) as usize)?,
                ray_time: GpuTensor::empty(ctx, "render ray times", rays as usize)?,
            });
        }
        self.work
            .as_mut()
            .ok_or_else(|| crate::NdvgError::invalid("Renderer", "no work buffers"))
    }

    /// Renders a dataset frame's camera at its time and scores it against its image.
    pub fn score_view(
        &mut self,
        ctx: &GpuContext,
        m: &RenderModel,
        frame: &crate::data::Frame,
    ) -> Result<ScoredView> {
        let t0 = std::time::Instant::now();
        let view = self.render(
            ctx,
            m,
            &frame.camera,
            &RenderOptions {
                time: frame.time,
                ..self.defaults
            },
        )?;
        let render_s = t0.elapsed().as_secs_f64();
        let mut view = view;
        if let Some(g) = m.camera_gains {
            g.apply(frame.camera_id, &mut view.rgb);
        }
        let psnr = crate::metrics::psnr(&view.rgb, &frame.rgb);
        let ssim = if view.width >= 11 && view.height >= 11 {
            crate::metrics::ssim(
                &view.rgb,
                &frame.rgb,
                view.width as usize,
                view.height as usize,
            )
        } else {
            f64::NAN
        };
        let silhouette_iou = frame
            .alpha
            .iter()
            .any(|&a| a < 1.0)
            .then(|| crate::metrics::silhouette_iou(&view.opacity, &frame.alpha));
        Ok(ScoredView {
            view,
            psnr,
            ssim,
            silhouette_iou,
            render_s,
        })
    }

    /// Renders `camera` (any resolution) at `opts.time`.
    pub fn render(
        &mut self,
        ctx: &GpuContext,
        m: &RenderModel,
        camera: &Camera,
        opts: &RenderOptions,
    ) -> Result<RenderedView> {
        let window = opts
            .window
            .clamp(1, m.geometry.sampling.steps_per_ray.max(1));
        let cameras = match self.last_camera.take() {
            Some((c, t)) if c == *camera => t,
            _ => upload_cameras(ctx, std::slice::from_ref(camera))?,
        };
        let n_px = camera.width * camera.height;
        let mut view = RenderedView {
            width: camera.width,
            height: camera.height,
            rgb: Vec::with_capacity(n_px as usize * 3),
            depth: Vec::with_capacity(n_px as usize),
            opacity: Vec::with_capacity(n_px as usize),
            motion: Vec::with_capacity(n_px as usize),
            samples: 0,
            parts: 0,
        };
        let mut sampling = m.geometry.sampling;
        sampling.jitter_seed = None;
        let composite = CompositeSettings {
            t_stop: opts.t_stop as f64,
            ..m.geometry.composite
        };
        let motion = m.model.deformation.is_some();
        let rays_per_batch = self.work(ctx, window, m.model.parts())?.rays;
        let (kernels, sampler, marcher) = (&self.kernels, &self.sampler, &self.marcher);
        let Some(w) = self.work.as_mut() else {
            unreachable!("work buffers were just made")
        };
        for start in (0..n_px).step_by(rays_per_batch as usize) {
            let rays = rays_per_batch.min(n_px - start);
            let requests: Vec<[u32; 2]> = (start..start + rays).map(|p| [0, p]).collect();
            sampler.generate(ctx, &mut w.batch, &cameras, &requests, start, &sampling)?;
            w.state.write(ctx, &Marcher::initial_state(rays))?;
            w.ray_time.write(ctx, &vec![opts.time; rays as usize])?;
            let mask = match m.time_masks {
                Some(t) if opts.deformation => Some(t.at(opts.time)),
                _ => m.deform_mask,
            };
            for step_offset in (0..sampling.steps_per_ray).step_by(window as usize) {
                sampler.filter_window(ctx, &mut w.batch, &sampling, mask, step_offset)?;
                let n = w.batch.n_samples;
                if n == 0 {
                    continue;
                }
                view.samples += n as u64;
                view.parts += 1;
                let (batch, b) = (&w.batch, &w.bufs);
                let mut enc = ctx.encoder("render window");
                if opts.deformation && motion {
                    kernels.gather_time(ctx, &mut enc, batch, &w.ray_time, b)?;
                    kernels.deform_and_density(ctx, &mut enc, m.model, &batch.sample_geom, n, b)?;
                } else {
                    // The canonical space (or a static model): no offsets to accumulate.
                    enc.clear_buffer(&b.motion.deform_out.buffer, 0, None);
                    kernels.canonical_and_density(
                        ctx,
                        &mut enc,
                        m.model,
                        &batch.sample_geom,
                        n,
                        b,
                    )?;
                }
                kernels.mask_canonical(ctx, &mut enc, m.model, n, b)?;
                let window = CompositeInput {
                    settings: &composite,
                    n_rays: rays,
                    n_samples: n,
                    samples: &b.composite.comp,
                    segments: &batch.segments,
                };
                marcher.weights(ctx, &mut enc, window, &w.state, &b.composite.sample_out)?;
                kernels.color_weighted_samples(
                    ctx,
                    &mut enc,
                    m.model,
                    m.geometry.color_thres,
                    batch,
                    b,
                )?;
                let march = MarchRays {
                    state: &w.state,
                    records: &batch.rays,
                };
                marcher.accumulate(
                    ctx,
                    &mut enc,
                    window,
                    &b.composite.sample_out,
                    &b.motion.deform_out,
                    march,
                )?;
                ctx.submit("render window", enc)?;
            }
            let mut enc = ctx.encoder("render finish");
            marcher.finish(
                ctx,
                &mut enc,
                &composite,
                rays,
                &w.state,
                &w.bufs.composite.ray_out,
            )?;
            ctx.submit("render finish", enc)?;
            let out = w.bufs.composite.ray_out.read_f32(ctx)?;
            let state = w.state.read_f32(ctx)?;
            for r in 0..rays as usize {
                view.rgb.extend_from_slice(&out[6 * r..6 * r + 3]);
                view.depth.push(out[6 * r + 3]);
                view.opacity.push(1.0 - out[6 * r + 4]);
                view.motion.push(state[MARCH_STATE as usize * r + 6]);
            }
        }
        debug_assert_eq!(
            RAY_FLOATS, 12,
            "march_accumulate closes rays in 12-float records"
        );
        self.last_camera = Some((*camera, cameras));
        Ok(view)
    }
}
