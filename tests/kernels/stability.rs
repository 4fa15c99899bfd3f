//! The stability suite: hard numerical cases, each stating its property and printing its
//! measured worst error (`cargo test --test kernels stability -- --nocapture`).
//!
//! Cases kept elsewhere, which belong to the suite too: Adam after many zero gradients, at
//! 1e30 and with NaN (`adam::adam_survives_nan_huge_and_long_zero_gradients`), a step with a
//! non-finite gradient applied nowhere (`adam::a_step_with_a_non_finite_gradient_is_not_applied_anywhere`),
//! times exactly 0 and 1 in the chain's gradient check (`model::check_chain`), and damaged
//! checkpoints and scene files (`tests/checkpoint`, `tests/data`, property tests).

use glam::{Mat3, Vec3};
use ndvg_core::data::{Aabb, Camera};
use ndvg_core::kernels::composite::{RAY_OUT, SAMPLE_GRAD, SAMPLE_IN, SAMPLE_OUT};
use ndvg_core::kernels::rays::{upload_cameras, RAY_FLOATS};
use ndvg_core::kernels::{
    CompositeSettings, Compositor, DenseGrid, GridSample, MatrixView, RaySampler, SampleBatch,
    SampleSettings,
};
use ndvg_core::model::LossWeights;
use ndvg_core::reference::render::{alpha_shift, camera_ray, composite, ray_loss, slab, Sample};
use ndvg_core::GpuTensor;
use ndvg_tests::*;
use rand::Rng;

use crate::model::{all_terms, check_chain, ChainCase};

/// Forward and backward of the compositor on rays given as sample lists: (ray outputs,
/// per-sample outputs, per-sample gradients).
fn composite_gpu(
    rays: &[Vec<Sample>],
    s: &CompositeSettings,
    ray_grad: &[f32],
    grad_w: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let ctx = ctx();
    let (mut flat, mut segs) = (Vec::new(), Vec::new());
    for ray in rays {
        let start = (flat.len() / SAMPLE_IN as usize) as u32;
        flat.extend(ray.iter().flat_map(|x| x.map(|v| v as f32)));
        segs.extend([start, start + ray.len() as u32]);
    }
    let (n, nr) = ((flat.len() / SAMPLE_IN as usize) as u32, rays.len() as u32);
    let samples = upload(ctx, "samples", &flat);
    let segments = GpuTensor::from_slice(ctx, "segments", &segs).unwrap();
    let sample_out = GpuTensor::zeros(ctx, "sample out", (n * SAMPLE_OUT).max(1) as usize).unwrap();
    let ray_out = GpuTensor::zeros(ctx, "ray out", (nr * RAY_OUT) as usize).unwrap();
    let (rg, gw) = (
        upload(ctx, "ray grad", ray_grad),
        upload(ctx, "grad w", grad_w),
    );
    let sample_grad =
        GpuTensor::zeros(ctx, "sample grad", (n * SAMPLE_GRAD).max(1) as usize).unwrap();
    let k = Compositor::new(ctx).unwrap();
    run(ctx, "composite", |e| {
        k.forward(ctx, e, s, nr, n, &samples, &segments, &sample_out, &ray_out)?;
        k.backward(
            ctx,
            e,
            s,
            nr,
            n,
            &samples,
            &segments,
            &sample_out,
            &ray_out,
            &rg,
            Some(&gw),
            &sample_grad,
        )
    });
    (
        read(ctx, &ray_out),
        read(ctx, &sample_out),
        read(ctx, &sample_grad),
    )
}

/// Central differences of the f64 compositor's ray loss, per input of each listed sample.
fn composite_fd(
    ray: &[Sample],
    s: &CompositeSettings,
    rg: &[f64; 5],
    gw: &[f64],
    samples: &[usize],
    h: f64,
) -> Vec<[f64; 5]> {
    samples
        .iter()
        .map(|&i| {
            std::array::from_fn(|q| {
                let (mut plus, mut minus) = (ray.to_vec(), ray.to_vec());
                plus[i][q] += h;
                minus[i][q] -= h;
                (ray_loss(&composite(&plus, s), rg, gw) - ray_loss(&composite(&minus, s), rg, gw))
                    / (2.0 * h)
            })
        })
        .collect()
}

