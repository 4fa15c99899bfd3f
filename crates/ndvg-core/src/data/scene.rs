//! What every loader produces: a scene's splits of frames (image, alpha, camera, time) at
//! one resolution, with its near and far planes and the layout it came from, and
//! [`load_scene`], which tells the layouts apart by their files.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use glam::Vec3;

use super::camera::{frustum_bounds, Aabb, Camera};
use super::error::DataError;
use super::{dnerf, nerfies, nerfstudio};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum SplitKind {
    Train,
    Val,
    Test,
}

impl SplitKind {
    pub const ALL: [SplitKind; 3] = [SplitKind::Train, SplitKind::Val, SplitKind::Test];
    pub fn name(self) -> &'static str {
        match self {
            SplitKind::Train => "train",
            SplitKind::Val => "val",
            SplitKind::Test => "test",
        }
    }
}

impl std::str::FromStr for SplitKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "train" => Ok(SplitKind::Train),
            "val" => Ok(SplitKind::Val),
            "test" => Ok(SplitKind::Test),
            _ => Err(format!("unknown split '{s}' (train, val or test)")),
        }
    }
}

/// One image of a split.
#[derive(Clone, Debug)]
pub struct Frame {
    pub image_path: PathBuf,
    pub time: f32,
    pub camera: Camera,
    /// Which of the scene's cameras took the image (a capture's `camera_id`; in a
    /// nerfstudio folder, its distinct set of intrinsics; 0 where the format has one).
    pub camera_id: u32,
    /// RGB on white, row-major, at the loaded resolution.
    pub rgb: Vec<f32>,
    /// Alpha (coverage) of each pixel, row-major.
    pub alpha: Vec<f32>,
}

#[derive(Clone, Debug)]
pub struct Split {
    pub kind: SplitKind,
    pub json_path: PathBuf,
    pub camera_angle_x: f32,
    pub frames: Vec<Frame>,
}

impl Split {
    pub fn cameras(&self) -> Vec<Camera> {
        self.frames.iter().map(|f| f.camera).collect()
    }

    /// A hand-built occupancy estimate without any model: a voxel of a `res` grid over
    /// `bounds` is occupied when its centre projects onto a covered pixel (alpha > 0.5) in at
    /// least `min_fraction` of the frames. Moving objects are covered at different places
    /// in different frames, so this over-approximates the union of the scene over time.
    pub fn silhouette_occupancy(
        &self,
        bounds: &Aabb,
        res: [u32; 3],
        min_fraction: f32,
    ) -> Vec<bool> {
        let need = ((self.frames.len() as f32 * min_fraction).ceil() as usize).max(1);
        let mut out = Vec::with_capacity(res.iter().map(|&r| r as usize).product());
        let e = bounds.extent();
        for x in 0..res[0] {
            for y in 0..res[1] {
                for z in 0..res[2] {
                    let f = |i: u32, n: u32| i as f32 / (n - 1).max(1) as f32;
                    let p =
                        bounds.min + e * glam::Vec3::new(f(x, res[0]), f(y, res[1]), f(z, res[2]));
                    let hits = self.frames.iter().filter(|fr| {
                        let c = &fr.camera;
                        let Some((i, j, _)) = c.project(p) else {
                            return false;
                        };
                        let (i, j) = (i.floor(), j.floor());
                        i >= 0.0
                            && j >= 0.0
                            && i < c.width as f32
                            && j < c.height as f32
                            && fr.alpha[(j as u32 * c.width + i as u32) as usize] > 0.5
                    });
                    out.push(hits.take(need).count() == need);
                }
            }
        }
        out
    }

    /// The distinct frame times, sorted.
    pub fn distinct_times(&self) -> Vec<f32> {
        let set: BTreeSet<u32> = self.frames.iter().map(|f| f.time.to_bits()).collect();
        let mut t: Vec<f32> = set.into_iter().map(f32::from_bits).collect();
        t.sort_by(f32::total_cmp);
        t
    }
}

