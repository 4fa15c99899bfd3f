//! Stability of whole steps: batches that miss everything, each loss term alone against
//! finite differences, points deformed out of the box.

use super::rays_and_grids::look_from;
use super::*;

/// Property: a batch in which every ray misses the scene, for 50 steps in a row, keeps
/// every loss finite and the parameters bit-identical (with d_tv off: it is the one term
/// that does not depend on the rays).
#[test]
fn batches_that_miss_everything_change_nothing_for_many_steps() {
    use ndvg_core::kernels::mlp::MlpShape;
    use ndvg_core::model::{
        HostColor, HostDeformation, LossScope, Model, ModelKernels, TrainingBatch,
    };
    use ndvg_core::train::optim::{GroupSpec, Optimizer};
    let ctx = ctx();
    let mut r = rng(303);
    let bounds = Aabb {
        min: Vec3::splat(-1.0),
        max: Vec3::splat(1.0),
    };
    // The camera looks away from the box.
    let cam = look_from(
        Vec3::new(0.0, 0.0, 4.0),
        Vec3::new(0.0, 0.0, 10.0),
        8,
        8,
        8.0,
    );
    let cam_buf = upload_cameras(ctx, &[cam]).unwrap();
    let req: Vec<[u32; 2]> = (0..64).map(|p| [0, p]).collect();
    let settings = SampleSettings {
        bounds,
        near: 0.5,
        far: 8.0,
        step_dist: 0.1,
        steps_per_ray: 32,
        jitter_seed: Some(1),
    };
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, 64, 32).unwrap();
    let (dres, rres) = ([4u32, 4, 4], [5u32, 5, 5]);
    let mlp = crate::model::he_init(&MlpShape::DEFORMATION, &mut r);
    let model = Model::build(
        ctx,
        bounds,
        Some(HostDeformation {
            res: dres,
            grid: &noise(&mut r, 4 * 64, -1.0, 1.0),
            mlp: &mlp,
            occlusion: true,
        }),
        rres,
        &noise(&mut r, 125, -2.0, 2.0),
        HostColor::Grid(&noise(&mut r, 375, -1.0, 1.0)),
    )
    .unwrap();
    let before: Vec<Vec<f32>> = model
        .param_groups()
        .unwrap()
        .iter()
        .flat_map(|g| g.iter().map(|(p, _)| read(ctx, p)))
        .collect();
    let sizes: Vec<Vec<usize>> = model
        .param_groups()
        .unwrap()
        .iter()
        .map(|g| g.iter().map(|(p, _)| p.len).collect())
        .collect();
    let specs = [
        "deformation grid",
        "deformation MLP",
        "density",
        "colour grid",
    ]
    .map(|name| GroupSpec {
        name,
        lr: 0.1,
        skip_zero_grad: false,
        frozen: false,
    })
    .to_vec();
    let mut optim = Optimizer::new(ctx, specs, &sizes).unwrap();
    let k = ModelKernels::new(ctx).unwrap();
    let bufs = k
        .buffers(ctx, 64 * 32, 64, ndvg_core::model::BufferParts::ALL)
        .unwrap();
    let s = CompositeSettings {
        shift: alpha_shift(1e-2),
        interval: 0.5,
        bg: 1.0,
        far: 8.0,
        t_stop: 0.0,
    };
    let w = LossWeights {
        color_thres: 0.0,
        deform_tv: 0.0,
        ..all_terms(false)
    };
    let times: Vec<f32> = (0..64).map(|i| i as f32 / 63.0).collect();
    let (rt, tg) = (
        upload(ctx, "times", &times),
        upload(ctx, "target", &noise(&mut r, 256, 0.0, 1.0)),
    );
    let scope = LossScope::of_times(&times);
    for _ in 0..50 {
        sampler
            .sample(ctx, &mut batch, &cam_buf, &req, &settings, None)
            .unwrap();
        assert_eq!(batch.n_samples, 0, "every ray misses");
        run(ctx, "missing step", |e| {
            let t = TrainingBatch {
                model: &model,
                composite: &s,
                weights: &w,
                scope: &scope,
                batch: &batch,
                ray_time: &rt,
                target: &tg,
            };
            k.forward(ctx, e, &t, &bufs)?;
            k.backward(ctx, e, &t, &bufs)?;
            optim.step(ctx, e, &model.param_groups()?, 1.0, None)
        });
        let loss = read(ctx, &bufs.composite.ray_loss);
        assert!(
            loss.iter().take(192).all(|v| v.is_finite()),
            "a non-finite loss"
        );
    }
    let after: Vec<Vec<f32>> = model
        .param_groups()
        .unwrap()
        .iter()
        .flat_map(|g| g.iter().map(|(p, _)| read(ctx, p)))
        .collect();
    assert_eq!(before, after, "a batch without samples moved a parameter");
    assert_eq!(
        optim.take_skipped(ctx).unwrap().steps,
        0,
        "no step was refused"
    );
    println!("50 steps of rays that miss: every loss finite, parameters bit-identical");
}

