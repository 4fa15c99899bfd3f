//! What a configuration must hold before a run starts: every value in range, and a
//! training image size that means something.

use super::*;

impl TrainConfig {
    /// Refuses values that cannot train: zero steps, rays or budgets, non-positive learning
    /// rates or decay, alpha_init outside (0, 1), scaling steps out of order or past the
    /// stage's end, and (with `budget`) a grid channel over the device's largest buffer.
    pub fn validate(&self, budget: Option<DeviceBudget>) -> Result<(), ConfigError> {
        if self.downscale == 0 {
            return Err(invalid("downscale", "must be at least 1"));
        }
        if self.log_every == 0 {
            return Err(invalid("log_every", "must be at least 1"));
        }
        for (name, s) in [("coarse", &self.coarse), ("fine", &self.fine)] {
            s.validate(name, budget)?;
        }
        Ok(())
    }
}

/// Image sides (pixels, after downscaling) under which training is refused: too few pixels
/// for a grid or a silhouette to mean anything.
pub const MIN_TRAINING_SIDE: u32 = 16;
/// Image sides under which training is warned of: the run works, but the images hold little
/// of the scene.
pub const SMALL_TRAINING_SIDE: u32 = 32;

impl TrainConfig {
    /// Checks the size the images train at, `width` x `height` after this configuration's
    /// downscale of images of `source` size: an error under [`MIN_TRAINING_SIDE`] pixels a
    /// side, a warning (returned) under [`SMALL_TRAINING_SIDE`]; both name the downscale,
    /// the preset it came from, the flag that changes it and a downscale that fits.
    pub fn check_training_size(
        &self,
        width: u32,
        height: u32,
        source: (u32, u32),
    ) -> Result<Option<String>, ConfigError> {
        let side = width.min(height);
        if side >= SMALL_TRAINING_SIDE {
            return Ok(None);
        }
        let source_side = source.0.min(source.1);
        let fitting = (source_side / SMALL_TRAINING_SIDE).max(1);
        let advice = if fitting < self.downscale {
            format!(
                "--downscale {fitting} trains at {}x{}",
                source.0 / fitting,
                source.1 / fitting
            )
        } else {
            format!("the images themselves are {}x{}", source.0, source.1)
        };
        let what = format!(
            "downscale {} (the '{}' configuration's; --downscale sets it) turns the {}x{} images into {width}x{height}, under {} pixels a side; {advice}",
            self.downscale,
            self.preset,
            source.0,
            source.1,
            if side < MIN_TRAINING_SIDE { MIN_TRAINING_SIDE } else { SMALL_TRAINING_SIDE },
        );
        if side < MIN_TRAINING_SIDE {
            return Err(invalid(
                "downscale",
                format!("{what}: too few pixels to train on"),
            ));
        }
        Ok(Some(format!(
            "{what}: the run will see little of the scene"
        )))
    }
}

impl TrainConfig {
    /// An upper bound on the disk space the run's checkpoints take at once (bytes): the
    /// coarse file, and twice the fine one (the rolling checkpoint and the new copy that
    /// replaces it). Parameters with their two Adam moments in f32, 10% and 1 MiB over for
    /// grid rounding, masks and metadata.
    pub fn checkpoint_disk_bytes(&self) -> u64 {
        use crate::shared::MlpShape;
        let stage = |s: &StageConfig, colour_channels: u64, colour_mlp: u64| {
            let params = s.radiance_voxels * (1 + colour_channels)
                + s.deform_voxels * crate::model::DEFORM_CHANNELS as u64
                + MlpShape::DEFORMATION.n_params() as u64
                + colour_mlp;
            params * 3 * 4 * 11 / 10 + (1 << 20)
        };
        stage(&self.coarse, 3, 0)
            + 2 * stage(
                &self.fine,
                crate::model::FEATURE_CHANNELS as u64,
                MlpShape::COLOR.n_params() as u64,
            )
    }
}

