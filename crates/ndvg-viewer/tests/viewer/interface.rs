//! The real interface (the app's logic and drawing passes) with no window, through
//! egui_kittest: errors shown and survived, the layout beside long effect lines, and the
//! start camera.

use super::*;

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
