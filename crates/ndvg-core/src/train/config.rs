//! Training configuration. Presets and `--config` files are the same structure, and a run
//! writes its resolved configuration beside its outputs.

use serde::{Deserialize, Serialize};

/// Loss weights of one stage (ALGORITHM.md section 4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    pub bg: f32,
    pub deform_norm: f32,
    pub deform_tv: f32,
    pub canonical: f32,
    pub ptc: f32,
}

/// One stage of the schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    pub iters: u32,
    pub rays: u32,
    /// Voxel budget of the density / colour / feature grids.
    pub radiance_voxels: u64,
    /// The budget whose voxel the radiance grid's voxel-size ratio is measured against (the
    /// reference's num_voxels_base): the coarse stage's masks and fine box activate density
    /// over that ratio. None: the stage's own `radiance_voxels` (ratio 1).
    #[serde(default)]
    pub radiance_voxels_base: Option<u64>,
    /// Voxel budget of the deformation grid (samples are spaced on it).
    pub deform_voxels: u64,
    /// The budget whose voxel the compositing interval is measured in (the reference's
    /// deform_num_voxels_base): interval = stepsize x voxel / base voxel, so a coarser grid
    /// takes longer steps in optical depth. None: the stage's own `deform_voxels`.
    #[serde(default)]
    pub deform_voxels_base: Option<u64>,
    pub alpha_init: f64,
    /// Sample spacing in deformation voxels.
    pub stepsize: f32,
    pub lr_grid: f64,
    pub lr_mlp: f64,
    /// Learning rates decay by 0.1 every this many steps.
    pub lr_decay_steps: f64,
    /// Progressive image sampling: only the first max(images_min, step / images_every)
    /// training images (0 = all images from the start).
    pub images_min: u32,
    pub images_every: u32,
    /// Progressive scaling steps (grids start at 1/8 of their voxels, double at each).
    pub scaling_steps: Vec<u32>,
    pub weights: LossConfig,
    /// Fine stage: colour is evaluated only for samples of weight above this (the
    /// reference's fast_color_thres); 0 evaluates every sample of non-zero weight.
    #[serde(default)]
    pub fast_color_thres: f32,
    /// Grid voxels whose gradient is exactly zero in a step keep their Adam moments and
    /// value (DVGO's masked Adam, which ALGORITHM.md describes). The authors' released code,
    /// which the quoted reference figures come from, runs plain Adam (lib/utils.py): every
    /// voxel moves on its momentum, so a voxel a ray touched keeps moving for some ten steps
    /// after. The presets follow the released code.
    #[serde(default)]
    pub skip_zero_grad: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub preset: String,
    pub downscale: u32,
    pub seed: u64,
    pub log_every: u32,
    /// The rolling checkpoint is saved every this many iterations (0 = only at the end of
    /// each stage and on Ctrl-C).
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: u32,
    pub coarse: StageConfig,
    pub fine: StageConfig,
}

fn default_checkpoint_every() -> u32 {
    500
}

fn cube(n: u64) -> u64 {
    n * n * n
}

