//! Training on a real scene through the library's training process, shortened to CI size:
//! coarse and fine stages, held-out test PSNR, pausing, and stopping mid-stage then
//! resuming from the checkpoint it leaves (which must end where the uninterrupted run ends),
//! and a live view: snapshots of the model rendered on another thread while it trains.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndvg_core::checkpoint::Checkpoint;
use ndvg_core::data::{load_dnerf, load_scene, LoadOptions, Scene, SceneFormat, SplitKind};
use ndvg_core::render::{RenderOptions, Renderer, TrainedModel};
use ndvg_core::train::process::{
    run_training, Control, Outcome, RunOptions, StageKind, TrainEvent,
};
use ndvg_core::train::TrainConfig;
use ndvg_core::NdvgError;
use ndvg_tests::ctx;

mod background_points;
mod camera_gains;
mod synthetic;
mod view_counts;

/// Test PSNR the shortened run must clear on the first four test views of bouncingballs
/// at 50x50. Measured on lavapipe: 18.0 dB (views 17.2 / 17.7 / 18.5 / 18.7), so 16 dB
/// leaves about 2 dB for run-to-run variation (float atomics reorder between runs).
const TEST_PSNR_FLOOR: f64 = 16.0;

fn scene() -> Scene {
    load_dnerf(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/dnerf/bouncingballs"),
        &LoadOptions { downscale: 16 },
    )
    .expect("bouncingballs")
}

/// The tiny schedule at CI size: fewer steps, rays and voxels, a larger initial alpha so
/// that density grows within the shortened coarse stage (the real schedule starts at 1e-6
/// and takes ~100 steps), and two progressive-scaling steps in the fine stage.
fn config() -> TrainConfig {
    let mut cfg = TrainConfig::tiny();
    let env = |k: &str, d: u32| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    cfg.coarse.iters = env("NDVG_TEST_ITERS", 150);
    cfg.coarse.rays = 256;
    cfg.coarse.deform_voxels = 20 * 20 * 20;
    cfg.coarse.radiance_voxels = 16 * 16 * 16;
    cfg.coarse.alpha_init = 1e-4;
    cfg.fine.iters = env("NDVG_TEST_FINE_ITERS", 60);
    cfg.fine.rays = 256;
    cfg.fine.deform_voxels = 24 * 24 * 24;
    cfg.fine.radiance_voxels = 20 * 20 * 20;
    // The second scaling comes after the mid-fine save, so the resumed run must redo it.
    cfg.fine.scaling_steps = vec![10, cfg.fine.iters - 5];
    cfg.log_every = 1;
    cfg.checkpoint_every = 10;
    cfg
}

/// Every test of this binary that uses the GPU takes its turn: the profiler and the host
/// counts are the context's, which the tests of one process share, so a run measured beside
/// another would count the other's dispatches and submits too.
static ONE_RUN_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_run_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ndvg-train-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A run into a fresh folder `name` that evaluates, profiles, snapshots and scores nothing.
fn bare_options(name: &str) -> RunOptions {
    RunOptions {
        out: out_dir(name),
        data: PathBuf::from("bouncingballs"),
        eval_split: None,
        eval_limit: None,
        profile: false,
        resume: None,
        snapshot_every: 0,
        time_masks: None,
        test_every: 0,
        test_views: 0,
    }
}

