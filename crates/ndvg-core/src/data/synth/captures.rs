//! The procedural scenes written as real captures: the Nerfies/HyperNeRF layout and a
//! nerfstudio folder, with two cameras of their own distorted lenses.

use super::*;

/// The lens of capture camera `id` (0 or 1) for images of `size` pixels: each its own focal
/// length (as a factor of the D-NeRF cameras'), principal point off the centre and lens, of
/// the size phone lenses have; camera 1 is a fisheye where `fisheye`.
fn capture_lens(id: usize, size: u32, fisheye: bool) -> (f32, Lens) {
    let s = size as f32;
    let (focal_scale, offset) = if id == 0 {
        (1.0, Vec2::new(0.02, -0.015))
    } else {
        (1.12, Vec2::new(-0.018, 0.02))
    };
    let distortion = match (id, fisheye) {
        (0, _) => Distortion::RadialTangential {
            k1: -0.10,
            k2: 0.03,
            k3: 0.0,
            k4: 0.0,
            p1: 0.001,
            p2: -0.0005,
        },
        (_, false) => Distortion::RadialTangential {
            k1: 0.06,
            k2: -0.015,
            k3: 0.0,
            k4: 0.0,
            p1: -0.0008,
            p2: 0.0006,
        },
        (_, true) => Distortion::Fisheye {
            k1: 0.04,
            k2: -0.01,
            k3: 0.0,
            k4: 0.0,
        },
    };
    (
        focal_scale,
        Lens {
            principal_point: Vec2::splat(0.5 * s) + offset * s,
            aspect: 1.0,
            skew: 0.0,
            distortion,
        },
    )
}

/// Capture camera `id`'s exposure: camera 1 sees [`SynthOptions::camera_gain`] of camera 0.
fn exposure(opts: &SynthOptions, id: usize) -> f32 {
    if id == 1 {
        opts.camera_gain
    } else {
        1.0
    }
}

/// One image of a synthetic capture: its time as D-NeRF's writer drew it, the camera (an
/// ideal pinhole; the capture gives it a lens) and whether it is a test image.
struct Shot {
    time: f32,
    camera: Camera,
    test: bool,
}

/// The images [`write_scene`] writes as D-NeRF, its validation images left out, in time order.
fn capture_shots(opts: &SynthOptions) -> Vec<Shot> {
    let mut draws = Draws(opts.seed ^ ((opts.kind as u64) << 32));
    let mut shots = Vec::new();
    for (split, n, offset) in [
        ("train", opts.train, 0.0f32),
        ("val", opts.val, 0.5),
        ("test", opts.test, 0.25),
    ] {
        for k in 0..n {
            let time = if split == "train" {
                k as f32 / (n - 1) as f32
            } else {
                ((k as f32 + offset) / n as f32).clamp(0.0, 1.0)
            };
            let camera = camera(&mut draws, opts.size);
            if split != "val" {
                shots.push(Shot {
                    time,
                    camera,
                    test: split == "test",
                });
            }
        }
    }
    shots.sort_by(|a, b| a.time.total_cmp(&b.time));
    shots
}

/// The capture's image of `cam` at `time`: opaque, what the lens saw, white where nothing was,
/// scaled by `exposure`.
fn capture_image(
    opts: &SynthOptions,
    cam: &Camera,
    time: f32,
    exposure: f32,
    path: &Path,
) -> crate::Result<()> {
    let rgba = render(&balls(opts.kind, time, opts.motion_scale), true, cam);
    let rgb: Vec<u8> = rgba
        .chunks_exact(4)
        .flat_map(|p| {
            [0, 1, 2].map(|c| {
                let v = p[c] as f32 * p[3] as f32 / 255.0 + 255.0 - p[3] as f32;
                (v * exposure).round().clamp(0.0, 255.0) as u8
            })
        })
        .collect();
    image::RgbImage::from_raw(cam.width, cam.height, rgb)
        .ok_or_else(|| io_error(path, "image size"))?
        .save(path)
        .map_err(|e| io_error(path, e))
}

fn create_dirs(root: &Path, dirs: &[&str]) -> crate::Result<()> {
    for d in dirs {
        let dir = root.join(d);
        std::fs::create_dir_all(&dir).map_err(|e| io_error(&dir, e))?;
    }
    Ok(())
}