impl TrainConfig {
    pub const PRESETS: [&'static str; 4] = ["tiny", "small", "fast", "paper"];

    /// The reference schedule at 400x400 (ALGORITHM.md section 3).
    pub fn paper() -> Self {
        let weights_coarse = LossConfig { bg: 0.01, deform_norm: 0.1, deform_tv: 1.0, canonical: 1000.0, ptc: 0.1 };
        let weights_fine = LossConfig { bg: 0.001, deform_norm: 0.01, deform_tv: 1.0, canonical: 1000.0, ptc: 0.01 };
        Self {
            preset: "paper".into(),
            downscale: 2,
            seed: 0,
            log_every: 100,
            checkpoint_every: 1000,
            coarse: StageConfig {
                iters: 5000,
                rays: 8192,
                radiance_voxels: 1_024_000,
                // The reference's *_num_voxels_base: separate settings that stay at the
                // paper's budgets when a smaller preset shrinks the grids, so a coarser grid
                // steps further in optical depth per sample (ALGORITHM.md's voxel_size_ratio).
                radiance_voxels_base: Some(1_024_000),
                deform_voxels: 1_664_000,
                deform_voxels_base: Some(1_664_000),
                alpha_init: 1e-6,
                stepsize: 0.5,
                lr_grid: 0.1,
                lr_mlp: 1e-3,
                lr_decay_steps: 20_000.0,
                images_min: 10,
                images_every: 30,
                scaling_steps: Vec::new(),
                weights: weights_coarse,
                fast_color_thres: 0.0,
                skip_zero_grad: false,
            },
            fine: StageConfig {
                iters: 10_000,
                rays: 8192,
                radiance_voxels: cube(160),
                radiance_voxels_base: Some(cube(160)),
                deform_voxels: cube(190),
                deform_voxels_base: Some(cube(190)),
                alpha_init: 1e-2,
                stepsize: 0.5,
                lr_grid: 0.1,
                lr_mlp: 1e-3,
                lr_decay_steps: 20_000.0,
                images_min: 0,
                images_every: 0,
                scaling_steps: vec![1000, 2000, 3000],
                weights: weights_fine,
                fast_color_thres: 1e-4,
                skip_zero_grad: false,
            },
        }
    }

    pub fn small() -> Self {
        let mut c = Self::paper();
        c.preset = "small".into();
        c.downscale = 8;
        c.log_every = 50;
        c.checkpoint_every = 250;
        for (s, iters, rad, def, scaling) in [(&mut c.coarse, 1000, 32, 40, vec![]), (&mut c.fine, 2000, 64, 72, vec![200, 400, 600])] {
            s.iters = iters;
            s.rays = 2048;
            s.radiance_voxels = cube(rad);
            s.deform_voxels = cube(def);
            s.lr_decay_steps = 4000.0;
            s.scaling_steps = scaling;
        }
        c.coarse.images_every = 6;
        c
    }

    pub fn tiny() -> Self {
        let mut c = Self::paper();
        c.preset = "tiny".into();
        c.downscale = 8;
        c.log_every = 20;
        c.checkpoint_every = 100;
        for (s, iters, rad, def, scaling) in [(&mut c.coarse, 300, 24, 30, vec![]), (&mut c.fine, 600, 48, 54, vec![60, 120, 180])] {
            s.iters = iters;
            s.rays = 512;
            s.radiance_voxels = cube(rad);
            s.deform_voxels = cube(def);
            s.lr_decay_steps = 1200.0;
            s.scaling_steps = scaling;
        }
        c.coarse.images_every = 2;
        c
    }

    /// Our choice for a real GPU in a few minutes: half the paper's iterations on grids
    /// about 60% of its size per axis, at 400x400.
    pub fn fast() -> Self {
        let mut c = Self::paper();
        c.preset = "fast".into();
        c.checkpoint_every = 500;
        c.coarse.iters = 2500;
        c.coarse.images_every = 15;
        c.fine.iters = 5000;
        c.fine.radiance_voxels = cube(128);
        c.fine.deform_voxels = cube(150);
        c.fine.scaling_steps = vec![500, 1000, 1500];
        c.coarse.lr_decay_steps = 10_000.0;
        c.fine.lr_decay_steps = 10_000.0;
        c
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "tiny" => Some(Self::tiny()),
            "small" => Some(Self::small()),
            "fast" => Some(Self::fast()),
            "paper" => Some(Self::paper()),
            _ => None,
        }
    }
}

impl TrainConfig {
    /// Scenes the reference trains with lowered d_norm weights (large motion).
    pub const LARGE_MOTION_SCENES: [&'static str; 3] = ["hellwarrior", "jumpingjacks", "trex"];

    /// The reference's large-motion setting: d_norm 0.01 (coarse) and 0.001 (fine), a tenth
    /// of the default, so the deformation can move points further.
    pub fn set_large_motion(&mut self) {
        self.coarse.weights.deform_norm = 0.01;
        self.fine.weights.deform_norm = 0.001;
    }
}

impl StageConfig {
    /// Learning-rate factor at `step`.
    pub fn lr_scale(&self, step: u32) -> f64 {
        0.1f64.powf(step as f64 / self.lr_decay_steps)
    }

    /// Training images visible at `step` under progressive image sampling.
    pub fn images_at(&self, step: u32, n_images: u32) -> u32 {
        if self.images_every == 0 {
            return n_images;
        }
        self.images_min.max(step / self.images_every).clamp(1, n_images)
    }
}
