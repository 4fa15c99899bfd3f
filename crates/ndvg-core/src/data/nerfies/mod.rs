//! The Nerfies / HyperNeRF capture layout (DyCheck's iPhone captures use it too), read into
//! cameras, times and splits:
//! - `dataset.json`: `ids`, `train_ids`, `val_ids`; with no `val_ids`, every 4th image
//!   trains and the one two after it tests (the NDVG authors' split);
//! - `metadata.json`: per id, `time_id` (else `warp_id`), `camera_id`, `appearance_id`;
//!   times are `time_id` over the largest one, in [0, 1];
//! - `scene.json`: `center` and `scale` (world = (position - center) * scale), `near`, `far`
//!   (already in the scaled units);
//! - `camera/<id>.json`: `orientation` (world-to-camera rows), `position`, `focal_length`,
//!   `principal_point`, `skew`, `pixel_aspect_ratio`, `radial_distortion` (k1..k3),
//!   `tangential_distortion` (p1, p2), `image_size` (width, height), in OpenCV's camera
//!   convention (x right, y down, looking along +z);
//! - `rgb/<N>x/<id>.png` at the downscale N, and `points.npy` (background points) where
//!   present.
//!
//! A folder is this layout when it holds `dataset.json`, `metadata.json` and `scene.json`.
//! Every defect is an error naming the file and the field.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use glam::{Mat3, Vec2, Vec3};

use super::camera::{Aabb, Camera, Lens};
use super::error::{bad_value as bad, DataError};
use super::image_io;
use super::lens::Distortion;
use super::scene::{Frame, Scene, SceneFormat, Split, SplitKind, OPAQUE_BACKGROUND};

/// Whether `dir` holds a capture in this layout (by its files, never its name).
pub fn is_nerfies_capture(dir: &Path) -> bool {
    ["dataset.json", "metadata.json", "scene.json"]
        .iter()
        .all(|f| dir.join(f).is_file())
}

/// One camera of the capture at the loaded downscale, in world units (the scene's centre and
/// scale applied).
#[derive(Clone, Debug, PartialEq)]
pub struct CaptureCamera {
    /// World-to-camera rotation, rows (OpenCV convention).
    pub orientation: [[f64; 3]; 3],
    pub position: [f64; 3],
    pub focal_length: f64,
    pub principal_point: [f64; 2],
    pub skew: f64,
    pub pixel_aspect_ratio: f64,
    pub distortion: Distortion,
    /// Width and height in pixels.
    pub image_size: [u32; 2],
}

impl CaptureCamera {
    /// The unit world direction of the ray through pixel (u, v) (pixel centres at + 0.5),
    /// through the lens exactly (undistorted by Newton's method); `None` where the lens model
    /// has no ray for it.
    pub fn pixel_direction(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        let y = (v - self.principal_point[1]) / (self.focal_length * self.pixel_aspect_ratio);
        let x = (u - self.principal_point[0] - self.skew * y) / self.focal_length;
        let (x, y) = self.distortion.undistort(x, y)?;
        // Camera to world: the transpose of the world-to-camera rotation.
        let r = &self.orientation;
        let d = [
            r[0][0] * x + r[1][0] * y + r[2][0],
            r[0][1] * x + r[1][1] * y + r[2][1],
            r[0][2] * x + r[1][2] * y + r[2][2],
        ];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        Some([d[0] / n, d[1] / n, d[2] / n])
    }
}

/// One image of the capture.
#[derive(Clone, Debug, PartialEq)]
pub struct CaptureFrame {
    pub id: String,
    /// In [0, 1].
    pub time: f64,
    pub camera_id: u32,
    pub appearance_id: u32,
    pub camera: CaptureCamera,
    pub image: PathBuf,
}