/// The layouts a scene folder can have, told apart by their files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneFormat {
    /// D-NeRF's synthetic scenes: `transforms_{train,val,test}.json`, images with alpha.
    DNerf,
    /// A Nerfies/HyperNeRF capture: `dataset.json`, `metadata.json`, `scene.json`,
    /// `camera/`, `rgb/<N>x/`; opaque images from real lenses.
    Nerfies,
    /// A nerfstudio folder: `transforms.json` with intrinsics and lens, `images/`,
    /// `images_N/`; opaque images from real lenses.
    Nerfstudio,
}

impl SceneFormat {
    pub fn describe(self) -> &'static str {
        match self {
            SceneFormat::DNerf => "D-NeRF synthetic (transforms_train/val/test.json)",
            SceneFormat::Nerfies => {
                "Nerfies/HyperNeRF capture (dataset.json, metadata.json, scene.json, camera/, rgb/)"
            }
            SceneFormat::Nerfstudio => "nerfstudio folder (transforms.json, images/)",
        }
    }
}

/// The background level of a scene whose images are opaque (a real capture): no pixel was
/// composited, so any level is true to the files; white, as `Background::Auto` is before it
/// is decided.
pub const OPAQUE_BACKGROUND: f32 = 1.0;

/// A loaded scene: all three splits at one resolution.
#[derive(Clone, Debug)]
pub struct Scene {
    pub name: String,
    pub root: PathBuf,
    pub format: SceneFormat,
    pub width: u32,
    pub height: u32,
    /// Size of the image files before downscaling.
    pub source_size: (u32, u32),
    pub downscale: u32,
    pub near: f32,
    pub far: f32,
    pub train: Split,
    pub val: Split,
    pub test: Split,
    /// Grey level the images are composited on (1: white, as loaded; 0: black).
    pub background: f32,
    /// Points of the static background (a capture's `points.npy`), in the scene's frame: the
    /// background-points loss keeps them from deforming. Empty where the scene has none.
    pub background_points: Vec<Vec3>,
    /// What the loader decided where the files left it open (times, split, near and far).
    pub notes: Vec<String>,
}

impl Scene {
    /// The scene with its images composited on grey level `level` instead (their alpha is
    /// kept): c a + (1 - a) level, from the loader's c a + (1 - a).
    pub fn with_background(mut self, level: f32) -> Self {
        let shift = self.background - level;
        for split in [&mut self.train, &mut self.val, &mut self.test] {
            for f in &mut split.frames {
                for (px, &a) in f.rgb.chunks_exact_mut(3).zip(&f.alpha) {
                    px.iter_mut().for_each(|c| *c -= (1.0 - a) * shift);
                }
            }
        }
        self.background = level;
        self
    }

    pub fn split(&self, kind: SplitKind) -> &Split {
        match kind {
            SplitKind::Train => &self.train,
            SplitKind::Val => &self.val,
            SplitKind::Test => &self.test,
        }
    }

    /// The box seen by the training cameras between near and far: the coarse stage's box.
    pub fn frustum_box(&self) -> Aabb {
        frustum_bounds(&self.train.cameras(), self.near, self.far)
    }
}

#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Integer area-downscale factor (2 gives the usual 400x400).
    pub downscale: u32,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { downscale: 2 }
    }
}

/// Loads a scene folder in whichever layout its files show ([`SceneFormat`]).
pub fn load_scene(root: &Path, opts: &LoadOptions) -> Result<Scene, DataError> {
    if !root.is_dir() {
        return Err(DataError::MissingFolder(root.to_path_buf()));
    }
    if !root.join("transforms_train.json").exists() {
        if nerfies::is_nerfies_capture(root) {
            return nerfies::load_nerfies(root, opts.downscale);
        }
        if nerfstudio::is_nerfstudio_folder(root) {
            return nerfstudio::load_nerfstudio(root, opts.downscale);
        }
        if !root.join("transforms_val.json").exists() && !root.join("transforms_test.json").exists()
        {
            return Err(DataError::UnknownLayout(root.to_path_buf()));
        }
    }
    dnerf::load_dnerf(root, opts)
}
