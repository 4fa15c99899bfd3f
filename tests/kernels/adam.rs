use ndvg_core::kernels::{Adam, AdamGroup, AdamHyper, StepGuard};
use ndvg_core::reference::adam::{adam_step, adam_step_scaled};
use ndvg_core::GpuTensor;
use ndvg_tests::*;

/// The reference's rates at lr 0.1.
fn hyper(skip_zero_grad: bool) -> AdamHyper {
    AdamHyper {
        lr: 0.1,
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        skip_zero_grad,
    }
}

fn check(skip_zero_grad: bool) {
    let ctx = ctx();
    let mut r = rng(30);
    let n = 5000;
    let h = hyper(skip_zero_grad);
    let mut p = f64s(&noise(&mut r, n, -1.0, 1.0));
    let mut m = f64s(&noise(&mut r, n, -0.1, 0.1));
    let mut v = f64s(&noise(&mut r, n, 0.0, 0.1));
    let to32 = |x: &[f64]| x.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    let (pg, mg, vg) = (
        upload(ctx, "p", &to32(&p)),
        upload(ctx, "m", &to32(&m)),
        upload(ctx, "v", &to32(&v)),
    );
    let adam = Adam::new(ctx).unwrap();
    for t in 1..=3u32 {
        // A third of the gradients are exactly zero (voxels no ray touched).
        let mut g = noise(&mut r, n, -1.0, 1.0);
        for (i, x) in g.iter_mut().enumerate() {
            if i % 3 == 0 {
                *x = 0.0;
            }
        }
        let gg = upload(ctx, "g", &g);
        let hl = AdamHyper {
            lr: h.lr * 0.1f64.powf(t as f64 / 20.0),
            ..h
        };
        run(ctx, "adam", |e| {
            adam.step(ctx, e, &hl, t, AdamGroup::new(&pg, &gg, &mg, &vg))
        });
        adam_step(&hl, t, &mut p, &f64s(&g), &mut m, &mut v);
    }
    assert_close("adam params", &read(ctx, &pg), &p, 1e-5, 1e-5);
    assert_close("adam m", &read(ctx, &mg), &m, 1e-6, 1e-5);
    assert_close("adam v", &read(ctx, &vg), &v, 1e-6, 1e-5);
}

#[test]
fn adam_matches_reference() {
    check(false);
}

/// Per-element rates (the view-count learning rate): element i moves at lr x scale[i], a
/// zero factor holds it, and a factor list of another length is refused.
#[test]
fn adam_with_per_element_rates_matches_reference() {
    let ctx = ctx();
    let mut r = rng(31);
    let n = 3000;
    let h = hyper(false);
    let mut p = f64s(&noise(&mut r, n, -1.0, 1.0));
    let mut m = vec![0.0; n];
    let mut v = vec![0.0; n];
    let mut scale = f64s(&noise(&mut r, n, 0.0, 1.0));
    for s in scale.iter_mut().step_by(7) {
        *s = 0.0;
    }
    let to32 = |x: &[f64]| x.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    let (pg, mg, vg) = (
        upload(ctx, "p", &to32(&p)),
        upload(ctx, "m", &to32(&m)),
        upload(ctx, "v", &to32(&v)),
    );
    let sg = upload(ctx, "scale", &to32(&scale));
    let guard = GpuTensor::zeros(ctx, "guard", 1).unwrap();
    let adam = Adam::new(ctx).unwrap();
    let before = p.clone();
    for t in 1..=3u32 {
        let g = noise(&mut r, n, -1.0, 1.0);
        let gg = upload(ctx, "g", &g);
        run(ctx, "adam", |e| {
            let group = AdamGroup {
                lr_scale: Some(&sg),
                ..AdamGroup::new(&pg, &gg, &mg, &vg)
            };
            let guard = StepGuard {
                flags: &guard,
                slots: 0,
            };
            adam.guarded_step(ctx, e, &h, t, group, guard)
        });
        adam_step_scaled(&h, t, Some(&scale), &mut p, &f64s(&g), &mut m, &mut v);
    }
    let got = read(ctx, &pg);
    assert_close("scaled adam params", &got, &p, 1e-5, 1e-5);
    for i in (0..n).step_by(7) {
        assert_eq!(
            got[i] as f64, before[i] as f32 as f64,
            "element {i} has factor 0"
        );
    }
    let short = upload(ctx, "short scale", &[1.0f32; 10]);
    let g = upload(ctx, "g", &vec![0.5f32; n]);
    let mut enc = ctx.encoder("adam");
    let err = adam
        .guarded_step(
            ctx,
            &mut enc,
            &h,
            4,
            AdamGroup {
                lr_scale: Some(&short),
                ..AdamGroup::new(&pg, &g, &mg, &vg)
            },
            StepGuard {
                flags: &guard,
                slots: 0,
            },
        )
        .expect_err("10 factors for 3000 parameters");
    assert!(
        err.to_string()
            .contains("10 learning-rate factors for 3000"),
        "{err}"
    );
}

