//! The viewer without a display: its state and render thread on the version-1 fixture
//! checkpoint (a short coarse stage of bouncingballs at 50x50), on one device.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

mod interface;

use ndvg_core::checkpoint::Checkpoint;
use ndvg_core::gpu::GpuOptions;
use ndvg_core::render::{RenderOptions, Renderer, TimeMaskSettings, TrainedModel};
use ndvg_core::GpuContext;
use ndvg_viewer::state::{Snapped, SweepKind};
use ndvg_viewer::worker::{Frame, SessionInfo, SweepRequest};
use ndvg_viewer::{OpenRequest, RenderRequest, RenderWorker, ViewerState, WorkerEvent};

fn ctx() -> Arc<GpuContext> {
    static CTX: OnceLock<Arc<GpuContext>> = OnceLock::new();
    CTX.get_or_init(|| {
        Arc::new(
            GpuContext::new(GpuOptions::default())
                .expect("tests need a GPU adapter (lavapipe works: see README)"),
        )
    })
    .clone()
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn fixture() -> PathBuf {
    root().join("tests/checkpoint/fixtures/coarse-v1.safetensors")
}

fn scene_dir() -> PathBuf {
    root().join("../shared/data/dnerf/bouncingballs")
}

const WAIT: Duration = Duration::from_secs(600);

fn open(worker: &RenderWorker, path: PathBuf) -> Result<SessionInfo, String> {
    worker.open(OpenRequest {
        path,
        data: Some(scene_dir()),
    });
    match worker.next_event(WAIT) {
        Some(WorkerEvent::Opened(info)) => Ok(*info),
        Some(WorkerEvent::Error(e)) => Err(e),
        Some(WorkerEvent::Frame(_))
        | Some(WorkerEvent::Exported { .. })
        | Some(WorkerEvent::MeshExported { .. }) => panic!("an answer to something not asked"),
        None => panic!("the render thread did not answer"),
    }
}

/// Renders `req` and returns its frames (a preview first where asked).
fn frames(worker: &RenderWorker, req: RenderRequest) -> Vec<Frame> {
    worker.render(req);
    let mut out = Vec::new();
    loop {
        match worker.next_event(WAIT) {
            Some(WorkerEvent::Frame(f)) => {
                let last = !f.preview;
                out.push(*f);
                if last {
                    return out;
                }
            }
            Some(WorkerEvent::Error(e)) => panic!("render failed: {e}"),
            Some(WorkerEvent::Opened(_))
            | Some(WorkerEvent::Exported { .. })
            | Some(WorkerEvent::MeshExported { .. }) => panic!("unexpected answer"),
            None => panic!("no frame"),
        }
    }
}

fn state_at_test_camera(info: &SessionInfo, k: usize) -> ViewerState {
    let (camera, _) = info.initial_camera();
    let mut s = ViewerState::new(&camera, info.training_times());
    let c = info
        .cameras
        .iter()
        .find(|c| c.split == ndvg_core::data::SplitKind::Test && c.index == k)
        .expect("test camera");
    s.snap(Snapped {
        split: c.split,
        index: c.index,
        camera: c.camera,
        time: c.time,
    });
    s
}

/// What `ndvg-train render` makes of `req`: the checkpoint at `model` over the scene in
/// `data` (at `downscale`), rendered by the library's Renderer with the default time masks.
fn library_render(
    model: &std::path::Path,
    data: &std::path::Path,
    downscale: u32,
    req: &RenderRequest,
) -> Vec<f32> {
    let ctx = ctx();
    let scene = ndvg_core::data::load_scene(data, &ndvg_core::data::LoadOptions { downscale })
        .expect("the scene loads");
    let mut model = TrainedModel::from_checkpoint(
        &ctx,
        &Checkpoint::load(model).expect("the checkpoint loads"),
        Some((scene.near, scene.far)),
    )
    .expect("the model");
    model
        .build_time_masks(&ctx, &TimeMaskSettings::default())
        .expect("time masks");
    Renderer::new(&ctx)
        .expect("a renderer")
        .render(
            &ctx,
            &model.view(),
            &req.camera,
            &RenderOptions::at(req.time),
        )
        .expect("a render")
        .rgb
}

/// The largest |a - b|; NaN where either holds a NaN, so a check on it fails.
fn max_difference(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, |m: f32, d| {
            if m.is_nan() || d.is_nan() {
                f32::NAN
            } else {
                m.max(d)
            }
        })
}

