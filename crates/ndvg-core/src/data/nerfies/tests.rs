//! Unit tests of `nerfies`.

use super::*;

/// A capture of `n` images 8x6 at 1x (and 4x3 at 2x) in a fresh folder, with the
/// camera JSON of image i from `camera(i)`.
fn write_capture(
    name: &str,
    n: usize,
    val_ids: &[&str],
    camera: impl Fn(usize) -> serde_json::Value,
) -> PathBuf {
    let root = std::env::temp_dir().join(format!("ndvg-nerfies-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    for d in ["camera", "rgb/1x", "rgb/2x"] {
        std::fs::create_dir_all(root.join(d)).expect("folders");
    }
    let ids: Vec<String> = (0..n).map(|i| format!("frame_{i:03}")).collect();
    let train: Vec<&String> = ids
        .iter()
        .filter(|id| !val_ids.contains(&id.as_str()))
        .collect();
    let write = |path: PathBuf, v: serde_json::Value| {
        std::fs::write(path, serde_json::to_string_pretty(&v).expect("json")).expect("writes")
    };
    write(
        root.join("dataset.json"),
        serde_json::json!({ "count": n, "num_exemplars": n, "ids": ids, "train_ids": train, "val_ids": val_ids }),
    );
    let meta: serde_json::Map<String, serde_json::Value> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| {
            (
                id.clone(),
                serde_json::json!({ "time_id": i, "camera_id": i % 2, "appearance_id": i }),
            )
        })
        .collect();
    write(root.join("metadata.json"), serde_json::Value::Object(meta));
    write(
        root.join("scene.json"),
        serde_json::json!({ "center": [1.0, 0.0, -1.0], "scale": 0.5, "near": 0.1, "far": 2.0 }),
    );
    for (i, id) in ids.iter().enumerate() {
        write(root.join("camera").join(format!("{id}.json")), camera(i));
        image::RgbImage::new(8, 6)
            .save(root.join("rgb/1x").join(format!("{id}.png")))
            .expect("png");
        image::RgbImage::new(4, 3)
            .save(root.join("rgb/2x").join(format!("{id}.png")))
            .expect("png");
    }
    root
}

fn camera_json(i: usize) -> serde_json::Value {
    serde_json::json!({
        "orientation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "position": [1.0 + i as f64, 2.0, -1.0],
        "focal_length": 10.0,
        "principal_point": [4.2, 2.9],
        "skew": 0.0,
        "pixel_aspect_ratio": 1.0,
        "radial_distortion": [0.05, -0.01, 0.0],
        "tangential_distortion": [0.001, 0.0],
        "image_size": [8, 6]
    })
}

