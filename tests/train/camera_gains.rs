//! Per-camera gains (`add_cam`) on a synthetic capture whose second camera sees the scene
//! darker: the gains find the ratio, the view-dependence measure looks through them, and the
//! test views score better through them.

use ndvg_core::data::synth::{write_scene, SynthFormat, SynthKind, SynthOptions};
use ndvg_core::data::{load_scene, LoadOptions};
use ndvg_core::render::Renderer;
use ndvg_core::train::effects::measure_view_dependence;
use ndvg_core::train::Stage;
use ndvg_tests::ctx;

const DARKER: f32 = 0.7;

#[test]
fn per_camera_gains_find_the_second_cameras_exposure() {
    let _turn = super::one_run_at_a_time();
    let ctx = ctx();
    let dir = super::out_dir("camera-gains-capture");
    let opts = SynthOptions {
        format: SynthFormat::Hypernerf,
        camera_gain: DARKER,
        ..super::synthetic::ci_synth(SynthKind::Moving)
    };
    write_scene(&dir, &opts).expect("synthetic capture");
    let scene = load_scene(&dir, &LoadOptions { downscale: 1 }).expect("loads");
    let mut cfg = super::config().coarse;
    cfg.images_min = 40;
    cfg.iters = 150;
    cfg.add_cam = true;
    let mut stage = Stage::new(ctx, &scene, &cfg, 5, &Default::default()).expect("stage");
    for step in 0..cfg.iters {
        stage.step(step % 10 == 9).expect("a step");
    }
    // The view-dependence measure sees each frame as its camera does: the exposure of the
    // darker camera is not view-dependent colour.
    let mut view = stage.render_model();
    view.geometry.sampling.jitter_seed = None;
    let excess = |view: &ndvg_core::render::RenderModel| {
        measure_view_dependence(ctx, view, &scene.train, None)
            .expect("measures")
            .expect("evidence")
            .excess
    };
    let (through_gains, plain) = (
        excess(&view),
        excess(&ndvg_core::render::RenderModel {
            camera_gains: None,
            ..view
        }),
    );
    println!("view-dependence excess: {through_gains:.3} through the gains, {plain:.3} without");
    assert!(through_gains < plain, "{through_gains} against {plain}");
    let trained = stage.snapshot("coarse").expect("snapshot");
    let gains = trained.camera_gains.clone().expect("two cameras: gains");
    assert_eq!(gains.ids, vec![0, 1]);
    let (a, b) = (gains.gain(0).unwrap(), gains.gain(1).unwrap());
    println!("gains: camera 0 {a:?}, camera 1 {b:?}");
    for c in 0..3 {
        let ratio = b[c] / a[c];
        assert!(
            (ratio - DARKER).abs() < 0.08,
            "channel {c}: camera 1 / camera 0 = {ratio}, the capture's {DARKER}"
        );
        assert!(
            (a[c] * b[c] - 1.0).abs() < 1e-3,
            "geometric mean 1: {a:?} {b:?}"
        );
    }
    // Scored through the gains, camera 1's test views match better than without them.
    let mut renderer = Renderer::new(ctx).expect("renderer");
    let (mut with, mut without) = (0.0, 0.0);
    let darker: Vec<_> = scene
        .test
        .frames
        .iter()
        .filter(|f| f.camera_id == 1)
        .collect();
    assert!(!darker.is_empty(), "a test view from camera 1");
    for f in &darker {
        with += renderer.score_view(ctx, &trained.view(), f).unwrap().psnr;
        let plain = ndvg_core::render::RenderModel {
            camera_gains: None,
            ..trained.view()
        };
        without += renderer.score_view(ctx, &plain, f).unwrap().psnr;
    }
    let n = darker.len() as f64;
    println!(
        "camera 1's test views: {:.2} dB with its gain, {:.2} without",
        with / n,
        without / n
    );
    assert!(
        with > without + 1.0,
        "{with} against {without} over {n} views"
    );

    // One camera: no gains, said.
    let one = super::scene();
    let mut stage = Stage::new(ctx, &one, &cfg, 5, &Default::default()).expect("stage");
    let notices = stage.take_notices();
    assert!(
        notices.iter().any(|n| n.contains("one camera")),
        "{notices:?}"
    );
    stage.step(true).expect("trains without gains");
    let _ = std::fs::remove_dir_all(&dir);
}
