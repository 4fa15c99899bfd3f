//! Shaders built with wgpu's run-time checks (`GpuOptions::checked_shaders`) compute exactly
//! what the unchecked build that training uses computes: the unchecked build's safety rests
//! on every kernel guarding its own indices, and a kernel that read past a guard would read
//! something else with the checks on.

use ndvg_core::gpu::GpuOptions;
use ndvg_core::kernels::composite::{
    CompositeGrads, CompositeInput, Composited, RAY_OUT, SAMPLE_GRAD, SAMPLE_IN, SAMPLE_OUT,
};
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{CompositeSettings, Compositor, MatrixView, Mlp, MlpGrads, MlpKernels};
use ndvg_core::reference::render::alpha_shift;
use ndvg_core::{GpuContext, GpuTensor};
use ndvg_tests::*;
use rand::Rng;

/// The compositor's forward and backward, and a small MLP's forward and backward, with
/// partly filled last workgroups: every output buffer, in order.
fn outputs(ctx: &GpuContext, seed: u64) -> Vec<Vec<f32>> {
    let mut r = rng(seed);
    // 37 rays of 0-23 samples each.
    let (mut flat, mut segs) = (Vec::new(), Vec::new());
    for _ in 0..37 {
        let start = (flat.len() / SAMPLE_IN as usize) as u32;
        let len = r.random_range(0..24u32);
        for i in 0..len {
            flat.extend([
                r.random_range(-8.0..8.0),
                r.random(),
                r.random(),
                r.random(),
                r.random(),
                2.0 + 0.1 * i as f32,
            ]);
        }
        segs.extend([start, start + len]);
    }
    let (n, nr) = ((flat.len() / SAMPLE_IN as usize) as u32, 37u32);
    let s = CompositeSettings {
        shift: alpha_shift(1e-2),
        interval: 0.5,
        bg: 1.0,
        far: 6.0,
        t_stop: 1e-3,
    };
    let samples = upload(ctx, "samples", &flat);
    let segments = GpuTensor::from_slice(ctx, "segments", &segs).unwrap();
    let sample_out = GpuTensor::zeros(ctx, "sample out", (n * SAMPLE_OUT) as usize).unwrap();
    let ray_out = GpuTensor::zeros(ctx, "ray out", (nr * RAY_OUT) as usize).unwrap();
    let ray_grad = upload(
        ctx,
        "ray grad",
        &noise(&mut r, (nr * 5) as usize, -1.0, 1.0),
    );
    let grad_w = upload(ctx, "grad w", &noise(&mut r, n as usize, -1.0, 1.0));
    let sample_grad = GpuTensor::zeros(ctx, "sample grad", (n * SAMPLE_GRAD) as usize).unwrap();
    let k = Compositor::new(ctx).unwrap();
    run(ctx, "composite", |e| {
        let input = CompositeInput {
            settings: &s,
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
            rays: &ray_grad,
            weights: Some(&grad_w),
            samples: &sample_grad,
        };
        k.forward(ctx, e, input, out)?;
        k.backward(ctx, e, input, out, grads)
    });

    // The MLP tests' small shape (its kernels are compiled once for them all); one workgroup
    // of rows, so the weight gradient's sums have one order.
    let shape = MlpShape {
        in_dim: 16,
        hidden: 40,
        n_layers: 3,
        out_dim: 5,
    };
    let rows = 13;
    let mlp = Mlp::with_kernels(ctx, shape, MlpKernels::Subgroups).unwrap();
    let params = upload(ctx, "params", &noise(&mut r, shape.n_params(), -0.4, 0.4));
    let x = upload(ctx, "x", &noise(&mut r, rows * 16, -1.0, 1.0));
    let go = upload(ctx, "grad out", &noise(&mut r, rows * 5, -1.0, 1.0));
    let (y, gx) = (
        upload(ctx, "y", &vec![0.0; rows * 5]),
        upload(ctx, "gx", &vec![0.0; rows * 16]),
    );
    let gp = upload(ctx, "gp", &vec![0.0; shape.n_params()]);
    let ws = mlp.workspace(ctx).unwrap();
    run(ctx, "mlp", |e| {
        mlp.forward(
            ctx,
            e,
            &params,
            rows as u32,
            MatrixView::dense(&x, 16),
            MatrixView::dense(&y, 5),
        )?;
        mlp.backward(
            ctx,
            e,
            &params,
            rows as u32,
            MatrixView::dense(&x, 16),
            MlpGrads {
                output: MatrixView::dense(&go, 5),
                input: Some(MatrixView::dense(&gx, 16)),
                params: &gp,
                workspace: &ws,
            },
        )
    });
    vec![
        read(ctx, &ray_out),
        read(ctx, &sample_out),
        read(ctx, &sample_grad),
        read(ctx, &y),
        read(ctx, &gx),
        read(ctx, &gp),
    ]
}

#[test]
fn checked_shaders_compute_what_unchecked_ones_compute() {
    let checked = GpuContext::new(GpuOptions {
        checked_shaders: true,
        ..Default::default()
    })
    .expect("a device with checked shaders");
    assert!(checked.checked_shaders() && !ctx().checked_shaders());
    let (a, b) = (outputs(ctx(), 5), outputs(&checked, 5));
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(
            x.iter().all(|v| v.is_finite()),
            "output {i} has a non-finite value"
        );
        assert_eq!(x, y, "output {i}: checked and unchecked shaders differ");
    }
}
