//! The nerfstudio `transforms.json` folder (what `ns-process-data video` writes after
//! COLMAP), read into a scene:
//! - intrinsics `fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`, distortion `k1`..`k4`, `p1`, `p2` and
//!   `camera_model` (`OPENCV`, `OPENCV_FISHEYE`, `PINHOLE`, `SIMPLE_PINHOLE`), at the top of
//!   the file for every frame or in a frame for that frame alone;
//! - per frame `file_path` and `transform_matrix` (camera-to-world, OpenGL axes as D-NeRF),
//!   and `time` in [0, 1] where every frame has one (else times run evenly in frame order);
//! - `train_filenames`, `val_filenames`, `test_filenames` where the file has them (else
//!   every 8th frame, from the first, tests);
//! - `near` and `far` where the file has them, else from the sparse points of
//!   `ply_file_path` ([`depth_range_from_points`]), else from the cameras ([`depth_range`]).
//!
//! `--downscale N` reads `images_N/` beside `images/` (as `ns-process-data` writes it), or
//! area-downscales the full images where that folder is missing; intrinsics scale with the
//! width and height kept. Pixel (i, j) is sampled at its centre (i + 0.5, j + 0.5), as
//! nerfstudio does with COLMAP's principal point.
//!
//! A folder is this layout when it holds `transforms.json` (and no D-NeRF
//! `transforms_train.json`). Every defect is an error naming the file and the field.

use std::path::{Path, PathBuf};

use glam::{Mat3, Vec2, Vec3};
use serde_json::Value;

use super::camera::{Camera, Lens};
use super::camera_path::axes_focus;
use super::error::{bad_value as bad, DataError};
use super::image_io;
use super::lens::Distortion;
use super::ply::read_ply_points;
use super::scene::{Frame, Scene, SceneFormat, Split, SplitKind, OPAQUE_BACKGROUND};

/// Whether `dir` holds a nerfstudio folder (by its files, never its name).
pub fn is_nerfstudio_folder(dir: &Path) -> bool {
    dir.join("transforms.json").is_file() && !dir.join("transforms_train.json").exists()
}

/// A number from the frame, else from the top of the file; `None` where neither has it.
fn number(
    json: &Path,
    frame: &Value,
    top: &Value,
    field: &str,
    at: &str,
) -> Result<Option<f64>, DataError> {
    match frame.get(field).or_else(|| top.get(field)) {
        None | Some(Value::Null) => Ok(None),
        Some(v) => match v.as_f64() {
            Some(x) if x.is_finite() => Ok(Some(x)),
            _ => Err(bad(
                json,
                &format!("{at}{field}"),
                format!("{v} is not a finite number"),
            )),
        },
    }
}

