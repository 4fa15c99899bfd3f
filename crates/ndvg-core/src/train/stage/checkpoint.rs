//! A stage's checkpoint I/O: what a checkpoint holds of a stage (tensors and metadata under
//! the names in [`keys`]) and the stage rebuilt from one.

use super::*;
use crate::checkpoint::{Checkpoint, CheckpointError};
use crate::render::TrainedModel;

/// The names of a stage checkpoint's tensors and metadata.
pub mod keys {
    pub const DEFORM_GRID: &str = "deform_grid";
    pub const DEFORM_MLP: &str = "deform_mlp";
    pub const DENSITY: &str = "density";
    pub const COLOR_GRID: &str = "color_grid";
    pub const FEATURE_GRID: &str = "feature_grid";
    pub const COLOR_MLP: &str = "color_mlp";
    pub const DEFORM_MASK: &str = "deform_mask";
    pub const CANONICAL_MASK: &str = "canonical_mask";
    /// Metadata.
    pub const STAGE: &str = "stage";
    pub const ITERATION: &str = "iteration";
    pub const CONFIG: &str = "config";
    pub const BOX: &str = "box";
    pub const SCENE: &str = "scene";
    pub const NEAR: &str = "near";
    pub const FAR: &str = "far";
    pub const ADAM_STEP: &str = "adam_step";
    pub const RNG: &str = "rng";
}

/// What a stage checkpoint holds of its model, read and checked against its schedule.
struct SavedModel {
    config: crate::train::TrainConfig,
    cfg: StageConfig,
    stage_name: String,
    fine: bool,
    step: u32,
    model: Model,
    canonical_mask: Option<OccupancyGrid>,
    deform_mask: Option<OccupancyGrid>,
    /// The schedule's grid levels and how many scalings the saved grids have been through.
    levels: Vec<GridLevel>,
    done: usize,
}