/// A capture's cameras, times and splits (indices into `frames`).
#[derive(Clone, Debug)]
pub struct NerfiesCapture {
    pub root: PathBuf,
    pub frames: Vec<CaptureFrame>,
    pub train: Vec<usize>,
    pub test: Vec<usize>,
    pub near: f64,
    pub far: f64,
    /// `points.npy`, where the capture has it.
    pub points: Option<PathBuf>,
    /// Its points (static background), in world units (the scene's centre and scale applied).
    pub background_points: Vec<[f64; 3]>,
    /// The split came from `val_ids` (several cameras: the authors' `add_cam`), not from
    /// every 4th image.
    pub split_from_val_ids: bool,
}

#[derive(Deserialize)]
struct DatasetJson {
    ids: Vec<String>,
    #[serde(default)]
    train_ids: Vec<String>,
    #[serde(default)]
    val_ids: Vec<String>,
}

#[derive(Deserialize)]
struct MetadataEntry {
    time_id: Option<u32>,
    warp_id: Option<u32>,
    #[serde(default)]
    camera_id: u32,
    #[serde(default)]
    appearance_id: u32,
}

#[derive(Deserialize)]
struct SceneJson {
    center: [f64; 3],
    scale: f64,
    near: f64,
    far: f64,
}

#[derive(Deserialize)]
struct CameraJson {
    orientation: [[f64; 3]; 3],
    position: [f64; 3],
    focal_length: f64,
    principal_point: [f64; 2],
    #[serde(default)]
    skew: f64,
    #[serde(default = "one")]
    pixel_aspect_ratio: f64,
    #[serde(default)]
    radial_distortion: Option<[f64; 3]>,
    #[serde(default)]
    tangential_distortion: Option<[f64; 2]>,
    image_size: [u32; 2],
}