/// The frame's camera at the file's resolution: OpenGL camera-to-world and its lens.
fn frame_camera(json: &Path, frame: &Value, top: &Value, k: usize) -> Result<Camera, DataError> {
    let at = format!("frames[{k}].");
    let need = |field: &str| {
        number(json, frame, top, field, &at)?.ok_or_else(|| {
            bad(
                json,
                &format!("{at}{field}"),
                "missing (in the frame and at the top of the file)",
            )
        })
    };
    let (fx, w, h) = (need("fl_x")?, need("w")?, need("h")?);
    let fy = number(json, frame, top, "fl_y", &at)?.unwrap_or(fx);
    let cx = number(json, frame, top, "cx", &at)?.unwrap_or(w * 0.5);
    let cy = number(json, frame, top, "cy", &at)?.unwrap_or(h * 0.5);
    if !(fx > 0.0 && fy > 0.0) {
        return Err(bad(
            json,
            &format!("{at}fl_x/fl_y"),
            format!("{fx} / {fy} are not positive focal lengths"),
        ));
    }
    if !(w >= 1.0 && h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0) {
        return Err(bad(
            json,
            &format!("{at}w/h"),
            format!("{w} x {h} is not an image size"),
        ));
    }
    let coefficient = |field: &str| number(json, frame, top, field, &at).map(|v| v.unwrap_or(0.0));
    let model = frame
        .get("camera_model")
        .or_else(|| top.get("camera_model"))
        .and_then(Value::as_str)
        .unwrap_or("OPENCV");
    let distortion = match model {
        "OPENCV" | "PINHOLE" | "SIMPLE_PINHOLE" => {
            let (k1, k2, k3, k4, p1, p2) = (coefficient("k1")?, coefficient("k2")?, coefficient("k3")?, coefficient("k4")?, coefficient("p1")?, coefficient("p2")?);
            if [k1, k2, k3, k4, p1, p2] == [0.0; 6] {
                Distortion::None
            } else {
                Distortion::RadialTangential { k1, k2, k3, k4, p1, p2 }
            }
        }
        "OPENCV_FISHEYE" => Distortion::Fisheye { k1: coefficient("k1")?, k2: coefficient("k2")?, k3: coefficient("k3")?, k4: coefficient("k4")? },
        other => return Err(bad(json, &format!("{at}camera_model"), format!("'{other}' is not a camera model this reader takes (OPENCV, OPENCV_FISHEYE, PINHOLE, SIMPLE_PINHOLE)"))),
    };
    let m = frame
        .get("transform_matrix")
        .ok_or_else(|| bad(json, &format!("{at}transform_matrix"), "missing"))?;
    let rows: Option<Vec<Vec<f64>>> = m.as_array().map(|r| {
        r.iter()
            .map(|row| {
                row.as_array()
                    .map(|v| v.iter().filter_map(Value::as_f64).collect())
                    .unwrap_or_default()
            })
            .collect()
    });
    let rows = rows
        .filter(|r| r.len() >= 3 && r.iter().take(3).all(|row| row.len() == 4))
        .ok_or_else(|| {
            bad(
                json,
                &format!("{at}transform_matrix"),
                "is not a 4x4 (or 3x4) matrix of numbers",
            )
        })?;
    if rows.iter().take(3).flatten().any(|v| !v.is_finite()) {
        return Err(bad(
            json,
            &format!("{at}transform_matrix"),
            "has a non-finite entry",
        ));
    }
    let col = |c: usize| Vec3::new(rows[0][c] as f32, rows[1][c] as f32, rows[2][c] as f32);
    let rotation = Mat3::from_cols(col(0), col(1), col(2));
    if (rotation.determinant() - 1.0).abs() > 1e-2 {
        return Err(bad(
            json,
            &format!("{at}transform_matrix"),
            format!(
                "its rotation has determinant {:.4}, not 1",
                rotation.determinant()
            ),
        ));
    }
    let (w, h) = (w as u32, h as u32);
    let ideal = fx == fy && cx == w as f64 * 0.5 && cy == h as f64 * 0.5 && distortion.is_none();
    let lens = (!ideal).then_some(Lens {
        principal_point: Vec2::new(cx as f32, cy as f32),
        aspect: (fy / fx) as f32,
        skew: 0.0,
        distortion,
    });
    Ok(Camera {
        rotation,
        origin: col(3),
        width: w,
        height: h,
        focal: fx as f32,
        lens,
    })
}

/// Near and far from the cameras alone: each camera's distance d to the point their optical
/// axes pass nearest ([`axes_focus`]); near = min d / 4, far = max d * 2.
pub fn depth_range(cameras: &[Camera]) -> (f32, f32) {
    let centre = axes_focus(cameras);
    let d: Vec<f32> = cameras.iter().map(|c| c.origin.distance(centre)).collect();
    let (lo, hi) = (
        d.iter().copied().fold(f32::INFINITY, f32::min),
        d.iter().copied().fold(0.0, f32::max),
    );
    ((lo / 4.0).max(1e-3), (hi * 2.0).max(lo / 4.0 + 1e-2))
}

/// Near and far from sparse points: over every training camera, the depths along its view of
/// the points in front of it; near = half the 1st percentile, far = 1.5 times the 99th.
/// `None` where no point is in front of a camera.
pub fn depth_range_from_points(cameras: &[Camera], points: &[Vec3]) -> Option<(f32, f32)> {
    let mut depths: Vec<f32> = cameras
        .iter()
        .flat_map(|c| {
            points
                .iter()
                .map(move |&p| -(c.rotation.transpose() * (p - c.origin)).z)
        })
        .filter(|&d| d > 0.0)
        .collect();
    if depths.is_empty() {
        return None;
    }
    depths.sort_by(f32::total_cmp);
    let at = |q: f32| depths[((depths.len() - 1) as f32 * q).round() as usize];
    let near = (0.5 * at(0.01)).max(1e-3);
    Some((near, (1.5 * at(0.99)).max(near + 1e-2)))
}

