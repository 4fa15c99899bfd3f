//! The background-points loss of a stage (`use_bg_points`): each step, points of the scene's
//! static background, each at the time of one of the step's rays, whose deformation the loss
//! pulls to zero ([`ModelKernels::add_background_points`]).

use super::*;
use crate::model::BackgroundBatch;

/// The points a stage draws from and its device buffers for one step's draw.
pub(super) struct BackgroundPoints {
    /// Points drawn per step: a third of the step's rays, as the reference draws.
    per_step: u32,
    /// [per_step][4]: x, y, z, 0.
    geom: GpuTensor,
    /// [per_step]: each point's time.
    time: GpuTensor,
}

impl BackgroundPoints {
    /// The term for a stage of `cfg` on `scene` with `model`: `None` where `use_bg_points`
    /// is off, or (with a line in `notices`) where the scene has no background points or
    /// the model no deformation to keep them from.
    pub(super) fn for_stage(
        ctx: &GpuContext,
        scene: &Scene,
        cfg: &StageConfig,
        model: &Model,
        notices: &mut Vec<String>,
    ) -> Result<Option<Self>> {
        if !cfg.use_bg_points || cfg.weights.bg_points == 0.0 {
            return Ok(None);
        }
        if scene.background_points.is_empty() {
            notices.push("use_bg_points is on, but the scene has no background points (a capture's points.npy): the term is off".into());
            return Ok(None);
        }
        if model.deformation.is_none() {
            notices.push("use_bg_points is on, but the model has no deformation (motion off): the term is off".into());
            return Ok(None);
        }
        let per_step = (cfg.rays / 3).max(1);
        log::info!(
            "background points: {} a step of {} in the scene, weight {}",
            per_step,
            scene.background_points.len(),
            cfg.weights.bg_points
        );
        Ok(Some(Self {
            per_step,
            geom: GpuTensor::zeros(ctx, "background points", 4 * per_step as usize)?,
            time: GpuTensor::zeros(ctx, "background point times", per_step as usize)?,
        }))
    }
}

impl Stage<'_> {
    /// Records the background-points term of the step whose rays have `times` into `enc`:
    /// points drawn at random (with replacement) from the scene's, at the times of the
    /// step's first rays. With `measure`, its value goes to the loss totals.
    pub(super) fn record_background_points(
        &mut self,
        enc: &mut wgpu::CommandEncoder,
        times: &[f32],
        measure: bool,
    ) -> Result<()> {
        let Self {
            bg_points: Some(bg),
            rng,
            scene,
            bufs,
            kernels,
            ctx,
            model,
            weights,
            loss_totals,
            ..
        } = self
        else {
            return Ok(());
        };
        let points = &scene.background_points;
        // The step buffers are the term's scratch: it never draws more than they hold.
        let n = bg.per_step.min(bufs.capacity().0) as usize;
        if n == 0 || times.is_empty() {
            return Ok(());
        }
        let mut geom = Vec::with_capacity(4 * n);
        for _ in 0..n {
            let p = points[rng.below(points.len() as u32) as usize];
            geom.extend_from_slice(&[p.x, p.y, p.z, 0.0]);
        }
        let time: Vec<f32> = (0..n).map(|i| times[i % times.len()]).collect();
        bg.geom.write_in(ctx, enc, &geom)?;
        bg.time.write_in(ctx, enc, &time)?;
        let points = BackgroundBatch {
            geom: &bg.geom,
            time: &bg.time,
            n: n as u32,
            totals: measure.then_some(&*loss_totals),
        };
        kernels.add_background_points(ctx, enc, model, weights, points, bufs)
    }
}
