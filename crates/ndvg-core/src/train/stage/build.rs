//! How a stage is made: the coarse stage from nothing, the fine stage from the coarse one,
//! each one's optimiser, and the grids again at every progressive scaling.

use super::*;
use crate::train::empty_space::EMPTY_DENSITY;
use crate::train::view_counts::{count_sampling, count_views, FEW_VIEWS};

/// What a stage is assembled from beside its scene and configuration: its model and
/// kernels, its random stream, its grid level and the levels still to come (with the step
/// each starts at), and, in the fine stage, what it takes from the coarse model.
pub(super) struct StageParts {
    pub model: Model,
    pub kernels: ModelKernels,
    pub rng: Pcg32,
    pub level: GridLevel,
    pub deform_mask: Option<OccupancyMask>,
    pub empty_prior: Option<OccupancyGrid>,
    pub pending_scales: Vec<(u32, GridLevel)>,
}

pub(super) fn mask_on_gpu(ctx: &GpuContext, m: &OccupancyGrid) -> Result<OccupancyMask> {
    OccupancyMask::from_host(ctx, m.res, m.bounds, &m.occupied)
}

pub(super) fn optimizer_for(
    ctx: &GpuContext,
    cfg: &StageConfig,
    model: &Model,
) -> Result<Optimizer> {
    let sizes: Vec<Vec<usize>> = model
        .param_groups()?
        .iter()
        .map(|g| g.iter().map(|(p, _)| p.len).collect())
        .collect();
    let mut specs = Vec::new();
    if model.deformation.is_some() {
        specs.push(GroupSpec {
            name: "deformation grid",
            lr: cfg.lr_grid,
            skip_zero_grad: cfg.skip_zero_grad,
            frozen: !cfg.deform_grid,
        });
        specs.push(GroupSpec {
            name: "deformation MLP",
            lr: cfg.lr_mlp,
            skip_zero_grad: false,
            frozen: false,
        });
    }
    specs.push(GroupSpec {
        name: "density",
        lr: cfg.lr_grid,
        skip_zero_grad: cfg.skip_zero_grad,
        frozen: false,
    });
    specs.push(GroupSpec {
        name: "colour or feature grid",
        lr: cfg.lr_grid,
        skip_zero_grad: cfg.skip_zero_grad,
        frozen: false,
    });
    if model.canonical.mlp().is_some() {
        specs.push(GroupSpec {
            name: "colour MLP",
            lr: cfg.lr_mlp,
            skip_zero_grad: false,
            frozen: false,
        });
    }
    Optimizer::new(ctx, specs, &sizes)
}