/// Property: raw densities of +-1e4 (alpha saturating to exactly 1, or exactly 0) give
/// finite colour, depth and gradients, equal to the f64 reference.
#[test]
fn saturated_densities_give_finite_colour_depth_and_gradients() {
    let s = CompositeSettings {
        shift: alpha_shift(1e-2),
        interval: 0.5,
        bg: 1.0,
        far: 6.0,
        t_stop: 0.0,
    };
    let ray = |f: &dyn Fn(usize) -> f64| {
        (0..24)
            .map(|i| [f(i), 0.8, 0.3, 0.6, 0.9, 2.0 + 0.05 * i as f64])
            .collect::<Vec<Sample>>()
    };
    let rays = vec![
        ray(&|_| 1e4),
        ray(&|_| -1e4),
        ray(&|i| if i % 3 == 0 { 1e4 } else { -1e4 }),
        ray(&|i| if i < 12 { -1e4 } else { 1e4 }),
        // Large but not saturated, around the saturation edge of f32 exp.
        ray(&|i| 40.0 + 10.0 * i as f64),
    ];
    let n: usize = rays.iter().map(|r| r.len()).sum();
    let rg = [0.3f32, -0.2, 0.5, 0.1, 0.05];
    let ray_grad: Vec<f32> = (0..rays.len()).flat_map(|_| rg).collect();
    let grad_w = vec![0.2f32; n];
    for t_stop in [0.0, 1e-3] {
        let s = CompositeSettings { t_stop, ..s };
        let (ray_out, sample_out, grad) = composite_gpu(&rays, &s, &ray_grad, &grad_w);
        assert!(
            ray_out
                .iter()
                .chain(&sample_out)
                .chain(&grad)
                .all(|v| v.is_finite()),
            "a non-finite output"
        );
        let (mut worst_rgb, mut worst_depth, mut worst_grad) = (0.0f64, 0.0f64, 0.0f64);
        let mut base = 0;
        for (k, r) in rays.iter().enumerate() {
            let want = composite(r, &s);
            for c in 0..3 {
                worst_rgb = nan_max(worst_rgb, (ray_out[k * 6 + c] as f64 - want.rgb[c]).abs());
            }
            worst_depth = nan_max(
                worst_depth,
                (ray_out[k * 6 + 3] as f64 - want.depth).abs() / want.depth.abs().max(1.0),
            );
            let idx: Vec<usize> = (0..r.len()).collect();
            let fd = composite_fd(
                r,
                &s,
                &rg.map(|v| v as f64),
                &vec![0.2; r.len()],
                &idx,
                1e-4,
            );
            for (i, f) in fd.iter().enumerate() {
                for q in 0..5 {
                    worst_grad =
                        nan_max(worst_grad, (grad[(base + i) * 5 + q] as f64 - f[q]).abs());
                }
            }
            base += r.len();
        }
        println!("saturation (t_stop {t_stop}): worst |colour error| {worst_rgb:.2e}, relative depth error {worst_depth:.2e}, |gradient - fd| {worst_grad:.2e}");
        assert!(
            worst_rgb < 1e-5 && worst_depth < 1e-5,
            "colour {worst_rgb:.2e}, depth {worst_depth:.2e}"
        );
        assert!(worst_grad < 1e-3, "gradient {worst_grad:.2e}");
    }
}