fn one() -> f64 {
    1.0
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, DataError> {
    if !path.is_file() {
        return Err(DataError::MissingJson {
            path: path.to_path_buf(),
        });
    }
    let text = std::fs::read_to_string(path).map_err(|e| DataError::UnreadableJson {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    serde_json::from_str(&text).map_err(|e| DataError::MalformedJson {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

impl NerfiesCapture {
    /// The box the cameras see between near and far (the authors' box for real scenes:
    /// no alpha bounds the object), over a grid of pixels of every camera that includes the
    /// image borders and the principal point, through the lens.
    pub fn frustum_box(&self) -> Aabb {
        let mut b = Aabb::empty();
        for f in &self.frames {
            let c = &f.camera;
            let [w, h] = c.image_size;
            // The principal point too: the axis reaches furthest along the view.
            let ticks = |n: u32, centre: f64| -> Vec<f64> {
                (0..=16)
                    .map(|k| n as f64 * k as f64 / 16.0)
                    .chain(std::iter::once(centre))
                    .collect()
            };
            for &v in &ticks(h, c.principal_point[1]) {
                for &u in &ticks(w, c.principal_point[0]) {
                    let Some(d) = c.pixel_direction(u, v) else {
                        continue;
                    };
                    for t in [self.near, self.far] {
                        b.grow(glam::Vec3::from_array(
                            [0, 1, 2].map(|k| (c.position[k] + d[k] * t) as f32),
                        ));
                    }
                }
            }
        }
        b
    }

    /// The distinct lenses and intrinsics of the capture's cameras, with how many images
    /// each takes.
    pub fn intrinsics(&self) -> Vec<(&CaptureCamera, usize)> {
        let mut out: Vec<(&CaptureCamera, usize)> = Vec::new();
        for f in &self.frames {
            let same = |c: &CaptureCamera| {
                c.focal_length == f.camera.focal_length
                    && c.principal_point == f.camera.principal_point
                    && c.distortion == f.camera.distortion
                    && c.image_size == f.camera.image_size
            };
            match out.iter_mut().find(|(c, _)| same(c)) {
                Some(entry) => entry.1 += 1,
                None => out.push((&f.camera, 1)),
            }
        }
        out
    }
}

impl CaptureCamera {
    /// The camera in this library's convention (OpenGL axes: the capture's y and z axes
    /// flip), its lens kept; an ideal pinhole at the image centre needs none.
    pub fn to_camera(&self) -> Camera {
        let r = &self.orientation;
        let row = |k: usize| Vec3::new(r[k][0] as f32, r[k][1] as f32, r[k][2] as f32);
        let [w, h] = self.image_size;
        let centred = self.principal_point == [w as f64 * 0.5, h as f64 * 0.5];
        let ideal = centred
            && self.pixel_aspect_ratio == 1.0
            && self.skew == 0.0
            && self.distortion.is_none();
        let lens = (!ideal).then(|| Lens {
            principal_point: Vec2::new(
                self.principal_point[0] as f32,
                self.principal_point[1] as f32,
            ),
            aspect: self.pixel_aspect_ratio as f32,
            skew: self.skew as f32,
            distortion: self.distortion,
        });
        Camera {
            rotation: Mat3::from_cols(row(0), -row(1), -row(2)),
            origin: Vec3::from_array(self.position.map(|v| v as f32)),
            width: w,
            height: h,
            focal: self.focal_length as f32,
            lens,
        }
    }
}

impl NerfiesCapture {
    /// The capture as a scene to train on: its images (opaque: alpha 1 everywhere), cameras,
    /// times, near and far; the test images are the validation split too.
    pub fn into_scene(self, downscale: u32) -> Result<Scene, DataError> {
        let load = |indices: &[usize], kind: SplitKind| -> Result<Split, DataError> {
            let mut frames = Vec::with_capacity(indices.len());
            for &i in indices {
                let f = &self.frames[i];
                let img = image_io::decode(&f.image)?;
                let rgb: Vec<f32> = img
                    .data
                    .chunks_exact(4)
                    .flat_map(|p| [p[0], p[1], p[2]])
                    .collect();
                let alpha = vec![1.0; (img.width * img.height) as usize];
                frames.push(Frame {
                    image_path: f.image.clone(),
                    time: f.time as f32,
                    camera: f.camera.to_camera(),
                    camera_id: f.camera_id,
                    rgb,
                    alpha,
                });
            }
            let camera_angle_x = frames.first().map_or(0.0, |f: &Frame| {
                2.0 * (0.5 * f.camera.width as f32 / f.camera.focal).atan()
            });
            Ok(Split {
                kind,
                json_path: self.root.join("dataset.json"),
                camera_angle_x,
                frames,
            })
        };
        let train = load(&self.train, SplitKind::Train)?;
        let test = load(&self.test, SplitKind::Test)?;
        let val = Split {
            kind: SplitKind::Val,
            ..test.clone()
        };
        let [width, height] = self.frames[self.train[0]].camera.image_size;
        let name = self
            .root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "capture".into());
        let source_size = (width * downscale, height * downscale);
        Ok(Scene {
            name,
            root: self.root,
            format: SceneFormat::Nerfies,
            width,
            height,
            source_size,
            downscale,
            near: self.near as f32,
            far: self.far as f32,
            train,
            val,
            test,
            background: OPAQUE_BACKGROUND,
            background_points: self
                .background_points
                .iter()
                .map(|p| Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32))
                .collect(),
            notes: Vec::new(),
        })
    }
}

/// Reads the capture in `root` as a scene at the image downscale `downscale`.
pub fn load_nerfies(root: &Path, downscale: u32) -> Result<Scene, DataError> {
    read_nerfies(root, downscale)?.into_scene(downscale)
}

/// Reads the capture in `root` at the image downscale `downscale` (the `rgb/<N>x` folder).
pub fn read_nerfies(root: &Path, downscale: u32) -> Result<NerfiesCapture, DataError> {
    if !root.is_dir() {
        return Err(DataError::MissingFolder(root.to_path_buf()));
    }
    let dataset_path = root.join("dataset.json");
    let metadata_path = root.join("metadata.json");
    let scene_path = root.join("scene.json");
    let dataset: DatasetJson = read_json(&dataset_path)?;
    let metadata: HashMap<String, MetadataEntry> = read_json(&metadata_path)?;
    let scene: SceneJson = read_json(&scene_path)?;
    if dataset.ids.is_empty() {
        return Err(bad(&dataset_path, "ids", "lists no image"));
    }
    if !(scene.scale.is_finite() && scene.scale > 0.0) {
        return Err(bad(
            &scene_path,
            "scale",
            format!("{} is not a positive scale", scene.scale),
        ));
    }
    if !(scene.near.is_finite()
        && scene.far.is_finite()
        && 0.0 <= scene.near
        && scene.near < scene.far)
    {
        return Err(bad(
            &scene_path,
            "near/far",
            format!(
                "{} .. {} is not a depth range (need 0 <= near < far)",
                scene.near, scene.far
            ),
        ));
    }
    if downscale == 0 {
        return Err(DataError::BadDownscale {
            factor: downscale,
            width: 0,
            height: 0,
        });
    }
    let mut frames = Vec::with_capacity(dataset.ids.len());
    let mut time_ids = Vec::with_capacity(dataset.ids.len());
    for id in &dataset.ids {
        let m = metadata
            .get(id)
            .ok_or_else(|| bad(&metadata_path, id, "no entry for this id of dataset.json"))?;
        let time_id = m.time_id.or(m.warp_id).ok_or_else(|| {
            bad(
                &metadata_path,
                &format!("{id}.time_id"),
                "missing (and no warp_id)",
            )
        })?;
        time_ids.push(time_id);
        let camera_path = root.join("camera").join(format!("{id}.json"));
        let camera = read_camera(&camera_path, &scene, downscale)?;
        let image = root
            .join("rgb")
            .join(format!("{downscale}x"))
            .join(format!("{id}.png"));
        if !image.is_file() {
            return Err(DataError::MissingCaptureImage {
                json: dataset_path.clone(),
                id: id.clone(),
                image,
            });
        }
        let (w, h) = image::image_dimensions(&image).map_err(|e| DataError::ImageUnreadable {
            path: image.clone(),
            message: e.to_string(),
        })?;
        if [w, h] != camera.image_size {
            return Err(DataError::SizeMismatch {
                path: image,
                got_w: w,
                got_h: h,
                first: camera_path,
                want_w: camera.image_size[0],
                want_h: camera.image_size[1],
            });
        }
        frames.push(CaptureFrame {
            id: id.clone(),
            time: 0.0,
            camera_id: m.camera_id,
            appearance_id: m.appearance_id,
            camera,
            image,
        });
    }
    let max_time = time_ids.iter().copied().max().unwrap_or(0);
    for (f, &t) in frames.iter_mut().zip(&time_ids) {
        f.time = if max_time == 0 {
            0.0
        } else {
            t as f64 / max_time as f64
        };
    }
    let split_from_val_ids = !dataset.val_ids.is_empty();
    let (train, test) = if split_from_val_ids {
        let index: HashMap<&str, usize> = dataset
            .ids
            .iter()
            .enumerate()
            .map(|(i, id)| (id.as_str(), i))
            .collect();
        let pick = |ids: &[String], field: &str| -> Result<Vec<usize>, DataError> {
            ids.iter()
                .map(|id| {
                    index
                        .get(id.as_str())
                        .copied()
                        .ok_or_else(|| bad(&dataset_path, field, format!("{id} is not one of ids")))
                })
                .collect()
        };
        (
            pick(&dataset.train_ids, "train_ids")?,
            pick(&dataset.val_ids, "val_ids")?,
        )
    } else {
        // Every 4th image trains; the one two after each but the last tests.
        let train: Vec<usize> = (0..frames.len()).step_by(4).collect();
        let test: Vec<usize> = train
            .iter()
            .map(|i| i + 2)
            .filter(|&i| i < frames.len())
            .take(train.len().saturating_sub(1))
            .collect();
        (train, test)
    };
    if train.is_empty() {
        return Err(bad(&dataset_path, "train_ids", "no training image"));
    }
    let points = Some(root.join("points.npy")).filter(|p| p.is_file());
    let background_points = match &points {
        Some(path) => super::npy::read_npy_points(path)?
            .into_iter()
            .map(|p| [0, 1, 2].map(|k| (p[k] - scene.center[k]) * scene.scale))
            .collect(),
        None => Vec::new(),
    };
    Ok(NerfiesCapture {
        root: root.to_path_buf(),
        frames,
        train,
        test,
        near: scene.near,
        far: scene.far,
        points,
        background_points,
        split_from_val_ids,
    })
}

/// One camera file, at the downscale and in world units.
fn read_camera(path: &Path, scene: &SceneJson, downscale: u32) -> Result<CaptureCamera, DataError> {
    let c: CameraJson = read_json(path)?;
    let r = c.orientation;
    // A rotation: orthonormal rows, determinant +1.
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let orthonormal = (0..3)
        .all(|i| (0..3).all(|j| (dot(r[i], r[j]) - if i == j { 1.0 } else { 0.0 }).abs() < 1e-4));
    let det = dot(
        r[0],
        [
            r[1][1] * r[2][2] - r[1][2] * r[2][1],
            r[1][2] * r[2][0] - r[1][0] * r[2][2],
            r[1][0] * r[2][1] - r[1][1] * r[2][0],
        ],
    );
    if !orthonormal || det < 0.0 {
        return Err(bad(
            path,
            "orientation",
            format!("{r:?} is not a rotation (orthonormal rows, determinant +1)"),
        ));
    }
    if !(c.focal_length.is_finite() && c.focal_length > 0.0) {
        return Err(bad(
            path,
            "focal_length",
            format!("{} is not a positive length", c.focal_length),
        ));
    }
    if !(c.pixel_aspect_ratio.is_finite() && c.pixel_aspect_ratio > 0.0) {
        return Err(bad(
            path,
            "pixel_aspect_ratio",
            format!("{} is not positive", c.pixel_aspect_ratio),
        ));
    }
    if c.image_size.contains(&0) {
        return Err(bad(
            path,
            "image_size",
            format!("{:?} has no pixels", c.image_size),
        ));
    }
    if !c
        .position
        .iter()
        .chain(&c.principal_point)
        .chain(std::iter::once(&c.skew))
        .all(|v| v.is_finite())
    {
        return Err(bad(path, "position/principal_point/skew", "not finite"));
    }
    let [k1, k2, k3] = c.radial_distortion.unwrap_or([0.0; 3]);
    let [p1, p2] = c.tangential_distortion.unwrap_or([0.0; 2]);
    let distortion = if [k1, k2, k3, p1, p2] == [0.0; 5] {
        Distortion::None
    } else {
        Distortion::RadialTangential {
            k1,
            k2,
            k3,
            k4: 0.0,
            p1,
            p2,
        }
    };
    // The Nerfies camera's scale(1 / N): lengths in pixels divide, the size rounds.
    let s = 1.0 / downscale as f64;
    let image_size = c.image_size.map(|v| (v as f64 * s).round() as u32);
    if image_size.contains(&0) {
        return Err(DataError::BadDownscale {
            factor: downscale,
            width: c.image_size[0],
            height: c.image_size[1],
        });
    }
    let position = [0, 1, 2].map(|k| (c.position[k] - scene.center[k]) * scene.scale);
    Ok(CaptureCamera {
        orientation: r,
        position,
        focal_length: c.focal_length * s,
        principal_point: c.principal_point.map(|v| v * s),
        skew: c.skew * s,
        pixel_aspect_ratio: c.pixel_aspect_ratio,
        distortion,
        image_size,
    })
}

#[cfg(test)]
mod tests;
