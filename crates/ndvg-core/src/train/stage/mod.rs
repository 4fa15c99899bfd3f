//! The two stages of the schedule. Coarse: the deformation module with a density grid and a
//! 3-channel colour grid over the camera-frustum box, trained with progressive image
//! sampling. Fine: over the tight box from the coarse model, with the mask caches filtering
//! samples, a 12-channel feature grid and the colour MLP, the deformation module carried
//! over from the coarse stage, and progressive scaling of all the grids.

use crate::data::{Aabb, Scene};
use crate::gpu::{DeviceRows, GpuContext, GpuTensor, LateRead, Rows};
use crate::kernels::mlp::MlpShape;
use crate::kernels::rays::upload_cameras;
use crate::kernels::rays::PartsSummary;
use crate::kernels::{CompositeSettings, RaySampler, RowCounter, SampleBatch, SampleSettings};
use crate::kernels::{DenseGrid, GridOps, GridSample, MatrixView, OccupancyMask};
use crate::model::losses::totals as loss_slots;
use crate::model::{BufferParts, HostColor, HostDeformation, LossScope, LossWeights, Model, ModelGrads, ModelKernels, StepBuffers};
use crate::model::{Canonical, DEFORM_CHANNELS, FEATURE_CHANNELS};
use crate::render::{RenderGeometry, RenderModel, RenderOptions, Renderer, TrainedModel};
use crate::shared::alpha_shift;
use crate::train::effects::EffectSettings;
use crate::train::empty_space::{mask_empty_space, mask_near_cameras};
use crate::train::fine_prep::{FinePrep, OccupancyGrid};
use crate::train::optim::SkippedSteps;
use crate::train::{grid_for_budget, steps_per_ray, GroupSpec, Optimizer, Pcg32, StageConfig};
use crate::Result;

const RAY_TARGET: usize = crate::shared::rows::RAY_TARGET as usize;

mod checkpoint;

/// What one logged step measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct StepStats {
    pub step: u32,
    pub photo: f64,
    pub bg: f64,
    /// The silhouette term (0 unless its weight is set).
    pub alpha: f64,
    pub deform_reg: f64,
    pub ptc: f64,
    /// PSNR of the batch's rays against their pixels.
    pub psnr: f64,
    pub samples: u32,
    pub kept_fraction: f64,
    /// Share of the batch's samples that got colour (below 1 with fast_color_thres).
    pub color_fraction: f64,
    /// Steps since the last logged one that the optimiser's guard did not apply
    /// (non-finite gradients), with the groups that caused them.
    pub skipped: SkippedSteps,
}

pub struct Stage<'a> {
    ctx: &'a GpuContext,
    scene: &'a Scene,
    pub cfg: StageConfig,
    pub model: Model,
    pub deform_res: [u32; 3],
    pub radiance_res: [u32; 3],
    kernels: ModelKernels,
    sampler: RaySampler,
    cameras: GpuTensor,
    batch: SampleBatch,
    bufs: StepBuffers,
    optim: Optimizer,
    rng: Pcg32,
    sampling: SampleSettings,
    composite: CompositeSettings,
    weights: LossWeights,
    ray_time: GpuTensor,
    target: GpuTensor,
    /// A logging step's loss totals, summed on the device ([`crate::model::losses::totals`]).
    loss_totals: GpuTensor,
    /// The loss totals and the optimiser guard's counts side by side: a logging step reads
    /// them back in one wait.
    readout: GpuTensor,
    /// Leave the survivors' count on the device (no wait in a step), where one batch holds
    /// the step's rays; off, every step waits for it (as the renderer does).
    pub counts_on_device: bool,
    /// The next step runs on the host's count, to size the buffers: at the stage's start,
    /// after a grid scaling and after an overflow, and while the rays need several parts.
    host_step_due: bool,
    counter: RowCounter,
    /// Each device step's (count, overflow flag, raw count), read a step or two later.
    late_counts: LateRead,
    /// Warnings for the run's log (overflows handled), taken by [`Self::take_notices`].
    notices: Vec<String>,
    pub step: u32,
    /// Fine stage: world-space samples in empty voxels of this mask are dropped.
    deform_mask: Option<OccupancyMask>,
    /// Fine stage: the canonical mask on the host; density in its empty space is held at
    /// [`crate::train::empty_space::EMPTY_DENSITY`] (set again after each scaling).
    empty_prior: Option<OccupancyGrid>,
    /// Voxel edge of the deformation grid at its base budget (`voxel_base`): the compositing interval is
    /// stepsize x (current voxel / this), as the reference's voxel-size ratio.
    deform_voxel_base: f32,
    /// Grid levels still to come, with the step at which each starts.
    pending_scales: Vec<(u32, GridLevel)>,
    /// Step of the last optimiser rebuild (the learning-rate decay restarts there).
    lr_origin: u32,
    /// Multiplies the learning rates: lowered after steps the guard refused.
    pub lr_factor: f64,
    /// Rendering and evaluation, made on first use.
    renderer: Option<Renderer>,
}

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
    (0..=k).map(|i| level_for(bounds, (cfg.radiance_voxels >> (k - i)).max(8), (cfg.deform_voxels >> (k - i)).max(8))).collect()
}

