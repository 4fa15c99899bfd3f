use std::path::PathBuf;

use ndvg_core::checkpoint::{Checkpoint, CheckpointError};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ndvg-ckpt-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d.join("model.safetensors")
}

/// Replaces `from` by `to` (same length) in a file's bytes.
fn patch(p: &std::path::Path, from: &[u8], to: &[u8]) {
    assert_eq!(from.len(), to.len());
    let mut bytes = std::fs::read(p).unwrap();
    let at = bytes
        .windows(from.len())
        .position(|w| w == from)
        .expect("pattern in file");
    bytes[at..at + to.len()].copy_from_slice(to);
    std::fs::write(p, bytes).unwrap();
}

fn sample() -> Checkpoint {
    let mut c = Checkpoint::default();
    c.meta.insert("stage".into(), "coarse".into());
    c.meta.insert("iteration".into(), "42".into());
    c.push(
        "coarse.density",
        vec![1, 2, 3, 4],
        (0..24).map(|i| i as f32 * 0.5).collect(),
    );
    c.push(
        "coarse.mlp",
        vec![5],
        vec![1.0, -2.0, 3.5, f32::MIN_POSITIVE, 1e30],
    );
    c
}

#[test]
fn round_trip_keeps_tensors_and_metadata() {
    let p = temp("roundtrip");
    let c = sample();
    c.save(&p).unwrap();
    let back = Checkpoint::load(&p).unwrap();
    assert_eq!(
        back.tensor("coarse.density", &[1, 2, 3, 4]).unwrap().data,
        c.tensors[0].data
    );
    assert_eq!(
        back.tensor("coarse.mlp", &[5]).unwrap().data,
        c.tensors[1].data
    );
    assert_eq!(back.get_meta("iteration").unwrap(), "42");
    assert_eq!(back.get_meta("version").unwrap(), "3");
    assert!(back.checksummed, "a new file carries checksums");
    // No temporary file is left beside it, and saving again replaces it.
    c.save(&p).unwrap();
    let names: Vec<_> = std::fs::read_dir(p.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn truncated_or_corrupt_files_are_rejected() {
    let p = temp("truncated");
    sample().save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    for cut in [4, 20, bytes.len() - 7] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let e = Checkpoint::load(&p).unwrap_err();
        assert!(
            matches!(e, CheckpointError::Corrupt { .. }),
            "cut at {cut}: {e}"
        );
        assert!(e.to_string().contains("model.safetensors"), "{e}");
    }
    std::fs::write(&p, b"definitely not a checkpoint").unwrap();
    assert!(matches!(
        Checkpoint::load(&p).unwrap_err(),
        CheckpointError::Corrupt { .. }
    ));
    assert!(matches!(
        Checkpoint::load(&p.with_file_name("missing.safetensors")).unwrap_err(),
        CheckpointError::Io { .. }
    ));
}

#[test]
fn wrong_format_or_version_is_rejected() {
    let p = temp("version");
    let mut c = sample();
    c.save(&p).unwrap();
    // Rewrite the version inside the header (same length, so the file stays well-formed).
    patch(&p, b"\"version\":\"3\"", b"\"version\":\"9\"");
    let e = Checkpoint::load(&p).unwrap_err();
    assert!(
        matches!(e, CheckpointError::UnsupportedVersion { .. }),
        "{e}"
    );
    assert!(e.to_string().contains("version 9"), "{e}");
    // A safetensors file from elsewhere.
    c.save(&p).unwrap();
    patch(&p, b"ndvg-checkpoint", b"ndvg-otherthing");
    assert!(matches!(
        Checkpoint::load(&p).unwrap_err(),
        CheckpointError::NotACheckpoint { .. }
    ));
    c.meta.clear();
}

#[test]
fn missing_or_misshapen_tensors_are_named() {
    let p = temp("shape");
    sample().save(&p).unwrap();
    let c = Checkpoint::load(&p).unwrap();
    let e = c.tensor("coarse.color", &[3]).unwrap_err();
    assert!(e.to_string().contains("coarse.color"), "{e}");
    let e = c.tensor("coarse.mlp", &[6]).unwrap_err();
    assert!(
        e.to_string().contains("[5]") && e.to_string().contains("[6]"),
        "{e}"
    );
    let mut bad = Checkpoint::default();
    bad.push("x", vec![2, 2], vec![1.0; 3]);
    assert!(matches!(
        bad.save(&p).unwrap_err(),
        CheckpointError::BadTensor { .. }
    ));
}

#[test]
fn metadata_alone_is_read_without_the_tensors_and_checked_the_same_way() {
    let p = temp("meta");
    sample().save(&p).unwrap();
    let meta = Checkpoint::load_meta(&p).unwrap();
    assert_eq!(meta.get("stage").map(String::as_str), Some("coarse"));
    assert_eq!(meta.get("iteration").map(String::as_str), Some("42"));
    // A header cut short, and a header length beyond the file, are corrupt.
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..40]).unwrap();
    assert!(
        matches!(
            Checkpoint::load_meta(&p),
            Err(CheckpointError::Corrupt { .. })
        ),
        "truncated header"
    );
    std::fs::write(&p, &bytes[..5]).unwrap();
    assert!(
        matches!(
            Checkpoint::load_meta(&p),
            Err(CheckpointError::Corrupt { .. })
        ),
        "no header length"
    );
    // Another program's safetensors file and a newer version are refused by name.
    std::fs::write(&p, &bytes).unwrap();
    patch(&p, b"ndvg-checkpoint", b"some-other-tool");
    assert!(matches!(
        Checkpoint::load_meta(&p),
        Err(CheckpointError::NotACheckpoint { .. })
    ));
    std::fs::write(&p, &bytes).unwrap();
    patch(&p, b"\"version\":\"3\"", b"\"version\":\"7\"");
    let e = Checkpoint::load_meta(&p).unwrap_err();
    assert!(
        matches!(e, CheckpointError::UnsupportedVersion { .. }),
        "{e}"
    );
    assert!(
        e.to_string().contains("model.safetensors"),
        "the error names the file: {e}"
    );
}

