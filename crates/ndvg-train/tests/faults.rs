//! Faults never lose work: a run killed with SIGKILL at several moments leaves checkpoints
//! that load, and `--resume` finishes it with the quality of an uninterrupted run; an output
//! folder that cannot be written, a disk too small for the checkpoints, a device with less
//! memory than the run needs, or images downscaled to a few pixels is refused before
//! training starts; a Nerfies/HyperNeRF capture is recognised by its files, inspected,
//! trained and rendered along its own cameras, and a defect in it is named.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ndvg_core::checkpoint::Checkpoint;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ndvg-train"))
}

fn output(cmd: &mut Command) -> (bool, String) {
    let out = cmd.output().expect("runs ndvg-train");
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

/// A short run of both stages on `scene` into `out` (`iters` steps each), logging every 5
/// iterations and checkpointing every 10, on grids of a few thousand voxels: what these
/// tests check does not depend on the model's size, and a step costs about its samples.
fn train(scene: &Path, out: &Path, iters: u32) -> Command {
    let mut cmd = Command::new(bin());
    cmd.args(["train", "--data"])
        .arg(scene)
        .arg("--out")
        .arg(out);
    let iters = iters.to_string();
    cmd.args([
        "--downscale",
        "1",
        "--coarse-iters",
        &iters,
        "--fine-iters",
        &iters,
        "--rays",
        "256",
        "--seed",
        "3",
        "--checkpoint-every",
        "10",
    ]);
    cmd.args(["--set", "fine.scaling_steps=[]", "--set", "log_every=5"]);
    for grid in [
        "coarse.deform_voxels=8000",
        "coarse.radiance_voxels=4096",
        "fine.deform_voxels=13824",
        "fine.radiance_voxels=8000",
    ] {
        cmd.args(["--set", grid]);
    }
    cmd
}

fn test_psnr(out: &Path) -> f64 {
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).expect("metrics.json"))
            .unwrap();
    m["mean_psnr"].as_f64().unwrap()
}

/// The (stage, iteration) of the newest training row of the run's log.
fn progress(out: &Path) -> Option<(String, u64)> {
    let log = std::fs::read_to_string(out.join("log.jsonl")).ok()?;
    let row: serde_json::Value = log
        .lines()
        .rev()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|r| r.get("loss").is_some())?;
    Some((
        row["stage"].as_str()?.to_string(),
        row["iteration"].as_u64().or(row["step"].as_u64())?,
    ))
}

