//! Training configuration. Presets and `--config` files are the same structure, and a run
//! writes its resolved configuration beside its outputs. Any field can be set by its dotted
//! path ([`TrainConfig::set`], the command line's `--set fine.deform_voxels=157464`), and
//! [`TrainConfig::validate`] refuses nonsensical values with the field's name and the
//! allowed range.

use serde::{Deserialize, Serialize};

/// The named schedules.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Downscale 8 (D-NeRF's 800x800 images train at 100x100), 300 + 600 steps: a CPU in
    /// minutes.
    Tiny,
    /// Downscale 8 (100x100 from 800x800), 1000 + 2000 steps.
    Small,
    /// Downscale 2 (400x400 from 800x800), half the paper's steps on smaller grids: a real
    /// GPU in a few minutes.
    Fast,
    /// Downscale 2 (400x400 from 800x800), the reference schedule.
    Paper,
    /// A real capture at the authors' real-scene settings: the reference fine stage (which
    /// their HyperNeRF configs share) on the capture's half-resolution images (`rgb/2x`,
    /// `images_2`), on a black background; the reference coarse stage before it gives the
    /// fine box, where the authors start from the camera frustums.
    Real,
}

impl Preset {
    pub fn config(self) -> TrainConfig {
        match self {
            Preset::Tiny => TrainConfig::tiny(),
            Preset::Small => TrainConfig::small(),
            Preset::Fast => TrainConfig::fast(),
            Preset::Paper => TrainConfig::paper(),
            Preset::Real => TrainConfig::real(),
        }
    }
}

/// A configuration value that cannot be used, named by its dotted path.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config: '{key}' {message}")]
    Invalid { key: String, message: String },
    #[error("config: no field '{key}' (fields here: {known})")]
    UnknownKey { key: String, known: String },
    #[error("config: '{key}' cannot be {value:?}: {message}")]
    BadValue {
        key: String,
        value: String,
        message: String,
    },
}

impl From<ConfigError> for crate::NdvgError {
    fn from(e: ConfigError) -> Self {
        crate::NdvgError::Config(Box::new(e))
    }
}

fn invalid(key: impl Into<String>, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.into(),
        message: message.into(),
    }
}

/// What [`TrainConfig::validate`] checks sizes against.
#[derive(Clone, Copy, Debug)]
pub struct DeviceBudget {
    /// The largest buffer one grid channel may take.
    pub max_buffer_bytes: u64,
}

/// Loss weights of one stage (ALGORITHM.md section 4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    pub bg: f32,
    /// Silhouette loss: the rendered opacity against the images' alpha (0, off, in the
    /// paper). It keeps objects whose colour is close to the background's, which
    /// empty-space filtering otherwise removes; it needs images with alpha.
    #[serde(default)]
    pub alpha: f32,
    pub deform_norm: f32,
    pub deform_tv: f32,
    pub canonical: f32,
    pub ptc: f32,
    /// The background-points term's weight (`use_bg_points`): mean |dx| over the points
    /// drawn each step.
    #[serde(default = "unit_weight")]
    pub bg_points: f32,
}

fn unit_weight() -> f32 {
    1.0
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
    /// Train the deformation grid (false: the paper's "without the deformation grid"
    /// ablation; the deformation MLP alone maps (x, t) to the offset).
    #[serde(default = "yes")]
    pub deform_grid: bool,
    /// Fine stage: empty-space filtering (the tight box from the coarse model and the
    /// canonical and deformation masks). False is the paper's "without the filters"
    /// ablation: the fine stage keeps the coarse box and masks nothing.
    #[serde(default = "yes")]
    pub empty_space_filter: bool,
    /// The view-count learning rate (the reference's `pervoxel_lr`, on in its real-scene
    /// configs): before the stage's first step, each density voxel counts the training views
    /// whose samples weigh it by more than 1 in all; Adam's step on the density grid is
    /// scaled by count / the largest count, and voxels seen by 2 views or fewer start empty.
    /// The first progressive scaling rebuilds the optimiser without it.
    #[serde(default)]
    pub pervoxel_lr: bool,
    /// The count casts every this many pixels' ray in each direction (the reference's
    /// `pervoxel_lr_downrate`).
    #[serde(default = "one")]
    pub pervoxel_lr_downrate: u32,
    /// The background-points loss (the reference's `use_bg_points`, on in its real-scene
    /// configs): each step, a third as many points of the scene's static background (a
    /// capture's `points.npy`) as the step has rays, each at a training image's time, add
    /// `weights.bg_points` x their mean |dx| to the loss, so the background does not deform.
    /// Off where the scene has no such points or the model no deformation.
    #[serde(default)]
    pub use_bg_points: bool,
    /// Per-camera colour gains (the reference's `add_cam`, on in its real-scene configs,
    /// where it tags each ray with its camera): where the training images come from two or
    /// more cameras, each camera's pixels are matched by the render times a gain per colour
    /// channel, fitted by least squares on the logging steps' rays and normalised to a
    /// geometric mean of 1; a test view from a trained camera is scored with its gain.
    #[serde(default)]
    pub add_cam: bool,
}

