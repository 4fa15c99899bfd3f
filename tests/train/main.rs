//! Training on a real scene, shortened to CI size: coarse and fine stages, held-out test
//! PSNR, and resuming from checkpoints mid-stage.

use std::path::Path;

use ndvg_core::data::{load_dnerf, LoadOptions};
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::train::fine_prep::prepare_fine;
use ndvg_core::checkpoint::Checkpoint;
use ndvg_core::train::{CoarseStage, Stage, TrainConfig};
use ndvg_tests::ctx;

/// Test PSNR the shortened run must clear on the first four test views of bouncingballs
/// at 50x50. Measured on lavapipe: 18.0 dB (views 17.2 / 17.7 / 18.5 / 18.7), so 16 dB
/// leaves about 2 dB for run-to-run variation (float atomics reorder between runs).
const TEST_PSNR_FLOOR: f64 = 16.0;

/// Relative L2 distance between two models' deformation MLPs and densities.
fn model_distance(ctx: &ndvg_core::GpuContext, a: &Stage, b: &Stage) -> f64 {
    let read = |s: &Stage| {
        let mut v = s.model.deform_mlp.read_f32(ctx).unwrap();
        v.extend(s.model.density.read(ctx).unwrap());
        v
    };
    let (x, y) = (read(a), read(b));
    assert_eq!(x.len(), y.len(), "model sizes");
    let d: f64 = x.iter().zip(&y).map(|(p, q)| (*p as f64 - *q as f64).powi(2)).sum::<f64>().sqrt();
    d / x.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt().max(1e-12)
}