/// The gradient of each loss term on its own (the step's gradient with the term minus the
/// gradient without it), per element against central differences of the f64 twin, with
/// the deformation and canonical masks on: an error confined to small entries cannot hide
/// in a norm. Bound per element: 2e-4 |fd| + 2e-5 x the group's largest.
#[test]
fn each_loss_term_on_its_own_matches_finite_differences_per_element_with_masks() {
    let none = LossWeights {
        bg: 0.0,
        alpha: 0.0,
        deform_tv: 0.0,
        deform_norm: 0.0,
        canonical: 0.0,
        bg_points: 0.0,
        ptc: 0.0,
        color_thres: 0.03,
        deform_grid: true,
    };
    let terms: [(&str, LossWeights); 6] = [
        ("bg", LossWeights { bg: 0.05, ..none }),
        ("silhouette", LossWeights { alpha: 0.4, ..none }),
        ("point colour", LossWeights { ptc: 0.5, ..none }),
        (
            "canonical",
            LossWeights {
                canonical: 2.0,
                ..none
            },
        ),
        (
            "d_norm",
            LossWeights {
                deform_norm: 3.0,
                ..none
            },
        ),
        (
            "d_tv",
            LossWeights {
                deform_tv: 0.5,
                ..none
            },
        ),
    ];
    for (seed, (term, w)) in terms.into_iter().enumerate() {
        let report = check_chain(&ChainCase {
            motion: true,
            occlusion: true,
            fine: true,
            seed: 310 + seed as u64,
            weights: w,
            minus: Some(none),
            masks: true,
            per_element: Some((2e-5, 2e-4)),
        });
        for (group, abs, ratio) in report {
            println!(
                "term {term:<12} {group:<17}: worst |gpu - fd| {abs:.2e}, {ratio:.1e} of the bound"
            );
        }
    }
    // And the whole loss of each stage with the masks on.
    for fine in [false, true] {
        let report = check_chain(&ChainCase {
            motion: true,
            occlusion: true,
            fine,
            seed: 320,
            weights: all_terms(fine),
            minus: None,
            masks: true,
            per_element: Some((2e-5, 2e-4)),
        });
        for (group, abs, ratio) in report {
            println!(
                "{} all terms {group:<17}: worst |gpu - fd| {abs:.2e}, {ratio:.1e} of the bound",
                if fine { "fine" } else { "coarse" }
            );
        }
    }
}

