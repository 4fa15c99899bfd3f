//! The background-points loss (`use_bg_points`) on a synthetic capture: the floor's points
//! keep still where the term trains, and a scene without points says the term is off.

use ndvg_core::data::synth::{write_scene, SynthFormat, SynthKind, SynthOptions};
use ndvg_core::data::{load_scene, LoadOptions, Scene};
use ndvg_core::reference::grid::GridShape;
use ndvg_core::reference::model::{deformation_output, ModelParams};
use ndvg_core::train::Stage;
use ndvg_tests::{ctx, f64s};

/// The mean |dx| (over points and axes) the stage's deformation gives the scene's first 256
/// background points, each at the time of a training image, by the f64 twin.
fn background_motion(stage: &Stage, scene: &Scene) -> f64 {
    let ctx = ctx();
    let model = stage.snapshot("coarse").expect("snapshot").model;
    let d = model.deformation.as_ref().expect("a deformation module");
    let shape = |channels: u32, res: [u32; 3]| GridShape {
        channels: channels as usize,
        res: res.map(|v| v as usize),
        xyz_min: model.bounds.min.to_array().map(f64::from),
        xyz_max: model.bounds.max.to_array().map(f64::from),
    };
    let params = ModelParams {
        motion: true,
        occlusion: d.occlusion,
        deform_shape: shape(d.grid.channels, d.grid.res),
        radiance_shape: shape(1, model.density.res),
        deform_grid: f64s(&d.grid.read(ctx).expect("grid")),
        deform_mlp: f64s(&d.mlp.read_f32(ctx).expect("MLP")),
        density: Vec::new(),
        color: Vec::new(),
        color_mlp: None,
        canonical_mask: None,
    };
    let points: Vec<f64> = scene
        .background_points
        .iter()
        .take(256)
        .flat_map(|p| p.to_array().map(f64::from))
        .collect();
    let frames = &scene.train.frames;
    let times: Vec<f64> = (0..points.len() / 3)
        .map(|i| frames[(7 * i) % frames.len()].time as f64)
        .collect();
    let out = deformation_output(&params, &points, &times);
    out.chunks_exact(4)
        .map(|r| r[0].abs() + r[1].abs() + r[2].abs())
        .sum::<f64>()
        / (3.0 * times.len() as f64)
}

/// Trained with the term, the floor moves less than trained without it (same seed, same
/// rays), and the term's value is logged; on a scene without points the stage says the term
/// is off and trains on.
#[test]
fn the_background_points_loss_keeps_the_floor_still() {
    let _turn = super::one_run_at_a_time();
    let ctx = ctx();
    let dir = super::out_dir("bg-points-capture");
    let opts = SynthOptions {
        format: SynthFormat::Hypernerf,
        ..super::synthetic::ci_synth(SynthKind::Moving)
    };
    write_scene(&dir, &opts).expect("synthetic capture");
    let scene = load_scene(&dir, &LoadOptions { downscale: 1 }).expect("loads");
    assert!(
        scene.background_points.len() >= 256,
        "the capture has points.npy"
    );
    let mut cfg = super::config().coarse;
    cfg.images_min = 40;
    // A weight at which the term shows within a short run (the floor barely moves in 80
    // steps, so at the reference's 1 the difference is within noise).
    cfg.weights.bg_points = 100.0;
    let mut motion = Vec::new();
    for on in [false, true] {
        cfg.use_bg_points = on;
        let mut stage = Stage::new(ctx, &scene, &cfg, 5, &Default::default()).expect("stage");
        let mut term = Vec::new();
        // The floor's motion over the last half of the run: L1 gradients under Adam keep the
        // offsets oscillating about their trend, so one snapshot is not a measure.
        let mut late = Vec::new();
        for step in 0..80 {
            if let Some(s) = stage.step(step % 10 == 9).expect("a step") {
                term.push(s.bg_points);
            }
            if step >= 40 && step % 4 == 3 {
                late.push(background_motion(&stage, &scene));
            }
        }
        if on {
            assert!(
                term.iter().all(|v| v.is_finite()) && term.iter().any(|&v| v > 0.0),
                "the term is logged: {term:?}"
            );
        } else {
            assert!(term.iter().all(|&v| v == 0.0), "off: {term:?}");
        }
        motion.push(late.iter().sum::<f64>() / late.len() as f64);
    }
    println!(
        "floor motion over steps 40-80: {:.2e} without the term, {:.2e} with it",
        motion[0], motion[1]
    );
    assert!(
        motion[0] > 1e-5,
        "the floor moved without the term: {motion:?}"
    );
    assert!(
        motion[1] < 0.8 * motion[0],
        "the term cuts the floor's motion by a fifth at least: {motion:?}"
    );

    let no_points = super::scene();
    cfg.use_bg_points = true;
    let mut stage = Stage::new(ctx, &no_points, &cfg, 5, &Default::default()).expect("stage");
    let notices = stage.take_notices();
    assert!(
        notices.iter().any(|n| n.contains("no background points")),
        "{notices:?}"
    );
    stage.step(false).expect("trains without the term");
    let _ = std::fs::remove_dir_all(&dir);
}