impl StageConfig {
    fn validate(&self, stage: &str, budget: Option<DeviceBudget>) -> Result<(), ConfigError> {
        let key = |f: &str| format!("{stage}.{f}");
        let positive = |f: &str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(invalid(
                    key(f),
                    format!("is {v}; it must be a positive number"),
                ))
            }
        };
        if self.iters == 0 {
            return Err(invalid(
                key("iters"),
                "is 0; a stage needs at least one step",
            ));
        }
        if self.rays == 0 {
            return Err(invalid(key("rays"), "is 0; a batch needs at least one ray"));
        }
        if self.pervoxel_lr_downrate == 0 {
            return Err(invalid(
                key("pervoxel_lr_downrate"),
                "is 0; the view count casts every n-th pixel's ray, n at least 1",
            ));
        }
        positive("lr_grid", self.lr_grid)?;
        positive("lr_mlp", self.lr_mlp)?;
        positive("lr_decay_steps", self.lr_decay_steps)?;
        positive("stepsize", self.stepsize as f64)?;
        if !(self.alpha_init > 0.0 && self.alpha_init < 1.0) {
            return Err(invalid(
                key("alpha_init"),
                format!("is {}; it must lie in (0, 1)", self.alpha_init),
            ));
        }
        if !(0.0..1.0).contains(&self.fast_color_thres) {
            return Err(invalid(
                key("fast_color_thres"),
                format!("is {}; it must lie in [0, 1)", self.fast_color_thres),
            ));
        }
        for (f, v) in [
            ("radiance_voxels", Some(self.radiance_voxels)),
            ("deform_voxels", Some(self.deform_voxels)),
            ("radiance_voxels_base", self.radiance_voxels_base),
            ("deform_voxels_base", self.deform_voxels_base),
        ] {
            if let Some(v) = v {
                if v < 8 {
                    return Err(invalid(
                        key(f),
                        format!("is {v}; a grid needs at least 8 voxels (2 per axis)"),
                    ));
                }
            }
        }
        let w = &self.weights;
        for (f, v) in [
            ("bg", w.bg),
            ("alpha", w.alpha),
            ("deform_norm", w.deform_norm),
            ("deform_tv", w.deform_tv),
            ("canonical", w.canonical),
            ("ptc", w.ptc),
            ("bg_points", w.bg_points),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(invalid(
                    key(&format!("weights.{f}")),
                    format!("is {v}; a loss weight must be finite and at least 0"),
                ));
            }
        }
        let mut last = 0;
        for &s in &self.scaling_steps {
            if s <= last {
                return Err(invalid(
                    key("scaling_steps"),
                    format!("{:?} must be increasing and above 0", self.scaling_steps),
                ));
            }
            if s >= self.iters {
                return Err(invalid(
                    key("scaling_steps"),
                    format!("step {s} is past the stage's end (iters = {})", self.iters),
                ));
            }
            last = s;
        }
        if let Some(b) = budget {
            // One channel of a grid is one buffer; the largest is a radiance or deformation
            // channel at the full budget (about budget voxels, up to a few percent more).
            for (f, v) in [
                ("radiance_voxels", self.radiance_voxels),
                ("deform_voxels", self.deform_voxels),
            ] {
                let bytes = v.saturating_mul(4) + v / 8;
                if bytes > b.max_buffer_bytes {
                    return Err(invalid(key(f), format!("is {v}: one grid channel would take about {} MiB, over the device's largest buffer of {} MiB", bytes >> 20, b.max_buffer_bytes >> 20)));
                }
            }
        }
        Ok(())
    }

    /// Sets the stage's length to `iters` and scales what is counted in steps along with it:
    /// the progressive scaling steps, the learning-rate decay and the progressive image
    /// sampling's pace, so a shorter run passes through the same schedule. Scaling steps
    /// that round onto each other or onto either end are dropped; the image pace stays at
    /// least one step per image.
    pub fn scale_schedule_to(&mut self, iters: u32) {
        let factor = iters as f64 / self.iters.max(1) as f64;
        let mut steps: Vec<u32> = self
            .scaling_steps
            .iter()
            .map(|&s| (s as f64 * factor).round() as u32)
            .filter(|&s| s > 0 && s < iters)
            .collect();
        steps.dedup();
        self.scaling_steps = steps;
        self.lr_decay_steps *= factor;
        if self.images_every > 0 {
            self.images_every = ((self.images_every as f64 * factor).round() as u32).max(1);
        }
        self.iters = iters;
    }

    /// Learning-rate factor at `step`.
    pub fn lr_scale(&self, step: u32) -> f64 {
        0.1f64.powf(step as f64 / self.lr_decay_steps)
    }

    /// Training images visible at `step` under progressive image sampling.
    pub fn images_at(&self, step: u32, n_images: u32) -> u32 {
        if self.images_every == 0 {
            return n_images;
        }
        self.images_min
            .max(step / self.images_every)
            .clamp(1, n_images)
    }
}