/// Values of `src` at the vertices of a grid of `res` over `bounds`, channel-major: how the
/// fine stage inherits the coarse deformation grid over a different box.
pub(super) fn sample_grid_at_vertices(
    ctx: &GpuContext,
    src: &DenseGrid,
    res: [u32; 3],
    bounds: &Aabb,
) -> Result<Vec<f32>> {
    let n = res.iter().map(|&r| r as usize).product::<usize>();
    let c = src.channels as usize;
    let mut out = vec![0.0f32; n * c];
    let gs = GridSample::new(ctx)?;
    // Points per pass: the points [m][3] and values [m][c] each within one storage binding.
    let chunk = n
        .min(1 << 18)
        .min((ctx.max_binding_bytes() / (4 * c.max(3) as u64)) as usize)
        .max(1);
    for start in (0..n).step_by(chunk) {
        let m = chunk.min(n - start);
        let pts: Vec<f32> = (start..start + m)
            .flat_map(|i| crate::train::empty_space::grid_vertex(bounds, res, i).to_array())
            .collect();
        let points = GpuTensor::from_slice(ctx, "vertices", &pts)?;
        let values = GpuTensor::empty(ctx, "vertex values", m * c)?;
        let mut enc = ctx.encoder("resample onto fine box");
        gs.forward(
            ctx,
            &mut enc,
            src,
            MatrixView::dense(&points, 3),
            m as u32,
            MatrixView::dense(&values, c as u32),
        )?;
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
        let end = if last {
            w + nin * nout
        } else {
            w + nin * nout + nout
        };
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
    pub fn new(
        ctx: &'a GpuContext,
        scene: &'a Scene,
        cfg: &StageConfig,
        seed: u64,
        effects: &EffectSettings,
    ) -> Result<Self> {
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
        let deform_grid = if motion {
            vec![0.0; DEFORM_CHANNELS as usize * nd]
        } else {
            Vec::new()
        };
        let deformation = motion.then_some(HostDeformation {
            res: deform_res,
            grid: &deform_grid,
            mlp: &mlp,
            occlusion,
        });
        let model = Model::build(
            ctx,
            bounds,
            deformation,
            radiance_res,
            &density,
            HostColor::Grid(&vec![0.0; 3 * nr]),
        )?;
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
        let parts = StageParts {
            model,
            kernels,
            rng,
            level,
            deform_mask: None,
            empty_prior: None,
            pending_scales: Vec::new(),
        };
        let mut stage = Self::assemble(ctx, scene, cfg, parts)?;
        if cfg.pervoxel_lr {
            stage.apply_view_counts(true)?;
        }
        Ok(stage)
    }

    /// The parts both stages build the same way around their model.
    pub(super) fn assemble(
        ctx: &'a GpuContext,
        scene: &'a Scene,
        cfg: &StageConfig,
        parts: StageParts,
    ) -> Result<Self> {
        let StageParts {
            model,
            kernels,
            rng,
            level,
            deform_mask,
            empty_prior,
            pending_scales,
        } = parts;
        let steps = steps_per_ray(level.deform, cfg.stepsize);
        let w = &cfg.weights;
        let model_bounds = model.bounds;
        let mut geometry = geometry_at(
            cfg,
            &model.bounds,
            level,
            scene.near,
            scene.far,
            scene.background,
        );
        // Training jitters every ray's first sample (a new seed per step).
        geometry.sampling.jitter_seed = Some(0);
        let mut notices = Vec::new();
        let bg_points =
            background_points::BackgroundPoints::for_stage(ctx, scene, cfg, &model, &mut notices)?;
        let camera_gains = camera_gains::gains_for_stage(scene, cfg, &mut notices);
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
            bufs: kernels.buffers(
                ctx,
                (cfg.rays * 16).min(ModelKernels::max_samples(ctx)),
                cfg.rays,
                model.parts(),
            )?,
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
                bg_points: if bg_points.is_some() {
                    w.bg_points
                } else {
                    0.0
                },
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
            notices,
            bg_points,
            camera_gains,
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
    pub fn new_fine(
        coarse: &Stage<'a>,
        prep: &FinePrep,
        cfg: &StageConfig,
        seed: u64,
        view_dependent: bool,
    ) -> Result<Self> {
        let ctx = coarse.ctx;
        // The deformation module (where the coarse model has one) carries over, as do the
        // cameras' gains.
        let mut fine = Self::fine_with(
            ctx,
            coarse.scene,
            prep,
            cfg,
            seed,
            view_dependent,
            |first, bounds, _| match &coarse.model.deformation {
                Some(d) => Ok(Some((
                    sample_grid_at_vertices(ctx, &d.grid, first.deform, bounds)?,
                    d.mlp.read_f32(ctx)?,
                    d.occlusion,
                ))),
                None => Ok(None),
            },
        )?;
        if fine.camera_gains.is_some() {
            if let Some(g) = &coarse.camera_gains {
                fine.camera_gains = Some(g.clone());
            }
        }
        Ok(fine)
    }

    /// The fine stage with no coarse stage before it (the authors' real-scene command): over
    /// the camera frustums' box enlarged by 5%, no masks, and (with motion) a deformation
    /// module that starts at zero.
    pub fn new_fine_alone(
        ctx: &'a GpuContext,
        scene: &'a Scene,
        cfg: &StageConfig,
        seed: u64,
        effects: &EffectSettings,
    ) -> Result<Self> {
        let bounds = scene.frustum_box().scaled(1.05);
        let first = grid_levels(&bounds, cfg)[0];
        let prep = FinePrep::unfiltered(bounds, first.deform, first.radiance);
        let (motion, occlusion) = (effects.motion_on(), effects.occlusion_on());
        Self::fine_with(
            ctx,
            scene,
            &prep,
            cfg,
            seed,
            effects.view_dependent_on(),
            |first, _, rng| {
                let voxels = first.deform.iter().map(|&r| r as usize).product::<usize>();
                Ok(motion.then(|| {
                    (
                        vec![0.0; DEFORM_CHANNELS as usize * voxels],
                        init_mlp(&MlpShape::DEFORMATION, rng, true),
                        occlusion,
                    )
                }))
            },
        )
    }

    /// The fine stage over `prep`, its deformation module (grid, MLP, occlusion weights on)
    /// from `deformation` at the first level.
    fn fine_with(
        ctx: &'a GpuContext,
        scene: &'a Scene,
        prep: &FinePrep,
        cfg: &StageConfig,
        seed: u64,
        view_dependent: bool,
        deformation: impl FnOnce(
            &GridLevel,
            &Aabb,
            &mut Pcg32,
        ) -> Result<Option<(Vec<f32>, Vec<f32>, bool)>>,
    ) -> Result<Self> {
        let bounds = prep.bounds;
        let levels = grid_levels(&bounds, cfg);
        let first = levels[0];
        let mut rng = Pcg32::new(seed);
        let deformation = deformation(&first, &bounds, &mut rng)?;
        let nr = first
            .radiance
            .iter()
            .map(|&r| r as usize)
            .product::<usize>();
        let color_mlp = init_mlp(&MlpShape::COLOR, &mut rng, false);
        let mut density = vec![0.0; nr];
        mask_empty_space(&mut density, &bounds, first.radiance, &prep.canonical_mask);
        let host = deformation
            .as_ref()
            .map(|(grid, mlp, occlusion)| HostDeformation {
                res: first.deform,
                grid,
                mlp,
                occlusion: *occlusion,
            });
        let channels = if view_dependent {
            FEATURE_CHANNELS as usize
        } else {
            3
        };
        let features = vec![0.0; channels * nr];
        let color = if view_dependent {
            HostColor::FeatureMlp {
                features: &features,
                mlp: &color_mlp,
            }
        } else {
            HostColor::Grid(&features)
        };
        let mut model = Model::build(ctx, bounds, host, first.radiance, &density, color)?;
        model.canonical_mask = Some(mask_on_gpu(ctx, &prep.canonical_mask)?);
        let steps: Vec<u32> = levels
            .iter()
            .map(|l| steps_per_ray(l.deform, cfg.stepsize))
            .collect();
        let show: Vec<([u32; 3], [u32; 3])> =
            levels.iter().map(|l| (l.deform, l.radiance)).collect();
        log::info!("fine stage: box {:?}..{:?}, (deformation, radiance) grids by level {show:?}, samples per ray {steps:?}", bounds.min, bounds.max);
        let pending = cfg
            .scaling_steps
            .iter()
            .copied()
            .zip(levels.into_iter().skip(1))
            .collect();
        let deform_mask = Some(mask_on_gpu(ctx, &prep.deform_mask)?);
        let parts = StageParts {
            model,
            kernels: ModelKernels::new(ctx)?,
            rng,
            level: first,
            deform_mask,
            empty_prior: Some(prep.canonical_mask.clone()),
            pending_scales: pending,
        };
        let mut stage = Self::assemble(ctx, scene, cfg, parts)?;
        if cfg.pervoxel_lr {
            stage.apply_view_counts(true)?;
        }
        Ok(stage)
    }

    /// The view-count learning rate ([`StageConfig::pervoxel_lr`]): counts the training views
    /// that see each density voxel and scales the density grid's Adam step by its count over
    /// the largest; with `fresh` (a stage's start, not a resumed one) the voxels seen by
    /// [`FEW_VIEWS`] views or fewer start empty.
    pub(super) fn apply_view_counts(&mut self, fresh: bool) -> Result<()> {
        let started = std::time::Instant::now();
        let res = self.model.density.res;
        let (near, far) = (self.scene.near, self.scene.far);
        let sampling = count_sampling(&self.model.bounds, res, near, far, self.cfg.stepsize);
        let counts = count_views(
            self.ctx,
            &self.scene.train.cameras(),
            &self.cameras,
            &sampling,
            res,
            self.cfg.pervoxel_lr_downrate,
        )?;
        self.optim
            .set_element_lr(self.ctx, "density", 0, &counts.lr_scale())?;
        let few = (0..counts.counts.len())
            .filter(|&i| counts.seen_by_few(i))
            .count();
        if fresh && few > 0 {
            let mut density = self.model.density.read(self.ctx)?;
            for (i, d) in density.iter_mut().enumerate() {
                if counts.seen_by_few(i) {
                    *d = EMPTY_DENSITY;
                }
            }
            self.model.density.write(self.ctx, &density)?;
        }
        log::info!(
            "view-count learning rate: {} views over a {res:?} density grid, at most {} see a voxel; {few} voxels seen by {FEW_VIEWS} or fewer{} ({:.1} s)",
            self.scene.train.frames.len(),
            counts.max(),
            if fresh { " start empty" } else { "" },
            started.elapsed().as_secs_f64()
        );
        Ok(())
    }

    /// At a progressive-scaling step: resample every grid (trilinear, corners aligned),
    /// subtract 1 from the raw density and hold the canonical mask's empty space empty again,
    /// respace the samples on the new deformation grid, and rebuild the optimiser.
    pub(super) fn scale_grids(&mut self, level: GridLevel) -> Result<()> {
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
            Canonical::ColorGrid { grid } => Canonical::ColorGrid {
                grid: ops.resample(ctx, grid, level.radiance, "colour grid")?,
            },
            Canonical::FeatureMlp { grid, mlp } => {
                let mlp_host = mlp.read_f32(ctx)?;
                Canonical::FeatureMlp {
                    grid: ops.resample(ctx, grid, level.radiance, "feature grid")?,
                    mlp: GpuTensor::from_slice(ctx, "colour MLP", &mlp_host)?,
                }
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
        log::info!(
            "step {}: grids scaled to deformation {:?}, radiance {:?}; {} samples per ray",
            self.step,
            level.deform,
            level.radiance,
            self.sampling.steps_per_ray
        );
        Ok(())
    }

    /// Sample spacing, candidate count and compositing interval for the deformation grid of
    /// `level`.
    fn set_deform_geometry(&mut self, level: GridLevel) -> Result<()> {
        let steps = steps_per_ray(level.deform, self.cfg.stepsize);
        self.sampling.step_dist = self.cfg.stepsize * level.deform_voxel;
        self.sampling.steps_per_ray = steps;
        self.composite.interval = interval(
            self.cfg.stepsize,
            level.deform_voxel,
            self.deform_voxel_base,
        );
        if steps != self.batch.steps_per_ray {
            self.batch = batch_for(self.ctx, self.cfg.rays, steps)?;
        }
        self.deform_res = level.deform;
        Ok(())
    }
}
