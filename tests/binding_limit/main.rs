//! Work that outgrows one storage binding runs in parts with the same result: a device
//! opened with a 512 KiB binding limit (`GpuOptions::max_binding_bytes`) renders a view and
//! computes a training step's gradients in many parts, and both equal those of the ordinary
//! device, which does each in one piece. (This process opens two devices on purpose.) Both
//! build their shaders as training does, without wgpu's run-time checks, so the kernels they
//! compile are those the other tests compile and lavapipe's shader cache serves them.

use std::path::Path;

use ndvg_core::data::{load_dnerf, LoadOptions, Scene};
use ndvg_core::gpu::GpuOptions;
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::model::{Canonical, ModelKernels};
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::train::fine_prep::{prepare_fine, MaskAlpha};
use ndvg_core::train::stage::init_mlp;
use ndvg_core::train::{radiance_voxel_ratio, Pcg32, Stage, StageConfig, TrainConfig};
use ndvg_core::GpuContext;

const SMALL_BINDING: u64 = 512 << 10;

fn small_device() -> GpuContext {
    GpuContext::new(GpuOptions {
        max_binding_bytes: Some(SMALL_BINDING),
        ..Default::default()
    })
    .expect("a device with small bindings")
}

fn scene() -> Scene {
    load_dnerf(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/dnerf/bouncingballs"),
        &LoadOptions { downscale: 16 },
    )
    .expect("bouncingballs")
}

fn coarse_config() -> StageConfig {
    let mut cfg = TrainConfig::tiny().coarse;
    // Density that matters from the first step, so every gradient group is reached.
    cfg.alpha_init = 1e-2;
    cfg.rays = 512;
    // Small grids: the parts come from the samples of 512 rays, not from the grids' size.
    cfg.deform_voxels = 20 * 20 * 20;
    cfg.radiance_voxels = 16 * 16 * 16;
    cfg
}

/// Every gradient buffer of the stage's model, by name, channel-major.
fn gradients(ctx: &GpuContext, s: &Stage) -> Vec<(&'static str, Vec<f32>)> {
    let g = s.model.gradients().unwrap();
    let d = g.deformation.as_ref().expect("a model with motion");
    let mut v = vec![
        ("deformation grid", d.grid.read(ctx).unwrap()),
        ("deformation MLP", d.mlp.read_f32(ctx).unwrap()),
        ("density", g.density.read(ctx).unwrap()),
    ];
    match &s.model.canonical {
        Canonical::ColorGrid { .. } => v.push(("colour grid", g.canonical_grid.read(ctx).unwrap())),
        Canonical::FeatureMlp { .. } => {
            v.push(("feature grid", g.canonical_grid.read(ctx).unwrap()));
            v.push((
                "colour MLP",
                g.color_mlp.as_ref().unwrap().read_f32(ctx).unwrap(),
            ));
        }
    }
    v
}

/// Worst relative L2 distance over the gradient groups (they differ only in the order of
/// float atomics); panics where a group has no gradient at all.
fn gradient_distance(a: &[(&str, Vec<f32>)], b: &[(&str, Vec<f32>)]) -> f64 {
    let mut worst: f64 = 0.0;
    for ((name, x), (_, y)) in a.iter().zip(b) {
        assert_eq!(x.len(), y.len(), "{name}: sizes");
        let norm = y.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        assert!(norm > 0.0, "{name}: no gradient reached it");
        let d = x
            .iter()
            .zip(y)
            .map(|(&p, &q)| (p as f64 - q as f64).powi(2))
            .sum::<f64>()
            .sqrt()
            / norm;
        println!("  {name}: relative L2 distance {d:.2e} (norm {norm:.3e})");
        worst = worst.max(d);
    }
    worst
}

