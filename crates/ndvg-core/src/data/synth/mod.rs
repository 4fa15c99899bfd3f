//! Procedural scenes with known ground truth, one kind per effect the model may simulate:
//! spheres ray-traced on the CPU (Lambert plus Blinn-Phong highlights, 2x2 samples per
//! pixel, transparent background or a textured floor), seen by cameras on a sphere of radius
//! 4 around the origin like the D-NeRF captures (one camera per frame, times spread over
//! [0, 1]), written in the D-NeRF format or as a Nerfies/HyperNeRF capture whose two cameras
//! have real lenses. `synth.json` beside the splits records the kind and the effects it calls for;
//! the loader never reads it (nothing is decided from it), the tests compare against it.

use std::path::{Path, PathBuf};

use glam::{Vec2, Vec3};

use super::camera::{Camera, Lens};
use super::lens::Distortion;

mod captures;

use captures::{write_capture, write_nerfstudio};

/// What a synthetic scene shows.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum SynthKind {
    /// Nothing moves (a camera circling still objects over time).
    Static,
    /// Objects move by a small part of the scene (a ball bouncing, one sliding).
    Moving,
    /// Objects cross most of the scene.
    LargeMotion,
    /// Still, shiny objects: highlights move with the viewpoint.
    Specular,
    /// Still objects and one that exists only for the middle third of the time.
    Appearing,
}

impl SynthKind {
    pub const ALL: [SynthKind; 5] = [
        SynthKind::Static,
        SynthKind::Moving,
        SynthKind::LargeMotion,
        SynthKind::Specular,
        SynthKind::Appearing,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SynthKind::Static => "static",
            SynthKind::Moving => "moving",
            SynthKind::LargeMotion => "large-motion",
            SynthKind::Specular => "specular",
            SynthKind::Appearing => "appearing",
        }
    }

    /// The effects this kind calls for: (motion, large motion, view-dependent colour,
    /// objects appearing or disappearing).
    pub fn truth(self) -> SynthTruth {
        let motion = !matches!(self, SynthKind::Static | SynthKind::Specular);
        SynthTruth {
            motion,
            large_motion: self == SynthKind::LargeMotion,
            view_dependent: self == SynthKind::Specular,
            appearing: self == SynthKind::Appearing,
        }
    }
}

/// Ground truth of a synthetic scene (written to `synth.json`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SynthTruth {
    pub motion: bool,
    pub large_motion: bool,
    pub view_dependent: bool,
    pub appearing: bool,
}

/// How a synthetic scene is written.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SynthOptions {
    pub kind: SynthKind,
    /// Width and height of every image.
    pub size: u32,
    pub train: usize,
    pub val: usize,
    pub test: usize,
    pub seed: u64,
    /// How far the moving kinds move: their paths are scaled about where they start (1 is
    /// the kind's own motion, 0.5 half of it; the still kinds ignore it).
    pub motion_scale: f32,
    pub format: SynthFormat,
    /// A textured floor under the objects, seen by every camera (opaque where it is): the
    /// non-uniform background of a real capture. The capture format always has it.
    pub floor: bool,
    /// In the capture formats, camera 1's exposure against camera 0's: its images are
    /// scaled by it (1: the two cameras see the same colours).
    pub camera_gain: f32,
}

/// The layout [`write_scene`] writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SynthFormat {
    /// D-NeRF's: ideal pinholes, images with alpha over a transparent background.
    #[default]
    Dnerf,
    /// A Nerfies/HyperNeRF capture: two cameras with different intrinsics and distorted
    /// lenses, opaque images (the floor, on white elsewhere), times from frame order.
    Hypernerf,
    /// A nerfstudio folder: the same, one camera radial-tangential (`OPENCV`) and one
    /// fisheye (`OPENCV_FISHEYE`), per-frame intrinsics, no times (frame order gives them).
    Nerfstudio,
}

impl SynthOptions {
    pub fn new(kind: SynthKind) -> Self {
        Self {
            kind,
            size: 100,
            train: 100,
            val: 10,
            test: 20,
            seed: 7,
            motion_scale: 1.0,
            format: SynthFormat::Dnerf,
            floor: false,
            camera_gain: 1.0,
        }
    }

