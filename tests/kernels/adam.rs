use ndvg_core::kernels::{Adam, AdamHyper};
use ndvg_core::reference::adam::adam_step;
use ndvg_tests::*;

fn check(skip_zero_grad: bool) {
    let ctx = ctx();
    let mut r = rng(30);
    let n = 5000;
    let h = AdamHyper { lr: 0.1, beta1: 0.9, beta2: 0.99, eps: 1e-8, skip_zero_grad };
    let mut p = f64s(&noise(&mut r, n, -1.0, 1.0));
    let mut m = f64s(&noise(&mut r, n, -0.1, 0.1));
    let mut v = f64s(&noise(&mut r, n, 0.0, 0.1));
    let to32 = |x: &[f64]| x.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    let (pg, mg, vg) = (upload(ctx, "p", &to32(&p)), upload(ctx, "m", &to32(&m)), upload(ctx, "v", &to32(&v)));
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
        let hl = AdamHyper { lr: h.lr * 0.1f64.powf(t as f64 / 20.0), ..h };
        run(ctx, "adam", |e| adam.step(ctx, e, &hl, t, &pg, &gg, &mg, &vg));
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

#[test]
fn masked_adam_leaves_zero_gradient_elements_untouched() {
    check(true);
}
