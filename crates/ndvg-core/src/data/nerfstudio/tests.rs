//! Unit tests of `nerfstudio`.

use super::*;

/// A camera-to-world matrix (rows) at `eye` looking at the origin, +z up.
fn look_at(eye: Vec3) -> Value {
    let c = Camera::look_at(eye, Vec3::ZERO, Vec3::Z, 8, 6, 10.0);
    let (r, o) = (c.rotation, c.origin);
    serde_json::json!([
        [r.x_axis.x, r.y_axis.x, r.z_axis.x, o.x],
        [r.x_axis.y, r.y_axis.y, r.z_axis.y, o.y],
        [r.x_axis.z, r.y_axis.z, r.z_axis.z, o.z],
        [0.0, 0.0, 0.0, 1.0]
    ])
}

/// A folder of `n` frames, 8x6 images (and 4x3 ones in images_2/), shared OPENCV
/// intrinsics at the top, frame 3 a fisheye with its own focal length; `edit` changes
/// the JSON before it is written.
fn write_folder(name: &str, n: usize, edit: impl Fn(&mut Value)) -> PathBuf {
    let root = std::env::temp_dir().join(format!("ndvg-nerfstudio-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    for d in ["images", "images_2"] {
        std::fs::create_dir_all(root.join(d)).expect("folders");
    }
    let frames: Vec<Value> = (0..n)
        .map(|k| {
            let a = k as f32 * 0.6;
            let mut f = serde_json::json!({ "file_path": format!("images/frame_{:05}.png", k + 1), "transform_matrix": look_at(4.0 * Vec3::new(a.cos(), a.sin(), 0.5)) });
            if k == 3 {
                f.as_object_mut()
                    .expect("object")
                    .extend(serde_json::json!({ "camera_model": "OPENCV_FISHEYE", "fl_x": 9.0, "k1": 0.02, "k2": 0.0, "k3": 0.0, "k4": 0.0 }).as_object().cloned().expect("object"));
            }
            image::RgbImage::new(8, 6).save(root.join(format!("images/frame_{:05}.png", k + 1))).expect("png");
            image::RgbImage::from_pixel(4, 3, image::Rgb([255, 0, 0])).save(root.join(format!("images_2/frame_{:05}.png", k + 1))).expect("png");
            f
        })
        .collect();
    let mut json = serde_json::json!({ "camera_model": "OPENCV", "fl_x": 10.0, "fl_y": 10.5, "cx": 4.2, "cy": 2.9, "w": 8, "h": 6, "k1": -0.05, "k2": 0.01, "p1": 0.001, "p2": 0.0, "frames": frames });
    edit(&mut json);
    std::fs::write(root.join("transforms.json"), json.to_string()).expect("writes");
    root
}

#[test]
fn a_folder_reads_with_its_lenses_and_says_what_it_filled_in() {
    let root = write_folder("read", 10, |_| {});
    assert!(is_nerfstudio_folder(&root));
    let s =
        crate::data::load_scene(&root, &crate::data::LoadOptions { downscale: 1 }).expect("reads");
    assert_eq!(
        (s.format, s.width, s.height),
        (SceneFormat::Nerfstudio, 8, 6)
    );
    // Every 8th frame from the first tests; times in frame order.
    assert_eq!((s.train.frames.len(), s.test.frames.len()), (8, 2));
    assert_eq!(s.test.frames[1].time, 8.0 / 9.0);
    assert_eq!(s.notes.len(), 3, "{:?}", s.notes);
    let lens = s.train.frames[0].camera.lens.expect("a lens");
    assert_eq!(
        (lens.principal_point, lens.aspect),
        (Vec2::new(4.2, 2.9), 1.05)
    );
    assert!(matches!(lens.distortion, Distortion::RadialTangential { k1, .. } if k1 == -0.05));
    let fisheye = s.train.frames[2].camera;
    assert_eq!(fisheye.focal, 9.0);
    assert!(matches!(
        fisheye.lens.expect("a lens").distortion,
        Distortion::Fisheye { .. }
    ));
    // Near and far from the cameras: all as far from the point their axes meet.
    let d = 4.0 * 1.25f32.sqrt();
    assert!(
        (s.near - d / 4.0).abs() < 1e-3 && (s.far - 2.0 * d).abs() < 1e-3,
        "{} {}",
        s.near,
        s.far
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_downscale_reads_images_n_or_downscales_the_full_images() {
    let root = write_folder("down", 4, |j| {
        j["train_filenames"] = serde_json::json!([
            "images/frame_00001.png",
            "images/frame_00002.png",
            "images/frame_00003.png"
        ]);
        j["test_filenames"] = serde_json::json!(["./images/frame_00004.png"]);
        j["near"] = serde_json::json!(0.5);
        j["far"] = serde_json::json!(9.0);
    });
    let s = load_nerfstudio(&root, 2).expect("reads");
    assert_eq!(
        (
            s.width,
            s.height,
            s.train.frames.len(),
            s.test.frames.len(),
            s.near,
            s.far
        ),
        (4, 3, 3, 1, 0.5, 9.0)
    );
    assert!(
        s.notes.len() == 1 && s.notes[0].starts_with("times"),
        "{:?}",
        s.notes
    );
    assert_eq!(
        s.train.frames[0].rgb[..3],
        [1.0, 0.0, 0.0],
        "images_2/ is read"
    );
    assert_eq!(
        s.train.frames[0]
            .camera
            .lens
            .expect("a lens")
            .principal_point,
        Vec2::new(2.1, 1.45),
        "intrinsics halve"
    );
    std::fs::remove_dir_all(root.join("images_2")).expect("removes");
    let s = load_nerfstudio(&root, 2).expect("reads");
    assert_eq!(
        (s.width, s.train.frames[0].rgb[0]),
        (4, 0.0),
        "the full images, downscaled"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn sparse_points_give_near_and_far_in_ascii_and_binary_ply() {
    // Points about the origin (where the cameras, 4.47 away, look), a spread of 0.5.
    let points: Vec<Vec3> = (0..50)
        .map(|k| {
            0.5 * Vec3::new(
                (k as f32 * 0.7).sin(),
                (k as f32 * 1.3).cos(),
                (k as f32 * 0.3).sin(),
            )
        })
        .collect();
    let header = |format: &str, props: &str| {
        format!("ply\nformat {format} 1.0\ncomment test\nelement vertex {}\n{props}element face 0\nproperty list uchar int vertex_indices\nend_header\n", points.len())
    };
    let root = write_folder("ply", 4, |j| {
        j["ply_file_path"] = serde_json::json!("sparse_pc.ply")
    });
    let mut ascii = header(
        "ascii",
        "property float x\nproperty float y\nproperty float z\nproperty uchar red\n",
    );
    for p in &points {
        ascii.push_str(&format!("{} {} {} 200\n", p.x, p.y, p.z));
    }
    std::fs::write(root.join("sparse_pc.ply"), ascii).expect("writes");
    let from_ascii = load_nerfstudio(&root, 1).expect("reads");
    let mut binary = header(
        "binary_little_endian",
        "property double x\nproperty uchar red\nproperty double y\nproperty double z\n",
    )
    .into_bytes();
    for p in &points {
        binary.extend((p.x as f64).to_le_bytes());
        binary.push(7);
        binary.extend((p.y as f64).to_le_bytes());
        binary.extend((p.z as f64).to_le_bytes());
    }
    std::fs::write(root.join("sparse_pc.ply"), binary).expect("writes");
    let from_binary = load_nerfstudio(&root, 1).expect("reads");
    assert!(
        (from_ascii.near - from_binary.near).abs() < 1e-4
            && (from_ascii.far - from_binary.far).abs() < 1e-4
    );
    let d = 4.0 * 1.25f32.sqrt();
    // Half the nearest depth, 1.5 times the furthest: the points lie within 0.87 of the focus.
    assert!(
        from_binary.near > 0.5 * (d - 0.9) && from_binary.near < 0.5 * d,
        "{}",
        from_binary.near
    );
    assert!(
        from_binary.far > 1.5 * d && from_binary.far < 1.5 * (d + 0.9),
        "{}",
        from_binary.far
    );
    assert!(
        from_binary
            .notes
            .iter()
            .any(|n| n.contains("50 sparse points of sparse_pc.ply")),
        "{:?}",
        from_binary.notes
    );
    std::fs::write(
        root.join("sparse_pc.ply"),
        header("binary_big_endian", "property float x\n"),
    )
    .expect("writes");
    let message = load_nerfstudio(&root, 1)
        .expect_err("big-endian")
        .to_string();
    assert!(
        message.contains("sparse_pc.ply: format: 'binary_big_endian'"),
        "{message}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn each_defect_is_refused_naming_its_file_and_field() {
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "focal",
            Box::new(|j: &mut Value| drop(j.as_object_mut().expect("object").remove("fl_x"))),
            "frames[0].fl_x: missing",
        ),
        (
            "model",
            Box::new(|j: &mut Value| {
                j["frames"][1]["camera_model"] = serde_json::json!("EQUIRECTANGULAR")
            }),
            "frames[1].camera_model: 'EQUIRECTANGULAR'",
        ),
        (
            "matrix",
            Box::new(|j: &mut Value| {
                j["frames"][2]["transform_matrix"][0][0] = serde_json::json!("x")
            }),
            "frames[2].transform_matrix: is not a 4x4",
        ),
        (
            "scaled",
            Box::new(|j: &mut Value| {
                j["frames"][2]["transform_matrix"][0][0] = serde_json::json!(3.0)
            }),
            "frames[2].transform_matrix: its rotation has determinant",
        ),
        (
            "time",
            Box::new(|j: &mut Value| {
                (0..4).for_each(|k| j["frames"][k]["time"] = serde_json::json!(k as f64))
            }),
            "frame 2: time 2 is outside [0, 1]",
        ),
        (
            "image",
            Box::new(|j: &mut Value| {
                j["frames"][1]["file_path"] = serde_json::json!("images/missing.png")
            }),
            "frame 1: image",
        ),
        (
            "size",
            Box::new(|j: &mut Value| j["w"] = serde_json::json!(10)),
            "image is 8x6 but",
        ),
        (
            "split",
            Box::new(|j: &mut Value| {
                j["train_filenames"] = serde_json::json!(["images/frame_00001.png"]);
                j["test_filenames"] = serde_json::json!(["images/other.png"]);
            }),
            "test_filenames: images/other.png is not a frame's file_path",
        ),
        (
            "depth",
            Box::new(|j: &mut Value| {
                j["near"] = serde_json::json!(3.0);
                j["far"] = serde_json::json!(1.0);
            }),
            "near/far: 3 .. 1 is not a depth range",
        ),
    ];
    for (name, edit, expected) in cases {
        let root = write_folder(name, 4, edit);
        let message = load_nerfstudio(&root, 1).expect_err(name).to_string();
        assert!(
            message.contains("transforms.json") || message.contains(".png"),
            "{name}: '{message}' names no file"
        );
        assert!(
            message.contains(expected),
            "{name}: '{message}' does not say '{expected}'"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