#[test]
fn bad_metadata_is_named() {
    let p = temp("badmeta");
    let mut c = sample();
    c.meta.insert("box".into(), "[[0, 0], nonsense".into());
    c.save(&p).unwrap();
    let back = Checkpoint::load(&p).unwrap();
    let e = back.meta_json::<[[f32; 3]; 2]>("box").unwrap_err();
    assert!(
        matches!(e, CheckpointError::BadMeta { ref key, .. } if key == "box"),
        "{e}"
    );
    assert!(matches!(
        back.meta_json::<u32>("absent"),
        Err(CheckpointError::Missing { .. })
    ));
}

/// A flipped bit anywhere in a tensor's bytes, or a metadata value edited inside the JSON
/// header (the file stays well-formed), is refused naming the file and the tensor or the
/// entry; so is an entry added or removed. load_meta checks the metadata the same way.
#[test]
fn damage_to_a_tensor_or_a_metadata_value_is_refused_by_name() {
    let p = temp("damaged");
    let c = sample();
    c.save(&p).unwrap();
    let clean = std::fs::read(&p).unwrap();
    let header = 8 + u64::from_le_bytes(clean[..8].try_into().unwrap()) as usize;
    // Tensor bytes follow the header in name order: coarse.density (96 bytes), coarse.mlp.
    for (at, tensor) in [
        (header, "coarse.density"),
        (header + 95, "coarse.density"),
        (header + 96 + 7, "coarse.mlp"),
    ] {
        let mut bytes = clean.clone();
        bytes[at] ^= 0x10;
        std::fs::write(&p, &bytes).unwrap();
        let e = Checkpoint::load(&p).unwrap_err();
        assert!(
            matches!(&e, CheckpointError::Damaged { name, what: "tensor", .. } if name == tensor),
            "byte {at}: {e}"
        );
        assert!(
            e.to_string().contains("model.safetensors") && e.to_string().contains(tensor),
            "{e}"
        );
    }
    // A value edited in place: same length, still valid JSON.
    std::fs::write(&p, &clean).unwrap();
    patch(&p, b"\"iteration\":\"42\"", b"\"iteration\":\"47\"");
    for e in [
        Checkpoint::load(&p).unwrap_err(),
        Checkpoint::load_meta(&p).unwrap_err(),
    ] {
        assert!(
            matches!(&e, CheckpointError::Damaged { name, what: "metadata", .. } if name == "iteration"),
            "{e}"
        );
    }
    // An entry renamed (so one is missing and another added).
    std::fs::write(&p, &clean).unwrap();
    patch(&p, b"\"stage\":", b"\"stagE\":");
    let e = Checkpoint::load(&p).unwrap_err();
    assert!(
        matches!(
            &e,
            CheckpointError::Damaged {
                what: "metadata",
                ..
            }
        ) && e.to_string().contains("stagE"),
        "{e}"
    );
    // The clean file still loads, checked.
    std::fs::write(&p, &clean).unwrap();
    assert!(Checkpoint::load(&p).unwrap().checksummed);
}