/// One step's gradients on both devices: the small one must need several parts, the big one
/// none, and both must agree. A stage's first step counts its survivors on the host; the
/// big one's next steps leave the count on the device (`on_device`), the small one's stay on
/// the host, since they need parts.
fn compare_step(
    label: &str,
    big_ctx: &GpuContext,
    big: &mut Stage,
    small_ctx: &GpuContext,
    small: &mut Stage,
    on_device: bool,
) {
    let (rays_a, rays_b) = (big.draw_rays(), small.draw_rays());
    assert_eq!(rays_a.requests, rays_b.requests, "same seed, same rays");
    let a = big.compute_gradients(&rays_a, true).expect("whole step");
    let b = small
        .compute_gradients(&rays_b, true)
        .expect("step in parts");
    assert_eq!(
        big.last_count_on_device(),
        on_device,
        "{label}: the whole step's count on the device"
    );
    assert!(
        !small.last_count_on_device(),
        "{label}: a step in parts counts on the host"
    );
    println!(
        "{label}: {} samples; {} part(s) on the ordinary device, {} with {SMALL_BINDING}-byte bindings (at most {} samples a part)",
        a.parts.samples,
        a.parts.parts,
        b.parts.parts,
        ModelKernels::max_samples(small_ctx)
    );
    assert_eq!(
        a.parts.parts, 1,
        "the ordinary device runs the step at once"
    );
    assert!(
        b.parts.parts >= 3,
        "the small device must split the step: {} parts",
        b.parts.parts
    );
    assert_eq!(a.parts.samples, b.parts.samples, "same samples");
    assert_eq!(a.coloured, b.coloured, "same coloured samples");
    for (what, x, y) in [
        ("photometric", a.photo, b.photo),
        ("background", a.bg, b.bg),
        ("deformation", a.deform_reg, b.deform_reg),
        ("point colour", a.ptc, b.ptc),
    ] {
        assert!(
            (x - y).abs() <= 1e-5 * x.abs().max(1e-6),
            "{label} {what} loss: {x} whole vs {y} in parts"
        );
    }
    let d = gradient_distance(&gradients(big_ctx, big), &gradients(small_ctx, small));
    assert!(
        d < 1e-4,
        "{label}: gradients in parts differ from the whole step's by {d:.2e}"
    );
}

fn compare_render(label: &str, big: &mut Stage, small: &mut Stage, scene: &Scene) {
    let f = &scene.test.frames[0];
    let a = big.render(&f.camera, 0.5).expect("whole render");
    let b = small.render(&f.camera, 0.5).expect("render in parts");
    println!(
        "{label} render: {} samples; {} part(s) whole, {} in parts",
        a.samples, a.parts, b.parts
    );
    assert!(
        b.parts > a.parts && b.parts >= 3,
        "the small device must split the view: {} vs {} parts",
        b.parts,
        a.parts
    );
    for (what, x, y) in [
        ("rgb", &a.rgb, &b.rgb),
        ("depth", &a.depth, &b.depth),
        ("opacity", &a.opacity, &b.opacity),
    ] {
        // Relative to the whole render's value; NaN anywhere fails the check.
        let worst = ndvg_tests::worst_difference(y, x);
        println!("  {what}: worst difference {worst:.2e}");
        assert!(
            worst < 1e-5,
            "{label} {what}: parts differ from the whole by {worst:.2e}"
        );
    }
}