/// Property: a deformation that carries every point out of the box makes every sample
/// empty (alpha exactly 0, the ray shows the background exactly) in the coarse model (the
/// box alone) and the fine one (the box and its canonical mask), with finite gradients. A
/// control run without the offset has samples that are not empty.
#[test]
fn points_deformed_out_of_the_box_become_empty_samples() {
    use ndvg_core::kernels::mlp::MlpShape;
    use ndvg_core::kernels::OccupancyMask;
    use ndvg_core::model::{
        HostColor, HostDeformation, LossScope, Model, ModelKernels, TrainingBatch,
    };
    let ctx = ctx();
    let bounds = Aabb {
        min: Vec3::splat(-1.0),
        max: Vec3::splat(1.0),
    };
    let cam = look_from(Vec3::new(0.0, 0.0, 4.0), Vec3::ZERO, 8, 8, 8.0);
    let cam_buf = upload_cameras(ctx, &[cam]).unwrap();
    let req: Vec<[u32; 2]> = (0..64).map(|p| [0, p]).collect();
    let settings = SampleSettings {
        bounds,
        near: 0.5,
        far: 8.0,
        step_dist: 0.1,
        steps_per_ray: 48,
        jitter_seed: Some(3),
    };
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, 64, 48).unwrap();
    sampler
        .sample(ctx, &mut batch, &cam_buf, &req, &settings, None)
        .unwrap();
    let n = batch.n_samples as usize;
    assert!(n > 100, "{n} samples");
    let times = vec![0.5f32; 64];
    let (rt, tg) = (
        upload(ctx, "times", &times),
        upload(ctx, "target", &[0.2f32; 256]),
    );
    let scope = LossScope::of_times(&times);
    let s = CompositeSettings {
        shift: alpha_shift(1e-2),
        interval: 0.5,
        bg: 1.0,
        far: 8.0,
        t_stop: 0.0,
    };
    let (dres, rres) = ([4u32, 4, 4], [5u32, 5, 5]);
    let mut r = rng(304);
    for fine in [false, true] {
        for offset in [0.0f32, 3.0] {
            // The deformation MLP's output is its last layer's bias: dx = (offset, 0, 0).
            let shape = MlpShape::DEFORMATION;
            let mut mlp = crate::model::he_init(&shape, &mut r);
            let (w, b) = *shape.offsets().last().unwrap();
            mlp[w..b].fill(0.0);
            mlp[b..b + 4].copy_from_slice(&[offset, 0.0, 0.0, 2.0]);
            let (dgrid, density) = (
                noise(&mut r, 4 * 64, -1.0, 1.0),
                noise(&mut r, 125, 1.0, 3.0),
            );
            let mut model = if fine {
                let features = noise(&mut r, 12 * 125, -1.0, 1.0);
                let color_mlp = crate::model::he_init(&MlpShape::COLOR, &mut r);
                Model::build(
                    ctx,
                    bounds,
                    Some(HostDeformation::new(dres, &dgrid, &mlp)),
                    rres,
                    &density,
                    HostColor::FeatureMlp {
                        features: &features,
                        mlp: &color_mlp,
                    },
                )
                .unwrap()
            } else {
                Model::build(
                    ctx,
                    bounds,
                    Some(HostDeformation::new(dres, &dgrid, &mlp)),
                    rres,
                    &density,
                    HostColor::Grid(&noise(&mut r, 375, -1.0, 1.0)),
                )
                .unwrap()
            };
            if fine {
                model.canonical_mask =
                    Some(OccupancyMask::from_host(ctx, rres, bounds, &[true; 125]).unwrap());
            }
            let k = ModelKernels::new(ctx).unwrap();
            let bufs = k
                .buffers(ctx, batch.n_samples, 64, ndvg_core::model::BufferParts::ALL)
                .unwrap();
            let w = LossWeights {
                color_thres: if fine { 1e-4 } else { 0.0 },
                ..all_terms(fine)
            };
            run(ctx, "deformed step", |e| {
                let t = TrainingBatch {
                    model: &model,
                    composite: &s,
                    weights: &w,
                    scope: &scope,
                    batch: &batch,
                    ray_time: &rt,
                    target: &tg,
                };
                k.forward(ctx, e, &t, &bufs)?;
                k.backward(ctx, e, &t, &bufs)
            });
            let alpha: Vec<f32> = read(ctx, &bufs.composite.sample_out)
                .chunks(SAMPLE_OUT as usize)
                .take(n)
                .map(|c| c[0])
                .collect();
            let rays = read(ctx, &bufs.composite.ray_out);
            let grads = model
                .param_groups()
                .unwrap()
                .iter()
                .flat_map(|g| g.iter().flat_map(|(_, gr)| read(ctx, gr)))
                .collect::<Vec<f32>>();
            assert!(grads.iter().all(|v| v.is_finite()), "a non-finite gradient");
            let stage = if fine { "fine" } else { "coarse" };
            if offset == 0.0 {
                assert!(
                    alpha.iter().any(|&a| a > 1e-3),
                    "{stage}: the control has no occupied sample"
                );
            } else {
                let worst = alpha.iter().fold(0.0f64, |m, &a| nan_max(m, a as f64));
                assert_eq!(
                    worst, 0.0,
                    "{stage}: a sample deformed out of the box has alpha {worst}"
                );
                assert!(
                    rays.chunks(RAY_OUT as usize)
                        .take(64)
                        .all(|c| c[..3] == [1.0, 1.0, 1.0]),
                    "{stage}: a ray does not show the background"
                );
                println!("{stage}: {n} samples deformed out of the box, largest alpha {worst}, every ray the background");
            }
        }
    }
}