/// The fixture with a deformation that moves everything along x in proportion to time
/// (dx = (0.6 t, 0, 0), no occlusion): the short coarse stage it comes from learned almost
/// no motion. The deformation MLP passes its input's raw t column (encoded column 77, after
/// PE(features) and PE(x)) through one ReLU unit per layer.
fn moving_fixture(dir: &std::path::Path) -> PathBuf {
    use ndvg_core::kernels::mlp::MlpShape;
    let mut ckpt = Checkpoint::load(&fixture()).unwrap();
    let shape = MlpShape::DEFORMATION;
    let mut p = vec![0.0f32; shape.n_params()];
    // Row 0 of each layer's W (row-major, out x in) takes t through; the last layer's row 0
    // is dx along x, and its bias makes the occlusion weight 1.
    for (l, (w, b)) in shape.offsets().into_iter().enumerate() {
        let last = l + 1 == shape.n_layers;
        p[w + if l == 0 { 77 } else { 0 }] = if last { 0.6 } else { 1.0 };
        if last {
            p[b + 3] = 30.0;
        }
    }
    let t = ckpt
        .tensors
        .iter_mut()
        .find(|t| t.name == "deform_mlp")
        .expect("the deformation MLP");
    t.data = p;
    let path = dir.join("moving.safetensors");
    ckpt.save(&path).unwrap();
    path
}