/// Relative L2 distance between the deformation MLPs and densities of two checkpoints.
fn distance(a: &Path, b: &Path) -> f64 {
    let read = |p: &Path| {
        let c = Checkpoint::load(p).expect("checkpoint");
        let mut v = c.tensor_any("deform_mlp").unwrap().data.clone();
        v.extend(&c.tensor_any("density").unwrap().data);
        v
    };
    let (x, y) = (read(a), read(b));
    assert_eq!(x.len(), y.len(), "model sizes");
    let d: f64 = x
        .iter()
        .zip(&y)
        .map(|(p, q)| (*p as f64 - *q as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    d / x
        .iter()
        .map(|p| (*p as f64).powi(2))
        .sum::<f64>()
        .sqrt()
        .max(1e-12)
}

#[test]
fn training_process_lowers_the_loss_resumes_exactly_and_scores_the_test_split() {
    let _turn = one_run_at_a_time();
    let ctx = ctx();
    let scene = scene();
    let cfg = config();
    let (coarse_stop, fine_stop) = (cfg.coarse.iters - 10, cfg.fine.iters - 10);

    // The uninterrupted run; its rolling checkpoints at the two stop points are kept aside,
    // and it is paused once (from another thread) on the way.
    let out = out_dir("full");
    let control = Arc::new(Control::default());
    let opts = RunOptions {
        out: out.clone(),
        data: PathBuf::from("bouncingballs"),
        eval_split: Some(SplitKind::Test),
        eval_limit: Some(4),
        profile: true,
        resume: None,
        snapshot_every: 50,
        time_masks: None,
        test_every: 50,
        test_views: 2,
    };
    // The live view: a thread that renders the first test view of every snapshot it is sent,
    // with its own renderer, while the training thread goes on.
    let (to_viewer, snapshots) = std::sync::mpsc::channel::<Arc<TrainedModel>>();
    let frame = scene.test.frames[0].clone();
    let viewer = std::thread::spawn(move || {
        let mut renderer = Renderer::new(ctx).expect("viewer renderer");
        let mut seen = Vec::new();
        for model in snapshots {
            let view = renderer
                .render(
                    ctx,
                    &model.view(),
                    &frame.camera,
                    &RenderOptions::at(frame.time),
                )
                .expect("render a snapshot");
            seen.push((
                model.stage.clone(),
                model.step,
                ndvg_core::metrics::psnr(&view.rgb, &frame.rgb),
            ));
        }
        seen
    });
    let (mut model_loss, mut fine_loss, mut events) = (Vec::new(), Vec::new(), Vec::new());
    let mut test_points = Vec::new();
    let mut prepared = None;
    let mut step_counts = Vec::new();
    let mut warnings = Vec::new();
    let mut metrics = None;
    let kept = |stage: &str| out.join(format!("kept-{stage}.safetensors"));
    let outcome = run_training(ctx, &scene, &cfg, &opts, &control, &mut |e| {
        match &e {
            TrainEvent::Step { stage, stats, .. } => {
                if stats.step % 10 == 0 {
                    println!(
                        "{stage} {:4}  photo {:.5}  psnr {:6.2}  samples {}  kept {:.1}%  coloured {:.1}%",
                        stats.step,
                        stats.photo,
                        stats.psnr,
                        stats.samples,
                        100.0 * stats.kept_fraction,
                        100.0 * stats.color_fraction
                    );
                }
                match stage {
                    StageKind::Coarse => model_loss.push(stats.photo),
                    StageKind::Fine => fine_loss.push(stats.photo),
                }
                if *stage == StageKind::Coarse && stats.step == 20 {
                    control.set_paused(true);
                    let c = control.clone();
                    std::thread::spawn(move || {
                        std::thread::sleep(std::time::Duration::from_millis(300));
                        c.set_paused(false);
                    });
                }
            }
            TrainEvent::CheckpointWritten { path, stage, iteration } => {
                let stop = if *stage == StageKind::Coarse { coarse_stop } else { fine_stop };
                if *iteration == stop {
                    std::fs::copy(path, kept(stage.name())).expect("keep the checkpoint");
                }
            }
            TrainEvent::FinePrepared { bounds, coarse_bounds, deform_mask_occupied, canonical_mask_occupied, .. } => {
                prepared = Some((*bounds, *coarse_bounds, *deform_mask_occupied, *canonical_mask_occupied))
            }
            TrainEvent::Evaluated { metrics: m, .. } => metrics = Some(m.clone()),
            TrainEvent::Snapshot { model, .. } => to_viewer.send(model.clone()).expect("the viewer thread is listening"),
            TrainEvent::StepCounts { stage, iteration, counts } => step_counts.push((*stage, *iteration, *counts)),
            TrainEvent::TestViews { stage, iteration, wall_s, psnr, views } => test_points.push((stage.name(), *iteration, *wall_s, *psnr, *views)),
            TrainEvent::Warning(w) => warnings.push(w.clone()),
            _ => {}
        }
        events.push(format!("{e:?}").chars().take(40).collect::<String>());
    })
    .expect("training run");
    assert!(matches!(outcome, Outcome::Finished { .. }), "{outcome:?}");
    // The step buffers are sized with headroom from the first counts: no step is lost to
    // their growth (nor to anything else).
    assert!(warnings.is_empty(), "the run warned: {warnings:#?}");
    // The PSNR-against-time curve: every 50 steps of each stage and at its end, 2 views,
    // on a clock that leaves the scoring out.
    println!("test-view curve: {test_points:?}");
    let at: Vec<(&str, u32)> = test_points.iter().map(|p| (p.0, p.1)).collect();
    assert_eq!(
        at,
        [
            ("coarse", 50),
            ("coarse", 100),
            ("coarse", 150),
            ("fine", 50),
            ("fine", 60)
        ]
    );
    assert!(
        test_points
            .iter()
            .all(|p| p.3.is_finite() && p.3 > 5.0 && p.4 == 2),
        "{test_points:?}"
    );
    assert!(
        test_points.windows(2).all(|w| w[1].2 >= w[0].2),
        "the wall clock runs forward: {test_points:?}"
    );
    let paused = events
        .iter()
        .position(|e| e.starts_with("Paused"))
        .expect("a Paused event");
    assert!(
        events[paused + 1].starts_with("Resumed"),
        "Paused is followed by Resumed"
    );

    // The coarse stage learns.
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (
        mean(&model_loss[..5]),
        mean(&model_loss[model_loss.len() - 5..]),
    );
    println!(
        "coarse photometric loss {first:.5} -> {last:.5} (batch PSNR {:.2} dB)",
        -10.0 * last.log10()
    );
    // Measured: 0.044 -> 0.0095 (20.2 dB) in 150 steps on lavapipe; thresholds leave margin.
    assert!(
        last < 0.4 * first,
        "photometric loss {first:.5} -> {last:.5} should fall below 40%"
    );
    assert!(
        -10.0 * last.log10() > 16.0,
        "coarse batch PSNR {:.2} dB",
        -10.0 * last.log10()
    );
    // What the fine stage takes from it: a tighter box and two non-trivial masks.
    let (fine_box, coarse_box, deform_occ, canonical_occ) = prepared.expect("FinePrepared");
    println!(
        "fine box {:.1}% of the coarse box; masks {:.1}% / {:.1}% occupied",
        100.0 * fine_box.volume() / coarse_box.volume(),
        100.0 * deform_occ,
        100.0 * canonical_occ
    );
    assert!(
        fine_box.volume() < coarse_box.volume(),
        "the fine box is tighter"
    );
    for occ in [deform_occ, canonical_occ] {
        assert!(occ > 0.0 && occ < 0.9, "mask occupancy {occ}");
    }
    // Means over ten steps: the fine batches' losses are noisy (bouncingballs is mostly
    // white background, so the fine stage starts low).
    let (fine_first, fine_last) = (
        mean(&fine_loss[..10]),
        mean(&fine_loss[fine_loss.len() - 10..]),
    );
    println!(
        "fine stage: photometric loss {fine_first:.5} -> {fine_last:.5} ({:.2} dB)",
        -10.0 * fine_last.log10()
    );
    assert!(
        fine_last < 0.85 * fine_first,
        "fine-stage loss {fine_first:.5} -> {fine_last:.5}"
    );
    let m = metrics.expect("Evaluated");
    println!(
        "test views: PSNR {:.2} dB, SSIM {:.3} ({:?}), {:.2} s per view",
        m.mean_psnr, m.mean_ssim, m.psnr, m.seconds_per_view
    );
    assert_eq!(m.psnr.len(), 4, "eval_limit");
    assert!(m.psnr.iter().chain(&m.ssim).all(|v| v.is_finite()));
    assert!(
        m.mean_psnr > TEST_PSNR_FLOOR,
        "test PSNR {:.2} dB",
        m.mean_psnr
    );

    // --profile counted what the host asked of the device in one non-logging step per stage.
    println!("per-step host counts: {step_counts:?}");
    assert_eq!(
        step_counts.iter().map(|(s, ..)| *s).collect::<Vec<_>>(),
        [StageKind::Coarse, StageKind::Fine]
    );
    for (stage, iteration, c) in &step_counts {
        assert!(
            *iteration > 5,
            "{stage} counted at {iteration}, before warm-up"
        );
        // Warm: nothing created; one submit, split once by each wait (this run logs every
        // step, so its read-back waits).
        assert!(
            c.dispatches > 10 && c.buffers_created == 0 && c.bind_groups_created == 0,
            "{stage}: {c:?}"
        );
        assert_eq!(c.submits, c.blocking_waits + 1, "{stage}: {c:?}");
        // The sample counts stay on the device: a logging step waits once, to read its loss
        // totals, counts and the guard's counts together.
        assert_eq!(c.blocking_waits, 1, "{stage}: {c:?}");
    }

    // The live view saw the coarse model every 50 steps and the final fine model, and its
    // render of the last snapshot is the evaluation's render of the same view.
    drop(to_viewer);
    let seen = viewer.join().expect("viewer thread");
    println!("live view: {seen:?}");
    let steps: Vec<(&str, u32)> = seen.iter().map(|(s, i, _)| (s.as_str(), *i)).collect();
    assert_eq!(
        steps,
        [
            ("coarse", 50),
            ("coarse", 100),
            ("coarse", 150),
            ("fine", 50),
            ("fine", 60)
        ],
        "snapshots"
    );
    let (.., last_psnr) = seen[seen.len() - 1];
    assert!(
        (last_psnr - m.psnr[0]).abs() < 1e-3,
        "final snapshot renders at {last_psnr:.4} dB, the evaluation at {:.4} dB",
        m.psnr[0]
    );

    // Resumed mid-fine from the kept checkpoint: the same final model (only the order of
    // float atomics differs between the two runs).
    let resume_out = out_dir("resumed-fine");
    let opts_b = RunOptions {
        out: resume_out.clone(),
        eval_split: None,
        snapshot_every: 0,
        resume: Some(Checkpoint::load(&kept("fine")).expect("kept fine checkpoint")),
        ..opts.clone()
    };
    run_training(ctx, &scene, &cfg, &opts_b, &Control::default(), &mut |_| {})
        .expect("resumed fine run");
    let drift = distance(
        &out.join("fine.safetensors"),
        &resume_out.join("fine.safetensors"),
    );
    println!("fine: resumed vs uninterrupted model differ by {drift:.2e} (relative L2)");
    assert!(drift < 1e-4, "the resumed fine run drifted by {drift:.2e}");

    // Resumed mid-coarse, stopped on request once the coarse stage is saved: the same coarse
    // model, and a rolling checkpoint to continue from.
    let resume_out = out_dir("resumed-coarse");
    let control = Control::default();
    let opts_c = RunOptions {
        out: resume_out.clone(),
        eval_split: None,
        snapshot_every: 0,
        resume: Some(Checkpoint::load(&kept("coarse")).expect("kept coarse checkpoint")),
        ..opts.clone()
    };
    let outcome = run_training(ctx, &scene, &cfg, &opts_c, &control, &mut |e| {
        if let TrainEvent::StageStarted {
            stage: StageKind::Fine,
            ..
        } = e
        {
            control.stop();
        }
    })
    .expect("resumed coarse run");
    let Outcome::Stopped { checkpoint } = outcome else {
        panic!("the run should stop on request: {outcome:?}")
    };
    assert!(
        checkpoint.exists(),
        "a stopped run leaves its rolling checkpoint"
    );
    let drift = distance(
        &out.join("coarse.safetensors"),
        &resume_out.join("coarse.safetensors"),
    );
    println!("coarse: resumed vs uninterrupted model differ by {drift:.2e} (relative L2)");
    assert!(
        drift < 1e-4,
        "the resumed coarse run drifted by {drift:.2e}"
    );
    for d in [out, resume_out] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// The silhouette loss compares the rendered opacity with the images' alpha: on images
/// without alpha (every pixel opaque) it is refused before training, naming the field and
/// the scene.
/// `coarse_stage` off (the authors' real-scene command): the fine stage alone over the
/// camera frustums' box trains (its photometric loss falls), writes no coarse checkpoint,
/// takes view-dependent colour by rule and scores its test split.
#[test]
fn the_fine_stage_trains_alone_without_a_coarse_stage() {
    let _turn = one_run_at_a_time();
    let ctx = ctx();
    let scene = scene();
    let mut cfg = config();
    cfg.coarse_stage = false;
    let opts = RunOptions {
        eval_split: Some(SplitKind::Test),
        eval_limit: Some(2),
        ..bare_options("fine-alone")
    };
    let (mut photo, mut lines, mut coarse_steps) = (Vec::new(), Vec::new(), 0);
    let outcome = run_training(
        ctx,
        &scene,
        &cfg,
        &opts,
        &Control::default(),
        &mut |e| match e {
            TrainEvent::Step {
                stage: StageKind::Fine,
                stats,
                ..
            } => photo.push(stats.photo),
            TrainEvent::Step { .. } => coarse_steps += 1,
            TrainEvent::EffectDecided { line, .. } => lines.push(line.clone()),
            _ => {}
        },
    )
    .expect("a fine-only run");
    let Outcome::Finished { metrics, .. } = outcome else {
        panic!("{outcome:?}")
    };
    assert_eq!(coarse_steps, 0, "no coarse step");
    assert!(!opts.out.join(StageKind::Coarse.file()).exists());
    assert!(opts.out.join(StageKind::Fine.file()).exists());
    let (first, last) = (photo[0], photo[photo.len() - 1]);
    println!("fine stage alone: photometric loss {first:.4} -> {last:.4}, metrics {metrics:?}");
    assert!(last < 0.7 * first, "the loss falls: {first} -> {last}");
    assert!(
        lines.iter().any(|l| l.contains("no coarse stage")),
        "view dependence by rule: {lines:?}"
    );
    let psnr = metrics.expect("test metrics").mean_psnr;
    assert!(psnr.is_finite() && psnr > 10.0, "{psnr}");
}

#[test]
fn the_silhouette_loss_is_refused_on_images_without_alpha() {
    let _turn = one_run_at_a_time();
    let ctx = ctx();
    let mut scene = scene();
    for f in &mut scene.train.frames {
        f.alpha.fill(1.0);
    }
    let mut cfg = config();
    cfg.fine.weights.alpha = 0.1;
    let opts = bare_options("opaque");
    let err = run_training(ctx, &scene, &cfg, &opts, &Control::default(), &mut |_| {})
        .expect_err("refused");
    let msg = err.to_string();
    assert!(
        msg.contains("fine.weights.alpha")
            && msg.contains("no alpha channel")
            && msg.contains("bouncingballs"),
        "{msg}"
    );
    assert!(
        !opts.out.join("config.json").exists(),
        "refused before anything was written"
    );
}

/// A run made to diverge (learning rates far too high) goes back to its last good state with
/// the learning rates halved, with a warning each time; after three times it stops with the
/// error naming the checkpoint that holds that state, and that checkpoint loads, finite.
#[test]
fn a_diverging_run_halves_its_rates_three_times_then_stops_naming_its_last_good_state() {
    let _turn = one_run_at_a_time();
    let ctx = ctx();
    let scene = scene();
    let mut cfg = config();
    cfg.coarse.iters = 60;
    cfg.coarse.lr_grid = 1e38;
    cfg.coarse.lr_mlp = 1e38;
    cfg.checkpoint_every = 0;
    let opts = bare_options("diverging");
    let mut warnings = Vec::new();
    let err = run_training(ctx, &scene, &cfg, &opts, &Control::default(), &mut |e| {
        if let TrainEvent::Warning(w) = e {
            warnings.push(w);
        }
    })
    .expect_err("a run with a learning rate of 1e38 diverges");
    let msg = err.to_string();
    let (checkpoint, incidents) = match &err {
        NdvgError::Diverged {
            checkpoint,
            incidents,
            ..
        }
        | NdvgError::NonFinite {
            checkpoint,
            incidents,
            ..
        } => (checkpoint.clone(), *incidents),
        other => panic!("not the divergence error: {other}"),
    };
    println!("{msg}\n{warnings:#?}");
    assert_eq!(incidents, ndvg_core::train::process::MAX_GUARD_INCIDENTS);
    let halvings: Vec<&String> = warnings
        .iter()
        .filter(|w| w.contains("such reductions"))
        .collect();
    assert_eq!(halvings.len(), 3, "one warning per halving: {warnings:#?}");
    for (w, factor) in halvings.iter().zip(["0.5", "0.25", "0.125"]) {
        assert!(w.contains(&format!("at {factor} of the schedule's")), "{w}");
    }
    assert!(
        msg.contains(&checkpoint.display().to_string()) && msg.contains("coarse stage"),
        "{msg}"
    );
    let saved = Checkpoint::load(&checkpoint).expect("the last good state loads");
    for name in ["density", "deform_mlp"] {
        let t = saved.tensor_any(name).expect("a tensor of the model");
        assert!(
            t.data.iter().all(|v| v.is_finite()),
            "{name} holds a non-finite value"
        );
    }
    ndvg_core::train::Stage::from_checkpoint(ctx, &scene, &saved)
        .expect("training can go on from it");
    let _ = std::fs::remove_dir_all(&opts.out);
}

/// What one short run on a synthetic scene gave: test PSNR, GPU milliseconds of the
/// profiled step per stage, and the modules those steps dispatched to.
struct EffectRun {
    psnr: f64,
    gpu_ms: Vec<(StageKind, f64)>,
    /// Of each profiled step, the GPU time of the deformation module's kernels.
    deformation_ms: Vec<(StageKind, f64)>,
    modules: std::collections::BTreeSet<String>,
    out: PathBuf,
    /// The effects decided during the run (after the coarse stage), as their lines.
    decided: Vec<String>,
}