/// A checkpoint written by the release before the library redesign (commit 5dc993c, format
/// version 1: a shortened coarse stage on bouncingballs at 50x50) loads through the
/// migration and renders the image that release rendered of it (`ndvg-train render
/// --camera test:3`, kept beside it), to within a level of 8-bit rounding: the new renderer
/// stops rays at T < 1e-3, the old one did not.
#[test]
fn a_version_1_checkpoint_loads_and_renders_as_it_did() {
    use ndvg_core::data::{load_dnerf, LoadOptions};
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/checkpoint/fixtures");
    let ckpt = Checkpoint::load(&dir.join("coarse-v1.safetensors")).expect("version-1 checkpoint");
    assert_eq!(ckpt.written_version(), 1);
    assert!(
        !ckpt.checksummed,
        "a version-1 file has no checksums, and loads unchecked"
    );
    assert_eq!(
        ckpt.get_meta("version").unwrap(),
        ndvg_core::checkpoint::VERSION.to_string()
    );
    let scene = load_dnerf(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/dnerf/bouncingballs"),
        &LoadOptions { downscale: 16 },
    )
    .expect("bouncingballs");
    let ctx = ndvg_tests::ctx();
    use ndvg_core::render::{RenderOptions, Renderer, TrainedModel};
    // Version 1 did not record the near and far planes: without the scene's, the file is
    // refused with a message naming them.
    let e = TrainedModel::from_checkpoint(ctx, &ckpt, None).expect_err("no planes");
    assert!(e.to_string().contains("'near' and 'far'"), "{e}");
    let model = TrainedModel::from_checkpoint(ctx, &ckpt, Some((scene.near, scene.far)))
        .expect("a version-1 checkpoint for rendering");
    assert!(
        model.model.grads.is_none(),
        "an inference model has no gradient buffers"
    );
    let frame = &scene.test.frames[3];
    let view = Renderer::new(ctx)
        .unwrap()
        .render(
            ctx,
            &model.view(),
            &frame.camera,
            &RenderOptions::at(frame.time),
        )
        .expect("render");
    // The training path loads it too (for resuming) and renders the same image.
    let mut stage = ndvg_core::train::Stage::from_checkpoint(ctx, &scene, &ckpt)
        .expect("stage from a version-1 checkpoint");
    assert_eq!(
        stage
            .render(&frame.camera, frame.time)
            .expect("stage render")
            .rgb,
        view.rgb
    );
    let old = image::open(dir.join("coarse-v1-test3.png"))
        .expect("the old release's render")
        .to_rgb8();
    assert_eq!((old.width(), old.height()), (view.width, view.height));
    let worst = old
        .as_raw()
        .iter()
        .zip(&view.rgb)
        .map(|(&o, &n)| (o as f64 - (n.clamp(0.0, 1.0) as f64 * 255.0).round()).abs())
        .fold(0.0, ndvg_tests::nan_max);
    let darkest = *old.as_raw().iter().min().unwrap();
    println!("version-1 checkpoint: worst pixel difference {worst} levels of 255 (darkest old pixel {darkest})");
    assert!(
        darkest < 250,
        "the fixture shows something besides the background"
    );
    assert!(
        worst <= 1.0,
        "the old and new renders differ by {worst} levels"
    );
}