/// Property: on the longest rays the paper's fine grid gives (662 samples, every one kept),
/// with transmittance falling to about 1e-12 and below 1e-40 (past f32's smallest normal
/// number), the weights and gradients match the f64
/// reference: weights within 2e-4 relative (plus 1e-12), gradients within 1e-3 relative
/// plus 1e-6 of the ray's largest.
#[test]
fn the_longest_rays_keep_weights_and_gradients_to_the_reference() {
    // N_max of a 190^3 deformation grid at half-voxel steps: floor(|191 (1,1,1)| / 0.5) + 1.
    let n_max = ((191.0f64 * 3f64.sqrt()) / 0.5).floor() as usize + 1;
    assert_eq!(n_max, 662);
    let s = CompositeSettings {
        shift: 0.0,
        interval: 0.5,
        bg: 1.0,
        far: 1e3,
        t_stop: 0.0,
    };
    let mut r = rng(301);
    // Two densities: transmittance at the ray's end about 1e-12, and below 1e-40.
    let make = |raw: f64, r: &mut rand::rngs::StdRng| -> Vec<Sample> {
        (0..n_max)
            .map(|i| {
                [
                    raw + r.random_range(-0.3..0.3),
                    r.random_range(0.3..1.0),
                    r.random_range(0.0..1.0),
                    r.random_range(0.0..1.0),
                    r.random_range(0.0..1.0),
                    2.0 + 0.01 * i as f64,
                ]
            })
            .collect()
    };
    let rays = vec![make(-2.0, &mut r), make(-0.5, &mut r)];
    let rg = [0.4f32, -0.3, 0.2, 0.05, 0.1];
    let ray_grad: Vec<f32> = (0..rays.len()).flat_map(|_| rg).collect();
    let grad_w: Vec<f32> = (0..2 * n_max).map(|_| r.random_range(-1.0..1.0)).collect();
    let (ray_out, sample_out, grad) = composite_gpu(&rays, &s, &ray_grad, &grad_w);
    for (k, ray) in rays.iter().enumerate() {
        let want = composite(ray, &s);
        let t_end = want.t_end;
        let (mut worst_w, mut worst_g) = (0.0f64, 0.0f64);
        for (i, p) in want.per_sample.iter().enumerate() {
            let got = sample_out[(k * n_max + i) * 3 + 2] as f64;
            let err = (got - p[2]).abs() / (1e-12 + 2e-4 * p[2].abs());
            assert!(
                err <= 1.0,
                "ray {k} sample {i}: weight {got:e} against {:e}",
                p[2]
            );
            worst_w = nan_max(worst_w, (got - p[2]).abs() / p[2].abs().max(1e-30));
        }
        // Every 37th sample, and the last ones where transmittance is smallest.
        let picks: Vec<usize> = (0..n_max).step_by(37).chain(n_max - 3..n_max).collect();
        let gw: Vec<f64> = grad_w[k * n_max..(k + 1) * n_max]
            .iter()
            .map(|&v| v as f64)
            .collect();
        let fd = composite_fd(ray, &s, &rg.map(|v| v as f64), &gw, &picks, 1e-6);
        let scale = fd.iter().flatten().fold(0.0f64, |m, v| nan_max(m, v.abs()));
        for (j, &i) in picks.iter().enumerate() {
            for q in 0..5 {
                let g = grad[(k * n_max + i) * 5 + q] as f64;
                let err = (g - fd[j][q]).abs();
                assert!(
                    err <= 1e-3 * fd[j][q].abs() + 1e-6 * scale,
                    "ray {k} sample {i} input {q}: {g:e} against {:e}",
                    fd[j][q]
                );
                worst_g = nan_max(worst_g, err / scale);
            }
        }
        assert!(ray_out[k * 6..k * 6 + 6].iter().all(|v| v.is_finite()));
        println!("longest ray {k} ({n_max} samples, T_end {t_end:.1e}): worst relative weight error {worst_w:.2e}, worst gradient error {worst_g:.2e} of the largest");
    }
}

fn look_from(eye: Vec3, target: Vec3, w: u32, h: u32, focal: f32) -> Camera {
    let back = (eye - target).normalize();
    let up_hint = if back.y.abs() > 0.99 {
        Vec3::Z
    } else {
        Vec3::Y
    };
    let right = up_hint.cross(back).normalize();
    Camera {
        rotation: Mat3::from_cols(right, back.cross(right), back),
        origin: eye,
        width: w,
        height: h,
        focal,
        lens: None,
    }
}