/// Loads the folder at `root` with images downscaled `downscale` times. What the reader
/// decided for lack of a field (times from frame order, the split, near and far from the
/// cameras) is in the scene's notes.
pub fn load_nerfstudio(root: &Path, downscale: u32) -> Result<Scene, DataError> {
    let json = root.join("transforms.json");
    let text = std::fs::read_to_string(&json).map_err(|e| DataError::UnreadableJson {
        path: json.clone(),
        message: e.to_string(),
    })?;
    let top: Value = serde_json::from_str(&text).map_err(|e| DataError::MalformedJson {
        path: json.clone(),
        message: e.to_string(),
    })?;
    let frames = top
        .get("frames")
        .and_then(Value::as_array)
        .ok_or_else(|| bad(&json, "frames", "missing or not a list"))?;
    if frames.is_empty() {
        return Err(DataError::EmptySplit { path: json });
    }
    if downscale == 0 {
        return Err(DataError::BadDownscale {
            factor: 0,
            width: 0,
            height: 0,
        });
    }
    let mut notes = Vec::new();
    let times: Vec<Option<f64>> = frames
        .iter()
        .enumerate()
        .map(|(k, f)| number(&json, f, &Value::Null, "time", &format!("frames[{k}].")))
        .collect::<Result<_, _>>()?;
    let from_file = times.iter().all(Option::is_some);
    if !from_file {
        notes.push(format!("times: not every frame has one; {} frames get times evenly over [0, 1] in the file's order", frames.len()));
    }
    let mut loaded = Vec::with_capacity(frames.len());
    let mut lenses: Vec<String> = Vec::new();
    for (k, f) in frames.iter().enumerate() {
        let file = f
            .get("file_path")
            .and_then(Value::as_str)
            .ok_or_else(|| bad(&json, &format!("frames[{k}].file_path"), "missing"))?;
        let time = if from_file {
            times[k].unwrap_or(0.0)
        } else {
            k as f64 / (frames.len() - 1).max(1) as f64
        };
        if !(0.0..=1.0).contains(&time) {
            return Err(DataError::TimeOutOfRange {
                json: json.clone(),
                frame: k,
                time,
            });
        }
        let camera = frame_camera(&json, f, &top, k)?;
        let (path, img) = image_at(root, file, downscale, &json, k)?;
        // images_N/ holds it downscaled already; a full-size file is downscaled here.
        let img = if downscale > 1 && (img.width, img.height) == (camera.width, camera.height) {
            image_io::downscale(&img, downscale)
        } else {
            img
        };
        let (want_w, want_h) = (camera.width / downscale, camera.height / downscale);
        if (img.width, img.height) != (want_w, want_h) {
            return Err(DataError::SizeMismatch {
                path,
                got_w: img.width,
                got_h: img.height,
                first: json.clone(),
                want_w,
                want_h,
            });
        }
        let camera = camera.with_size(want_w, want_h, 1.0 / downscale as f32);
        let rgb: Vec<f32> = img
            .data
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        let alpha = vec![1.0; (img.width * img.height) as usize];
        // A camera is a distinct set of intrinsics, numbered in the order they appear.
        let intrinsics = format!(
            "{} {} {} {:?}",
            camera.focal, camera.width, camera.height, camera.lens
        );
        let camera_id = match lenses.iter().position(|l| *l == intrinsics) {
            Some(i) => i as u32,
            None => {
                lenses.push(intrinsics);
                lenses.len() as u32 - 1
            }
        };
        loaded.push((
            file.to_string(),
            Frame {
                image_path: path,
                time: time as f32,
                camera,
                camera_id,
                rgb,
                alpha,
            },
        ));
    }
    let list = |field: &str| {
        top.get(field).and_then(Value::as_array).map(|v| {
            v.iter()
                .filter_map(Value::as_str)
                .map(str::to_string)
                .collect::<Vec<_>>()
        })
    };
    let (train, test): (Vec<usize>, Vec<usize>) = match (
        list("train_filenames"),
        list("test_filenames").or_else(|| list("val_filenames")),
    ) {
        (Some(train), Some(test)) => {
            let find = |name: &str, field: &str| {
                loaded
                    .iter()
                    .position(|(f, _)| {
                        f == name || f.trim_start_matches("./") == name.trim_start_matches("./")
                    })
                    .ok_or_else(|| bad(&json, field, format!("{name} is not a frame's file_path")))
            };
            (
                train
                    .iter()
                    .map(|n| find(n, "train_filenames"))
                    .collect::<Result<_, _>>()?,
                test.iter()
                    .map(|n| find(n, "test_filenames"))
                    .collect::<Result<_, _>>()?,
            )
        }
        _ => {
            notes.push("split: no train_filenames / test_filenames; every 8th frame, from the first, tests".into());
            (
                (0..loaded.len()).filter(|k| k % 8 != 0).collect(),
                (0..loaded.len()).filter(|k| k % 8 == 0).collect(),
            )
        }
    };
    if train.is_empty() {
        return Err(bad(&json, "train_filenames", "no training frame"));
    }
    let cameras: Vec<Camera> = train.iter().map(|&k| loaded[k].1.camera).collect();
    let (near, far) = match (
        number(&json, &top, &Value::Null, "near", "")?,
        number(&json, &top, &Value::Null, "far", "")?,
    ) {
        (Some(n), Some(f)) if 0.0 <= n && n < f => (n as f32, f as f32),
        (Some(n), Some(f)) => {
            return Err(bad(
                &json,
                "near/far",
                format!("{n} .. {f} is not a depth range (need 0 <= near < far)"),
            ))
        }
        _ => match top.get("ply_file_path").and_then(Value::as_str) {
            Some(ply) => {
                let path = root.join(ply);
                let points = read_ply_points(&path)?;
                let (n, f) = depth_range_from_points(&cameras, &points).ok_or_else(|| {
                    bad(
                        &path,
                        "vertex",
                        "no point lies in front of a training camera",
                    )
                })?;
                notes.push(format!("near / far: not in the file; {n:.3} / {f:.3} from the depths of the {} sparse points of {ply} in front of the training cameras", points.len()));
                (n, f)
            }
            None => {
                let (n, f) = depth_range(&cameras);
                notes.push(format!("near / far: not in the file; {n:.3} / {f:.3} from where the cameras look and how far they are from it"));
                (n, f)
            }
        },
    };
    let split = |indices: &[usize], kind: SplitKind| {
        let frames: Vec<Frame> = indices.iter().map(|&k| loaded[k].1.clone()).collect();
        let camera_angle_x = frames.first().map_or(0.0, |f| {
            2.0 * (0.5 * f.camera.width as f32 / f.camera.focal).atan()
        });
        Split {
            kind,
            json_path: json.clone(),
            camera_angle_x,
            frames,
        }
    };
    let (train, test) = (
        split(&train, SplitKind::Train),
        split(&test, SplitKind::Test),
    );
    let val = Split {
        kind: SplitKind::Val,
        ..test.clone()
    };
    let (width, height) = (train.frames[0].camera.width, train.frames[0].camera.height);
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "capture".into());
    let source_size = (width * downscale, height * downscale);
    Ok(Scene {
        name,
        root: root.to_path_buf(),
        format: SceneFormat::Nerfstudio,
        width,
        height,
        source_size,
        downscale,
        near,
        far,
        train,
        val,
        test,
        background: OPAQUE_BACKGROUND,
        background_points: Vec::new(),
        notes,
    })
}

/// The image of `file_path` at `downscale`: from `images_N/` where it exists, else the
/// full-size file (to be downscaled).
fn image_at(
    root: &Path,
    file_path: &str,
    downscale: u32,
    json: &Path,
    k: usize,
) -> Result<(PathBuf, image_io::Rgba), DataError> {
    let full = root.join(file_path);
    let small = (downscale > 1).then(|| {
        let rel = Path::new(file_path.trim_start_matches("./"));
        let mut parts = rel.components();
        let first = parts
            .next()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .unwrap_or_default();
        root.join(format!("{first}_{downscale}"))
            .join(parts.as_path())
    });
    let path = small.filter(|p| p.is_file()).unwrap_or(full);
    if !path.is_file() {
        return Err(DataError::MissingImage {
            json: json.to_path_buf(),
            frame: k,
            image: path,
        });
    }
    let img = image_io::decode(&path)?;
    Ok((path, img))
}

#[cfg(test)]
mod tests;
