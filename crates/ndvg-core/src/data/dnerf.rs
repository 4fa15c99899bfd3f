//! The D-NeRF synthetic format: `transforms_{train,val,test}.json` beside folders of RGBA
//! PNGs (see ALGORITHM.md section 1). Every defect in the input is an error naming the file
//! and what is wrong; nothing is skipped silently. Only the files the JSON lists are read,
//! so stray files in the image folders (jumpingjacks has JSON files there) do not matter.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::camera::Camera;
use super::error::DataError;
use super::image_io;
use super::scene::{Frame, LoadOptions, Scene, SceneFormat, Split, SplitKind};

#[derive(Deserialize)]
struct TransformsJson {
    camera_angle_x: f64,
    frames: Vec<FrameJson>,
}

#[derive(Deserialize)]
struct FrameJson {
    file_path: String,
    time: f64,
    transform_matrix: Vec<Vec<f64>>,
}

fn parse_camera(json: &Path, frame: usize, m: &[Vec<f64>]) -> Result<[[f32; 4]; 4], DataError> {
    let bad = |message: String| DataError::BadCamera {
        json: json.to_path_buf(),
        frame,
        message,
    };
    if m.len() != 4 || m.iter().any(|r| r.len() != 4) {
        return Err(bad(format!("must be 4x4, got {} rows", m.len())));
    }
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(bad("has a non-finite entry".into()));
    }
    let r = |i: usize, j: usize| m[i][j];
    let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
        - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
    if det.abs() < 1e-6 {
        return Err(bad(format!("is singular (rotation determinant {det:.3e})")));
    }
    let mut out = [[0f32; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            out[i][j] = m[i][j] as f32;
        }
    }
    Ok(out)
}

fn image_path(root: &Path, file_path: &str) -> PathBuf {
    let p = root.join(file_path);
    if p.extension().is_some() && p.exists() {
        p
    } else {
        root.join(format!("{file_path}.png"))
    }
}

/// First image's (path, width, height) at the original resolution, to check all agree.
type SizeRef = Option<(PathBuf, u32, u32)>;

fn load_split(
    root: &Path,
    kind: SplitKind,
    opts: &LoadOptions,
    size: &mut SizeRef,
) -> Result<Split, DataError> {
    let json_path = root.join(format!("transforms_{}.json", kind.name()));
    if !json_path.is_file() {
        return Err(DataError::MissingJson { path: json_path });
    }
    let text = std::fs::read_to_string(&json_path).map_err(|e| DataError::UnreadableJson {
        path: json_path.clone(),
        message: e.to_string(),
    })?;
    let parsed: TransformsJson =
        serde_json::from_str(&text).map_err(|e| DataError::MalformedJson {
            path: json_path.clone(),
            message: e.to_string(),
        })?;
    if parsed.frames.is_empty() {
        return Err(DataError::EmptySplit { path: json_path });
    }
    let fov = parsed.camera_angle_x;
    if !(fov.is_finite() && fov > 0.0 && fov < std::f64::consts::PI) {
        return Err(DataError::BadFieldOfView {
            json: json_path,
            value: fov,
        });
    }
    let mut frames = Vec::with_capacity(parsed.frames.len());
    for (i, f) in parsed.frames.iter().enumerate() {
        if !(f.time.is_finite() && (0.0..=1.0).contains(&f.time)) {
            return Err(DataError::TimeOutOfRange {
                json: json_path.clone(),
                frame: i,
                time: f.time,
            });
        }
        let c2w = parse_camera(&json_path, i, &f.transform_matrix)?;
        let path = image_path(root, &f.file_path);
        if !path.is_file() {
            return Err(DataError::MissingImage {
                json: json_path.clone(),
                frame: i,
                image: path,
            });
        }
        let img = image_io::decode(&path)?;
        match size {
            Some((first, w, h)) if (*w, *h) != (img.width, img.height) => {
                return Err(DataError::SizeMismatch {
                    path,
                    got_w: img.width,
                    got_h: img.height,
                    first: first.clone(),
                    want_w: *w,
                    want_h: *h,
                });
            }
            Some(_) => {}
            None => {
                if opts.downscale == 0 || opts.downscale > img.width.min(img.height) {
                    return Err(DataError::BadDownscale {
                        factor: opts.downscale,
                        width: img.width,
                        height: img.height,
                    });
                }
                *size = Some((path.clone(), img.width, img.height));
            }
        }
        let small = image_io::downscale(&img, opts.downscale);
        // Focal length follows the width actually kept.
        let focal = (0.5 * img.width as f64 / (0.5 * fov).tan()) as f32 * small.width as f32
            / img.width as f32;
        let camera = Camera::from_c2w(&c2w, small.width, small.height, focal);
        let alpha = small.data.chunks_exact(4).map(|p| p[3]).collect();
        frames.push(Frame {
            image_path: path,
            time: f.time as f32,
            camera,
            camera_id: 0,
            rgb: image_io::composite_white(&small),
            alpha,
        });
    }
    Ok(Split {
        kind,
        json_path,
        camera_angle_x: fov as f32,
        frames,
    })
}

/// Loads a D-NeRF scene folder.
pub fn load_dnerf(root: &Path, opts: &LoadOptions) -> Result<Scene, DataError> {
    if !root.is_dir() {
        return Err(DataError::MissingFolder(root.to_path_buf()));
    }
    let mut size = None;
    let train = load_split(root, SplitKind::Train, opts, &mut size)?;
    let val = load_split(root, SplitKind::Val, opts, &mut size)?;
    let test = load_split(root, SplitKind::Test, opts, &mut size)?;
    let cam = train.frames[0].camera;
    let source_size = size
        .map(|(_, w, h)| (w, h))
        .unwrap_or((cam.width, cam.height));
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into());
    Ok(Scene {
        name,
        root: root.to_path_buf(),
        format: SceneFormat::DNerf,
        width: cam.width,
        height: cam.height,
        source_size,
        downscale: opts.downscale,
        near: 2.0,
        far: 6.0,
        train,
        val,
        test,
        background: 1.0,
        background_points: Vec::new(),
        notes: Vec::new(),
    })
}