/// Saves `stage` to a file and loads it back, as `--resume` does.
fn round_trip<'a>(ctx: &'a ndvg_core::GpuContext, scene: &'a ndvg_core::data::Scene, stage: &Stage, name: &str, cfg: &TrainConfig) -> Stage<'a> {
    let path = std::env::temp_dir().join(format!("ndvg-resume-{}-{name}.safetensors", std::process::id()));
    stage.checkpoint(name, &serde_json::to_string(cfg).unwrap()).unwrap().save(&path).unwrap();
    let loaded = Checkpoint::load(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    Stage::from_checkpoint(ctx, scene, &loaded).expect("stage from checkpoint")
}

/// Runs `stage` to `iters`, returning the photometric loss of each step.
fn run_to(stage: &mut Stage, iters: u32, label: &str) -> Vec<f64> {
    let start = std::time::Instant::now();
    let mut history = Vec::new();
    while stage.step < iters {
        let s = stage.step(true).expect("step").expect("stats");
        if s.step % 10 == 0 || s.step <= 2 {
            println!("{label} {:4}  photo {:.5}  psnr {:6.2}  ptc {:.5}  reg {:.5}  samples {}  kept {:.1}%  coloured {:.1}%  {:.1}s", s.step, s.photo, s.psnr, s.ptc, s.deform_reg, s.samples, 100.0 * s.kept_fraction, 100.0 * s.color_fraction, start.elapsed().as_secs_f64());
        }
        history.push(s.photo);
    }
    history
}

#[test]
fn coarse_then_fine_lowers_the_loss_on_a_real_scene() {
    let ctx = ctx();
    let scene = load_dnerf(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/dnerf/bouncingballs"), &LoadOptions { downscale: 16 }).expect("bouncingballs");
    let mut run_cfg = TrainConfig::tiny();
    let mut cfg = run_cfg.coarse.clone();
    cfg.iters = std::env::var("NDVG_TEST_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(150);
    // CI-sized: fewer rays and smaller grids, and a larger initial alpha so that density
    // grows within the shortened run (the real schedule starts at 1e-6 and takes ~100 steps).
    cfg.rays = 256;
    cfg.deform_voxels = 20 * 20 * 20;
    cfg.radiance_voxels = 16 * 16 * 16;
    cfg.alpha_init = 1e-4;
    run_cfg.coarse = cfg.clone();
    let mut stage = CoarseStage::new(ctx, &scene, &cfg, 1).expect("stage");
    // Ten steps before the end the run is saved; the copy resumed from it must end where
    // the uninterrupted run does.
    let mut history = run_to(&mut stage, cfg.iters - 10, "coarse");
    let mut resumed = round_trip(ctx, &scene, &stage, "coarse", &run_cfg);
    history.extend(run_to(&mut stage, cfg.iters, "coarse"));
    let resumed_hist = run_to(&mut resumed, cfg.iters, "coarse (resumed)");
    let drift = model_distance(ctx, &stage, &resumed);
    println!("coarse: resumed vs uninterrupted model differ by {drift:.2e} (relative L2); last losses {:.6} / {:.6}", history.last().unwrap(), resumed_hist.last().unwrap());
    // Only the order of float atomics differs between the two runs.
    assert!(drift < 1e-4, "the resumed coarse run drifted by {drift:.2e}");
    drop(resumed);
    let first: f64 = history[..5].iter().sum::<f64>() / 5.0;
    let last: f64 = history[history.len() - 5..].iter().sum::<f64>() / 5.0;
    let psnr = -10.0 * last.log10();
    println!("photometric loss {first:.5} -> {last:.5} (batch PSNR {psnr:.2} dB)");
    // Measured: 0.044 -> 0.0095 (20.2 dB) in 150 steps on lavapipe; thresholds leave margin.
    assert!(last < 0.4 * first, "photometric loss {first:.5} -> {last:.5} should fall below 40%");
    assert!(psnr > 16.0, "batch PSNR {psnr:.2} dB after {} steps", cfg.iters);

    // What the fine stage takes from it: a tighter box and two non-trivial masks.
    let times = scene.train.distinct_times();
    let kernels = ndvg_core::model::CoarseKernels::new(ctx).unwrap();
    let t0 = std::time::Instant::now();
    let prep = prepare_fine(ctx, &kernels, &stage.model, stage.deform_res, &times, alpha_shift(cfg.alpha_init), ndvg_core::train::radiance_voxel_ratio(&stage.model.bounds, &cfg), 1e-3).unwrap();
    let (coarse, fine) = (stage.model.bounds, prep.bounds);
    println!(
        "fine box {:?}..{:?} ({:.1}% of the coarse box's volume); deformation mask {:.1}% and canonical mask {:.1}% occupied ({:.1}s)",
        fine.min, fine.max, 100.0 * fine.volume() / coarse.volume(), 100.0 * prep.deform_mask.fraction(), 100.0 * prep.canonical_mask.fraction(), t0.elapsed().as_secs_f64()
    );
    assert!(fine.volume() < coarse.volume(), "the fine box is tighter");
    for m in [&prep.deform_mask, &prep.canonical_mask] {
        assert!(m.fraction() > 0.0 && m.fraction() < 0.9, "mask occupancy {}", m.fraction());
    }

    // The fine stage, CI-sized, with two progressive-scaling steps.
    let mut fcfg = TrainConfig::tiny().fine;
    fcfg.iters = std::env::var("NDVG_TEST_FINE_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(60);
    fcfg.rays = 256;
    fcfg.deform_voxels = 24 * 24 * 24;
    fcfg.radiance_voxels = 20 * 20 * 20;
    // The second scaling comes after the save, so the resumed run must redo it.
    fcfg.scaling_steps = vec![10, fcfg.iters - 5];
    run_cfg.fine = fcfg.clone();
    let mut fine_stage = Stage::new_fine(&stage, &prep, &fcfg, 2).expect("fine stage");
    let mut fine_hist = run_to(&mut fine_stage, fcfg.iters - 10, "fine");
    let mut resumed = round_trip(ctx, &scene, &fine_stage, "fine", &run_cfg);
    fine_hist.extend(run_to(&mut fine_stage, fcfg.iters, "fine"));
    run_to(&mut resumed, fcfg.iters, "fine (resumed)");
    let drift = model_distance(ctx, &fine_stage, &resumed);
    println!("fine: resumed vs uninterrupted model differ by {drift:.2e} (relative L2)");
    assert!(drift < 1e-4, "the resumed fine run drifted by {drift:.2e}");
    drop(resumed);
    // Means over ten steps: the fine batches' losses are noisy (bouncingballs is mostly
    // white background, so the fine stage starts low).
    let fine_first: f64 = fine_hist[..10].iter().sum::<f64>() / 10.0;
    let fine_last: f64 = fine_hist[fine_hist.len() - 10..].iter().sum::<f64>() / 10.0;
    println!("fine stage: photometric loss {fine_first:.5} -> {fine_last:.5} ({:.2} dB)", -10.0 * fine_last.log10());
    // Held-out views: the first four of the test split.
    let mut test = scene.test.clone();
    test.frames.truncate(4);
    let m = fine_stage.evaluate(&test).expect("evaluate");
    println!("test views: PSNR {:.2} dB, SSIM {:.3} ({:?}), {:.2} s per view", m.mean_psnr, m.mean_ssim, m.psnr, m.seconds_per_view);
    assert!(m.psnr.iter().chain(&m.ssim).all(|v| v.is_finite()));
    assert!(fine_last < 0.85 * fine_first, "fine-stage loss {fine_first:.5} -> {fine_last:.5}");
    assert!(m.mean_psnr > TEST_PSNR_FLOOR, "test PSNR {:.2} dB", m.mean_psnr);
}