/// Damaged copies of a real checkpoint (the version-1 fixture): truncated anywhere, bits
/// flipped (mostly in the JSON header, where they change meaning), or a header length far
/// beyond the file. Reading never panics and never allocates by a declared size: each copy
/// loads, or fails with an error naming the file; one that loads either opens as a model
/// or is refused with an error, never a panic. (safetensors is data only: a header of
/// names, dtypes, shapes and offsets, then raw tensor bytes; nothing in it is executed.)
mod damaged {
    use super::*;
    use proptest::prelude::*;

    fn fixture() -> &'static [u8] {
        static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
        BYTES.get_or_init(|| {
            std::fs::read(
                std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("tests/checkpoint/fixtures/coarse-v1.safetensors"),
            )
            .unwrap()
        })
    }

    fn check(bytes: &[u8], case: &str) -> Result<(), TestCaseError> {
        let p = temp(case);
        std::fs::write(&p, bytes).unwrap();
        let named = |e: &dyn std::fmt::Display| e.to_string().contains("model.safetensors");
        match Checkpoint::load_meta(&p) {
            Ok(_) => {}
            Err(e) => prop_assert!(named(&e), "load_meta: {e}"),
        }
        match Checkpoint::load(&p) {
            Ok(ckpt) => {
                let planes = Some((2.0, 6.0));
                if let Err(e) = ndvg_core::render::TrainedModel::from_checkpoint(
                    ndvg_tests::ctx(),
                    &ckpt,
                    planes,
                ) {
                    prop_assert!(!e.to_string().is_empty());
                }
            }
            Err(e) => prop_assert!(named(&e), "load: {e}"),
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

        #[test]
        fn a_truncated_checkpoint_is_an_error_naming_it(cut in 0usize..196_680) {
            let bytes = fixture();
            check(&bytes[..cut.min(bytes.len() - 1)], "cut")?;
        }

        #[test]
        fn flipped_bits_never_panic(flips in proptest::collection::vec((0usize..8192, 0u8..8), 1..6), anywhere in proptest::collection::vec(0usize..196_680, 0..3)) {
            let mut bytes = fixture().to_vec();
            for (at, bit) in flips {
                let at = at % bytes.len();
                bytes[at] ^= 1 << bit;
            }
            for at in anywhere {
                let at = at % bytes.len();
                bytes[at] = !bytes[at];
            }
            check(&bytes, "flip")?;
        }

        #[test]
        fn a_huge_declared_header_is_refused(len in any::<u64>()) {
            let mut bytes = fixture().to_vec();
            bytes[..8].copy_from_slice(&len.to_le_bytes());
            check(&bytes, "header")?;
        }
    }
}