/// Property: degenerate rays (direction components exactly zero, rays along a box face and
/// edge, a camera inside the box, a camera nearer the box than the near plane) give finite
/// ray bounds that match the f64 slab reference (t within 1e-4), and samples inside the box.
#[test]
fn degenerate_rays_match_the_slab_reference() {
    let ctx = ctx();
    let b = Aabb {
        min: Vec3::new(-1.0, -1.0, -1.0),
        max: Vec3::new(1.0, 1.0, 1.0),
    };
    let cams = vec![
        // Axis-aligned: the centre pixel's direction is (0, 0, -1) exactly.
        Camera {
            rotation: Mat3::IDENTITY,
            origin: Vec3::new(0.0, 0.0, 4.0),
            width: 21,
            height: 21,
            focal: 30.0,
            lens: None,
        },
        // On the plane of the top face, looking along it; and along the edge y = 1, x = 1.
        Camera {
            rotation: Mat3::IDENTITY,
            origin: Vec3::new(0.0, 1.0, 4.0),
            width: 21,
            height: 21,
            focal: 30.0,
            lens: None,
        },
        Camera {
            rotation: Mat3::IDENTITY,
            origin: Vec3::new(1.0, 1.0, 4.0),
            width: 21,
            height: 21,
            focal: 30.0,
            lens: None,
        },
        // Inside the box.
        look_from(
            Vec3::new(0.2, -0.1, 0.3),
            Vec3::new(1.0, 0.5, -2.0),
            16,
            12,
            10.0,
        ),
        // Nearer the box than the near plane (0.5): its rays start at t = near, inside the box.
        look_from(Vec3::new(0.0, 0.0, 1.1), Vec3::ZERO, 16, 12, 12.0),
    ];
    let cam_buf = upload_cameras(ctx, &cams).unwrap();
    let req: Vec<[u32; 2]> = cams
        .iter()
        .enumerate()
        .flat_map(|(k, c)| (0..c.width * c.height).map(move |p| [k as u32, p]))
        .collect();
    let steps = 64;
    let near = 0.5;
    let settings = SampleSettings {
        bounds: b,
        near,
        far: 8.0,
        step_dist: 0.05,
        steps_per_ray: steps,
        jitter_seed: None,
    };
    let sampler = RaySampler::new(ctx).unwrap();
    let mut batch = SampleBatch::new(ctx, req.len() as u32, steps).unwrap();
    sampler
        .sample(ctx, &mut batch, &cam_buf, &req, &settings, None)
        .unwrap();
    let rays = read(ctx, &batch.rays);
    let (bmin, bmax) = ([-1.0; 3], [1.0; 3]);
    let mut worst_t = 0.0f64;
    let mut hits = vec![0usize; cams.len()];
    for (n, q) in req.iter().enumerate() {
        let c = &cams[q[0] as usize];
        let rot = [0, 1, 2].map(|r| c.rotation.row(r).to_array().map(|v| v as f64));
        let (o, d) = camera_ray(
            rot,
            c.origin.to_array().map(|v| v as f64),
            c.focal as f64,
            c.width,
            c.height,
            q[1] % c.width,
            q[1] / c.width,
        );
        let (t0, t1) = slab(o, d, bmin, bmax, near as f64, 8.0);
        let g = &rays[n * RAY_FLOATS..(n + 1) * RAY_FLOATS];
        assert!(
            g.iter().all(|v| v.is_finite()),
            "ray {n} of camera {}: {g:?}",
            q[0]
        );
        if t1 > t0 + 1e-3 {
            hits[q[0] as usize] += 1;
            let err = (g[3] as f64 - t0).abs().max((g[7] as f64 - t1).abs());
            assert!(
                err < 1e-4,
                "camera {} ray {n}: t {} {} against {t0} {t1}",
                q[0],
                g[3],
                g[7]
            );
            worst_t = nan_max(worst_t, err);
            assert!(
                g[3] as f64 >= near as f64 - 1e-6,
                "a ray starts before the near plane"
            );
        }
    }
    assert!(
        hits.iter().all(|&h| h > 0),
        "every camera sees the box: {hits:?}"
    );
    let geom = read(ctx, &batch.sample_geom);
    let n = batch.n_samples as usize;
    assert!(n > 0);
    for i in 0..n {
        let p = &geom[4 * i..4 * i + 4];
        assert!(
            p.iter().all(|v| v.is_finite()) && (0..3).all(|a| p[a].abs() <= 1.0),
            "sample {i} at {p:?}"
        );
    }
    println!(
        "degenerate rays: {} rays, {n} samples, worst |t - reference| {worst_t:.2e}",
        req.len()
    );
}