#[test]
fn a_run_killed_at_any_moment_resumes_to_the_quality_of_an_uninterrupted_run() {
    let root = std::env::temp_dir().join(format!("ndvg-faults-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let scene = root.join("scene");
    let (ok, text) = output(
        Command::new(bin())
            .args(["synth", "--out"])
            .arg(&scene)
            .args(["--kind", "moving", "--size", "24", "--frames", "30"]),
    );
    assert!(ok, "{text}");
    let full = root.join("full");
    let (ok, text) = output(&mut train(&scene, &full, 40));
    assert!(ok, "{text}");
    let want = test_psnr(&full);
    // The device memory estimated before training bounds what the run's tensors took.
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(full.join("metrics.json")).unwrap()).unwrap();
    let (peak, estimate) = (
        m["peak_gpu_mib"].as_f64().unwrap(),
        m["estimated_gpu_mib"].as_f64().unwrap(),
    );
    println!(
        "device memory: peak {peak:.1} MiB of tensors, estimated {estimate:.1} MiB before training"
    );
    assert!(
        peak > 0.0 && peak <= estimate,
        "peak {peak} MiB, estimate {estimate} MiB"
    );
    // Kill points: in the coarse stage, in the fine stage, and near the end (with a random
    // extra delay, so some land inside a checkpoint write or the evaluation).
    let points: [(&str, u64, u64); 3] = [("coarse", 25, 37), ("fine", 15, 113), ("fine", 35, 211)];
    for (k, (stage, after, extra_ms)) in points.into_iter().enumerate() {
        let out = root.join(format!("killed{k}"));
        let mut child = train(&scene, &out, 40)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start a run");
        let t0 = Instant::now();
        loop {
            if let Some((s, it)) = progress(&out) {
                if (s == stage && it >= after) || (stage == "coarse" && s == "fine") {
                    break;
                }
            }
            assert!(
                child.try_wait().unwrap().is_none(),
                "the run ended before kill point {k}"
            );
            assert!(
                t0.elapsed() < Duration::from_secs(600),
                "no progress to kill point {k}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(extra_ms));
        child.kill().expect("SIGKILL");
        child.wait().unwrap();
        // Every checkpoint left behind loads (no torn file under a checkpoint's name).
        let ckpts: Vec<PathBuf> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
            .collect();
        assert!(!ckpts.is_empty(), "kill point {k}: no checkpoint left");
        for c in &ckpts {
            Checkpoint::load(c)
                .unwrap_or_else(|e| panic!("kill point {k}: {} does not load: {e}", c.display()));
        }
        let (ok, text) = output(
            Command::new(bin())
                .args(["train", "--resume", "--data"])
                .arg(&scene)
                .arg("--out")
                .arg(&out),
        );
        assert!(ok, "kill point {k}: the resume failed:\n{text}");
        let got = test_psnr(&out);
        println!("killed in the {stage} stage after iteration {after} (+{extra_ms} ms), resumed: test PSNR {got:.3} dB against {want:.3} dB uninterrupted");
        assert!(
            (got - want).abs() < 0.05,
            "kill point {k}: {got:.3} dB after resuming, {want:.3} dB uninterrupted"
        );
    }
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_folder_disk_or_device_that_cannot_take_the_run_is_refused_before_training() {
    let root = std::env::temp_dir().join(format!("ndvg-faults-out-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let scene = root.join("scene");
    let (ok, text) = output(
        Command::new(bin())
            .args(["synth", "--out"])
            .arg(&scene)
            .args(["--kind", "static", "--size", "16", "--frames", "10"]),
    );
    assert!(ok, "{text}");
    // A folder that cannot be made (a file is in the way; root ignores permission bits).
    let file = root.join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let (ok, text) = output(&mut train(&scene, &file.join("run"), 10));
    assert!(
        !ok && text.contains("a-file") && !text.contains("coarse stage"),
        "{text}"
    );
    // A disk too small for the checkpoints: a model whose checkpoints need petabytes.
    let out = root.join("huge");
    let (ok, text) =
        output(train(&scene, &out, 10).args(["--set", "fine.radiance_voxels=100000000000000"]));
    assert!(
        !ok && text.contains("MiB free") && text.contains("need about"),
        "{text}"
    );
    assert!(!out.join("log.jsonl").exists(), "training started");
    // A run larger than the device memory it may use: refused with both figures, untrained.
    let out = root.join("small-device");
    let (ok, text) = output(train(&scene, &out, 10).args(["--gpu-memory", "8"]));
    assert!(
        !ok && text.contains("MiB of device memory") && text.contains("(--gpu-memory) is 8 MiB"),
        "{text}"
    );
    assert!(
        std::fs::read_to_string(out.join("log.jsonl")).map_or(true, |l| l.trim().is_empty()),
        "training started"
    );
    // Room for the parameters but not for every candidate sample: the batches are split
    // finer, with a warning, and the run's tensors stay within the limit.
    let out = root.join("tight-device");
    // (This run needs 345 MiB with its smallest batches, 422 MiB with every candidate sample.)
    let (ok, text) = output(train(&scene, &out, 10).args(["--gpu-memory", "400"]));
    assert!(ok && text.contains("a batch holds at most"), "{text}");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert!(m["peak_gpu_mib"].as_f64().unwrap() <= 400.0, "{m}");
    std::fs::remove_dir_all(&root).ok();
}

/// A preset's downscale that would leave a few pixels of a small scene is refused before
/// anything runs, naming the downscale, the preset and the flag that fits; a small size that
/// can still train is warned of.
#[test]
fn a_training_size_that_makes_no_sense_is_refused_naming_the_downscale_and_the_flag() {
    let root = std::env::temp_dir().join(format!("ndvg-faults-size-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let scene = root.join("scene");
    let (ok, text) = output(
        Command::new(bin())
            .args(["synth", "--out"])
            .arg(&scene)
            .args(["--kind", "static", "--size", "32", "--frames", "10"]),
    );
    assert!(ok, "{text}");
    let out = root.join("run");
    let (ok, text) = output(
        Command::new(bin())
            .args(["train", "--preset", "tiny", "--data"])
            .arg(&scene)
            .arg("--out")
            .arg(&out),
    );
    assert!(
        !ok && text.contains("downscale 8")
            && text.contains("'tiny'")
            && text.contains("4x4")
            && text.contains("--downscale 1 trains at 32x32"),
        "{text}"
    );
    assert!(
        !out.join("config.json").exists() && !text.contains("motion:"),
        "refused before the effects or the run: {text}"
    );
    std::fs::remove_dir_all(&root).ok();
}

/// A Nerfies/HyperNeRF capture of four 32x32 images with a distorted lens.
fn write_capture(root: &Path) {
    for d in ["camera", "rgb/1x"] {
        std::fs::create_dir_all(root.join(d)).expect("folders");
    }
    let ids: Vec<String> = (0..4).map(|i| format!("{i:06}")).collect();
    let write = |name: &str, v: serde_json::Value| {
        std::fs::write(root.join(name), v.to_string()).expect("writes")
    };
    write(
        "dataset.json",
        serde_json::json!({ "ids": ids, "train_ids": ids[..3], "val_ids": [&ids[3]] }),
    );
    write(
        "metadata.json",
        serde_json::Value::Object(
            ids.iter()
                .enumerate()
                .map(|(k, id)| {
                    (
                        id.clone(),
                        serde_json::json!({ "time_id": k, "camera_id": 0, "appearance_id": k }),
                    )
                })
                .collect(),
        ),
    );
    write(
        "scene.json",
        serde_json::json!({ "center": [0.0, 0.0, 0.0], "scale": 0.5, "near": 0.1, "far": 2.0 }),
    );
    for (k, id) in ids.iter().enumerate() {
        let camera = serde_json::json!({
            "orientation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "position": [0.1 * k as f64, 0.0, -2.0],
            "focal_length": 40.0, "principal_point": [16.3, 15.8], "skew": 0.0, "pixel_aspect_ratio": 1.0,
            "radial_distortion": [0.05, -0.02, 0.0], "tangential_distortion": [0.001, 0.0], "image_size": [32, 32]
        });
        write(&format!("camera/{id}.json"), camera);
        image::RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(8 * x) as u8, (8 * y) as u8, 128])
        })
        .save(root.join(format!("rgb/1x/{id}.png")))
        .expect("png");
    }
}

#[test]
fn a_capture_is_told_by_its_files_inspected_trained_and_rendered() {
    let root = std::env::temp_dir().join(format!("ndvg-capture-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let capture = root.join("capture");
    write_capture(&capture);
    let (ok, text) = output(
        Command::new(bin())
            .args(["inspect", "--downscale", "1", "--data"])
            .arg(&capture),
    );
    assert!(ok, "{text}");
    for expected in [
        "format       Nerfies/HyperNeRF capture",
        "4 (3 train, 1 test",
        "lens {\"model\":\"radial_tangential\"",
        "camera-frustum box",
    ] {
        assert!(text.contains(expected), "'{expected}' not in:\n{text}");
    }
    let run = root.join("run");
    let (ok, text) = output(train(&capture, &run, 10).stdin(Stdio::null()));
    assert!(
        ok && text.contains("no silhouettes to measure motion with (images without alpha"),
        "{text}"
    );
    let (ok, text) = output(
        Command::new(bin())
            .args(["render", "--camera", "training", "--frames", "2", "--ckpt"])
            .arg(run.join("fine.safetensors"))
            .arg("--out")
            .arg(root.join("path")),
    );
    assert!(ok && root.join("path/rgb_001.png").is_file(), "{text}");
    let (ok, text) = output(
        Command::new(bin())
            .args(["eval", "--ckpt"])
            .arg(run.join("fine.safetensors"))
            .arg("--data")
            .arg(&capture)
            .arg("--out")
            .arg(root.join("eval")),
    );
    assert!(
        ok && text.contains("test split: PSNR") && text.contains("no silhouettes (opaque images)"),
        "{text}"
    );
    // A defect names the file and the field.
    let camera = capture.join("camera/000002.json");
    let mut c: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&camera).expect("reads")).expect("json");
    c.as_object_mut().expect("object").remove("focal_length");
    std::fs::write(&camera, c.to_string()).expect("writes");
    let (ok, text) = output(
        Command::new(bin())
            .args(["inspect", "--downscale", "1", "--data"])
            .arg(&capture),
    );
    assert!(
        !ok && text.contains("000002.json")
            && text.contains("focal_length")
            && !text.contains("panicked"),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