    fn has_floor(&self) -> bool {
        self.floor || self.format != SynthFormat::Dnerf
    }
}

/// The D-NeRF cameras' horizontal field of view (radians), as in their captures.
const CAMERA_ANGLE_X: f32 = 0.691;
const CAMERA_RADIUS: f32 = 4.0;

struct Ball {
    centre: Vec3,
    radius: f32,
    albedo: Vec3,
    /// Blinn-Phong highlight strength and exponent.
    specular: f32,
    shininess: f32,
}

/// The balls of `kind` at time `t`, each moved `scale` times as far from where it is at
/// time 0 as the kind moves it.
fn balls(kind: SynthKind, t: f32, scale: f32) -> Vec<Ball> {
    let start = balls_unscaled(kind, 0.0);
    let mut now = balls_unscaled(kind, t);
    for (b, b0) in now.iter_mut().zip(&start) {
        b.centre = b0.centre + scale * (b.centre - b0.centre);
    }
    now
}

fn balls_unscaled(kind: SynthKind, t: f32) -> Vec<Ball> {
    let tau = std::f32::consts::TAU;
    let matte = |centre: Vec3, radius: f32, albedo: Vec3| Ball {
        centre,
        radius,
        albedo,
        specular: 0.0,
        shininess: 1.0,
    };
    let (red, green, blue) = (
        Vec3::new(0.85, 0.15, 0.12),
        Vec3::new(0.15, 0.75, 0.2),
        Vec3::new(0.15, 0.3, 0.85),
    );
    let still = || {
        vec![
            matte(Vec3::new(-0.45, 0.0, 0.0), 0.35, red),
            matte(Vec3::new(0.45, 0.3, 0.1), 0.3, green),
            matte(Vec3::new(0.1, -0.45, -0.15), 0.25, blue),
        ]
    };
    match kind {
        SynthKind::Static => still(),
        SynthKind::Moving => vec![
            // A bounce of a fifth of the box, and a slide of a tenth.
            matte(Vec3::new(-0.45, 0.0, 0.25 * (tau * t).sin()), 0.35, red),
            matte(Vec3::new(0.45, 0.3, 0.1), 0.3, green),
            matte(Vec3::new(0.1 + 0.2 * t, -0.45, -0.15), 0.25, blue),
        ],
        SynthKind::LargeMotion => vec![
            // Across the scene, and half a turn around it.
            matte(Vec3::new(-0.8 + 1.6 * t, 0.0, 0.0), 0.3, red),
            matte(
                0.65 * Vec3::new(
                    (std::f32::consts::PI * t).cos(),
                    (std::f32::consts::PI * t).sin(),
                    0.0,
                ) + Vec3::new(0.0, 0.0, 0.3),
                0.25,
                green,
            ),
            matte(Vec3::new(0.0, -0.3, -0.5 + 0.8 * t), 0.2, blue),
        ],
        SynthKind::Specular => still()
            .into_iter()
            .map(|b| Ball {
                specular: 0.7,
                shininess: 40.0,
                ..b
            })
            .collect(),
        SynthKind::Appearing => {
            let mut b = still();
            if (1.0 / 3.0..=2.0 / 3.0).contains(&t) {
                b.push(matte(
                    Vec3::new(0.0, 0.45, -0.35),
                    0.28,
                    Vec3::new(0.9, 0.8, 0.15),
                ));
            }
            b
        }
    }
}

/// Height of the floor plane and its radius about the z axis.
const FLOOR_Z: f32 = -0.8;
const FLOOR_RADIUS: f32 = 1.8;

/// The floor's matte colour at (x, y): two soft waves of a warm grey.
fn floor_colour(x: f32, y: f32) -> Vec3 {
    let wave = 0.5 + 0.5 * (2.5 * x).sin() * (2.5 * y).cos();
    Vec3::new(0.40, 0.36, 0.30) + wave * Vec3::new(0.30, 0.28, 0.22)
}