#[test]
fn masked_adam_leaves_zero_gradient_elements_untouched() {
    check(true);
}

/// Hard gradients: a NaN or an infinity leaves its element's parameter and moments as they
/// were (one NaN would otherwise poison the moments for good); a spike of 1e30 keeps the
/// moments finite and the element trains on afterwards; many zero gradients in a row decay
/// the moments without a NaN. GPU against the f64 twin, every value finite.
#[test]
fn adam_survives_nan_huge_and_long_zero_gradients() {
    let ctx = ctx();
    let h = AdamHyper {
        lr: 0.01,
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        skip_zero_grad: false,
    };
    let n = 6;
    let (mut p, mut m, mut v) = (vec![0.5f64; n], vec![0.0f64; n], vec![0.0f64; n]);
    let to32 = |x: &[f64]| x.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    let (pg, mg, vg) = (
        upload(ctx, "p", &to32(&p)),
        upload(ctx, "m", &to32(&m)),
        upload(ctx, "v", &to32(&v)),
    );
    let adam = Adam::new(ctx).unwrap();
    let mut worst = 0.0f64;
    for t in 1..=300u32 {
        // Elements: steady, NaN at step 5, +inf at step 6, a 1e30 spike at step 7, zero
        // after step 10, and -1e30 at every step.
        let g: Vec<f32> = (0..n)
            .map(|i| match (i, t) {
                (1, 5) => f32::NAN,
                (2, 6) => f32::INFINITY,
                (3, 7) => 1e30,
                (4, t) if t > 10 => 0.0,
                (5, _) => -1e30,
                _ => 0.1,
            })
            .collect();
        let gg = upload(ctx, "g", &g);
        run(ctx, "adam", |e| {
            adam.step(ctx, e, &h, t, AdamGroup::new(&pg, &gg, &mg, &vg))
        });
        adam_step(&h, t, &mut p, &f64s(&g), &mut m, &mut v);
        let (gp, gm, gv) = (read(ctx, &pg), read(ctx, &mg), read(ctx, &vg));
        for (got, want) in [(&gp, &p), (&gm, &m), (&gv, &v)] {
            assert!(
                got.iter().all(|x| x.is_finite()),
                "step {t}: a non-finite value on the GPU: {got:?}"
            );
            for (a, b) in got.iter().zip(want.iter()) {
                worst = nan_max(worst, (*a as f64 - b).abs() / b.abs().max(1.0));
            }
        }
    }
    println!("adam with NaN, inf, 1e30 and 290 zero gradients: worst relative difference to f64 {worst:.2e}");
    assert!(worst < 1e-4, "worst relative difference {worst}");
    // The elements hit by NaN and inf train on like the steady one; the spiked one keeps
    // moving the right way, with steps shrunk by the spike's second moment until it decays
    // (0.99 per step), as in PyTorch's Adam.
    let gp = read(ctx, &pg);
    assert!(
        gp[1] < 0.5 - 2.0 && gp[2] < 0.5 - 2.0,
        "NaN/inf elements kept training: {gp:?}"
    );
    assert!(gp[3] < 0.5 - 0.05, "the spiked element trains on: {gp:?}");
}