impl SavedModel {
    fn read(ctx: &GpuContext, ckpt: &Checkpoint) -> Result<Self> {
        let path = ckpt.path.clone();
        let bad = |key: &str, message: String| CheckpointError::BadMeta {
            path: path.clone(),
            key: key.into(),
            message,
        };
        let config: crate::train::TrainConfig = ckpt.meta_json(keys::CONFIG)?;
        let stage_name = ckpt.get_meta(keys::STAGE)?;
        let fine = match stage_name {
            "coarse" => false,
            "fine" => true,
            other => {
                return Err(bad(
                    keys::STAGE,
                    format!("'{other}' is neither 'coarse' nor 'fine'"),
                )
                .into())
            }
        };
        let cfg = if fine {
            config.fine.clone()
        } else {
            config.coarse.clone()
        };
        let step: u32 = ckpt
            .get_meta(keys::ITERATION)?
            .parse()
            .map_err(|e| bad(keys::ITERATION, format!("{e}")))?;
        let to_box = |v: [[f32; 3]; 2]| Aabb {
            min: glam::Vec3::from_array(v[0]),
            max: glam::Vec3::from_array(v[1]),
        };
        let bounds = to_box(ckpt.meta_json(keys::BOX)?);
        let grid_res = |name: &str, channels: usize| -> Result<([u32; 3], &[f32])> {
            let t = ckpt.tensor_any(name)?;
            if t.shape.len() != 4 || t.shape[0] != channels || t.shape[1..].iter().any(|&r| r < 2) {
                return Err(CheckpointError::BadTensor {
                    path: path.clone(),
                    name: name.into(),
                    message: format!("has shape {:?}, expected [{channels}, X, Y, Z]", t.shape),
                }
                .into());
            }
            Ok((
                [t.shape[1] as u32, t.shape[2] as u32, t.shape[3] as u32],
                &t.data,
            ))
        };
        // A model without motion (the configuration says so) has no deformation module.
        let motion = config.effects.motion_on();
        let deformation = if motion {
            Some(grid_res(keys::DEFORM_GRID, DEFORM_CHANNELS as usize)?)
        } else {
            None
        };
        let deform_res = deformation.map(|(res, _)| res);
        let (radiance_res, density) = grid_res(keys::DENSITY, 1)?;
        // Progressive scaling: which level the grids are at says which scalings are done
        // (the coarse stage has one level).
        let levels = if fine {
            grid_levels(&bounds, &cfg)
        } else {
            vec![level_for(&bounds, cfg.radiance_voxels, cfg.deform_voxels)]
        };
        let done = levels.iter().position(|l| l.radiance == radiance_res && deform_res.is_none_or(|d| l.deform == d)).ok_or_else(|| {
            let known: Vec<_> = levels.iter().map(|l| (l.deform, l.radiance)).collect();
            bad(keys::CONFIG, format!("grids (deformation {deform_res:?}, radiance {radiance_res:?}) match none of the schedule's levels {known:?}"))
        })?;
        // Without occlusion weights, the MLP is saved without its occlusion output.
        let occlusion = config.effects.occlusion_on();
        let deform_mlp = match (motion, occlusion) {
            (false, _) => None,
            (true, true) => Some(
                ckpt.tensor(keys::DEFORM_MLP, &[MlpShape::DEFORMATION.n_params()])?
                    .data
                    .clone(),
            ),
            (true, false) => Some(crate::model::with_zero_occlusion_output(
                &ckpt
                    .tensor(
                        keys::DEFORM_MLP,
                        &[crate::model::DEFORMATION_WITHOUT_OCCLUSION.n_params()],
                    )?
                    .data,
            )),
        };
        let deformation = deformation
            .zip(deform_mlp.as_deref())
            .map(|((res, grid), mlp)| HostDeformation {
                res,
                grid,
                mlp,
                occlusion,
            });
        // The fine stage's colour MLP, where the configuration has view-dependent colour.
        let color = if fine && config.effects.view_dependent_on() {
            let (res, features) = grid_res(keys::FEATURE_GRID, FEATURE_CHANNELS as usize)?;
            if res != radiance_res {
                return Err(bad(
                    keys::FEATURE_GRID,
                    format!("resolution {res:?} differs from the density's {radiance_res:?}"),
                )
                .into());
            }
            let color_mlp = &ckpt
                .tensor(keys::COLOR_MLP, &[MlpShape::COLOR.n_params()])?
                .data;
            HostColor::FeatureMlp {
                features,
                mlp: color_mlp,
            }
        } else {
            let (res, color) = grid_res(keys::COLOR_GRID, 3)?;
            if res != radiance_res {
                return Err(bad(
                    keys::COLOR_GRID,
                    format!("resolution {res:?} differs from the density's {radiance_res:?}"),
                )
                .into());
            }
            HostColor::Grid(color)
        };
        let model = Model::build(ctx, bounds, deformation, radiance_res, density, color)?;
        let mask = |name: &str| -> Result<Option<OccupancyGrid>> {
            let Ok(t) = ckpt.tensor_any(name) else {
                return Ok(None);
            };
            if t.shape.len() != 3 {
                return Err(CheckpointError::BadTensor {
                    path: path.clone(),
                    name: name.into(),
                    message: format!("has shape {:?}, expected [X, Y, Z]", t.shape),
                }
                .into());
            }
            let res = [t.shape[0] as u32, t.shape[1] as u32, t.shape[2] as u32];
            let occupied: Vec<bool> = t.data.iter().map(|&v| v != 0.0).collect();
            Ok(Some(OccupancyGrid {
                res,
                bounds: to_box(ckpt.meta_json(&format!("{name}_box"))?),
                occupied,
            }))
        };
        let mut saved = Self {
            config,
            cfg,
            stage_name: stage_name.into(),
            fine,
            step,
            model,
            canonical_mask: mask(keys::CANONICAL_MASK)?,
            deform_mask: mask(keys::DEFORM_MASK)?,
            levels,
            done,
        };
        saved.model.canonical_mask = saved
            .canonical_mask
            .as_ref()
            .map(|m| mask_on_gpu(ctx, m))
            .transpose()?;
        Ok(saved)
    }
}

/// The per-camera gains a checkpoint holds (`add_cam`), where it has them.
fn saved_gains(ckpt: &Checkpoint) -> Result<Option<crate::model::CameraGains>> {
    let key = super::camera_gains::CAMERA_GAINS_KEY;
    if !ckpt.meta.contains_key(key) {
        return Ok(None);
    }
    let gains: crate::model::CameraGains = ckpt.meta_json(key)?;
    let valid = gains.ids.len() == gains.gains.len()
        && gains
            .gains
            .iter()
            .flatten()
            .all(|g| g.is_finite() && *g > 0.0);
    if !valid {
        return Err(CheckpointError::BadMeta {
            path: ckpt.path.clone(),
            key: key.into(),
            message: "each camera needs three finite, positive gains".into(),
        }
        .into());
    }
    Ok(Some(gains))
}