/// Colour of one ray, where it hits something.
fn trace(balls: &[Ball], floor: bool, origin: Vec3, dir: Vec3) -> Option<Vec3> {
    let d = dir.normalize();
    let mut best: Option<(f32, &Ball)> = None;
    for b in balls {
        let oc = origin - b.centre;
        let half_b = oc.dot(d);
        let disc = half_b * half_b - (oc.length_squared() - b.radius * b.radius);
        if disc < 0.0 {
            continue;
        }
        let t = -half_b - disc.sqrt();
        if t > 0.0 && best.is_none_or(|(bt, _)| t < bt) {
            best = Some((t, b));
        }
    }
    if floor && d.z < 0.0 {
        let t = (FLOOR_Z - origin.z) / d.z;
        let p = origin + t * d;
        if t > 0.0 && best.is_none_or(|(bt, _)| t < bt) && p.truncate().length() <= FLOOR_RADIUS {
            return Some(floor_colour(p.x, p.y));
        }
    }
    let (t, b) = best?;
    let p = origin + t * d;
    let n = (p - b.centre) / b.radius;
    let light = Vec3::new(0.35, -0.45, 0.82).normalize();
    let diffuse = n.dot(light).max(0.0);
    let half = (light - d).normalize();
    let highlight = b.specular * n.dot(half).max(0.0).powf(b.shininess);
    Some((b.albedo * (0.3 + 0.7 * diffuse) + Vec3::splat(highlight)).clamp(Vec3::ZERO, Vec3::ONE))
}

/// RGBA bytes of `camera`'s view of `balls` (2x2 samples per pixel), through its lens.
fn render(balls: &[Ball], floor: bool, camera: &Camera) -> Vec<u8> {
    let (w, h) = (camera.width, camera.height);
    let mut out = Vec::with_capacity((4 * w * h) as usize);
    for j in 0..h {
        for i in 0..w {
            let (mut colour, mut cover) = (Vec3::ZERO, 0.0f32);
            for s in 0..4 {
                let (u, v) = (
                    i as f32 + 0.25 + 0.5 * (s & 1) as f32,
                    j as f32 + 0.25 + 0.5 * (s >> 1) as f32,
                );
                let d_cam = match camera.lens {
                    None => Some(Vec3::new(
                        (u - w as f32 * 0.5) / camera.focal,
                        -(v - h as f32 * 0.5) / camera.focal,
                        -1.0,
                    )),
                    Some(_) => camera.direction_at(u as f64, v as f64),
                };
                if let Some(c) =
                    d_cam.and_then(|d| trace(balls, floor, camera.origin, camera.rotation * d))
                {
                    colour += c;
                    cover += 1.0;
                }
            }
            // Straight (not premultiplied) colour, as PNG stores it.
            let rgb = if cover > 0.0 {
                colour / cover
            } else {
                Vec3::ZERO
            };
            out.extend(rgb.to_array().map(|c| (c * 255.0).round() as u8));
            out.push((cover / 4.0 * 255.0).round() as u8);
        }
    }
    out
}

/// A small deterministic generator (SplitMix64) for the camera positions.
struct Draws(u64);