/// Both grids' sizes for their voxel budgets over `bounds`.
fn level_for(bounds: &Aabb, radiance_voxels: u64, deform_voxels: u64) -> GridLevel {
    let (radiance, _) = grid_for_budget(bounds, radiance_voxels);
    let (deform, deform_voxel) = grid_for_budget(bounds, deform_voxels);
    GridLevel { radiance, deform, deform_voxel }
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
pub fn device_needs(ctx: &GpuContext, scene: &Scene, cfg: &crate::train::TrainConfig) -> Result<DeviceNeeds> {
    let held = || ctx.tensor_bytes().0;
    let kernels = ModelKernels::new(ctx)?;
    let (samples, rays) = (4096u64, 64u32);
    let before = held();
    let motion = cfg.effects.motion_on();
    let view_dependent = cfg.effects.view_dependent_on();
    // The larger of the two stages' buffers: the fine stage's, with its colour MLP.
    let bufs = kernels.buffers(ctx, samples as u32, rays, BufferParts { motion, color_mlp: view_dependent })?;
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
        let (colour_channels, colour_mlp) = if fine && view_dependent { (FEATURE_CHANNELS as u64, MlpShape::COLOR.n_params() as u64) } else { (3, 0) };
        let deformation = if motion { nd * DEFORM_CHANNELS as u64 + MlpShape::DEFORMATION.n_params() as u64 } else { 0 };
        let params = nr * (1 + colour_channels) + deformation + colour_mlp;
        parameters += params * 4 * 4;
        let steps = steps_per_ray(level.deform, s.stepsize);
        let candidates = s.rays.min(SampleBatch::rays_that_fit(ctx, steps)) as u64 * steps as u64;
        let survivors = (s.rays as u64 * steps as u64).min(ModelKernels::max_samples(ctx) as u64);
        // The masks: one word per vertex of each grid.
        fixed += candidates * per_candidate + (nd + nr) * 4;
        batches += survivors * per_sample;
    }
    Ok(DeviceNeeds { parameters, fixed, batches, per_sample, total: parameters + fixed + batches })
}

/// A sample batch for up to `rays` rays of `steps` candidates, fewer where their candidates
/// exceed one storage binding (the step then samples its rays in several passes).
fn batch_for(ctx: &GpuContext, rays: u32, steps: u32) -> Result<SampleBatch> {
    let fit = SampleBatch::rays_that_fit(ctx, steps);
    if fit == 0 {
        return Err(crate::NdvgError::invalid("SampleBatch", format!("one ray of {steps} candidate samples exceeds the device's largest storage binding ({} bytes)", ctx.max_binding_bytes())));
    }
    SampleBatch::new(ctx, rays.min(fit), steps)
}

/// Grows `bufs` to hold `rays` rays and twice the `samples` a step was counted with. A
/// step's survivors vary with its rays and grow as the model fills in, so every count the
/// host takes leaves that headroom (never more than the batch's `candidates`, every sample
/// surviving, which the device estimate allows for, nor than one batch may hold): the device
/// steps that follow rarely overflow.
fn ensure_capacity(ctx: &GpuContext, kernels: &ModelKernels, bufs: &mut StepBuffers, samples: u32, rays: u32, candidates: u64) -> Result<()> {
    let (cap_samples, cap_rays) = bufs.capacity();
    let ceiling = candidates.min(ModelKernels::max_samples(ctx) as u64) as u32;
    let wanted = samples.saturating_mul(SAMPLE_HEADROOM).min(ceiling).max(samples);
    if wanted > cap_samples || rays > cap_rays {
        let want = wanted.max(cap_samples);
        let parts = bufs.parts();
        // The old buffers go first, so both sets are never alive at once.
        *bufs = kernels.buffers(ctx, 1, 1, parts)?;
        *bufs = kernels.buffers(ctx, want, rays.max(cap_rays), parts)?;
    }
    Ok(())
}

/// The step buffers hold this many times the survivors they are sized from.
const SAMPLE_HEADROOM: u32 = 2;

/// The rays of one training step: (camera, pixel) requests, their pixels' colours and alpha
/// [rays][4] and their frames' times.
#[derive(Clone, Debug, Default)]
pub struct RayDraw {
    pub requests: Vec<[u32; 2]>,
    pub target: Vec<f32>,
    pub times: Vec<f32>,
}

/// What a step's forward and backward measured (losses only when asked for).
#[derive(Clone, Debug, Default)]
pub struct GradientPass {
    pub photo: f64,
    pub bg: f64,
    /// The silhouette term (0 unless its weight is set).
    pub alpha: f64,
    pub deform_reg: f64,
    pub ptc: f64,
    /// Samples that got colour, over all parts.
    pub coloured: u64,
    /// Samples, candidates and parts of the step's rays.
    pub parts: PartsSummary,
}

impl GradientPass {
    /// Takes the loss terms from a step's totals ([`crate::model::losses::totals`]).
    fn set_losses(&mut self, totals: &[f32]) {
        let t = |slot: u32| totals.get(slot as usize).map_or(0.0, |&v| v as f64);
        (self.photo, self.bg, self.alpha) = (t(loss_slots::PHOTO), t(loss_slots::BACKGROUND), t(loss_slots::ALPHA));
        (self.deform_reg, self.ptc) = (t(loss_slots::DEFORM_REG), t(loss_slots::POINT_COLOR));
        let count = |slot: u32| totals.get(slot as usize).map_or(0, |c| c.to_bits() as u64);
        self.coloured += count(loss_slots::COLOURED);
        self.parts.samples += count(loss_slots::SAMPLES);
    }
}

fn mask_on_gpu(ctx: &GpuContext, m: &OccupancyGrid) -> Result<OccupancyMask> {
    OccupancyMask::from_host(ctx, m.res, m.bounds, &m.occupied)
}

