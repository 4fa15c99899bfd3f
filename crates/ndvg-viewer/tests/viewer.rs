//! The viewer without a display: its state and render thread on the version-1 fixture
//! checkpoint (a short coarse stage of bouncingballs at 50x50), on one device.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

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
    // `ndvg-train render` renders with the library's Renderer and the default time masks.
    let ctx = ctx();
    let scene = ndvg_core::data::load_dnerf(
        &scene_dir(),
        &ndvg_core::data::LoadOptions { downscale: 16 },
    )
    .unwrap();
    let mut model = TrainedModel::from_checkpoint(
        &ctx,
        &Checkpoint::load(&fixture()).unwrap(),
        Some((scene.near, scene.far)),
    )
    .unwrap();
    model
        .build_time_masks(&ctx, &TimeMaskSettings::default())
        .unwrap();
    let direct = Renderer::new(&ctx)
        .unwrap()
        .render(
            &ctx,
            &model.view(),
            &req.camera,
            &RenderOptions::at(req.time),
        )
        .unwrap();
    assert_eq!(
        direct.rgb, refined.view.rgb,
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

/// A file dropped on the window, as an integration hands it to egui.
#[derive(Debug)]
struct Dropped(PathBuf);

impl eframe::egui::DroppedFile for Dropped {
    fn path(&self) -> &std::path::Path {
        &self.0
    }

    fn bytes(&self) -> Result<Vec<u8>, String> {
        std::fs::read(&self.0).map_err(|e| e.to_string())
    }
}

/// Steps the interface until a label containing `text` is on screen (or fails after `WAIT`).
fn wait_for_label(harness: &mut egui_kittest::Harness<'_, ndvg_viewer::ViewerApp>, text: &str) {
    use egui_kittest::kittest::Queryable;
    let deadline = std::time::Instant::now() + WAIT;
    loop {
        harness.step();
        if harness.query_by_label_contains(text).is_some() {
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no label with '{text}'; errors: {:?}",
            harness.state().errors()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn the_interface_shows_a_bad_or_newer_checkpoint_as_an_error_and_opens_the_next() {
    use egui_kittest::kittest::Queryable;
    let dir = std::env::temp_dir().join(format!("ndvg-viewer-ui-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let newer = dir.join("newer.safetensors");
    let bytes = std::fs::read(fixture()).unwrap();
    let at = bytes
        .windows(13)
        .position(|w| w == b"\"version\":\"1\"")
        .expect("the fixture's version");
    let mut patched = bytes;
    patched[at..at + 13].copy_from_slice(b"\"version\":\"9\"");
    std::fs::write(&newer, patched).unwrap();
    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"not a checkpoint").unwrap();

    // The real interface (the app's own logic and drawing passes), with no window.
    let app = ndvg_viewer::ViewerApp::new(
        RenderWorker::spawn(ctx(), || {}),
        OpenRequest {
            path: newer,
            data: Some(scene_dir()),
        },
        Default::default(),
    );
    let mut harness = egui_kittest::Harness::builder()
        .with_size([1100.0, 800.0])
        .build_ui_state(
            |ui, app: &mut ndvg_viewer::ViewerApp| {
                app.logic_pass(ui.ctx());
                app.draw(ui);
            },
            app,
        );
    wait_for_label(&mut harness, "version 9");
    // A file dropped on the window opens next: garbage is an error too, named by file.
    let drop = |harness: &mut egui_kittest::Harness<'_, ndvg_viewer::ViewerApp>, path: PathBuf| {
        harness
            .input_mut()
            .dropped_files
            .push(Arc::new(Dropped(path)));
    };
    drop(&mut harness, garbage);
    wait_for_label(&mut harness, "garbage.safetensors: ");
    // Dismissed, then the fixture: the interface shows its stage and the errors are gone.
    harness.get_by_label("dismiss").click();
    // One pass takes the click, the next draws without the errors.
    harness.run_steps(2);
    assert!(harness.query_by_label_contains("version 9").is_none());
    drop(&mut harness, fixture());
    wait_for_label(&mut harness, "coarse @ iteration");
    assert!(
        harness.state().errors().is_empty(),
        "{:?}",
        harness.state().errors()
    );
    // The in-window browser starts in the open file's folder and opens what is clicked.
    harness.get_by_label("Browse...").click();
    wait_for_label(&mut harness, "Open a checkpoint or run folder");
    harness
        .get_by_role_and_label(
            eframe::egui::accesskit::Role::Button,
            "coarse-v1.safetensors",
        )
        .click();
    harness.run_steps(2);
    assert!(
        harness
            .query_by_label_contains("Open a checkpoint or run folder")
            .is_none(),
        "the browser closes on a choice"
    );
    wait_for_label(&mut harness, "coarse @ iteration");
    assert!(
        harness.state().errors().is_empty(),
        "{:?}",
        harness.state().errors()
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The fixture with every effect decided as a real run decides them (the silhouettes of
/// bouncingballs, and a view-dependence measure), so the side panel holds the longest lines
/// a run gives it.
fn fixture_with_effect_lines(dir: &std::path::Path) -> PathBuf {
    use ndvg_core::train::effects::{EffectSettings, ViewEvidence};
    let scene = ndvg_core::data::load_dnerf(
        &scene_dir(),
        &ndvg_core::data::LoadOptions { downscale: 16 },
    )
    .expect("bouncingballs");
    let mut effects = EffectSettings::default();
    effects.resolve(&scene);
    let evidence = ViewEvidence {
        frames: 64,
        observations: 9000,
        near_pairs: 3818,
        near_difference: 0.05,
        near_large: 0.196,
        far_pairs: 9971,
        far_difference: 0.09,
        far_large: 0.291,
        excess: 0.095,
        excess_halves: [0.09, 0.1],
        motion_error: Some(0.04),
    };
    effects.decide_view_dependence(Some(&evidence));
    let mut ckpt = Checkpoint::load(&fixture()).unwrap();
    let mut cfg: ndvg_core::train::TrainConfig = ckpt.meta_json("config").unwrap();
    cfg.effects = effects;
    ckpt.meta
        .insert("config".into(), serde_json::to_string(&cfg).unwrap());
    let path = dir.join("with-effects.safetensors");
    ckpt.save(&path).unwrap();
    path
}

/// At 1280x800, with every effect's decision line in the side panel, the panel keeps its
/// width (long lines are elided, in full on hover) and the views get at least half of the
/// window.
#[test]
fn the_views_get_at_least_half_the_window_beside_the_effects_rows() {
    let dir = std::env::temp_dir().join(format!("ndvg-viewer-layout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = fixture_with_effect_lines(&dir);
    let lines: Vec<String> = ndvg_core::checkpoint::Checkpoint::load(&path)
        .unwrap()
        .meta_json::<ndvg_core::train::TrainConfig>("config")
        .unwrap()
        .effects
        .decisions;
    let longest = lines.iter().map(String::len).max().unwrap_or(0);
    assert!(
        longest > 150,
        "the lines are as long as a run's: {lines:#?}"
    );
    let app = ndvg_viewer::ViewerApp::new(
        RenderWorker::spawn(ctx(), || {}),
        OpenRequest {
            path,
            data: Some(scene_dir()),
        },
        Default::default(),
    );
    let (width, height) = (1280.0, 800.0);
    let mut harness = egui_kittest::Harness::builder()
        .with_size([width, height])
        .build_ui_state(
            |ui, app: &mut ndvg_viewer::ViewerApp| {
                app.logic_pass(ui.ctx());
                app.draw(ui);
            },
            app,
        );
    wait_for_label(&mut harness, "coarse @ iteration");
    let deadline = std::time::Instant::now() + WAIT;
    while harness.state().views_rect().is_none() {
        assert!(
            std::time::Instant::now() < deadline,
            "no view drawn; errors: {:?}",
            harness.state().errors()
        );
        harness.step();
        std::thread::sleep(Duration::from_millis(20));
    }
    harness.run_steps(3);
    let views = harness.state().views_rect().expect("views");
    println!("views at {views:?} in a {width}x{height} window; longest decision line {longest} characters");
    assert!(
        views.width() >= 0.5 * width,
        "the views are {} of {width} points wide",
        views.width()
    );
    // The panel stays at its opening width: the long lines did not widen it.
    let panel_end = ndvg_viewer::app::SIDE_PANEL_WIDTH + 24.0;
    assert!(
        views.left() <= panel_end,
        "the side panel ends at {}, past {panel_end}",
        views.left()
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `--camera test:K` names its camera in the selector; with `--size` at another size the
/// free camera starts from its pose at that size, at its own size it stays snapped.
#[test]
fn the_start_camera_is_kept_with_or_without_a_size() {
    use ndvg_core::data::SplitKind;
    let open_with = |size: Option<(u32, u32)>| {
        let app = ndvg_viewer::ViewerApp::new(
            RenderWorker::spawn(ctx(), || {}),
            OpenRequest {
                path: fixture(),
                data: Some(scene_dir()),
            },
            ndvg_viewer::app::Startup {
                camera: Some((SplitKind::Test, 1)),
                size,
                ..Default::default()
            },
        );
        let mut harness = egui_kittest::Harness::builder()
            .with_size([1280.0, 800.0])
            .build_ui_state(
                |ui, app: &mut ndvg_viewer::ViewerApp| {
                    app.logic_pass(ui.ctx());
                    app.draw(ui);
                },
                app,
            );
        wait_for_label(&mut harness, "coarse @ iteration");
        let app = harness.state();
        assert_eq!(app.camera_selector(), (SplitKind::Test, 1));
        let state = app.view_state().expect("opened").clone();
        (state.snapped.is_some(), state.camera())
    };
    let (snapped, own) = open_with(None);
    assert!(snapped, "--camera alone snaps to the camera");
    let (snapped, same) = open_with(Some((own.width, own.height)));
    assert!(snapped, "--size at the camera's own size keeps it snapped");
    assert_eq!(same, own);
    let (snapped, free) = open_with(Some((64, 48)));
    assert!(!snapped, "--size at another size frees the camera");
    assert_eq!((free.width, free.height), (64, 48));
    assert!(
        free.origin.distance(own.origin) < 1e-3,
        "the free camera starts at the dataset camera's pose: {:?} against {:?}",
        free.origin,
        own.origin
    );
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
    let ctx = ctx();
    let scene = ndvg_core::data::load_scene(&dir, &ndvg_core::data::LoadOptions { downscale: 1 })
        .expect("loads");
    let mut model = TrainedModel::from_checkpoint(
        &ctx,
        &Checkpoint::load(&model_path).unwrap(),
        Some((scene.near, scene.far)),
    )
    .unwrap();
    model
        .build_time_masks(&ctx, &TimeMaskSettings::default())
        .unwrap();
    let direct = Renderer::new(&ctx)
        .unwrap()
        .render(
            &ctx,
            &model.view(),
            &req.camera,
            &RenderOptions::at(req.time),
        )
        .unwrap();
    assert_eq!(
        direct.rgb, refined.view.rgb,
        "the viewer's frame is the library's render through the lens"
    );
    std::fs::remove_dir_all(&dir).ok();
}
