use ndvg_core::kernels::composite::{
    CompositeGrads, CompositeInput, Composited, RAY_GRAD, RAY_OUT, SAMPLE_GRAD, SAMPLE_IN,
    SAMPLE_OUT,
};
use ndvg_core::kernels::{CompositeSettings, Compositor};
use ndvg_core::reference::render::{alpha_shift, composite, ray_loss, Sample};
use ndvg_core::GpuTensor;
use ndvg_tests::*;
use rand::Rng;

const SETTINGS: CompositeSettings = CompositeSettings {
    shift: 0.0,
    interval: 0.5,
    bg: 1.0,
    far: 6.0,
    t_stop: 0.0,
};

struct Out {
    ray: Vec<f32>,
    sample: Vec<f32>,
    grad: Vec<f32>,
}

/// Runs forward and backward on rays given as lists of samples.
fn run_gpu(
    rays: &[Vec<Sample>],
    s: &CompositeSettings,
    ray_grad: &[f32],
    grad_w: Option<&[f32]>,
) -> Out {
    let ctx = ctx();
    let mut r = rng(80);
    let mut flat = Vec::new();
    let mut segs = Vec::new();
    for ray in rays {
        let start = (flat.len() / SAMPLE_IN as usize) as u32;
        for x in ray {
            flat.extend(x.iter().map(|&v| v as f32));
        }
        segs.extend([start, start + ray.len() as u32]);
    }
    let n = (flat.len() / SAMPLE_IN as usize) as u32;
    let nr = rays.len() as u32;
    let samples = upload(ctx, "samples", &flat);
    let segments = GpuTensor::from_slice(ctx, "segments", &segs).unwrap();
    let sample_out = noisy(ctx, &mut r, "sample out", (n * SAMPLE_OUT).max(1) as usize);
    let ray_out = noisy(ctx, &mut r, "ray out", (nr * RAY_OUT) as usize);
    let rg = upload(ctx, "ray grad", ray_grad);
    let gw = grad_w.map(|g| upload(ctx, "grad w", g));
    let sample_grad = noisy(
        ctx,
        &mut r,
        "sample grad",
        (n * SAMPLE_GRAD).max(1) as usize,
    );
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
            weights: gw.as_ref(),
            samples: &sample_grad,
        };
        k.forward(ctx, e, input, out)?;
        k.backward(ctx, e, input, out, grads)
    });
    Out {
        ray: read(ctx, &ray_out),
        sample: read(ctx, &sample_out),
        grad: read(ctx, &sample_grad),
    }
}

fn random_rays(
    r: &mut rand::rngs::StdRng,
    n: usize,
    max_len: usize,
    density_range: (f64, f64),
) -> Vec<Vec<Sample>> {
    (0..n)
        .map(|_| {
            let len = r.random_range(0..=max_len);
            let mut d = 2.0;
            (0..len)
                .map(|_| {
                    d += r.random_range(0.01..0.1);
                    [
                        r.random_range(density_range.0..density_range.1),
                        r.random_range(0.2..1.0),
                        r.random_range(0.0..1.0),
                        r.random_range(0.0..1.0),
                        r.random_range(0.0..1.0),
                        d,
                    ]
                })
                .collect()
        })
        .collect()
}