fn optimizer_for(ctx: &GpuContext, cfg: &StageConfig, model: &Model) -> Result<Optimizer> {
    let sizes: Vec<Vec<usize>> = model.param_groups()?.iter().map(|g| g.iter().map(|(p, _)| p.len).collect()).collect();
    let mut specs = Vec::new();
    if model.deformation.is_some() {
        specs.push(GroupSpec { name: "deformation grid", lr: cfg.lr_grid, skip_zero_grad: cfg.skip_zero_grad, frozen: !cfg.deform_grid });
        specs.push(GroupSpec { name: "deformation MLP", lr: cfg.lr_mlp, skip_zero_grad: false, frozen: false });
    }
    specs.push(GroupSpec { name: "density", lr: cfg.lr_grid, skip_zero_grad: cfg.skip_zero_grad, frozen: false });
    specs.push(GroupSpec { name: "colour or feature grid", lr: cfg.lr_grid, skip_zero_grad: cfg.skip_zero_grad, frozen: false });
    if model.canonical.mlp().is_some() {
        specs.push(GroupSpec { name: "colour MLP", lr: cfg.lr_mlp, skip_zero_grad: false, frozen: false });
    }
    Optimizer::new(ctx, specs, &sizes)
}

/// Values of `src` at the vertices of a grid of `res` over `bounds`, channel-major: how the
/// fine stage inherits the coarse deformation grid over a different box.
fn sample_grid_at_vertices(ctx: &GpuContext, src: &DenseGrid, res: [u32; 3], bounds: &Aabb) -> Result<Vec<f32>> {
    let n = res.iter().map(|&r| r as usize).product::<usize>();
    let c = src.channels as usize;
    let mut out = vec![0.0f32; n * c];
    let gs = GridSample::new(ctx)?;
    // Points per pass: the points [m][3] and values [m][c] each within one storage binding.
    let chunk = n.min(1 << 18).min((ctx.max_binding_bytes() / (4 * c.max(3) as u64)) as usize).max(1);
    for start in (0..n).step_by(chunk) {
        let m = chunk.min(n - start);
        let pts: Vec<f32> = (start..start + m).flat_map(|i| crate::train::empty_space::grid_vertex(bounds, res, i).to_array()).collect();
        let points = GpuTensor::from_slice(ctx, "vertices", &pts)?;
        let values = GpuTensor::empty(ctx, "vertex values", m * c)?;
        let mut enc = ctx.encoder("resample onto fine box");
        gs.forward(ctx, &mut enc, src, MatrixView::dense(&points, 3), m as u32, MatrixView::dense(&values, c as u32))?;
        ctx.submit("resample onto fine box", enc)?;
        let v = values.read_f32(ctx)?;
        for k in 0..m {
            for ch in 0..c {
                out[ch * n + start + k] = v[k * c + ch];
            }
        }
    }
    Ok(out)
}