#[test]
fn a_capture_reads_into_cameras_times_and_the_authors_split() {
    let root = write_capture("read", 9, &[], camera_json);
    assert!(is_nerfies_capture(&root));
    let c = read_nerfies(&root, 2).expect("reads");
    assert_eq!(c.frames.len(), 9);
    // No val_ids: every 4th image trains, two after each but the last tests.
    assert_eq!(
        (c.train.clone(), c.test.clone(), c.split_from_val_ids),
        (vec![0, 4, 8], vec![2, 6], false)
    );
    assert_eq!(c.frames[4].time, 0.5);
    assert_eq!(c.frames[3].camera_id, 1);
    let cam = &c.frames[2].camera;
    // (position - center) * scale; pixel lengths halve at 2x.
    assert_eq!(cam.position, [1.0, 1.0, 0.0]);
    assert_eq!(
        (cam.focal_length, cam.principal_point, cam.image_size),
        (5.0, [2.1, 1.45], [4, 3])
    );
    // The ray through the principal point is the optical axis, distortion or not.
    let d = cam.pixel_direction(2.1, 1.45).expect("a ray");
    assert!((d[2] - 1.0).abs() < 1e-12, "{d:?}");
    // Off axis, the lens bends the ray: not the pinhole's direction.
    let d = cam.pixel_direction(4.0, 3.0).expect("a ray");
    let pinhole = [(4.0 - 2.1) / 5.0, (3.0 - 1.45) / 5.0, 1.0];
    let n = (pinhole[0] * pinhole[0] + pinhole[1] * pinhole[1] + 1.0f64).sqrt();
    assert!((d[0] - pinhole[0] / n).abs() > 1e-4, "{d:?}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn the_box_holds_every_camera_between_near_and_far_and_the_capture_loads_as_a_scene() {
    let root = write_capture("box", 3, &[], camera_json);
    let c = read_nerfies(&root, 1).expect("reads");
    let b = c.frustum_box();
    for f in &c.frames {
        let centre = f.camera.pixel_direction(4.2, 2.9).expect("a ray");
        for t in [c.near, c.far] {
            let p = glam::Vec3::from_array(
                [0, 1, 2].map(|k| (f.camera.position[k] + centre[k] * t) as f32),
            );
            assert!(
                p.cmpge(b.min - 1e-5).all() && p.cmple(b.max + 1e-5).all(),
                "{p} outside {b:?}"
            );
        }
    }
    // One set of intrinsics for the three images.
    assert_eq!(c.intrinsics().len(), 1);
    assert_eq!(c.intrinsics()[0].1, 3);
    // As a scene: told by its files, opaque images, OpenGL cameras with the lens kept.
    let scene = crate::data::load_scene(&root, &crate::data::LoadOptions { downscale: 1 })
        .expect("a scene");
    assert_eq!(
        (
            scene.format,
            scene.train.frames.len(),
            scene.test.frames.len(),
            scene.near,
            scene.far
        ),
        (crate::data::SceneFormat::Nerfies, 1, 0, 0.1, 2.0)
    );
    let f = &scene.train.frames[0];
    assert!(f.alpha.iter().all(|&a| a == 1.0) && f.rgb.len() == 3 * 8 * 6);
    let cam = f.camera;
    let lens_dir = c.frames[0].camera.pixel_direction(6.5, 1.5).expect("a ray");
    let (_, d) = cam.ray(6, 1);
    let d = d.normalize();
    assert!(
        (0..3).all(|k| (d[k] as f64 - lens_dir[k]).abs() < 1e-5),
        "{d} vs {lens_dir:?}"
    );
    assert!(
        cam.project(cam.origin + d * 1.5)
            .is_some_and(|(u, v, _)| (u - 6.5).abs() < 1e-3 && (v - 1.5).abs() < 1e-3),
        "project inverts the ray"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn val_ids_give_the_split() {
    let root = write_capture("val", 5, &["frame_001", "frame_003"], camera_json);
    let c = read_nerfies(&root, 1).expect("reads");
    assert_eq!(
        (c.train, c.test, c.split_from_val_ids),
        (vec![0, 2, 4], vec![1, 3], true)
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn background_points_load_in_the_scenes_frame() {
    let root = write_capture("points", 3, &[], camera_json);
    let c = read_nerfies(&root, 1).expect("reads");
    assert!(c.points.is_none() && c.background_points.is_empty());
    let world = [[3.0, 2.0, -1.0], [1.0, -4.0, 0.5]];
    std::fs::write(
        root.join("points.npy"),
        crate::data::npy::npy_points_bytes(&world),
    )
    .expect("writes");
    // scene.json: centre (1, 0, -1), scale 0.5, as the cameras' positions.
    let c = read_nerfies(&root, 1).expect("reads");
    assert_eq!(
        c.background_points,
        vec![[1.0, 1.0, 0.0], [0.0, -2.0, 0.75]]
    );
    let scene = c.into_scene(1).expect("a scene");
    assert_eq!(
        scene.background_points,
        vec![
            glam::Vec3::new(1.0, 1.0, 0.0),
            glam::Vec3::new(0.0, -2.0, 0.75)
        ]
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn each_defect_is_refused_naming_its_file_and_field() {
    type Damage = Box<dyn Fn(&Path)>;
    let cases: Vec<(&str, Damage, &str)> = vec![
        (
            "field",
            Box::new(|r: &Path| {
                let mut c = camera_json(1);
                c.as_object_mut().expect("object").remove("focal_length");
                std::fs::write(r.join("camera/frame_001.json"), c.to_string()).expect("writes");
            }),
            "frame_001.json: malformed: missing field `focal_length`",
        ),
        (
            "image",
            Box::new(|r: &Path| {
                std::fs::remove_file(r.join("rgb/1x/frame_002.png")).expect("removes")
            }),
            "image frame_002 is listed but",
        ),
        (
            "size",
            Box::new(|r: &Path| {
                image::RgbImage::new(7, 6)
                    .save(r.join("rgb/1x/frame_000.png"))
                    .expect("png")
            }),
            "image is 7x6 but",
        ),
        (
            "nan",
            Box::new(|r: &Path| {
                let text = camera_json(0)
                    .to_string()
                    .replace("[1.0,0.0,0.0]", "[NaN,0.0,0.0]");
                std::fs::write(r.join("camera/frame_000.json"), text).expect("writes");
            }),
            "frame_000.json: malformed",
        ),
        (
            "rotation",
            Box::new(|r: &Path| {
                let mut c = camera_json(0);
                c["orientation"] =
                    serde_json::json!([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
                std::fs::write(r.join("camera/frame_000.json"), c.to_string()).expect("writes");
            }),
            "frame_000.json: orientation: ",
        ),
        (
            "metadata",
            Box::new(|r: &Path| std::fs::write(r.join("metadata.json"), "{}").expect("writes")),
            "metadata.json: frame_000: no entry",
        ),
        (
            "near",
            Box::new(|r: &Path| {
                std::fs::write(
                    r.join("scene.json"),
                    r#"{"center":[0,0,0],"scale":1,"near":2,"far":1}"#,
                )
                .expect("writes")
            }),
            "scene.json: near/far: ",
        ),
        (
            "points",
            Box::new(|r: &Path| {
                std::fs::write(r.join("points.npy"), b"not an array").expect("writes")
            }),
            "points.npy: magic: ",
        ),
    ];
    for (name, damage, expected) in cases {
        let root = write_capture(name, 3, &[], camera_json);
        damage(&root);
        let message = read_nerfies(&root, 1).expect_err(name).to_string();
        assert!(
            message.contains(expected),
            "{name}: '{message}' does not say '{expected}'"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