/// The Nerfies/HyperNeRF layout of the same scene [`write_scene`] writes as D-NeRF (the
/// same cameras' positions and times; the validation frames left out, the test frames as
/// `val_ids`): cameras 0 and 1 alternate with their own lenses ([`capture_lens`]), images are
/// opaque (the floor, white elsewhere), times are frame numbers (`time_id`), a D-NeRF time t
/// becoming the nearest of 4 (train - 1) + 1 evenly spaced ones, and `points.npy` holds
/// points of the floor.
pub(super) fn write_capture(root: &Path, opts: &SynthOptions) -> crate::Result<SynthSummary> {
    let steps = 4 * (opts.train - 1);
    let shots = capture_shots(opts);
    create_dirs(root, &["camera", "rgb/1x"])?;
    let (mut ids, mut train_ids, mut val_ids) = (Vec::new(), Vec::new(), Vec::new());
    let mut metadata = serde_json::Map::new();
    for (k, shot) in shots.iter().enumerate() {
        let id = format!("{k:06}");
        let time_id = (shot.time * steps as f32).round() as usize;
        let camera_id = k % 2;
        let (focal_scale, lens) = capture_lens(camera_id, opts.size, false);
        let cam = Camera {
            focal: shot.camera.focal * focal_scale,
            lens: Some(lens),
            ..shot.camera
        };
        capture_image(
            opts,
            &cam,
            time_id as f32 / steps as f32,
            exposure(opts, camera_id),
            &root.join("rgb/1x").join(format!("{id}.png")),
        )?;
        // World-to-camera rows in OpenCV's axes (y down, looking along +z).
        let r = cam.rotation;
        let orientation = [r.x_axis, -r.y_axis, -r.z_axis].map(|a| a.to_array());
        let Distortion::RadialTangential {
            k1, k2, k3, p1, p2, ..
        } = lens.distortion
        else {
            unreachable!("capture_lens without fisheye is radial-tangential")
        };
        let camera = serde_json::json!({
            "orientation": orientation, "position": cam.origin.to_array(), "focal_length": cam.focal,
            "principal_point": lens.principal_point.to_array(), "skew": 0.0, "pixel_aspect_ratio": 1.0,
            "radial_distortion": [k1, k2, k3], "tangential_distortion": [p1, p2], "image_size": [opts.size, opts.size]
        });
        write_json(&root.join("camera").join(format!("{id}.json")), &camera)?;
        metadata.insert(id.clone(), serde_json::json!({"time_id": time_id, "warp_id": time_id, "camera_id": camera_id, "appearance_id": time_id}));
        if shot.test {
            val_ids.push(id.clone())
        } else {
            train_ids.push(id.clone())
        }
        ids.push(id);
    }
    write_json(
        &root.join("dataset.json"),
        &serde_json::json!({"count": ids.len(), "num_exemplars": train_ids.len(), "ids": ids, "train_ids": train_ids, "val_ids": val_ids}),
    )?;
    write_json(
        &root.join("metadata.json"),
        &serde_json::Value::Object(metadata),
    )?;
    write_json(
        &root.join("scene.json"),
        &serde_json::json!({"center": [0.0, 0.0, 0.0], "scale": 1.0, "near": 2.0, "far": 6.0}),
    )?;
    let points_path = root.join("points.npy");
    std::fs::write(
        &points_path,
        crate::data::npy::npy_points_bytes(&floor_points(opts.seed)),
    )
    .map_err(|e| io_error(&points_path, e))?;
    write_record(root, opts, shots.len())
}

/// Points of the floor (the capture's static background), as `points.npy` holds a capture's
/// sparse background points: 1,024 spread evenly over its disc.
fn floor_points(seed: u64) -> Vec<[f64; 3]> {
    let mut draws = Draws(seed ^ 0xf100_0000);
    (0..1024)
        .map(|_| {
            let r = FLOOR_RADIUS * draws.next().sqrt();
            let a = std::f32::consts::TAU * draws.next();
            [r * a.cos(), r * a.sin(), FLOOR_Z].map(f64::from)
        })
        .collect()
}

/// The nerfstudio layout of the same scene (as [`write_capture`]): `transforms.json` with
/// per-frame intrinsics, camera 0 `OPENCV` and camera 1 `OPENCV_FISHEYE`, no `time` (frame k
/// of n shows time k / (n - 1)), the test frames as `test_filenames`, near 2 and far 6.
pub(super) fn write_nerfstudio(root: &Path, opts: &SynthOptions) -> crate::Result<SynthSummary> {
    let shots = capture_shots(opts);
    create_dirs(root, &["images"])?;
    let (mut frames, mut train, mut test) = (Vec::new(), Vec::new(), Vec::new());
    for (k, shot) in shots.iter().enumerate() {
        let file = format!("images/frame_{:05}.png", k + 1);
        let (focal_scale, lens) = capture_lens(k % 2, opts.size, true);
        let cam = Camera {
            focal: shot.camera.focal * focal_scale,
            lens: Some(lens),
            ..shot.camera
        };
        capture_image(
            opts,
            &cam,
            k as f32 / (shots.len() - 1) as f32,
            exposure(opts, k % 2),
            &root.join(&file),
        )?;
        let mut frame = serde_json::json!({
            "file_path": file, "transform_matrix": c2w(&cam), "fl_x": cam.focal, "fl_y": cam.focal,
            "cx": lens.principal_point.x, "cy": lens.principal_point.y, "w": opts.size, "h": opts.size,
        });
        let extra = match lens.distortion {
            Distortion::RadialTangential { k1, k2, p1, p2, .. } => {
                serde_json::json!({"camera_model": "OPENCV", "k1": k1, "k2": k2, "p1": p1, "p2": p2})
            }
            Distortion::Fisheye { k1, k2, k3, k4 } => {
                serde_json::json!({"camera_model": "OPENCV_FISHEYE", "k1": k1, "k2": k2, "k3": k3, "k4": k4})
            }
            Distortion::None => serde_json::json!({}),
        };
        frame
            .as_object_mut()
            .expect("an object")
            .extend(extra.as_object().cloned().unwrap_or_default());
        frames.push(frame);
        if shot.test {
            test.push(file)
        } else {
            train.push(file)
        }
    }
    write_json(
        &root.join("transforms.json"),
        &serde_json::json!({"camera_model": "OPENCV", "near": 2.0, "far": 6.0, "frames": frames, "train_filenames": train, "test_filenames": test}),
    )?;
    write_record(root, opts, shots.len())
}