/// How a stage's model at grid `level` samples and composites its rays over `bounds`
/// between the scene's `near` and `far` planes (no jitter: rendering).
pub(crate) fn geometry_at(cfg: &StageConfig, bounds: &Aabb, level: GridLevel, near: f32, far: f32, background: f32) -> RenderGeometry {
    RenderGeometry {
        sampling: SampleSettings { bounds: *bounds, near, far, step_dist: cfg.stepsize * level.deform_voxel, steps_per_ray: steps_per_ray(level.deform, cfg.stepsize), jitter_seed: None },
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
fn voxel_base(bounds: &Aabb, cfg: &StageConfig) -> f32 {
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
fn interval(stepsize: f32, voxel: f32, voxel_base: f32) -> f64 {
    stepsize as f64 * (voxel as f64 / voxel_base as f64)
}

/// PyTorch's default Linear initialisation, U(-1/sqrt(in), 1/sqrt(in)) for weights and
/// biases, with the last layer at zero (so training starts from dx = 0, w_occ = 0.5).
/// With `zero_last_weights` false only the last bias is zero (the colour MLP, as in DVGO).
pub fn init_mlp(shape: &MlpShape, rng: &mut Pcg32, zero_last_weights: bool) -> Vec<f32> {
    let mut p = vec![0.0f32; shape.n_params()];
    let layers = shape.layers();
    for (l, ((nin, nout), (w, _))) in layers.iter().zip(shape.offsets()).enumerate() {
        let last = l + 1 == layers.len();
        if last && zero_last_weights {
            continue;
        }
        let bound = 1.0 / (*nin as f32).sqrt();
        let end = if last { w + nin * nout } else { w + nin * nout + nout };
        for v in &mut p[w..end] {
            *v = rng.uniform(-bound, bound);
        }
    }
    p
}

impl<'a> Stage<'a> {
    /// The scene the stage trains on.
    pub fn scene(&self) -> &'a Scene {
        self.scene
    }

    /// The coarse stage, from scratch, simulating what `effects` turns on: with motion, a
    /// deformation module (without, the model is static and has none), with or without its
    /// occlusion weights.
    pub fn new(ctx: &'a GpuContext, scene: &'a Scene, cfg: &StageConfig, seed: u64, effects: &EffectSettings) -> Result<Self> {
        let (motion, occlusion) = (effects.motion_on(), effects.occlusion_on());
        let bounds: Aabb = scene.frustum_box();
        // The coarse stage never scales: one level, the full budgets.
        let level = level_for(&bounds, cfg.radiance_voxels, cfg.deform_voxels);
        let (deform_res, radiance_res) = (level.deform, level.radiance);
        let mut rng = Pcg32::new(seed);
        let mlp = init_mlp(&MlpShape::DEFORMATION, &mut rng, true);
        let nd = deform_res.iter().map(|&r| r as usize).product::<usize>();
        let nr = radiance_res.iter().map(|&r| r as usize).product::<usize>();
        let mut density = vec![0.0; nr];
        let origins: Vec<glam::Vec3> = scene.train.frames.iter().map(|f| f.camera.origin).collect();
        let near_cam = mask_near_cameras(&mut density, &bounds, radiance_res, &origins, scene.near);
        let deform_grid = if motion { vec![0.0; DEFORM_CHANNELS as usize * nd] } else { Vec::new() };
        let deformation = motion.then_some(HostDeformation { res: deform_res, grid: &deform_grid, mlp: &mlp, occlusion });
        let model = Model::build(ctx, bounds, deformation, radiance_res, &density, HostColor::Grid(&vec![0.0; 3 * nr]))?;
        let steps = steps_per_ray(deform_res, cfg.stepsize);
        let kernels = ModelKernels::new(ctx)?;
        log::info!(
            "coarse stage: box {:?}..{:?}, deformation grid {}, radiance grids {radiance_res:?}, {steps} samples per ray, {near_cam} density voxels nearer a camera than the near plane held empty",
            bounds.min,
            bounds.max,
            match (motion, occlusion) {
                (false, _) => "none (motion off)".into(),
                (true, true) => format!("{deform_res:?}"),
                (true, false) => format!("{deform_res:?} (occlusion weights off)"),
            }
        );
        Self::assemble(ctx, scene, cfg, model, kernels, rng, level, None, None, Vec::new())
    }

    /// The parts both stages build the same way around their model.
    #[allow(clippy::too_many_arguments)]
    fn assemble(
        ctx: &'a GpuContext,
        scene: &'a Scene,
        cfg: &StageConfig,
        model: Model,
        kernels: ModelKernels,
        rng: Pcg32,
        level: GridLevel,
        deform_mask: Option<OccupancyMask>,
        empty_prior: Option<OccupancyGrid>,
        pending_scales: Vec<(u32, GridLevel)>,
    ) -> Result<Self> {
        let steps = steps_per_ray(level.deform, cfg.stepsize);
        let w = &cfg.weights;
        let model_bounds = model.bounds;
        let mut geometry = geometry_at(cfg, &model.bounds, level, scene.near, scene.far, scene.background);
        // Training jitters every ray's first sample (a new seed per step).
        geometry.sampling.jitter_seed = Some(0);
        Ok(Self {
            ctx,
            scene,
            cfg: cfg.clone(),
            deform_res: level.deform,
            radiance_res: level.radiance,
            sampler: RaySampler::new(ctx)?,
            cameras: upload_cameras(ctx, &scene.train.cameras())?,
            batch: batch_for(ctx, cfg.rays, steps)?,
            // Grown on demand to the batch's surviving samples.
            bufs: kernels.buffers(ctx, (cfg.rays * 16).min(ModelKernels::max_samples(ctx)), cfg.rays, model.parts())?,
            optim: optimizer_for(ctx, cfg, &model)?,
            kernels,
            rng,
            sampling: geometry.sampling,
            composite: geometry.composite,
            weights: LossWeights {
                bg: w.bg,
                alpha: w.alpha,
                deform_tv: w.deform_tv,
                deform_norm: w.deform_norm,
                canonical: w.canonical,
                ptc: w.ptc,
                color_thres: geometry.color_thres,
                deform_grid: cfg.deform_grid,
            },
            ray_time: GpuTensor::empty(ctx, "ray times", cfg.rays as usize)?,
            loss_totals: GpuTensor::zeros(ctx, "loss totals", loss_slots::LEN)?,
            readout: GpuTensor::zeros(ctx, "step readout", 1)?,
            counts_on_device: true,
            host_step_due: true,
            counter: RowCounter::new(ctx)?,
            late_counts: LateRead::new(ctx, "survivor counts", DeviceRows::HEADER_WORDS, 4),
            notices: Vec::new(),
            target: GpuTensor::empty(ctx, "ray targets", cfg.rays as usize * RAY_TARGET)?,
            model,
            step: 0,
            deform_mask,
            empty_prior,
            deform_voxel_base: voxel_base(&model_bounds, cfg),
            pending_scales,
            lr_origin: 0,
            lr_factor: 1.0,
            renderer: None,
        })
    }

    /// The fine stage, initialised from a trained coarse stage and what was derived from it;
    /// with `view_dependent`, colour from the feature grid and the colour MLP on the view
    /// direction, else from a colour grid.
    pub fn new_fine(coarse: &Stage<'a>, prep: &FinePrep, cfg: &StageConfig, seed: u64, view_dependent: bool) -> Result<Self> {
        let (ctx, scene) = (coarse.ctx, coarse.scene);
        let bounds = prep.bounds;
        let levels = grid_levels(&bounds, cfg);
        let first = levels[0];
        let mut rng = Pcg32::new(seed);
        // The deformation module (where the coarse model has one) carries over.
        let deformation = match &coarse.model.deformation {
            Some(d) => Some((sample_grid_at_vertices(ctx, &d.grid, first.deform, &bounds)?, d.mlp.read_f32(ctx)?, d.occlusion)),
            None => None,
        };
        let nr = first.radiance.iter().map(|&r| r as usize).product::<usize>();
        let color_mlp = init_mlp(&MlpShape::COLOR, &mut rng, false);
        let mut density = vec![0.0; nr];
        mask_empty_space(&mut density, &bounds, first.radiance, &prep.canonical_mask);
        let host = deformation.as_ref().map(|(grid, mlp, occlusion)| HostDeformation { res: first.deform, grid, mlp, occlusion: *occlusion });
        let channels = if view_dependent { FEATURE_CHANNELS as usize } else { 3 };
        let features = vec![0.0; channels * nr];
        let color = if view_dependent { HostColor::FeatureMlp { features: &features, mlp: &color_mlp } } else { HostColor::Grid(&features) };
        let mut model = Model::build(ctx, bounds, host, first.radiance, &density, color)?;
        model.canonical_mask = Some(mask_on_gpu(ctx, &prep.canonical_mask)?);
        let steps: Vec<u32> = levels.iter().map(|l| steps_per_ray(l.deform, cfg.stepsize)).collect();
        let show: Vec<([u32; 3], [u32; 3])> = levels.iter().map(|l| (l.deform, l.radiance)).collect();
        log::info!("fine stage: box {:?}..{:?}, (deformation, radiance) grids by level {show:?}, samples per ray {steps:?}", bounds.min, bounds.max);
        let pending = cfg.scaling_steps.iter().copied().zip(levels.into_iter().skip(1)).collect();
        let deform_mask = Some(mask_on_gpu(ctx, &prep.deform_mask)?);
        Self::assemble(ctx, scene, cfg, model, ModelKernels::new(ctx)?, rng, first, deform_mask, Some(prep.canonical_mask.clone()), pending)
    }

    /// At a progressive-scaling step: resample every grid (trilinear, corners aligned),
    /// subtract 1 from the raw density and hold the canonical mask's empty space empty again,
    /// respace the samples on the new deformation grid, and rebuild the optimiser.
    fn scale_grids(&mut self, level: GridLevel) -> Result<()> {
        let ctx = self.ctx;
        let ops = GridOps::new(ctx)?;
        let density = ops.resample(ctx, &self.model.density, level.radiance, "density")?;
        let mut d = density.read(ctx)?;
        for v in &mut d {
            *v -= 1.0;
        }
        if let Some(prior) = &self.empty_prior {
            mask_empty_space(&mut d, &self.model.bounds, level.radiance, prior);
        }
        density.write(ctx, &d)?;
        self.model.density = density;
        let canonical = match &self.model.canonical {
            Canonical::ColorGrid { grid } => Canonical::ColorGrid { grid: ops.resample(ctx, grid, level.radiance, "colour grid")? },
            Canonical::FeatureMlp { grid, mlp } => {
                let mlp_host = mlp.read_f32(ctx)?;
                Canonical::FeatureMlp { grid: ops.resample(ctx, grid, level.radiance, "feature grid")?, mlp: GpuTensor::from_slice(ctx, "colour MLP", &mlp_host)? }
            }
        };
        self.model.canonical = canonical;
        if let Some(d) = &mut self.model.deformation {
            d.grid = ops.resample(ctx, &d.grid, level.deform, "deformation grid")?;
        }
        // Gradient buffers for the new shapes (the old ones are released first).
        self.model.grads = None;
        self.model.grads = Some(ModelGrads::for_model(ctx, &self.model)?);
        self.set_deform_geometry(level)?;
        self.radiance_res = level.radiance;
        self.optim = optimizer_for(ctx, &self.cfg, &self.model)?;
        self.lr_origin = self.step;
        // More samples per ray: the next step measures them on the host.
        self.host_step_due = true;
        log::info!("step {}: grids scaled to deformation {:?}, radiance {:?}; {} samples per ray", self.step, level.deform, level.radiance, self.sampling.steps_per_ray);
        Ok(())
    }

    /// Sample spacing, candidate count and compositing interval for the deformation grid of
    /// `level`.
    fn set_deform_geometry(&mut self, level: GridLevel) -> Result<()> {
        let steps = steps_per_ray(level.deform, self.cfg.stepsize);
        self.sampling.step_dist = self.cfg.stepsize * level.deform_voxel;
        self.sampling.steps_per_ray = steps;
        self.composite.interval = interval(self.cfg.stepsize, level.deform_voxel, self.deform_voxel_base);
        if steps != self.batch.steps_per_ray {
            self.batch = batch_for(self.ctx, self.cfg.rays, steps)?;
        }
        self.deform_res = level.deform;
        Ok(())
    }

    /// One optimisation step; with `measure`, reads back the batch's losses.
    pub fn step(&mut self, measure: bool) -> Result<Option<StepStats>> {
        let ctx = self.ctx;
        if let Some(&(at, level)) = self.pending_scales.first() {
            if self.step >= at {
                self.pending_scales.remove(0);
                self.scale_grids(level)?;
            }
        }
        self.handle_late_counts()?;
        let rays = self.draw_rays();
        let mut pass = self.record_gradients(&rays, measure)?;
        let mut enc = ctx.encoder("optimiser step");
        self.kernels.add_step_terms(ctx, &mut enc, &self.model, &self.weights)?;
        // Where the survivors' count stayed on the device, a step whose samples overflowed
        // their buffers is not applied; the host learns of it a step or two later.
        let device_count = match self.batch.rows() {
            Rows::Device(d) => Some(&d.words),
            Rows::Host(_) => None,
        };
        if let Some(words) = device_count {
            self.late_counts.record(ctx, &mut enc, words, 0)?;
        }
        let skip_if = device_count.map(|w| (w, DeviceRows::OVERFLOW_WORD));
        ctx.in_module(crate::model::modules::OPTIMISER, || self.optim.step(ctx, &mut enc, &self.model.param_groups()?, self.cfg.lr_scale(self.step - self.lr_origin) * self.lr_factor, skip_if))?;
        if measure {
            // The loss totals and the guard's counts into one buffer, read in one wait.
            let words = loss_slots::LEN + self.optim.count_words();
            if self.readout.len != words {
                self.readout = GpuTensor::zeros(ctx, "step readout", words)?;
            }
            enc.copy_buffer_to_buffer(&self.loss_totals.buffer, 0, &self.readout.buffer, 0, Some(4 * loss_slots::LEN as u64));
            self.optim.record_counts_copy(&mut enc, &self.readout, loss_slots::LEN);
        }
        ctx.submit("optimiser step", enc)?;
        // The step's work goes to the device now, while the host draws the next step's rays.
        ctx.flush()?;
        self.late_counts.submitted(ctx);
        self.step += 1;
        if !measure {
            return Ok(None);
        }
        let words = self.readout.read_u32(ctx)?;
        let totals: Vec<f32> = words[..loss_slots::LEN].iter().map(|&w| f32::from_bits(w)).collect();
        pass.set_losses(&totals);
        let skipped = self.optim.skipped_from(ctx, &words[loss_slots::LEN..])?;
        let n = pass.parts.samples;
        Ok(Some(StepStats {
            skipped,
            step: self.step,
            photo: pass.photo,
            bg: pass.bg,
            alpha: pass.alpha,
            deform_reg: pass.deform_reg,
            ptc: pass.ptc,
            color_fraction: pass.coloured as f64 / n.max(1) as f64,
            psnr: -10.0 * pass.photo.max(1e-12).log10(),
            samples: n.min(u32::MAX as u64) as u32,
            kept_fraction: pass.parts.kept_fraction(),
        }))
    }

    /// Draws the next step's rays: an image among those the schedule uses so far, then a
    /// pixel, per ray.
    pub fn draw_rays(&mut self) -> RayDraw {
        let split = &self.scene.train;
        let n_images = self.cfg.images_at(self.step, split.frames.len() as u32);
        let (w, h) = (self.scene.width, self.scene.height);
        let n = self.cfg.rays as usize;
        let mut draw = RayDraw { requests: Vec::with_capacity(n), target: Vec::with_capacity(n * RAY_TARGET), times: Vec::with_capacity(n) };
        for _ in 0..n {
            let img = self.rng.below(n_images);
            let px = self.rng.below(w * h);
            let f = &split.frames[img as usize];
            draw.requests.push([img, px]);
            draw.target.extend_from_slice(&f.rgb[px as usize * 3..px as usize * 3 + 3]);
            draw.target.push(f.alpha[px as usize]);
            draw.times.push(f.time);
        }
        self.sampling.jitter_seed = Some(self.rng.next_u32());
        draw
    }

    /// The forward and backward of `rays` without the optimiser: leaves the step's gradients
    /// (less the step-wide terms of [`ModelKernels::add_step_terms`]) in the model's gradient
    /// buffers. Rays whose samples exceed one batch run in parts whose gradients add up to
    /// those of the whole; with `measure`, the losses are read back (one wait).
    pub fn compute_gradients(&mut self, rays: &RayDraw, measure: bool) -> Result<GradientPass> {
        let mut pass = self.record_gradients(rays, measure)?;
        if measure {
            pass.set_losses(&self.loss_totals.read_f32(self.ctx)?);
        }
        Ok(pass)
    }

    /// [`Self::compute_gradients`], with the loss totals left on the device (in
    /// `loss_totals`) where `measure` is set: on the device's count of the survivors where
    /// it may ([`Self::counts_on_device`]), else on the host's.
    fn record_gradients(&mut self, rays: &RayDraw, measure: bool) -> Result<GradientPass> {
        let one_batch = rays.requests.len() <= self.batch.max_rays as usize;
        if self.counts_on_device && !self.host_step_due && one_batch {
            return self.record_gradients_on_device(rays, measure);
        }
        let pass = self.record_gradients_on_host(rays, measure)?;
        // Later steps leave the count on the device once one part held a step.
        self.host_step_due = pass.parts.parts != 1;
        Ok(pass)
    }

    /// One batch, its survivors' count left on the device: nothing waits. The buffers hold
    /// what the last host step measured, with headroom; a step with more survivors is flagged
    /// on the device, not applied ([`Self::step`]), and the buffers grow when the host reads
    /// the flag ([`Self::handle_late_counts`]).
    fn record_gradients_on_device(&mut self, rays: &RayDraw, measure: bool) -> Result<GradientPass> {
        let ctx = self.ctx;
        let scope = LossScope::of_times(&rays.times);
        let Self { kernels, bufs, model, composite, weights, ray_time, target, sampler, batch, cameras, sampling, deform_mask, loss_totals, counter, .. } = self;
        let (capacity, _) = bufs.capacity();
        batch.count_on_device(ctx, capacity, &kernels.sample_rows_per_group())?;
        ctx.in_module(crate::model::modules::SAMPLING, || sampler.generate(ctx, batch, cameras, &rays.requests, 0, sampling))?;
        ensure_capacity(ctx, kernels, bufs, 0, batch.n_rays, 0)?;
        let mut enc = ctx.encoder("training step");
        ray_time.write_in(ctx, &mut enc, &rays.times)?;
        target.write_in(ctx, &mut enc, &rays.target)?;
        kernels.clear_gradients(&mut enc, model)?;
        enc.clear_buffer(&loss_totals.buffer, 0, None);
        ctx.in_module(crate::model::modules::SAMPLING, || sampler.filter_on_device(ctx, &mut enc, batch, sampling, deform_mask.as_ref(), counter))?;
        kernels.forward(ctx, &mut enc, model, composite, weights, &scope, batch, ray_time, target, bufs)?;
        kernels.accumulate_backward(ctx, &mut enc, model, composite, weights, &scope, batch, target, bufs)?;
        if measure {
            kernels.sum_losses(ctx, &mut enc, model, weights, batch, bufs, loss_totals)?;
        }
        ctx.submit("training step", enc)?;
        // The samples and coloured samples come with the loss totals where measured.
        let candidates = batch.n_rays as u64 * batch.steps_per_ray as u64;
        Ok(GradientPass { coloured: bufs.color_rows().unwrap_or(0) as u64, parts: PartsSummary { samples: 0, candidates, parts: 1 }, ..Default::default() })
    }

    /// Takes the survivor counts of earlier device steps that have arrived (no wait). Where
    /// one overflowed its buffers (that step was not applied), the buffers grow to its count
    /// with headroom, or, past what one batch may hold, the steps go back to the host's
    /// count and run in parts; either way with a notice.
    fn handle_late_counts(&mut self) -> Result<()> {
        let ctx = self.ctx;
        for words in self.late_counts.take(ctx)? {
            let (overflowed, raw) = (words[DeviceRows::OVERFLOW_WORD] != 0, words[DeviceRows::HEADER_WORDS - 1]);
            let (capacity, rays) = self.bufs.capacity();
            if !overflowed || raw <= capacity {
                continue;
            }
            let most = ModelKernels::max_samples(ctx);
            if raw > most {
                self.host_step_due = true;
                self.notices.push(format!("near step {}: {raw} samples survived, more than the {most} one batch holds: a step was not applied, and the steps now run in parts", self.step));
            } else {
                let candidates = self.batch.n_rays as u64 * self.batch.steps_per_ray as u64;
                ensure_capacity(ctx, &self.kernels, &mut self.bufs, raw, rays, candidates)?;
                self.notices.push(format!(
                    "near step {}: {raw} samples survived, more than the {capacity} the buffers held: a step was not applied, and the buffers grew to {}",
                    self.step,
                    self.bufs.capacity().0
                ));
            }
        }
        Ok(())
    }

    /// Resizes the step buffers to hold `samples` surviving samples (within what one batch
    /// may hold). They grow on their own as steps need; a smaller bound makes the next device
    /// steps overflow, which they survive (the tests use it).
    pub fn set_sample_capacity(&mut self, samples: u32) -> Result<()> {
        let (_, rays) = self.bufs.capacity();
        let parts = self.bufs.parts();
        // The old buffers go first, so both sets are never alive at once.
        self.bufs = self.kernels.buffers(self.ctx, 1, 1, parts)?;
        self.bufs = self.kernels.buffers(self.ctx, samples.clamp(1, ModelKernels::max_samples(self.ctx)), rays, parts)?;
        Ok(())
    }

    /// Surviving samples the step buffers hold now.
    pub fn sample_capacity(&self) -> u32 {
        self.bufs.capacity().0
    }

    /// Whether the last step left its survivors' count on the device.
    pub fn last_count_on_device(&self) -> bool {
        matches!(self.batch.rows(), Rows::Device(_))
    }

    /// Warnings since the last call (overflowing samples handled), for the run's log.
    pub fn take_notices(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notices)
    }

    /// [`Self::record_gradients`] on the host's count of the survivors (one wait per part).
    fn record_gradients_on_host(&mut self, rays: &RayDraw, measure: bool) -> Result<GradientPass> {
        let ctx = self.ctx;
        let scope = LossScope::of_times(&rays.times);
        let mut pass = GradientPass::default();
        // The gradients (and loss totals) are cleared in the first part's encoder: no submit
        // of its own.
        let mut cleared = false;
        let Self { kernels, bufs, model, composite, weights, ray_time, target, sampler, batch, cameras, sampling, deform_mask, loss_totals, .. } = self;
        pass.parts = ctx.in_module(crate::model::modules::SAMPLING, || {
            sampler.sample_in_parts(ctx, batch, cameras, &rays.requests, sampling, deform_mask.as_ref(), ModelKernels::max_samples(ctx), |batch, range| {
                let n = batch.n_samples;
                ensure_capacity(ctx, kernels, bufs, n, batch.n_rays, batch.n_rays as u64 * batch.steps_per_ray as u64)?;
                let mut enc = ctx.encoder("training step");
                ray_time.write_in(ctx, &mut enc, &rays.times[range.clone()])?;
                target.write_in(ctx, &mut enc, &rays.target[range.start * RAY_TARGET..range.end * RAY_TARGET])?;
                if !cleared {
                    kernels.clear_gradients(&mut enc, model)?;
                    enc.clear_buffer(&loss_totals.buffer, 0, None);
                    cleared = true;
                }
                kernels.forward(ctx, &mut enc, model, composite, weights, &scope, batch, ray_time, target, bufs)?;
                kernels.accumulate_backward(ctx, &mut enc, model, composite, weights, &scope, batch, target, bufs)?;
                if measure {
                    kernels.sum_losses(ctx, &mut enc, model, weights, batch, bufs, loss_totals)?;
                }
                ctx.submit("training step", enc)?;
                // Where the count stayed on the device, the loss totals carry it.
                pass.coloured += bufs.color_rows().unwrap_or(0) as u64;
                Ok(())
            })
        })?;
        if !cleared {
            let mut enc = ctx.encoder("clear gradients");
            self.kernels.clear_gradients(&mut enc, &self.model)?;
            enc.clear_buffer(&self.loss_totals.buffer, 0, None);
            ctx.submit("clear gradients", enc)?;
        }
        Ok(pass)
    }
}

pub use crate::render::RenderedView;

/// Per-view and mean quality of a rendered split.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SplitMetrics {
    pub psnr: Vec<f64>,
    pub ssim: Vec<f64>,
    /// Per view, the silhouette IoU of the rendered opacity against the frame's alpha (`None`
    /// for an opaque frame).
    pub silhouette_iou: Vec<Option<f64>>,
    pub mean_psnr: f64,
    pub mean_ssim: f64,
    /// Over the views that have a silhouette; `None` where none has.
    pub mean_silhouette_iou: Option<f64>,
    pub seconds_per_view: f64,
}