/// Property: under the heaviest contention (every sample of a batch at one point inside one
/// voxel) the scattered grid gradient equals the f64 sum of the contributions within
/// n x 2^-24 of the sum of their magnitudes (f32 accumulation in any order).
#[test]
fn every_sample_in_one_voxel_accumulates_to_the_f64_sum() {
    let ctx = ctx();
    let mut r = rng(302);
    let (c, res) = (4u32, [6u32, 5, 7]);
    let n = 1usize << 14;
    let grid = DenseGrid::from_data(
        ctx,
        "grid",
        c,
        res,
        [-1.0; 3],
        [1.0; 3],
        Some(&vec![0.0; c as usize * 210]),
        None,
    )
    .unwrap();
    let p = [0.13f32, -0.27, 0.41];
    let pts: Vec<f32> = (0..n).flat_map(|_| p).collect();
    let gv: Vec<f32> = (0..n * c as usize)
        .map(|_| r.random_range(-1.0..1.0))
        .collect();
    let grad_grid = DenseGrid::from_data(
        ctx,
        "grad grid",
        c,
        res,
        [-1.0; 3],
        [1.0; 3],
        Some(&vec![0.0; c as usize * 210]),
        None,
    )
    .unwrap();
    let (points, grad_values) = (upload(ctx, "points", &pts), upload(ctx, "grad values", &gv));
    let k = GridSample::new(ctx).unwrap();
    run(ctx, "contended backward", |e| {
        k.backward(
            ctx,
            e,
            &grid,
            MatrixView::dense(&points, 3),
            n as u32,
            MatrixView::dense(&grad_values, c),
            &grad_grid,
            None,
        )
    });
    let got = grad_grid.read(ctx).unwrap();
    let (want, _) = ndvg_core::reference::grid::grid_sample_backward(
        &grid.shape(),
        &vec![0.0; c as usize * 210],
        &f64s(&pts),
        &f64s(&gv),
    );
    // The bound per entry: n x 2^-24 x sum |contribution|, from the reference's magnitudes.
    let (abs_want, _) = ndvg_core::reference::grid::grid_sample_backward(
        &grid.shape(),
        &vec![0.0; c as usize * 210],
        &f64s(&pts),
        &gv.iter().map(|v| v.abs() as f64).collect::<Vec<_>>(),
    );
    let mut worst = 0.0f64;
    let touched = want.iter().filter(|v| **v != 0.0).count();
    assert_eq!(touched, 8 * c as usize, "one voxel's 8 corners per channel");
    for i in 0..got.len() {
        let err = (got[i] as f64 - want[i]).abs();
        let bound = n as f64 * 2f64.powi(-24) * abs_want[i];
        assert!(
            err <= bound + 1e-30,
            "entry {i}: {} against {} (bound {bound:.2e})",
            got[i],
            want[i]
        );
        if abs_want[i] > 0.0 {
            worst = nan_max(worst, err / abs_want[i]);
        }
    }
    println!("contention ({n} samples in one voxel): worst |error| / sum |contribution| {worst:.2e} (bound {:.2e})", n as f64 * 2f64.powi(-24));
}

/// Property: a batch in which every ray misses the scene, for 50 steps in a row, keeps
/// every loss finite and the parameters bit-identical (with d_tv off: it is the one term
/// that does not depend on the rays).
#[test]
fn batches_that_miss_everything_change_nothing_for_many_steps() {
    use ndvg_core::kernels::mlp::MlpShape;
    use ndvg_core::model::{LossScope, Model, ModelKernels};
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
    let model = Model::from_host(
        ctx,
        bounds,
        dres,
        rres,
        &noise(&mut r, 4 * 64, -1.0, 1.0),
        &mlp,
        &noise(&mut r, 125, -2.0, 2.0),
        &noise(&mut r, 375, -1.0, 1.0),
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
            k.forward(ctx, e, &model, &s, &w, &scope, &batch, &rt, &tg, &bufs)?;
            k.backward(ctx, e, &model, &s, &w, &scope, &batch, &tg, &bufs)?;
            optim.step(ctx, e, &model.param_groups()?, 1.0, None)
        });
        let loss = read(ctx, &bufs.ray_loss);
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
    use ndvg_core::model::{LossScope, Model, ModelKernels};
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
                Model::fine_from_host(
                    ctx, bounds, dres, rres, &dgrid, &mlp, &density, &features, &color_mlp,
                )
                .unwrap()
            } else {
                Model::from_host(
                    ctx,
                    bounds,
                    dres,
                    rres,
                    &dgrid,
                    &mlp,
                    &density,
                    &noise(&mut r, 375, -1.0, 1.0),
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
                k.forward(ctx, e, &model, &s, &w, &scope, &batch, &rt, &tg, &bufs)?;
                k.backward(ctx, e, &model, &s, &w, &scope, &batch, &tg, &bufs)
            });
            let alpha: Vec<f32> = read(ctx, &bufs.sample_out)
                .chunks(SAMPLE_OUT as usize)
                .take(n)
                .map(|c| c[0])
                .collect();
            let rays = read(ctx, &bufs.ray_out);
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