/// The optimiser's guard: a step in which any group's gradient holds a NaN or an infinity
/// changes no parameter and no moment of any group, and is counted against the groups that
/// caused it; the next finite step is applied as usual (the same as the f64 twin's).
#[test]
fn a_step_with_a_non_finite_gradient_is_not_applied_anywhere() {
    use ndvg_core::train::optim::SkippedSteps;
    use ndvg_core::train::{GroupSpec, Optimizer};
    let ctx = ctx();
    let specs = vec![
        GroupSpec {
            name: "grid",
            lr: 0.1,
            skip_zero_grad: false,
            frozen: false,
        },
        GroupSpec {
            name: "mlp",
            lr: 0.01,
            skip_zero_grad: false,
            frozen: false,
        },
    ];
    let mut opt = Optimizer::new(ctx, specs, &[vec![300, 200], vec![100]]).unwrap();
    let mut r = rng(4);
    let params: Vec<_> = [300, 200, 100]
        .iter()
        .map(|&n| upload(ctx, "p", &noise(&mut r, n, -1.0, 1.0)))
        .collect();
    let finite: Vec<Vec<f32>> = [300, 200, 100]
        .iter()
        .map(|&n| noise(&mut r, n, -1.0, 1.0))
        .collect();
    let before: Vec<Vec<f32>> = params.iter().map(|p| read(ctx, p)).collect();
    // The step's own flag: word 1 set (its samples overflowed their buffers), word 0 clear.
    let flag = GpuTensor::from_slice(ctx, "step flag", &[0u32, 1]).unwrap();
    let step = |opt: &mut Optimizer, grads: &[Vec<f32>], skip_if: Option<(&GpuTensor, usize)>| {
        let g: Vec<_> = grads.iter().map(|g| upload(ctx, "g", g)).collect();
        let groups = vec![
            vec![(&params[0], &g[0]), (&params[1], &g[1])],
            vec![(&params[2], &g[2])],
        ];
        run(ctx, "guarded step", |e| {
            opt.step(ctx, e, &groups, 1.0, skip_if)
        });
    };
    for bad in [f32::NAN, f32::INFINITY] {
        let mut grads = finite.clone();
        grads[2][37] = bad;
        step(&mut opt, &grads, None);
        for (p, b) in params.iter().zip(&before) {
            assert_eq!(&read(ctx, p), b, "a refused step changed a parameter");
        }
        assert_eq!(
            opt.take_skipped(ctx).unwrap(),
            SkippedSteps {
                steps: 1,
                groups: vec![("mlp", 1)],
                overflowed: 0
            }
        );
    }
    // A finite step whose flag is set is not applied either, and counts apart.
    step(&mut opt, &finite, Some((&flag, 1)));
    for (p, b) in params.iter().zip(&before) {
        assert_eq!(&read(ctx, p), b, "a flagged step changed a parameter");
    }
    assert_eq!(
        opt.take_skipped(ctx).unwrap(),
        SkippedSteps {
            steps: 1,
            groups: vec![],
            overflowed: 1
        }
    );
    // A finite step with its flag clear is applied: the same as the twin's first step (the
    // moments are still zero; the refused steps moved nothing but the step counter).
    step(&mut opt, &finite, Some((&flag, 0)));
    assert_eq!(opt.take_skipped(ctx).unwrap(), SkippedSteps::default());
    for (k, (lr, t)) in [(0.1, 0usize), (0.1, 1), (0.01, 2)].into_iter().enumerate() {
        let h = AdamHyper {
            lr,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            skip_zero_grad: false,
        };
        let (mut p, mut m, mut v) = (
            f64s(&before[t]),
            vec![0.0; before[t].len()],
            vec![0.0; before[t].len()],
        );
        adam_step(&h, 4, &mut p, &f64s(&finite[t]), &mut m, &mut v);
        assert_close(
            &format!("tensor {k} after the finite step"),
            &read(ctx, &params[t]),
            &p,
            1e-5,
            1e-5,
        );
    }
}