impl Draws {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A camera on the upper part of the sphere of radius 4, looking at the origin.
fn camera(draws: &mut Draws, size: u32) -> Camera {
    let azimuth = std::f32::consts::TAU * draws.next();
    let elevation = (10.0 + 50.0 * draws.next()).to_radians();
    let eye = CAMERA_RADIUS
        * Vec3::new(
            elevation.cos() * azimuth.cos(),
            elevation.cos() * azimuth.sin(),
            elevation.sin(),
        );
    let focal = 0.5 * size as f32 / (0.5 * CAMERA_ANGLE_X).tan();
    Camera::look_at(eye, Vec3::ZERO, Vec3::Z, size, size, focal)
}

/// The camera-to-world matrix (rows) of `c`, as `transform_matrix` stores it.
fn c2w(c: &Camera) -> [[f32; 4]; 4] {
    let (r, o) = (c.rotation, c.origin);
    [
        [r.x_axis.x, r.y_axis.x, r.z_axis.x, o.x],
        [r.x_axis.y, r.y_axis.y, r.z_axis.y, o.y],
        [r.x_axis.z, r.y_axis.z, r.z_axis.z, o.z],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// What [`write_scene`] wrote.
#[derive(Clone, Debug)]
pub struct SynthSummary {
    pub root: PathBuf,
    pub images: usize,
    pub truth: SynthTruth,
}

fn io_error(path: &Path, e: impl std::fmt::Display) -> crate::NdvgError {
    crate::NdvgError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// The procedural demo scene (moving balls, [`SynthKind::Moving`]) in `dir`, written unless
/// a scene is there already: what `train --demo`, `sweep` and `bench train` use without
/// `--data`. Returns what was written, or `None` where the scene was there.
pub fn ensure_demo_scene(dir: &Path) -> crate::Result<Option<SynthSummary>> {
    if dir.join("transforms_train.json").exists() {
        return Ok(None);
    }
    write_scene(dir, &SynthOptions::new(SynthKind::Moving)).map(Some)
}

/// Writes the scene of `opts` into `root` (created if missing): `transforms_{train,val,test}.json`,
/// `{train,val,test}/r_NNN.png` and `synth.json`. Train times run evenly over [0, 1]; val and
/// test times fall between them.
pub fn write_scene(root: &Path, opts: &SynthOptions) -> crate::Result<SynthSummary> {
    if opts.size < 8
        || opts.size > 4096
        || opts.train < 2
        || opts.val == 0
        || opts.test == 0
        || !(0.0..=4.0).contains(&opts.motion_scale)
        || !(opts.camera_gain > 0.0 && opts.camera_gain <= 4.0)
    {
        return Err(crate::NdvgError::invalid(
            "synth",
            format!("size {} (8 to 4096), {} train (at least 2), {} val and {} test frames (at least 1 each), motion scale {} (0 to 4), camera gain {} (above 0, at most 4)", opts.size, opts.train, opts.val, opts.test, opts.motion_scale, opts.camera_gain),
        ));
    }
    match opts.format {
        SynthFormat::Dnerf => {}
        SynthFormat::Hypernerf => return write_capture(root, opts),
        SynthFormat::Nerfstudio => return write_nerfstudio(root, opts),
    }
    let mut draws = Draws(opts.seed ^ ((opts.kind as u64) << 32));
    let mut images = 0;
    for (split, n, offset) in [
        ("train", opts.train, 0.0f32),
        ("val", opts.val, 0.5),
        ("test", opts.test, 0.25),
    ] {
        let dir = root.join(split);
        std::fs::create_dir_all(&dir).map_err(|e| io_error(&dir, e))?;
        let mut frames = Vec::with_capacity(n);
        for k in 0..n {
            // Train: 0 and 1 included; val and test: between the training times.
            let time = if split == "train" {
                k as f32 / (n - 1) as f32
            } else {
                ((k as f32 + offset) / n as f32).clamp(0.0, 1.0)
            };
            let cam = camera(&mut draws, opts.size);
            let rgba = render(
                &balls(opts.kind, time, opts.motion_scale),
                opts.has_floor(),
                &cam,
            );
            let path = dir.join(format!("r_{k:03}.png"));
            image::RgbaImage::from_raw(opts.size, opts.size, rgba)
                .ok_or_else(|| io_error(&path, "image size"))?
                .save(&path)
                .map_err(|e| io_error(&path, e))?;
            images += 1;
            frames.push(serde_json::json!({"file_path": format!("./{split}/r_{k:03}"), "time": time, "transform_matrix": c2w(&cam)}));
        }
        write_json(
            &root.join(format!("transforms_{split}.json")),
            &serde_json::json!({"camera_angle_x": CAMERA_ANGLE_X, "frames": frames}),
        )?;
    }
    write_record(root, opts, images)
}

/// `synth.json`: what was written and the effects it calls for.
fn write_record(root: &Path, opts: &SynthOptions, images: usize) -> crate::Result<SynthSummary> {
    let truth = opts.kind.truth();
    let path = root.join("synth.json");
    let record = serde_json::json!({"kind": opts.kind, "size": opts.size, "seed": opts.seed, "motion_scale": opts.motion_scale, "format": opts.format, "floor": opts.has_floor(), "camera_gain": opts.camera_gain, "effects": truth});
    write_json(&path, &record)?;
    Ok(SynthSummary {
        root: root.to_path_buf(),
        images,
        truth,
    })
}

fn write_json(path: &Path, value: &serde_json::Value) -> crate::Result<()> {
    std::fs::write(
        path,
        serde_json::to_string_pretty(value).map_err(|e| io_error(path, e))?,
    )
    .map_err(|e| io_error(path, e))
}

#[cfg(test)]
mod tests;