fn yes() -> bool {
    true
}

fn one() -> u32 {
    1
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
    /// Train the coarse stage first (its model gives the fine stage a tight box and the mask
    /// caches). Off: the fine stage alone over the camera frustums' box, unmasked, as the
    /// authors' real-scene command runs it.
    #[serde(default = "yes")]
    pub coarse_stage: bool,
    pub coarse: StageConfig,
    pub fine: StageConfig,
    /// Which effects the model simulates (`auto` ones are decided from the data before
    /// training and written back as `on` or `off`, with the evidence).
    #[serde(default)]
    pub effects: crate::train::effects::EffectSettings,
}

fn default_checkpoint_every() -> u32 {
    500
}

fn cube(n: u64) -> u64 {
    n * n * n
}

impl TrainConfig {
    /// The reference schedule at 400x400 (ALGORITHM.md section 3).
    pub fn paper() -> Self {
        let weights_coarse = LossConfig {
            bg: 0.01,
            alpha: 0.0,
            deform_norm: 0.1,
            deform_tv: 1.0,
            canonical: 1000.0,
            ptc: 0.1,
            bg_points: 1.0,
        };
        let weights_fine = LossConfig {
            bg: 0.001,
            alpha: 0.0,
            deform_norm: 0.01,
            deform_tv: 1.0,
            canonical: 1000.0,
            ptc: 0.01,
            bg_points: 1.0,
        };
        Self {
            preset: "paper".into(),
            downscale: 2,
            seed: 0,
            log_every: 100,
            checkpoint_every: 1000,
            coarse_stage: true,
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
                deform_grid: true,
                empty_space_filter: true,
                pervoxel_lr: false,
                pervoxel_lr_downrate: 1,
                use_bg_points: false,
                add_cam: false,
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
                deform_grid: true,
                empty_space_filter: true,
                pervoxel_lr: false,
                pervoxel_lr_downrate: 1,
                use_bg_points: false,
                add_cam: false,
            },
            effects: Default::default(),
        }
    }

    pub fn small() -> Self {
        let mut c = Self::paper();
        c.preset = "small".into();
        c.downscale = 8;
        c.log_every = 50;
        c.checkpoint_every = 250;
        for (s, iters, rad, def, scaling) in [
            (&mut c.coarse, 1000, 32, 40, vec![]),
            (&mut c.fine, 2000, 64, 72, vec![200, 400, 600]),
        ] {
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
        for (s, iters, rad, def, scaling) in [
            (&mut c.coarse, 300, 24, 30, vec![]),
            (&mut c.fine, 600, 48, 54, vec![60, 120, 180]),
        ] {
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

    /// [`Preset::Real`]: the authors' real-scene settings: the paper's fine stage alone
    /// (`coarse_stage` off) at downscale 2 on black (their `white_bkgd = False`), with the
    /// view-count learning rate (`pervoxel_lr`), the background-points loss
    /// (`use_bg_points`) and per-camera gains (`add_cam`); with `--set coarse_stage=true`, a coarse
    /// stage first that adds an image every 15 steps.
    pub fn real() -> Self {
        let mut c = Self::paper();
        c.preset = "real".into();
        c.effects.background = crate::train::effects::Background::Black;
        c.coarse.pervoxel_lr = true;
        c.fine.pervoxel_lr = true;
        c.coarse.use_bg_points = true;
        c.fine.use_bg_points = true;
        c.coarse.add_cam = true;
        c.fine.add_cam = true;
        // Their real-scene coarse stage adds a training image every 15 steps, not 30.
        c.coarse.images_every = 15;
        // Their command trains the fine stage alone (`--use_fine_voxgrid` only).
        c.coarse_stage = false;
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
}

impl TrainConfig {
    /// The reference's large-motion setting: d_norm 0.01 (coarse) and 0.001 (fine), a tenth
    /// of the default, so the deformation can move points further.
    pub fn set_large_motion(&mut self) {
        self.coarse.weights.deform_norm = 0.01;
        self.fine.weights.deform_norm = 0.001;
    }

    /// Resolves the `auto` effects from `scene` (see [`crate::train::effects`]) and applies
    /// what the decisions change in the schedule (large motion's d_norm weights); returns
    /// every decision with its evidence, for the caller to show.
    pub fn resolve_effects(
        &mut self,
        scene: &crate::data::Scene,
    ) -> Vec<crate::train::effects::Decision> {
        let decisions = self.effects.resolve(scene);
        if self.effects.large_motion == crate::train::effects::Switch::On {
            self.set_large_motion();
        }
        decisions
    }
}

mod flags;
mod validate;

pub use flags::{FlagAlias, FLAG_ALIASES};
pub use validate::{MIN_TRAINING_SIDE, SMALL_TRAINING_SIDE};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_field_is_set_by_its_dotted_path() {
        let mut c = TrainConfig::tiny();
        c.set("fine.deform_voxels", "157464").unwrap();
        assert_eq!(c.fine.deform_voxels, 157_464);
        c.set("coarse.weights.deform_norm", "0.5").unwrap();
        assert_eq!(c.coarse.weights.deform_norm, 0.5);
        c.set("fine.scaling_steps", "[10, 20]").unwrap();
        assert_eq!(c.fine.scaling_steps, vec![10, 20]);
        c.set("preset", "mine").unwrap();
        assert_eq!(c.preset, "mine");
        let e = c.set("fine.deform_voxel", "3").unwrap_err().to_string();
        assert!(
            e.contains("fine.deform_voxel") && e.contains("deform_voxels"),
            "{e}"
        );
        let e = c.set("fine.rays", "-3").unwrap_err().to_string();
        assert!(e.contains("fine.rays") && e.contains("-3"), "{e}");
    }

    #[test]
    fn a_training_size_too_small_is_refused_or_warned_with_the_downscale_that_fits() {
        let tiny = TrainConfig::tiny();
        let e = tiny
            .check_training_size(4, 4, (32, 32))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("downscale 8")
                && e.contains("'tiny'")
                && e.contains("--downscale 1 trains at 32x32")
                && e.contains("4x4"),
            "{e}"
        );
        let w = tiny
            .check_training_size(25, 25, (200, 200))
            .unwrap()
            .expect("a warning");
        assert!(w.contains("--downscale 6 trains at 33x33"), "{w}");
        let mut one = TrainConfig::tiny();
        one.downscale = 1;
        let w = one
            .check_training_size(24, 24, (24, 24))
            .unwrap()
            .expect("a warning");
        assert!(w.contains("the images themselves are 24x24"), "{w}");
        assert_eq!(
            tiny.check_training_size(100, 100, (800, 800)).unwrap(),
            None
        );
    }

    #[test]
    fn a_shorter_stage_passes_through_the_same_schedule() {
        let mut fine = TrainConfig::tiny().fine;
        fine.scale_schedule_to(20);
        assert_eq!(fine.iters, 20);
        assert_eq!(fine.scaling_steps, vec![2, 4, 6], "60, 120, 180 of 600");
        assert!((fine.lr_decay_steps - 40.0).abs() < 1e-9);
        let mut c = TrainConfig::tiny();
        c.fine = fine;
        c.validate(None).expect("a scaled schedule is valid");
        let mut coarse = TrainConfig::tiny().coarse;
        coarse.scale_schedule_to(30);
        assert_eq!(coarse.images_every, 1, "at least a step per image");
        assert_eq!(coarse.images_at(15, 100), coarse.images_min.max(15));
        let mut fine = TrainConfig::tiny().fine;
        fine.scale_schedule_to(3);
        assert!(
            fine.scaling_steps.iter().all(|&s| s > 0 && s < 3),
            "{:?}",
            fine.scaling_steps
        );
        let mut longer = TrainConfig::tiny().fine;
        longer.scale_schedule_to(1200);
        assert_eq!(longer.scaling_steps, vec![120, 240, 360]);
    }

    #[test]
    fn a_flag_alias_sets_its_paths_and_tells_which_differs() {
        let mut c = TrainConfig::tiny();
        let rays = FlagAlias::find("--rays").expect("in the table");
        c.set_alias(rays, "64").unwrap();
        assert_eq!((c.coarse.rays, c.fine.rays), (64, 64));
        assert!(rays.differs(&c, &TrainConfig::tiny()));
        assert!(!FlagAlias::find("seed")
            .expect("by name")
            .differs(&c, &TrainConfig::tiny()));
        // A stage length scales its schedule, as --fine-iters does.
        c.set_alias(FlagAlias::find("fine_iters").expect("by name"), "1200")
            .unwrap();
        assert_eq!(
            (c.fine.iters, c.fine.scaling_steps.clone()),
            (1200, vec![120, 240, 360])
        );
        c.set_alias(
            FlagAlias::find("--large-motion").expect("in the table"),
            "\"on\"",
        )
        .unwrap();
        assert_eq!(c.effects.large_motion, crate::train::effects::Switch::On);
        assert!(c
            .set_alias(
                FlagAlias::find("--coarse-iters").expect("in the table"),
                "many"
            )
            .is_err());
        assert!(FLAG_ALIASES.iter().all(|a| !a.paths.is_empty()));
    }

    #[test]
    fn nonsense_is_refused_with_the_field_and_its_range() {
        assert!(TrainConfig::tiny().validate(None).is_ok());
        for p in [
            Preset::Tiny,
            Preset::Small,
            Preset::Fast,
            Preset::Paper,
            Preset::Real,
        ] {
            p.config().validate(None).unwrap();
        }
        // The real-scene preset is the paper's on black, with the authors' real-scene
        // view-count rate and progressive images (configs/expspaper/hypernerf/settings.py).
        let (real, paper) = (TrainConfig::real(), TrainConfig::paper());
        assert!(real.coarse.pervoxel_lr && real.fine.pervoxel_lr && !real.coarse_stage);
        assert!(real.coarse.use_bg_points && real.fine.use_bg_points);
        assert!(real.coarse.add_cam && real.fine.add_cam);
        assert!(paper.coarse_stage);
        assert!(!paper.coarse.pervoxel_lr && !TrainConfig::tiny().fine.pervoxel_lr);
        assert_eq!((real.coarse.images_min, real.coarse.images_every), (10, 15));
        assert_eq!(
            (
                real.fine.iters,
                real.fine.radiance_voxels,
                real.downscale,
                real.effects.background
            ),
            (
                paper.fine.iters,
                paper.fine.radiance_voxels,
                2,
                crate::train::effects::Background::Black
            )
        );
        let cases: [(&str, &str, &str); 9] = [
            ("coarse.iters", "0", "at least one step"),
            ("fine.pervoxel_lr_downrate", "0", "at least 1"),
            ("fine.rays", "0", "at least one ray"),
            ("fine.lr_grid", "-0.1", "positive"),
            ("coarse.lr_decay_steps", "0", "positive"),
            ("coarse.alpha_init", "1.0", "(0, 1)"),
            ("fine.scaling_steps", "[100, 50]", "increasing"),
            ("fine.scaling_steps", "[600]", "past the stage's end"),
            ("fine.weights.ptc", "-1", "at least 0"),
        ];
        for (key, value, says) in cases {
            let mut c = TrainConfig::tiny();
            c.set(key, value).unwrap();
            let e = c.validate(None).unwrap_err().to_string();
            assert!(
                e.contains(
                    key.split('.')
                        .take(2)
                        .collect::<Vec<_>>()
                        .join(".")
                        .as_str()
                ) && e.contains(says),
                "{key}={value}: {e}"
            );
        }
        let small_device = DeviceBudget {
            max_buffer_bytes: 1 << 20,
        };
        let e = TrainConfig::paper()
            .validate(Some(small_device))
            .unwrap_err()
            .to_string();
        assert!(e.contains("voxels") && e.contains("largest buffer"), "{e}");
    }
}
