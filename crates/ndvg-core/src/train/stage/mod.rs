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
use crate::model::{
    BufferParts, HostColor, HostDeformation, LossScope, LossWeights, Model, ModelGrads,
    ModelKernels, StepBuffers,
};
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
const RAY_OUT: usize = crate::shared::rows::RAY_OUT as usize;

mod background_points;
mod build;
mod camera_gains;
mod checkpoint;
mod geometry;
mod step;

pub use build::init_mlp;
use build::{mask_on_gpu, StageParts};

pub use geometry::*;
pub use step::*;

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
    /// The background-points term (0 where `use_bg_points` is off).
    pub bg_points: f64,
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
    /// The background-points loss, where it is on and has points to use.
    bg_points: Option<background_points::BackgroundPoints>,
    /// Per-camera gains (`add_cam`), where on and the training images have two or more
    /// cameras.
    camera_gains: Option<crate::model::CameraGains>,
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

pub use crate::render::RenderedView;

impl StepStats {
    /// The step's loss: the sum of its terms.
    pub fn total(&self) -> f64 {
        self.photo + self.bg + self.alpha + self.deform_reg + self.ptc + self.bg_points
    }
}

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
        RenderModel {
            model: &self.model,
            deform_mask: self.deform_mask.as_ref(),
            time_masks: None,
            geometry: self.render_geometry(),
            camera_gains: self.camera_gains.as_ref(),
        }
    }

    /// Where the current model's rays are sampled and how they composite.
    pub fn render_geometry(&self) -> RenderGeometry {
        RenderGeometry {
            sampling: self.sampling,
            composite: self.composite,
            color_thres: self.weights.color_thres,
        }
    }

    /// Renders `camera` at `time` with the current model through the stage's own
    /// [`Renderer`] (made on first use).
    pub fn render(&mut self, camera: &crate::data::Camera, time: f32) -> Result<RenderedView> {
        if self.renderer.is_none() {
            self.renderer = Some(Renderer::new(self.ctx)?);
        }
        let model = RenderModel {
            model: &self.model,
            deform_mask: self.deform_mask.as_ref(),
            time_masks: None,
            geometry: self.render_geometry(),
            camera_gains: None,
        };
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
        let deform_mask = self
            .deform_mask
            .as_ref()
            .map(|m| m.duplicate(ctx, &mut enc))
            .transpose()?;
        ctx.submit("model snapshot", enc)?;
        let mut geometry = self.render_geometry();
        geometry.sampling.jitter_seed = None;
        Ok(TrainedModel {
            model,
            deform_mask,
            time_masks: None,
            geometry,
            stage: stage_name.into(),
            step: self.step,
            camera_gains: self.camera_gains.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn every_grid_scales_from_an_eighth_to_the_full_budget() {
        let bounds = Aabb {
            min: Vec3::new(-1.0, -1.0, -0.5),
            max: Vec3::new(1.0, 1.5, 1.0),
        };
        let cfg = crate::train::TrainConfig::tiny().fine;
        let levels = grid_levels(&bounds, &cfg);
        assert_eq!(levels.len(), cfg.scaling_steps.len() + 1);
        let full = levels[levels.len() - 1];
        assert_eq!(
            full.radiance,
            grid_for_budget(&bounds, cfg.radiance_voxels).0
        );
        assert_eq!(
            (full.deform, full.deform_voxel),
            grid_for_budget(&bounds, cfg.deform_voxels)
        );
        let voxels = |r: [u32; 3]| r.iter().map(|&v| v as f64).product::<f64>();
        for pair in levels.windows(2) {
            // Doubling the budget: voxel counts about double (floor per axis), edges shrink by 2^(1/3).
            for (a, b) in [
                (pair[0].radiance, pair[1].radiance),
                (pair[0].deform, pair[1].deform),
            ] {
                let ratio = voxels(b) / voxels(a);
                assert!((1.6..2.5).contains(&ratio), "{a:?} -> {b:?}: x{ratio}");
            }
            assert!((pair[0].deform_voxel / pair[1].deform_voxel - 2f32.cbrt()).abs() < 1e-3);
        }
        // The first level has 1/8 of the deformation budget: voxels twice the full edge, so
        // samples twice as far apart and an interval of twice the stepsize.
        assert!((levels[0].deform_voxel / full.deform_voxel - 2.0).abs() < 1e-3);
        assert!(
            (interval(cfg.stepsize, levels[0].deform_voxel, full.deform_voxel)
                - 2.0 * cfg.stepsize as f64)
                .abs()
                < 1e-3
        );
        assert_eq!(
            interval(cfg.stepsize, full.deform_voxel, full.deform_voxel),
            cfg.stepsize as f64
        );
    }

    #[test]
    fn a_stage_without_scaling_has_one_level() {
        let bounds = Aabb {
            min: Vec3::splat(-2.0),
            max: Vec3::splat(2.0),
        };
        let cfg = crate::train::TrainConfig::tiny().coarse;
        let (deform, deform_voxel) = grid_for_budget(&bounds, cfg.deform_voxels);
        assert_eq!(
            grid_levels(&bounds, &cfg),
            vec![GridLevel {
                radiance: grid_for_budget(&bounds, cfg.radiance_voxels).0,
                deform,
                deform_voxel
            }]
        );
    }

    #[test]
    fn the_interval_is_measured_in_the_base_budgets_voxel() {
        let bounds = Aabb {
            min: Vec3::splat(-2.0),
            max: Vec3::new(2.0, 2.0, 1.0),
        };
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