/// A model with NaN or an infinity is never written (the file already there stays as it
/// was), and a file holding one is refused on loading, naming the tensor.
#[test]
fn non_finite_values_are_neither_saved_nor_loaded() {
    let p = temp("nonfinite");
    let good = sample();
    good.save(&p).unwrap();
    let before = std::fs::read(&p).unwrap();
    for bad_value in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut bad = sample();
        bad.tensors[1].data[2] = bad_value;
        let e = bad.save(&p).expect_err("a non-finite model is not saved");
        assert!(
            e.to_string().contains("coarse.mlp") && e.to_string().contains("index 2"),
            "{e}"
        );
        assert_eq!(
            std::fs::read(&p).unwrap(),
            before,
            "the last good file stays"
        );
    }
    // A file written by another tool (or damaged into a NaN): -2.0 is only in the MLP.
    patch(&p, &(-2.0f32).to_le_bytes(), &f32::NAN.to_le_bytes());
    let e = Checkpoint::load(&p).expect_err("a NaN in the file");
    assert!(
        matches!(e, CheckpointError::BadTensor { ref name, .. } if name == "coarse.mlp"),
        "{e}"
    );
    assert!(e.to_string().contains("non-finite"), "{e}");
}

/// A model trained on a black background renders its empty space black: the renderer takes
/// the background from the checkpoint's configuration (white where it says nothing).
#[test]
fn the_checkpoint_background_reaches_the_renderer() {
    use ndvg_core::render::{RenderOptions, Renderer, TrainedModel};
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/checkpoint/fixtures");
    let mut ckpt = Checkpoint::load(&dir.join("coarse-v1.safetensors")).unwrap();
    let ctx = ndvg_tests::ctx();
    let camera = ndvg_core::data::Camera::look_at(
        glam::Vec3::new(0.0, -4.0, 1.0),
        glam::Vec3::ZERO,
        glam::Vec3::Z,
        24,
        24,
        30.0,
    );
    let mut corners = Vec::new();
    for background in [None, Some("black")] {
        let mut config: serde_json::Value =
            serde_json::from_str(ckpt.get_meta("config").unwrap()).unwrap();
        if let Some(b) = background {
            config["effects"]["background"] = serde_json::json!(b);
        }
        ckpt.meta.insert("config".into(), config.to_string());
        let model = TrainedModel::from_checkpoint(ctx, &ckpt, Some((2.0, 6.0))).unwrap();
        let view = Renderer::new(ctx)
            .unwrap()
            .render(ctx, &model.view(), &camera, &RenderOptions::at(0.5))
            .unwrap();
        corners.push((
            model.geometry.composite.bg,
            view.rgb[..3].to_vec(),
            view.opacity[0],
        ));
    }
    println!("background white then black: {corners:?}");
    assert_eq!((corners[0].0, corners[1].0), (1.0, 0.0));
    // The corner ray sees (almost) nothing: its colour is the background's.
    for (bg, rgb, opacity) in &corners {
        assert!(
            *opacity < 0.05,
            "the corner ray is empty: opacity {opacity}"
        );
        assert!(
            rgb.iter().all(|c| (c - *bg as f32).abs() < 0.06),
            "{rgb:?} on a background of {bg}"
        );
    }
}

/// A write that fails part-way (here its temporary file cannot be created: a folder is in
/// the way) is an error naming the file, and the last good checkpoint stays as it was.
#[test]
fn a_failed_write_never_replaces_the_last_good_checkpoint() {
    let p = temp("failed-write");
    let good = sample();
    good.save(&p).unwrap();
    let before = std::fs::read(&p).unwrap();
    let blocker = p
        .parent()
        .unwrap()
        .join(format!(".model.safetensors.tmp-{}", std::process::id()));
    std::fs::create_dir_all(blocker.join("inside")).unwrap();
    let mut newer = sample();
    newer.meta.insert("iteration".into(), "43".into());
    let err = newer.save(&p).unwrap_err();
    assert!(err.to_string().contains("model.safetensors"), "{err}");
    assert_eq!(
        std::fs::read(&p).unwrap(),
        before,
        "the last good checkpoint changed"
    );
    assert_eq!(
        Checkpoint::load(&p).unwrap().get_meta("iteration").unwrap(),
        "42"
    );
}