impl Stage<'_> {
    /// What the renderer needs of the current model: its parameters, mask and geometry.
    pub fn render_model(&self) -> RenderModel<'_> {
        RenderModel { model: &self.model, deform_mask: self.deform_mask.as_ref(), time_masks: None, geometry: self.render_geometry() }
    }

    /// Where the current model's rays are sampled and how they composite.
    pub fn render_geometry(&self) -> RenderGeometry {
        RenderGeometry { sampling: self.sampling, composite: self.composite, color_thres: self.weights.color_thres }
    }

    /// Renders `camera` at `time` with the current model through the stage's own
    /// [`Renderer`] (made on first use).
    pub fn render(&mut self, camera: &crate::data::Camera, time: f32) -> Result<RenderedView> {
        if self.renderer.is_none() {
            self.renderer = Some(Renderer::new(self.ctx)?);
        }
        let model = RenderModel { model: &self.model, deform_mask: self.deform_mask.as_ref(), time_masks: None, geometry: self.render_geometry() };
        match self.renderer.as_mut() {
            Some(r) => r.render(self.ctx, &model, camera, &RenderOptions::at(time)),
            None => Err(crate::NdvgError::invalid("Stage::render", "no renderer")),
        }
    }

    /// A copy of the current model that owns its parameters (made on the GPU, without
    /// gradients): a renderer on another thread can show it while training goes on.
    pub fn snapshot(&self, stage_name: &str) -> Result<TrainedModel> {
        let ctx = self.ctx;
        let mut enc = ctx.encoder("model snapshot");
        let model = self.model.duplicate_for_inference(ctx, &mut enc)?;
        let deform_mask = self.deform_mask.as_ref().map(|m| m.duplicate(ctx, &mut enc)).transpose()?;
        ctx.submit("model snapshot", enc)?;
        let mut geometry = self.render_geometry();
        geometry.sampling.jitter_seed = None;
        Ok(TrainedModel { model, deform_mask, time_masks: None, geometry, stage: stage_name.into(), step: self.step })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn every_grid_scales_from_an_eighth_to_the_full_budget() {
        let bounds = Aabb { min: Vec3::new(-1.0, -1.0, -0.5), max: Vec3::new(1.0, 1.5, 1.0) };
        let cfg = crate::train::TrainConfig::tiny().fine;
        let levels = grid_levels(&bounds, &cfg);
        assert_eq!(levels.len(), cfg.scaling_steps.len() + 1);
        let full = levels[levels.len() - 1];
        assert_eq!(full.radiance, grid_for_budget(&bounds, cfg.radiance_voxels).0);
        assert_eq!((full.deform, full.deform_voxel), grid_for_budget(&bounds, cfg.deform_voxels));
        let voxels = |r: [u32; 3]| r.iter().map(|&v| v as f64).product::<f64>();
        for pair in levels.windows(2) {
            // Doubling the budget: voxel counts about double (floor per axis), edges shrink by 2^(1/3).
            for (a, b) in [(pair[0].radiance, pair[1].radiance), (pair[0].deform, pair[1].deform)] {
                let ratio = voxels(b) / voxels(a);
                assert!((1.6..2.5).contains(&ratio), "{a:?} -> {b:?}: x{ratio}");
            }
            assert!((pair[0].deform_voxel / pair[1].deform_voxel - 2f32.cbrt()).abs() < 1e-3);
        }
        // The first level has 1/8 of the deformation budget: voxels twice the full edge, so
        // samples twice as far apart and an interval of twice the stepsize.
        assert!((levels[0].deform_voxel / full.deform_voxel - 2.0).abs() < 1e-3);
        assert!((interval(cfg.stepsize, levels[0].deform_voxel, full.deform_voxel) - 2.0 * cfg.stepsize as f64).abs() < 1e-3);
        assert_eq!(interval(cfg.stepsize, full.deform_voxel, full.deform_voxel), cfg.stepsize as f64);
    }

    #[test]
    fn a_stage_without_scaling_has_one_level() {
        let bounds = Aabb { min: Vec3::splat(-2.0), max: Vec3::splat(2.0) };
        let cfg = crate::train::TrainConfig::tiny().coarse;
        let (deform, deform_voxel) = grid_for_budget(&bounds, cfg.deform_voxels);
        assert_eq!(grid_levels(&bounds, &cfg), vec![GridLevel { radiance: grid_for_budget(&bounds, cfg.radiance_voxels).0, deform, deform_voxel }]);
    }

    #[test]
    fn the_interval_is_measured_in_the_base_budgets_voxel() {
        let bounds = Aabb { min: Vec3::splat(-2.0), max: Vec3::new(2.0, 2.0, 1.0) };
        let mut cfg = crate::train::TrainConfig::tiny().coarse;
        cfg.deform_voxels_base = None;
        let own = grid_for_budget(&bounds, cfg.deform_voxels).1;
        assert_eq!(voxel_base(&bounds, &cfg), own);
        // A base of 8x the voxels has voxels of half the edge: the grid's steps count double.
        cfg.deform_voxels_base = Some(8 * cfg.deform_voxels);
        let base = voxel_base(&bounds, &cfg);
        assert!((own / base - 2.0).abs() < 1e-4, "{own} / {base}");
        assert!((interval(cfg.stepsize, own, base) - 2.0 * cfg.stepsize as f64).abs() < 1e-4);
    }
}