#[test]
fn the_time_slider_moves_the_scene_but_not_the_canonical_space() {
    let worker = RenderWorker::spawn(ctx(), || {});
    let dir = std::env::temp_dir().join(format!("ndvg-viewer-moving-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let info = open(&worker, moving_fixture(&dir)).expect("the moving fixture opens");
    assert!(
        !info.cameras.is_empty() && info.training_times().len() > 10,
        "the scene's cameras and times"
    );
    let mut s = state_at_test_camera(&info, 0);
    let mut at = |t: f32, canonical: bool| {
        s.set_time(t);
        s.canonical = canonical;
        frames(&worker, s.request(true)).pop().unwrap().view
    };
    let (a, b) = (at(0.1, false), at(0.9, false));
    let moved = max_difference(&a.rgb, &b.rgb);
    let (ca, cb) = (at(0.1, true), at(0.9, true));
    let canonical = max_difference(&ca.rgb, &cb.rgb);
    println!("largest pixel change from t = 0.1 to 0.9: {moved:.3} (canonical space: {canonical})");
    assert!(
        moved > 0.05,
        "the balls move between the two times: {moved}"
    );
    assert_eq!(
        canonical, 0.0,
        "the canonical space does not depend on time"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_viewer_shows_what_the_library_renders_with_a_preview_first() {
    let worker = RenderWorker::spawn(ctx(), || {});
    let info = open(&worker, fixture()).expect("the fixture opens");
    let mut s = state_at_test_camera(&info, 3);
    let req = s.request(false);
    let got = frames(&worker, req);
    assert_eq!(got.len(), 2, "a preview, then the refined frame");
    assert!(
        got[0].preview && got[0].view.width < got[1].view.width,
        "the preview is smaller"
    );
    let refined = &got[1];
    assert_eq!(
        (refined.view.width, refined.view.height),
        (req.camera.width, req.camera.height)
    );
    let (_, psnr) = refined
        .ground_truth
        .as_ref()
        .expect("a dataset camera at its frame's time is compared with its image");
    println!("test:3 at t = {}: PSNR {psnr:.2} dB against the dataset; preview {:.0} ms, refined {:.0} ms", req.time, 1e3 * got[0].render_s, 1e3 * refined.render_s);
    assert!(*psnr > 15.0, "{psnr}");
    assert_eq!(
        library_render(&fixture(), &scene_dir(), 16, &req),
        refined.view.rgb,
        "the viewer's frame is the library's render"
    );
    // Moving the camera drops the comparison; a newer request replaces an older one.
    s.unsnap();
    s.orbit.orbit(0.3, 0.1);
    let moved = frames(&worker, s.request(true));
    assert!(moved[0].ground_truth.is_none());
}

#[test]
fn a_bad_or_newer_checkpoint_is_an_error_the_viewer_survives() {
    let worker = RenderWorker::spawn(ctx(), || {});
    let dir = std::env::temp_dir().join(format!("ndvg-viewer-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"not a checkpoint at all").unwrap();
    let e = open(&worker, garbage.clone()).expect_err("garbage");
    assert!(
        e.contains("garbage.safetensors"),
        "the error names the file: {e}"
    );
    let newer = dir.join("newer.safetensors");
    let bytes = std::fs::read(fixture()).unwrap();
    let at = bytes
        .windows(13)
        .position(|w| w == b"\"version\":\"1\"")
        .expect("the fixture's version");
    let mut patched = bytes.clone();
    patched[at..at + 13].copy_from_slice(b"\"version\":\"9\"");
    std::fs::write(&newer, patched).unwrap();
    let e = open(&worker, newer).expect_err("a newer format");
    assert!(e.contains("version 9"), "the error names the version: {e}");
    let e = open(&worker, dir.clone()).expect_err("a folder without checkpoints");
    assert!(e.contains("holds no checkpoint"), "{e}");
    // The same render thread still opens and renders a good one.
    let info = open(&worker, fixture()).expect("the fixture opens after the failures");
    let f = frames(&worker, state_at_test_camera(&info, 0).request(true));
    assert_eq!(f.len(), 1);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_time_sweep_writes_its_frames() {
    let worker = RenderWorker::spawn(ctx(), || {});
    let info = open(&worker, fixture()).expect("the fixture opens");
    let out = std::env::temp_dir().join(format!("ndvg-viewer-sweep-{}", std::process::id()));
    let state = state_at_test_camera(&info, 0);
    let camera = state.camera();
    worker.sweep(SweepRequest {
        path: state.sweep_path(SweepKind::Time, 3),
        canonical: false,
        out: out.clone(),
    });
    match worker.next_event(WAIT) {
        Some(WorkerEvent::Exported { dir, frames, .. }) => {
            assert_eq!((dir, frames), (out.clone(), 3))
        }
        Some(WorkerEvent::Error(e)) => panic!("sweep failed: {e}"),
        _ => panic!("no answer"),
    }
    for i in 0..3 {
        let img = image::open(out.join(format!("rgb_{i:03}.png")))
            .expect("a frame")
            .to_rgb8();
        assert_eq!((img.width(), img.height()), (camera.width, camera.height));
    }
    // Half a turn apart, the frames differ.
    worker.sweep(SweepRequest {
        path: state.sweep_path(SweepKind::Orbit, 4),
        canonical: false,
        out: out.clone(),
    });
    let Some(WorkerEvent::Exported {
        frames: 4, video, ..
    }) = worker.next_event(WAIT)
    else {
        panic!("no orbit sweep")
    };
    check_video(&video, 4);
    let frame = |i: usize| {
        image::open(out.join(format!("rgb_{i:03}.png")))
            .expect("an orbit frame")
            .to_rgb8()
            .into_raw()
    };
    let differing = frame(0)
        .iter()
        .zip(frame(2))
        .filter(|(a, b)| a.abs_diff(*b) > 8)
        .count();
    assert!(
        differing > 50,
        "{differing} pixels differ half a turn apart"
    );
    // A shorter sweep into the same folder: its video leaves the older frames out.
    worker.sweep(SweepRequest {
        path: state.sweep_path(SweepKind::Time, 2),
        canonical: false,
        out: out.clone(),
    });
    let Some(WorkerEvent::Exported {
        frames: 2, video, ..
    }) = worker.next_event(WAIT)
    else {
        panic!("no second sweep")
    };
    check_video(&video, 2);
    worker.sweep(SweepRequest {
        path: state.sweep_path(SweepKind::Orbit, 1),
        canonical: false,
        out: out.clone(),
    });
    assert!(
        matches!(worker.next_event(WAIT), Some(WorkerEvent::Error(e)) if e.contains("at least 2 frames"))
    );
    std::fs::remove_dir_all(&out).ok();
}

/// Where ffmpeg is installed, the sweep's MP4 holds exactly its `frames` (counted by
/// ffprobe); elsewhere the sweep says there is no ffmpeg.
fn check_video(video: &Result<PathBuf, String>, frames: usize) {
    let has_ffmpeg = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    match (video, has_ffmpeg) {
        (Ok(mp4), true) => {
            let probe = std::process::Command::new("ffprobe")
                .args([
                    "-v",
                    "error",
                    "-count_frames",
                    "-select_streams",
                    "v:0",
                    "-show_entries",
                    "stream=nb_read_frames",
                    "-of",
                    "csv=p=0",
                ])
                .arg(mp4)
                .output()
                .expect("ffprobe comes with ffmpeg");
            assert_eq!(
                String::from_utf8_lossy(&probe.stdout).trim(),
                frames.to_string(),
                "frames in {}",
                mp4.display()
            );
        }
        (Err(why), false) => assert!(why.contains("no ffmpeg"), "{why}"),
        (v, has) => panic!("video {v:?} with ffmpeg installed: {has}"),
    }
}

#[test]
fn a_mesh_export_writes_the_scene_at_its_time() {
    use ndvg_core::export::ExportSettings;
    use ndvg_viewer::worker::MeshRequest;
    let worker = RenderWorker::spawn(ctx(), || {});
    open(&worker, fixture()).expect("the fixture opens");
    let dir = std::env::temp_dir().join(format!("ndvg-viewer-mesh-{}", std::process::id()));
    let out = dir.join("scene.ply");
    let settings = ExportSettings {
        time: 0.5,
        resolution: 48,
        ..Default::default()
    };
    worker.export_mesh(MeshRequest {
        settings,
        out: out.clone(),
    });
    match worker.next_event(WAIT) {
        Some(WorkerEvent::MeshExported {
            ply,
            volume,
            vertices,
            triangles,
        }) => {
            println!("fixture mesh at t = 0.5: {vertices} vertices, {triangles} triangles");
            assert_eq!(ply, out);
            assert!(vertices > 0 && triangles > 0);
            let header = std::fs::read(&ply).unwrap();
            let text = String::from_utf8_lossy(&header[..400.min(header.len())]).into_owned();
            assert!(
                text.contains(&format!("element vertex {vertices}\n")),
                "{text}"
            );
            assert!(volume.exists() && ndvg_core::export::sidecar(&volume).exists());
        }
        Some(WorkerEvent::Error(e)) => panic!("mesh export failed: {e}"),
        _ => panic!("no answer"),
    }
    worker.export_mesh(MeshRequest {
        settings,
        out: dir.join("scene.obj"),
    });
    assert!(matches!(worker.next_event(WAIT), Some(WorkerEvent::Error(e)) if e.contains("PLY")));
    std::fs::remove_dir_all(&dir).ok();
}

/// A real capture's cameras carry lenses: the viewer opens a checkpoint over a synthetic
/// HyperNeRF capture (two distorted cameras, opaque images), snaps to a test camera with its
/// lens, and shows what the library renders through that lens beside the capture's image.
#[test]
fn a_capture_s_lens_cameras_render_in_the_viewer_as_in_the_library() {
    use ndvg_core::data::synth::{write_scene, SynthFormat, SynthKind, SynthOptions};
    let dir = std::env::temp_dir().join(format!("ndvg-viewer-capture-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let opts = SynthOptions {
        size: 24,
        train: 8,
        val: 1,
        test: 2,
        format: SynthFormat::Hypernerf,
        ..SynthOptions::new(SynthKind::Moving)
    };
    write_scene(&dir, &opts).expect("a synthetic capture");
    // The fixture's model, recorded as trained at the capture's own image size.
    let mut ckpt = Checkpoint::load(&fixture()).unwrap();
    let mut config: serde_json::Value = serde_json::from_str(&ckpt.meta["config"]).unwrap();
    config["downscale"] = serde_json::json!(1);
    ckpt.meta.insert("config".into(), config.to_string());
    let model_path = dir.join("model.safetensors");
    ckpt.save(&model_path).unwrap();
    let worker = RenderWorker::spawn(ctx(), || {});
    worker.open(OpenRequest {
        path: model_path.clone(),
        data: Some(dir.clone()),
    });
    let info = match worker.next_event(WAIT) {
        Some(WorkerEvent::Opened(info)) => *info,
        Some(WorkerEvent::Error(e)) => panic!("the capture does not open: {e}"),
        _ => panic!("no answer to the open request"),
    };
    let c = info
        .cameras
        .iter()
        .find(|c| c.split == ndvg_core::data::SplitKind::Test)
        .expect("a test camera");
    assert!(
        c.camera.lens.is_some(),
        "the capture's camera keeps its lens"
    );
    let (camera, _) = info.initial_camera();
    let mut s = ViewerState::new(&camera, info.training_times());
    s.snap(Snapped {
        split: c.split,
        index: c.index,
        camera: c.camera,
        time: c.time,
    });
    let req = s.request(false);
    assert_eq!(
        req.camera.lens, c.camera.lens,
        "the request renders through the lens"
    );
    let refined = frames(&worker, req).pop().expect("a frame");
    assert!(
        refined.ground_truth.is_some(),
        "compared with the capture's image"
    );
    assert_eq!(
        library_render(&model_path, &dir, 1, &req),
        refined.view.rgb,
        "the viewer's frame is the library's render through the lens"
    );
    std::fs::remove_dir_all(&dir).ok();
}
