//! The coarse stage: the deformation module with a density grid and a 3-channel colour
//! grid over the camera-frustum box, trained with progressive image sampling.

use crate::data::{Aabb, Scene};
use crate::gpu::{GpuContext, GpuTensor};
use crate::kernels::mlp::MlpShape;
use crate::kernels::rays::upload_cameras;
use crate::kernels::{CompositeSettings, RaySampler, SampleBatch, SampleSettings};
use crate::model::{CoarseKernels, CoarseModel, LossWeights, StepBuffers};
use crate::reference::render::alpha_shift;
use crate::train::{grid_for_budget, steps_per_ray, GroupSpec, Optimizer, Pcg32, StageConfig};
use crate::Result;

/// What one logged step measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct StepStats {
    pub step: u32,
    pub photo: f64,
    pub bg: f64,
    pub deform_reg: f64,
    /// PSNR of the batch's rays against their pixels.
    pub psnr: f64,
    pub samples: u32,
    pub kept_fraction: f64,
}

pub struct CoarseStage<'a> {
    ctx: &'a GpuContext,
    scene: &'a Scene,
    pub cfg: StageConfig,
    pub model: CoarseModel,
    pub deform_res: [u32; 3],
    pub radiance_res: [u32; 3],
    kernels: CoarseKernels,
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
    pub step: u32,
}

/// PyTorch's default Linear initialisation, U(-1/sqrt(in), 1/sqrt(in)) for weights and
/// biases, with the last layer at zero (so training starts from dx = 0, w_occ = 0.5).
pub fn init_mlp(shape: &MlpShape, rng: &mut Pcg32) -> Vec<f32> {
    let mut p = vec![0.0f32; shape.n_params()];
    let layers = shape.layers();
    for (l, ((nin, nout), (w, _))) in layers.iter().zip(shape.offsets()).enumerate() {
        if l + 1 == layers.len() {
            continue;
        }
        let bound = 1.0 / (*nin as f32).sqrt();
        for v in &mut p[w..w + nin * nout + nout] {
            *v = rng.uniform(-bound, bound);
        }
    }
    p
}

impl<'a> CoarseStage<'a> {
    pub fn new(ctx: &'a GpuContext, scene: &'a Scene, cfg: &StageConfig, seed: u64) -> Result<Self> {
        let bounds: Aabb = scene.frustum_box();
        let (deform_res, deform_voxel) = grid_for_budget(&bounds, cfg.deform_voxels);
        let (radiance_res, _) = grid_for_budget(&bounds, cfg.radiance_voxels);
        let mut rng = Pcg32::new(seed);
        let mlp = init_mlp(&MlpShape::DEFORMATION, &mut rng);
        let nd = deform_res.iter().map(|&r| r as usize).product::<usize>();
        let nr = radiance_res.iter().map(|&r| r as usize).product::<usize>();
        let model = CoarseModel::from_host(ctx, bounds, deform_res, radiance_res, &vec![0.0; 4 * nd], &mlp, &vec![0.0; nr], &vec![0.0; 3 * nr])?;
        let steps = steps_per_ray(deform_res, cfg.stepsize);
        let kernels = CoarseKernels::new(ctx)?;
        let sizes: Vec<Vec<usize>> = model.param_groups().iter().map(|g| g.iter().map(|(p, _)| p.len).collect()).collect();
        let specs = vec![
            GroupSpec { name: "deformation grid", lr: cfg.lr_grid, skip_zero_grad: true },
            GroupSpec { name: "deformation MLP", lr: cfg.lr_mlp, skip_zero_grad: false },
            GroupSpec { name: "density", lr: cfg.lr_grid, skip_zero_grad: true },
            GroupSpec { name: "colour grid", lr: cfg.lr_grid, skip_zero_grad: true },
        ];
        let optim = Optimizer::new(ctx, specs, &sizes)?;
        let w = &cfg.weights;
        log::info!(
            "coarse stage: box {:?}..{:?}, deformation grid {deform_res:?}, radiance grids {radiance_res:?}, {steps} samples per ray",
            bounds.min,
            bounds.max
        );
        Ok(Self {
            ctx,
            scene,
            cfg: cfg.clone(),
            deform_res,
            radiance_res,
            sampler: RaySampler::new(ctx)?,
            cameras: upload_cameras(ctx, &scene.train.cameras())?,
            batch: SampleBatch::new(ctx, cfg.rays, steps)?,
            // Grown on demand to the batch's surviving samples.
            bufs: kernels.buffers(ctx, cfg.rays * 16, cfg.rays)?,
            kernels,
            optim,
            rng,
            sampling: SampleSettings { bounds, near: scene.near, far: scene.far, step_dist: cfg.stepsize * deform_voxel, steps_per_ray: steps, jitter_seed: Some(0) },
            // No progressive scaling in this stage, so the voxel size ratio is 1.
            composite: CompositeSettings { shift: alpha_shift(cfg.alpha_init), interval: cfg.stepsize as f64, bg: 1.0, far: scene.far as f64, t_stop: 0.0 },
            weights: LossWeights { bg: w.bg, deform_tv: w.deform_tv, deform_norm: w.deform_norm, canonical: w.canonical },
            ray_time: GpuTensor::empty(ctx, "ray times", cfg.rays as usize)?,
            target: GpuTensor::empty(ctx, "ray targets", cfg.rays as usize * 3)?,
            model,
            step: 0,
        })
    }