impl TrainedModel {
    /// The model a stage checkpoint holds, for rendering: parameters and masks only (no
    /// gradient or optimiser buffers). Its near and far planes are the ones the checkpoint
    /// recorded; files from before they were recorded (version 1) take `scene_planes`, the
    /// scene's (near, far), and are refused without them.
    pub fn from_checkpoint(
        ctx: &GpuContext,
        ckpt: &Checkpoint,
        scene_planes: Option<(f32, f32)>,
    ) -> Result<Self> {
        let saved = SavedModel::read(ctx, ckpt)?;
        let plane = |key: &str| -> Result<Option<f32>> {
            match ckpt.meta.get(key) {
                Some(v) => Ok(Some(v.parse().map_err(|e| CheckpointError::BadMeta {
                    path: ckpt.path.clone(),
                    key: key.into(),
                    message: format!("'{v}': {e}"),
                })?)),
                None => Ok(None),
            }
        };
        let (near, far) = match (plane(keys::NEAR)?, plane(keys::FAR)?, scene_planes) {
            (Some(n), Some(f), _) => (n, f),
            (_, _, Some(planes)) => planes,
            _ => {
                return Err(CheckpointError::Missing {
                    path: ckpt.path.clone(),
                    what: "metadata (written since version 2; an older file needs the scene it was trained on)",
                    name: format!("{}' and '{}", keys::NEAR, keys::FAR),
                }
                .into())
            }
        };
        let geometry = geometry_at(
            &saved.cfg,
            &saved.model.bounds,
            saved.levels[saved.done],
            near,
            far,
            saved.config.effects.background.level(),
        );
        let deform_mask = saved
            .deform_mask
            .as_ref()
            .map(|m| mask_on_gpu(ctx, m))
            .transpose()?;
        Ok(Self {
            model: saved.model.without_gradients(),
            deform_mask,
            time_masks: None,
            geometry,
            stage: saved.stage_name,
            step: saved.step,
            camera_gains: saved_gains(ckpt)?,
        })
    }
}

impl<'a> Stage<'a> {
    /// A stage of the run `ckpt` was saved from, at the iteration it was saved at, over
    /// `scene` (the same data at the same downscale): for resuming training (optimiser state
    /// and generator included, so the run continues as if it had not stopped).
    pub fn from_checkpoint(
        ctx: &'a GpuContext,
        scene: &'a Scene,
        ckpt: &Checkpoint,
    ) -> Result<Self> {
        let SavedModel {
            config,
            cfg,
            fine,
            step,
            model,
            canonical_mask,
            deform_mask,
            levels,
            done,
            ..
        } = SavedModel::read(ctx, ckpt)?;
        let bad = |key: &str, message: String| CheckpointError::BadMeta {
            path: ckpt.path.clone(),
            key: key.into(),
            message,
        };
        let level = levels[done];
        let deform_mask = deform_mask.map(|m| mask_on_gpu(ctx, &m)).transpose()?;
        let pending: Vec<(u32, GridLevel)> = cfg
            .scaling_steps
            .iter()
            .copied()
            .zip(levels.into_iter().skip(1))
            .skip(done)
            .collect();
        let lr_origin = if done > 0 {
            cfg.scaling_steps[done - 1]
        } else {
            0
        };
        let rng: Pcg32 = match ckpt.meta.get(keys::RNG) {
            Some(_) => ckpt.meta_json(keys::RNG)?,
            None => Pcg32::new(config.seed),
        };
        let kernels = ModelKernels::new(ctx)?;
        let empty_prior = if fine { canonical_mask } else { None };
        let parts = StageParts {
            model,
            kernels,
            rng,
            level,
            deform_mask,
            empty_prior,
            pending_scales: pending,
        };
        let mut stage = Self::assemble(ctx, scene, &cfg, parts)?;
        stage.step = step;
        stage.lr_origin = lr_origin;
        if let Some(adam_step) = ckpt.meta.get(keys::ADAM_STEP) {
            let adam_step: u32 = adam_step
                .parse()
                .map_err(|e| bad(keys::ADAM_STEP, format!("{e}")))?;
            stage.optim.restore(ctx, adam_step, |name, len| {
                Ok(ckpt.tensor(name, &[len])?.data.clone())
            })?;
        }
        // Until the first scaling rebuilds the optimiser, its density steps were scaled.
        if cfg.pervoxel_lr && done == 0 {
            stage.apply_view_counts(false)?;
        }
        if stage.camera_gains.is_some() {
            if let Some(g) = saved_gains(ckpt)? {
                stage.camera_gains = Some(g);
            }
        }
        Ok(stage)
    }
}