fn check(s: CompositeSettings, seed: u64) {
    let mut r = rng(seed);
    let rays = random_rays(&mut r, 60, 40, (-4.0, 3.0));
    let ray_grad: Vec<f32> = (0..rays.len() * RAY_GRAD as usize)
        .map(|_| r.random_range(-1.0..1.0))
        .collect();
    let n: usize = rays.iter().map(|x| x.len()).sum();
    let grad_w: Vec<f32> = (0..n).map(|_| r.random_range(-1.0..1.0)).collect();
    let out = run_gpu(&rays, &s, &ray_grad, Some(&grad_w));
    let mut base = 0;
    let mut got_grad = Vec::new();
    let mut fd_grad = Vec::new();
    for (k, ray) in rays.iter().enumerate() {
        let want = composite(ray, &s);
        let g = &out.ray[k * 6..k * 6 + 6];
        let expect = [
            want.rgb[0],
            want.rgb[1],
            want.rgb[2],
            want.depth,
            want.t_end,
            want.used as f64,
        ];
        assert_close(&format!("ray {k} outputs"), g, &expect, 2e-5, 1e-5);
        for (i, p) in want.per_sample.iter().enumerate() {
            assert_close(
                &format!("ray {k} sample {i}"),
                &out.sample[(base + i) * 3..(base + i) * 3 + 3],
                p,
                2e-5,
                1e-5,
            );
        }
        // Central differences of the f64 forward, per input of every sample.
        let rg: [f64; 5] = std::array::from_fn(|q| ray_grad[k * 5 + q] as f64);
        let gw: Vec<f64> = grad_w[base..base + ray.len()]
            .iter()
            .map(|&v| v as f64)
            .collect();
        for i in 0..ray.len() {
            for (q, input) in [0usize, 1, 2, 3, 4].iter().enumerate() {
                let h = 1e-6;
                let mut plus = ray.clone();
                plus[i][*input] += h;
                let mut minus = ray.clone();
                minus[i][*input] -= h;
                let fd = (ray_loss(&composite(&plus, &s), &rg, &gw)
                    - ray_loss(&composite(&minus, &s), &rg, &gw))
                    / (2.0 * h);
                fd_grad.push(fd);
                got_grad.push(out.grad[(base + i) * 5 + q] as f64);
            }
        }
        base += ray.len();
    }
    assert_rel(
        "compositing gradient vs finite differences",
        &got_grad,
        &fd_grad,
        1e-3,
    );
}

#[test]
fn forward_and_backward_match_reference_and_finite_differences() {
    check(SETTINGS, 81);
}

#[test]
fn early_termination_has_an_exact_backward() {
    let s = CompositeSettings {
        t_stop: 1e-3,
        shift: alpha_shift(1e-2),
        ..SETTINGS
    };
    check(s, 82);
}

#[test]
fn ray_without_samples_returns_exactly_the_background() {
    let rays = vec![Vec::new(), Vec::new()];
    let out = run_gpu(&rays, &SETTINGS, &[1.0; 10], None);
    for k in 0..2 {
        assert_eq!(&out.ray[k * 6..k * 6 + 6], &[1.0, 1.0, 1.0, 6.0, 1.0, 0.0]);
    }
}

#[test]
fn a_sample_dropped_as_empty_leaves_the_pixel_unchanged() {
    let mut r = rng(83);
    let full = random_rays(&mut r, 1, 20, (-2.0, 2.0)).remove(0);
    // Empty space: a raw density so low that alpha is exactly 0.
    let mut with_empty = full.clone();
    with_empty.insert(7.min(full.len()), [-1e4, 0.9, 0.3, 0.2, 0.1, 2.5]);
    let a = run_gpu(&[full], &SETTINGS, &[0.5; 5], None);
    let b = run_gpu(&[with_empty], &SETTINGS, &[0.5; 5], None);
    assert_eq!(
        &a.ray[..5],
        &b.ray[..5],
        "dropping an empty sample changes nothing"
    );
}

#[test]
fn saturated_densities_stay_finite() {
    let mut rays = Vec::new();
    for &d in &[1e4, -1e4] {
        rays.push(
            (0..10)
                .map(|i| [d, 0.7, 0.4, 0.5, 0.6, 2.0 + 0.1 * i as f64])
                .collect::<Vec<_>>(),
        );
    }
    rays.push(
        (0..10)
            .map(|i| {
                [
                    if i % 2 == 0 { 1e4 } else { -1e4 },
                    1.0,
                    0.4,
                    0.5,
                    0.6,
                    2.0 + 0.1 * i as f64,
                ]
            })
            .collect(),
    );
    for t_stop in [0.0, 1e-3] {
        let s = CompositeSettings { t_stop, ..SETTINGS };
        let out = run_gpu(&rays, &s, &[0.3; 15], Some(&[0.2; 30]));
        assert!(
            out.ray
                .iter()
                .chain(&out.sample)
                .chain(&out.grad)
                .all(|v| v.is_finite()),
            "non-finite output: {:?}",
            out.grad
        );
        for (k, ray) in rays.iter().enumerate() {
            let want = composite(ray, &s);
            assert_close(
                "saturated ray colour",
                &out.ray[k * 6..k * 6 + 3],
                &want.rgb,
                1e-6,
                1e-6,
            );
        }
        // An all-empty ray shows the background.
        assert_eq!(&out.ray[6..9], &[1.0, 1.0, 1.0]);
    }
}