    /// One optimisation step; with `measure`, reads back the batch's losses.
    pub fn step(&mut self, measure: bool) -> Result<Option<StepStats>> {
        let ctx = self.ctx;
        let split = &self.scene.train;
        let n_images = self.cfg.images_at(self.step, split.frames.len() as u32);
        let (w, h) = (self.scene.width, self.scene.height);
        let mut requests = Vec::with_capacity(self.cfg.rays as usize);
        let mut target = Vec::with_capacity(self.cfg.rays as usize * 3);
        let mut times = Vec::with_capacity(self.cfg.rays as usize);
        for _ in 0..self.cfg.rays {
            let img = self.rng.below(n_images);
            let px = self.rng.below(w * h);
            let f = &split.frames[img as usize];
            requests.push([img, px]);
            target.extend_from_slice(&f.rgb[px as usize * 3..px as usize * 3 + 3]);
            times.push(f.time);
        }
        self.sampling.jitter_seed = Some(self.rng.next_u32());
        self.sampler.sample(ctx, &mut self.batch, &self.cameras, &requests, &self.sampling, None)?;
        let n = self.batch.n_samples;
        if n > self.bufs.capacity().0 {
            self.bufs = self.kernels.buffers(ctx, n + n / 4, self.cfg.rays)?;
        }
        self.ray_time.write(ctx, &times)?;
        self.target.write(ctx, &target)?;
        let mut enc = ctx.encoder("coarse step");
        self.kernels.forward(ctx, &mut enc, &self.model, &self.composite, &self.weights, &self.batch, &self.ray_time, &self.target, &self.bufs)?;
        self.kernels.backward(ctx, &mut enc, &self.model, &self.composite, &self.weights, &self.batch, &self.bufs)?;
        self.optim.step(ctx, &mut enc, &self.model.param_groups(), self.cfg.lr_scale(self.step))?;
        ctx.submit("coarse step", enc)?;
        self.step += 1;
        if !measure {
            return Ok(None);
        }
        let rays = self.cfg.rays as usize;
        let losses = self.bufs.ray_loss.read_f32(ctx)?;
        let photo: f64 = losses[..2 * rays].iter().step_by(2).map(|&v| v as f64).sum();
        let bg: f64 = losses[1..2 * rays].iter().step_by(2).map(|&v| v as f64).sum();
        let deform_reg: f64 = if n > 0 { self.bufs.reg_loss.read_f32(ctx)?[..n as usize].iter().map(|&v| v as f64).sum() } else { 0.0 };
        Ok(Some(StepStats { step: self.step, photo, bg, deform_reg, psnr: -10.0 * photo.max(1e-12).log10(), samples: n, kept_fraction: self.batch.kept_fraction() }))
    }
}
