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
use ndvg_core::kernels::composite::{
    CompositeGrads, CompositeInput, Composited, RAY_OUT, SAMPLE_GRAD, SAMPLE_IN, SAMPLE_OUT,
};
use ndvg_core::kernels::rays::{upload_cameras, RAY_FLOATS};
use ndvg_core::kernels::{
    CompositeSettings, Compositor, DenseGrid, GridGrads, GridSample, MatrixView, RaySampler,
    SampleBatch, SampleSettings,
};
use ndvg_core::model::LossWeights;
use ndvg_core::reference::render::{alpha_shift, camera_ray, composite, ray_loss, slab, Sample};
use ndvg_core::GpuTensor;
use ndvg_tests::*;
use rand::Rng;

use crate::model::{all_terms, check_chain, ChainCase};

mod rays_and_grids;
mod steps;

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
        let input = CompositeInput {
            settings: s,
            n_rays: nr,
            n_samples: n,
            samples: &samples,
            segments: &segments,
        };
        let out = Composited {
            samples: &sample_out,
            rays: &ray_out,
        };
        let grads = CompositeGrads {
            rays: &rg,
            weights: Some(&gw),
            samples: &sample_grad,
        };
        k.forward(ctx, e, input, out)?;
        k.backward(ctx, e, input, out, grads)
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