#[test]
fn work_split_by_the_binding_limit_matches_the_whole() {
    let scene = scene();
    let big_ctx = ndvg_tests::ctx();
    let small_ctx = small_device();
    assert!(
        small_ctx.max_binding_bytes() <= SMALL_BINDING,
        "the override lowers the limit"
    );
    let cfg = coarse_config();
    let mut big = Stage::new(big_ctx, &scene, &cfg, 3, &Default::default()).expect("coarse stage");
    let mut small = Stage::new(&small_ctx, &scene, &cfg, 3, &Default::default())
        .expect("coarse stage, small bindings");
    // A deformation MLP whose last layer is not zero (as it is at initialisation), so the
    // gradient reaches the deformation grid too.
    let deform_mlp = init_mlp(&MlpShape::DEFORMATION, &mut Pcg32::new(9), false);
    for (ctx, s) in [(big_ctx, &big), (&small_ctx, &small)] {
        s.model
            .deformation
            .as_ref()
            .expect("a model with motion")
            .mlp
            .write(ctx, &deform_mlp)
            .unwrap();
    }
    compare_step(
        "coarse step",
        big_ctx,
        &mut big,
        &small_ctx,
        &mut small,
        false,
    );
    compare_step(
        "coarse step, count on the device",
        big_ctx,
        &mut big,
        &small_ctx,
        &mut small,
        true,
    );
    compare_render("coarse", &mut big, &mut small, &scene);

    // The fine stage (colour MLP on the kept samples, masks) from the same coarse models.
    let times = scene.train.distinct_times();
    let shift = alpha_shift(cfg.alpha_init);
    let ratio = radiance_voxel_ratio(&big.model.bounds, &cfg);
    let prep_big = prepare_fine(
        big_ctx,
        &ModelKernels::new(big_ctx).unwrap(),
        &big.model,
        big.deform_res,
        &times,
        MaskAlpha {
            shift,
            interval: ratio,
            threshold: 1e-3,
        },
    )
    .unwrap();
    let prep_small = prepare_fine(
        &small_ctx,
        &ModelKernels::new(&small_ctx).unwrap(),
        &small.model,
        small.deform_res,
        &times,
        MaskAlpha {
            shift,
            interval: ratio,
            threshold: 1e-3,
        },
    )
    .unwrap();
    assert_eq!(prep_big.bounds, prep_small.bounds, "fine box");
    assert_eq!(
        prep_big.deform_mask.occupied, prep_small.deform_mask.occupied,
        "deformation mask"
    );
    let mut fcfg = TrainConfig::tiny().fine;
    fcfg.rays = 512;
    fcfg.deform_voxels = 24 * 24 * 24;
    fcfg.radiance_voxels = 20 * 20 * 20;
    let mut big_fine = Stage::new_fine(&big, &prep_big, &fcfg, 4, true).expect("fine stage");
    let mut small_fine =
        Stage::new_fine(&small, &prep_small, &fcfg, 4, true).expect("fine stage, small bindings");
    compare_step(
        "fine step",
        big_ctx,
        &mut big_fine,
        &small_ctx,
        &mut small_fine,
        false,
    );
    compare_step(
        "fine step, count on the device",
        big_ctx,
        &mut big_fine,
        &small_ctx,
        &mut small_fine,
        true,
    );
    compare_render("fine", &mut big_fine, &mut small_fine, &scene);
}

/// A step whose surviving samples overflow the buffers that hold them (their count on the
/// device) is flagged there and not applied; the host reads the flag a step later, grows the
/// buffers with a notice, and the next step is applied.
#[test]
fn a_step_over_the_sample_buffers_is_not_applied_and_the_buffers_grow() {
    let scene = scene();
    let ctx = ndvg_tests::ctx();
    let mut stage =
        Stage::new(ctx, &scene, &coarse_config(), 3, &Default::default()).expect("coarse stage");
    let first = stage.step(true).expect("first step").expect("measured");
    assert!(
        !stage.last_count_on_device() && first.samples > 100,
        "the first step counts on the host: {} samples",
        first.samples
    );
    stage.set_sample_capacity(100).unwrap();
    let before = stage.model.density.read(ctx).unwrap();
    let over = stage
        .step(true)
        .expect("overflowing step")
        .expect("measured");
    assert!(stage.last_count_on_device());
    assert_eq!(
        (over.skipped.steps, over.skipped.overflowed),
        (1, 1),
        "the step is refused for its samples: {:?}",
        over.skipped
    );
    assert!(
        over.skipped.groups.is_empty(),
        "and not for a non-finite gradient"
    );
    assert_eq!(
        stage.model.density.read(ctx).unwrap(),
        before,
        "a refused step changed the density grid"
    );
    assert!(
        stage.take_notices().is_empty(),
        "the host has not read the flag yet"
    );
    let next = stage.step(true).expect("next step").expect("measured");
    let notices = stage.take_notices();
    println!(
        "{notices:?}; buffers now hold {} samples",
        stage.sample_capacity()
    );
    assert!(
        notices.len() == 1 && notices[0].contains("the buffers grew"),
        "{notices:?}"
    );
    assert!(
        stage.sample_capacity() > first.samples,
        "grown to hold the overflowing count: {} samples",
        stage.sample_capacity()
    );
    assert_eq!(
        next.skipped.steps, 0,
        "the next step is applied: {:?}",
        next.skipped
    );
    assert_ne!(
        stage.model.density.read(ctx).unwrap(),
        before,
        "the next step moved the density grid"
    );
}