impl Stage<'_> {
    /// The model's tensors and what is needed to render it again: grids as [C, X, Y, Z],
    /// MLPs flat, the mask caches as 0/1 grids; stage, step, box and shapes as metadata.
    pub fn checkpoint(&self, stage_name: &str, config_json: &str) -> Result<Checkpoint> {
        let ctx = self.ctx;
        let mut c = Checkpoint::default();
        let shape = |g: &DenseGrid| {
            vec![
                g.channels as usize,
                g.res[0] as usize,
                g.res[1] as usize,
                g.res[2] as usize,
            ]
        };
        let m = &self.model;
        if let Some(d) = &m.deformation {
            c.push(keys::DEFORM_GRID, shape(&d.grid), d.grid.read(ctx)?);
            // Without occlusion weights, the MLP's occlusion output is neither used nor saved.
            let mlp = d.mlp.read_f32(ctx)?;
            let mlp = if d.occlusion {
                mlp
            } else {
                crate::model::without_occlusion_output(&mlp)
            };
            c.push(keys::DEFORM_MLP, vec![mlp.len()], mlp);
        }
        c.push(keys::DENSITY, shape(&m.density), m.density.read(ctx)?);
        match &m.canonical {
            Canonical::ColorGrid { grid, .. } => {
                c.push(keys::COLOR_GRID, shape(grid), grid.read(ctx)?)
            }
            Canonical::FeatureMlp { grid, mlp, .. } => {
                c.push(keys::FEATURE_GRID, shape(grid), grid.read(ctx)?);
                c.push(keys::COLOR_MLP, vec![mlp.len], mlp.read_f32(ctx)?);
            }
        }
        for (name, mask) in [
            (keys::DEFORM_MASK, &self.deform_mask),
            (keys::CANONICAL_MASK, &m.canonical_mask),
        ] {
            if let Some(mask) = mask {
                let v: Vec<f32> = mask.data.read_u32(ctx)?.iter().map(|&o| o as f32).collect();
                c.push(name, mask.res.iter().map(|&r| r as usize).collect(), v);
                c.meta.insert(
                    format!("{name}_box"),
                    serde_json::to_string(&[
                        mask.bounds.min.to_array(),
                        mask.bounds.max.to_array(),
                    ])
                    .unwrap_or_default(),
                );
            }
        }
        // What resuming needs to continue exactly: the optimiser's moments and step, the
        // ray-selection generator.
        for (name, data) in self.optim.state(ctx)? {
            let n = data.len();
            c.push(name, vec![n], data);
        }
        c.meta
            .insert(keys::ADAM_STEP.into(), self.optim.step.to_string());
        c.meta.insert(
            keys::RNG.into(),
            serde_json::to_string(&self.rng).unwrap_or_default(),
        );
        c.meta.insert(keys::STAGE.into(), stage_name.into());
        c.meta.insert(keys::ITERATION.into(), self.step.to_string());
        c.meta.insert(keys::SCENE.into(), self.scene.name.clone());
        c.meta
            .insert(keys::NEAR.into(), self.scene.near.to_string());
        c.meta.insert(keys::FAR.into(), self.scene.far.to_string());
        c.meta.insert(
            keys::BOX.into(),
            serde_json::to_string(&[m.bounds.min.to_array(), m.bounds.max.to_array()])
                .unwrap_or_default(),
        );
        c.meta.insert(keys::CONFIG.into(), config_json.into());
        if let Some(g) = &self.camera_gains {
            c.meta.insert(
                super::camera_gains::CAMERA_GAINS_KEY.into(),
                serde_json::to_string(g).unwrap_or_default(),
            );
        }
        Ok(c)
    }
}
