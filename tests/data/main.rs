//! The D-NeRF loader on real scenes and on every kind of broken input.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};

use ndvg_core::data::{load_dnerf, DataError, LoadOptions};
use serde_json::{json, Value};

mod synthetic;

fn shared_scene(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/dnerf")
        .join(name)
}

/// A fresh folder under the system temp dir.
fn temp_dir(tag: &str) -> PathBuf {
    static N: AtomicU32 = AtomicU32::new(0);
    let d = std::env::temp_dir().join(format!(
        "ndvg-test-{}-{tag}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

fn c2w(angle: f64) -> Value {
    // Looking at the origin from radius 4 on a circle in the x-z plane.
    let (s, c) = angle.sin_cos();
    json!([
        [c, 0.0, s, 4.0 * s],
        [0.0, 1.0, 0.0, 0.0],
        [-s, 0.0, c, 4.0 * c],
        [0.0, 0.0, 0.0, 1.0]
    ])
}

/// Writes a small valid scene: 3 frames per split of 16x16 RGBA images.
fn write_scene(dir: &Path) {
    for split in ["train", "val", "test"] {
        std::fs::create_dir_all(dir.join(split)).unwrap();
        let mut frames = Vec::new();
        for k in 0..3 {
            let img = image::RgbaImage::from_fn(16, 16, |x, y| {
                image::Rgba([
                    (x * 16) as u8,
                    (y * 16) as u8,
                    128,
                    if (x + y) % 2 == 0 { 255 } else { 0 },
                ])
            });
            img.save(dir.join(format!("{split}/r_{k:03}.png"))).unwrap();
            frames.push(json!({"file_path": format!("./{split}/r_{k:03}"), "time": k as f64 / 2.0, "rotation": 0.1, "transform_matrix": c2w(k as f64)}));
        }
        let doc = json!({"camera_angle_x": 0.69, "frames": frames});
        std::fs::write(
            dir.join(format!("transforms_{split}.json")),
            serde_json::to_string_pretty(&doc).unwrap(),
        )
        .unwrap();
    }
}

fn edit_json(dir: &Path, split: &str, f: impl FnOnce(&mut Value)) {
    let p = dir.join(format!("transforms_{split}.json"));
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

fn load(dir: &Path) -> Result<ndvg_core::data::Scene, DataError> {
    load_dnerf(dir, &LoadOptions { downscale: 1 })
}

fn expect_err(dir: &Path, needles: &[&str]) -> DataError {
    let err = load(dir).expect_err("bad input must be rejected");
    let msg = err.to_string();
    for n in needles {
        assert!(msg.contains(n), "message '{msg}' should mention '{n}'");
    }
    err
}

#[test]
fn real_scene_loads_with_splits_times_and_downscale() {
    let scene =
        load_dnerf(&shared_scene("lego"), &LoadOptions { downscale: 16 }).expect("lego loads");
    // lego: unpadded names, 50 train and 11 val frames.
    assert_eq!(
        (
            scene.train.frames.len(),
            scene.val.frames.len(),
            scene.test.frames.len()
        ),
        (50, 11, 20)
    );
    assert_eq!((scene.width, scene.height), (50, 50));
    assert_eq!(scene.train.frames[0].time, 0.0);
    let cam = scene.train.frames[0].camera;
    let want_focal = 0.5 * 800.0 / (0.5 * scene.train.camera_angle_x).tan() / 16.0;
    assert!(
        (cam.focal - want_focal).abs() < 1e-3,
        "focal {} vs {want_focal}",
        cam.focal
    );
    let rgb = &scene.train.frames[0].rgb;
    assert_eq!(rgb.len(), 50 * 50 * 3);
    assert!(rgb.iter().all(|&v| (0.0..=1.0).contains(&v)));
    // The corners of a D-NeRF image are background: white after compositing.
    assert!(rgb[..3].iter().all(|&v| v > 0.99), "corner {:?}", &rgb[..3]);
    let b = scene.frustum_box();
    assert!(b.min.x < -2.0 && b.max.x > 2.0, "frustum box {b:?}");
}

#[test]
fn area_filter_and_white_compositing() {
    let dir = temp_dir("area");
    write_scene(&dir);
    let s = load_dnerf(&dir, &LoadOptions { downscale: 2 }).unwrap();
    assert_eq!((s.width, s.height), (8, 8));
    // Pixel (0,0) averages (0,0) a=1, (1,0) a=0, (0,1) a=0, (1,1) a=1 in straight RGBA,
    // then composites on white: rgb_avg * 0.5 + 0.5.
    let r_avg = (0.0 + 16.0 + 0.0 + 16.0) / 4.0 / 255.0;
    let want = r_avg * 0.5 + 0.5;
    assert!(
        (s.train.frames[0].rgb[0] - want as f32).abs() < 1e-6,
        "{} vs {want}",
        s.train.frames[0].rgb[0]
    );
    // A downscale that does not divide the size keeps whole blocks only.
    let s3 = load_dnerf(&dir, &LoadOptions { downscale: 3 }).unwrap();
    assert_eq!((s3.width, s3.height), (5, 5));
}

#[test]
fn stray_files_in_image_folders_are_ignored() {
    let dir = temp_dir("stray");
    write_scene(&dir);
    std::fs::write(dir.join("train/transforms.json"), "{ not json").unwrap();
    std::fs::write(dir.join("train/notes.txt"), "x").unwrap();
    assert_eq!(load(&dir).unwrap().train.frames.len(), 3);
}

#[test]
fn missing_folder_or_json() {
    let dir = temp_dir("missing");
    expect_err(&dir.join("nope"), &["nope", "does not exist"]);
    write_scene(&dir);
    std::fs::remove_file(dir.join("transforms_val.json")).unwrap();
    expect_err(&dir, &["transforms_val.json", "missing"]);
}

#[test]
fn malformed_json_names_file_and_field() {
    let dir = temp_dir("malformed");
    write_scene(&dir);
    std::fs::write(
        dir.join("transforms_test.json"),
        "{\"camera_angle_x\": 0.7, \"frames\": [",
    )
    .unwrap();
    expect_err(&dir, &["transforms_test.json", "malformed"]);
    write_scene(&dir);
    edit_json(&dir, "train", |v| {
        v["frames"][1].as_object_mut().unwrap().remove("time");
    });
    expect_err(&dir, &["transforms_train.json", "time"]);
}

#[test]
fn missing_or_unreadable_image() {
    let dir = temp_dir("image");
    write_scene(&dir);
    std::fs::remove_file(dir.join("val/r_001.png")).unwrap();
    expect_err(
        &dir,
        &[
            "transforms_val.json",
            "frame 1",
            "r_001.png",
            "does not exist",
        ],
    );
    write_scene(&dir);
    std::fs::write(dir.join("test/r_002.png"), b"not a png at all").unwrap();
    expect_err(&dir, &["r_002.png", "cannot decode"]);
}

#[test]
fn images_of_different_sizes() {
    let dir = temp_dir("sizes");
    write_scene(&dir);
    image::RgbaImage::new(16, 12)
        .save(dir.join("val/r_000.png"))
        .unwrap();
    expect_err(&dir, &["val/r_000.png", "16x12", "one size"]);
}

#[test]
fn non_finite_or_singular_camera() {
    let dir = temp_dir("camera");
    write_scene(&dir);
    // JSON has no NaN or infinity; an overflowing literal is how a non-finite value arrives.
    edit_json(&dir, "train", |v| {
        v["frames"][2]["transform_matrix"][0][0] = json!(12345.5)
    });
    let p = dir.join("transforms_train.json");
    std::fs::write(
        &p,
        std::fs::read_to_string(&p)
            .unwrap()
            .replace("12345.5", "1e999"),
    )
    .unwrap();
    let err = load(&dir).expect_err("non-finite camera");
    let msg = err.to_string();
    assert!(
        msg.contains("transforms_train.json")
            && (msg.contains("non-finite") || msg.contains("out of range")),
        "{msg}"
    );
    write_scene(&dir);
    edit_json(&dir, "train", |v| {
        v["frames"][2]["transform_matrix"] =
            json!([[0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 4], [0, 0, 0, 1]])
    });
    expect_err(&dir, &["transforms_train.json", "frame 2", "singular"]);
    write_scene(&dir);
    edit_json(&dir, "test", |v| {
        v["frames"][0]["transform_matrix"] = json!([[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    });
    expect_err(&dir, &["transforms_test.json", "frame 0", "4x4"]);
}

#[test]
fn time_outside_unit_interval() {
    let dir = temp_dir("time");
    write_scene(&dir);
    edit_json(&dir, "val", |v| v["frames"][1]["time"] = json!(1.5));
    expect_err(
        &dir,
        &["transforms_val.json", "frame 1", "1.5", "outside [0, 1]"],
    );
}

#[test]
fn unsupported_channel_layout() {
    let dir = temp_dir("channels");
    write_scene(&dir);
    image::GrayImage::new(16, 16)
        .save(dir.join("train/r_000.png"))
        .unwrap();
    expect_err(&dir, &["r_000.png", "channel layout"]);
}

#[test]
fn empty_split() {
    let dir = temp_dir("empty");
    write_scene(&dir);
    edit_json(&dir, "test", |v| v["frames"] = json!([]));
    expect_err(&dir, &["transforms_test.json", "no frames"]);
}

#[test]
fn bad_downscale_factor() {
    let dir = temp_dir("downscale");
    write_scene(&dir);
    for f in [0, 17] {
        let err = load_dnerf(&dir, &LoadOptions { downscale: f }).expect_err("bad factor");
        assert!(err.to_string().contains("downscale factor"), "{err}");
    }
}

/// Damaged scene files: the training JSON truncated anywhere or with bytes flipped, and an
/// image whose header declares an enormous size. The loader never panics and never
/// allocates by a declared size: each scene loads, or fails with an error naming a file of
/// the scene.
mod damaged {
    use super::*;
    use proptest::prelude::*;

    fn scene_json() -> &'static (PathBuf, Vec<u8>) {
        static SCENE: std::sync::OnceLock<(PathBuf, Vec<u8>)> = std::sync::OnceLock::new();
        SCENE.get_or_init(|| {
            let dir = temp_dir("damaged-json");
            write_scene(&dir);
            let bytes = std::fs::read(dir.join("transforms_train.json")).unwrap();
            (dir, bytes)
        })
    }

    fn loads_or_names_a_file(dir: &Path) -> Result<(), TestCaseError> {
        if let Err(e) = load(dir) {
            let msg = e.to_string();
            prop_assert!(
                msg.contains(&dir.display().to_string()),
                "the error names no file of the scene: {msg}"
            );
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

        #[test]
        fn a_damaged_transforms_json_is_an_error_naming_it(cut in 0usize..4000, flips in proptest::collection::vec((0usize..4000, any::<u8>()), 0..4)) {
            let (dir, original) = scene_json();
            let mut bytes = original[..cut.min(original.len())].to_vec();
            for (at, v) in flips {
                if !bytes.is_empty() {
                    let at = at % bytes.len();
                    bytes[at] = v;
                }
            }
            std::fs::write(dir.join("transforms_train.json"), &bytes).unwrap();
            let result = loads_or_names_a_file(dir);
            std::fs::write(dir.join("transforms_train.json"), original).unwrap();
            result?;
        }
    }

    #[test]
    fn an_image_declaring_a_huge_size_is_refused_without_allocating_it() {
        let dir = temp_dir("huge-png");
        write_scene(&dir);
        // A PNG whose header says 60000 x 60000 RGBA (14 GB decoded) but holds no data.
        let mut png = Vec::new();
        png.extend_from_slice(&[0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a]);
        let mut ihdr = b"IHDR".to_vec();
        ihdr.extend_from_slice(&60_000u32.to_be_bytes());
        ihdr.extend_from_slice(&60_000u32.to_be_bytes());
        ihdr.extend_from_slice(&[8, 6, 0, 0, 0]);
        png.extend_from_slice(&13u32.to_be_bytes());
        png.extend_from_slice(&ihdr);
        png.extend_from_slice(&crc32(&ihdr).to_be_bytes());
        std::fs::write(dir.join("train/r_001.png"), &png).unwrap();
        let e = load(&dir).expect_err("a huge image is refused");
        assert!(e.to_string().contains("r_001.png"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// PNG's chunk checksum (CRC-32, IEEE).
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
}

/// The background: recompositing keeps covered pixels and moves transparent ones to the new
/// grey (and back), and `auto` picks white for images with alpha and the border colour for
/// images without it.
#[test]
fn background_is_recomposited_and_decided_from_the_images() {
    use ndvg_core::train::effects::{Background, EffectSettings};
    let dir = temp_dir("background");
    write_scene(&dir);
    let white = load(&dir).unwrap();
    assert_eq!(white.background, 1.0);
    let black = white.clone().with_background(0.0);
    let (fw, fb) = (&white.train.frames[1], &black.train.frames[1]);
    for (k, &a) in fw.alpha.iter().enumerate() {
        for c in 0..3 {
            let (w, b) = (fw.rgb[3 * k + c], fb.rgb[3 * k + c]);
            assert!(
                (b - (w - (1.0 - a))).abs() < 1e-6,
                "pixel {k}: {w} on white, {b} on black, alpha {a}"
            );
        }
    }
    let back = black.with_background(1.0);
    assert!(
        back.train.frames[1]
            .rgb
            .iter()
            .zip(&fw.rgb)
            .all(|(a, b)| (a - b).abs() < 1e-6),
        "black and back to white"
    );
    let decide = |scene: &ndvg_core::data::Scene| {
        let mut e = EffectSettings::default();
        let d = e
            .resolve(scene)
            .into_iter()
            .find(|d| d.effect == "background")
            .unwrap();
        (e.background, d.line())
    };
    let (b, line) = decide(&white);
    assert_eq!(b, Background::White, "{line}");
    assert!(line.contains("alpha"), "{line}");
    // Opaque RGB images on a black, then a white, border.
    for (edge, want) in [(0u8, Background::Black), (255u8, Background::White)] {
        for split in ["train", "val", "test"] {
            for k in 0..3 {
                let img = image::RgbImage::from_fn(16, 16, |x, y| {
                    if x == 0 || y == 0 || x == 15 || y == 15 {
                        image::Rgb([edge; 3])
                    } else {
                        image::Rgb([200, 40, 40])
                    }
                });
                img.save(dir.join(format!("{split}/r_{k:03}.png"))).unwrap();
            }
        }
        let (b, line) = decide(&load(&dir).unwrap());
        assert_eq!(b, want, "{line}");
        assert!(line.contains("no alpha"), "{line}");
    }
    let mut asked = EffectSettings {
        background: Background::Black,
        ..Default::default()
    };
    asked.resolve(&white);
    assert_eq!(
        asked.background,
        Background::Black,
        "an explicit choice stays"
    );
    std::fs::remove_dir_all(&dir).ok();
}
