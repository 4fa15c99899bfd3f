//! Training on a real scene, shortened to CI size.

use std::path::Path;

use ndvg_core::data::{load_dnerf, LoadOptions};
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::train::fine_prep::prepare_fine;
use ndvg_core::train::{CoarseStage, Stage, TrainConfig};
use ndvg_tests::ctx;

#[test]
fn coarse_then_fine_lowers_the_loss_on_a_real_scene() {
    let ctx = ctx();
    let scene = load_dnerf(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/dnerf/lego"), &LoadOptions { downscale: 16 }).expect("lego");
    let mut cfg = TrainConfig::tiny().coarse;
    cfg.iters = std::env::var("NDVG_TEST_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(150);
    // CI-sized: fewer rays and smaller grids, and a larger initial alpha so that density
    // grows within the shortened run (the real schedule starts at 1e-6 and takes ~100 steps).
    cfg.rays = 256;
    cfg.deform_voxels = 20 * 20 * 20;
    cfg.radiance_voxels = 16 * 16 * 16;
    cfg.alpha_init = 1e-4;
    let mut stage = CoarseStage::new(ctx, &scene, &cfg, 1).expect("stage");
    let start = std::time::Instant::now();
    let mut history = Vec::new();
    for _ in 0..cfg.iters {
        let s = stage.step(true).expect("step").expect("stats");
        if s.step % 10 == 0 || s.step <= 3 {
            println!("step {:4}  photo {:.5}  psnr {:6.2}  bg {:.5}  reg {:.5}  samples {}  kept {:.1}%  {:.1}s", s.step, s.photo, s.psnr, s.bg, s.deform_reg, s.samples, 100.0 * s.kept_fraction, start.elapsed().as_secs_f64());
        }
        history.push(s.photo);
    }
    let first: f64 = history[..5].iter().sum::<f64>() / 5.0;
    let last: f64 = history[history.len() - 5..].iter().sum::<f64>() / 5.0;
    let psnr = -10.0 * last.log10();
    println!("photometric loss {first:.5} -> {last:.5} (batch PSNR {psnr:.2} dB)");
    // Measured: 0.068 -> 0.014 (18.6 dB) in 150 steps on lavapipe; thresholds leave margin.
    assert!(last < 0.4 * first, "photometric loss {first:.5} -> {last:.5} should fall below 40%");
    assert!(psnr > 16.0, "batch PSNR {psnr:.2} dB after {} steps", cfg.iters);

    // What the fine stage takes from it: a tighter box and two non-trivial masks.
    let times = scene.train.distinct_times();
    let kernels = ndvg_core::model::CoarseKernels::new(ctx).unwrap();
    let t0 = std::time::Instant::now();
    let prep = prepare_fine(ctx, &kernels, &stage.model, stage.deform_res, &times, alpha_shift(cfg.alpha_init), cfg.stepsize as f64, 1e-3).unwrap();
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
    fcfg.scaling_steps = vec![10, 20];
    let mut fine_stage = Stage::new_fine(&stage, &prep, &fcfg, 2).expect("fine stage");
    let start = std::time::Instant::now();
    let mut fine_hist = Vec::new();
    for _ in 0..fcfg.iters {
        let s = fine_stage.step(true).expect("step").expect("stats");
        if s.step % 10 == 0 || s.step <= 2 {
            println!("fine {:4}  photo {:.5}  psnr {:6.2}  samples {}  kept {:.1}%  {:.1}s", s.step, s.photo, s.psnr, s.samples, 100.0 * s.kept_fraction, start.elapsed().as_secs_f64());
        }
        fine_hist.push(s.photo);
    }
    let fine_first: f64 = fine_hist[..5].iter().sum::<f64>() / 5.0;
    let fine_last: f64 = fine_hist[fine_hist.len() - 5..].iter().sum::<f64>() / 5.0;
    println!("fine stage: photometric loss {fine_first:.5} -> {fine_last:.5} ({:.2} dB)", -10.0 * fine_last.log10());
    // Measured: 0.062 -> ~0.016 over 60 steps (the radiance grids start empty).
    assert!(fine_last < 0.6 * fine_first, "fine-stage loss {fine_first:.5} -> {fine_last:.5}");

    // Held-out views (the first four of lego's val split, whose poses match training).
    let mut val = scene.val.clone();
    val.frames.truncate(4);
    let m = fine_stage.evaluate(&val).expect("evaluate");
    println!("val views: PSNR {:.2} dB, SSIM {:.3} ({:?}), {:.2} s per view", m.mean_psnr, m.mean_ssim, m.psnr, m.seconds_per_view);
    assert!(m.psnr.iter().chain(&m.ssim).all(|v| v.is_finite()));
    // Measured 16.1 dB after this shortened schedule.
    assert!(m.mean_psnr > 14.0, "val PSNR {:.2} dB", m.mean_psnr);
}
