use ndvg_core::data::Aabb;
use ndvg_core::kernels::{DenseGrid, TotalVariation};
use ndvg_core::reference::finite_difference;
use ndvg_core::reference::total_variation::{total_variation, total_variation_grad};
use ndvg_tests::*;

#[test]
fn value_and_gradient_match_reference_and_finite_differences() {
    let ctx = ctx();
    let mut r = rng(40);
    let (c, res) = (4u32, [6u32, 5, 7]);
    let n = c as usize * 210;
    let data = noise(&mut r, n, -1.0, 1.0);
    // Two channels per chunk: the loss's means run over all chunks together.
    let grid = DenseGrid::from_data(
        ctx,
        "g",
        c,
        res,
        Aabb::new([0.0; 3], [1.0; 3]),
        Some(&data),
        Some(2 * 210 * 4),
    )
    .unwrap();
    assert_eq!(grid.chunks.len(), 2);
    let tv = TotalVariation::new(ctx).unwrap();
    let weight = 0.7;
    let got = tv.value(ctx, &grid, weight).unwrap();
    let res_us = res.map(|x| x as usize);
    let want = weight as f64 * total_variation(c as usize, res_us, &f64s(&data));
    assert!(
        (got - want).abs() < 1e-5 * want.abs().max(1.0),
        "tv value {got} vs {want}"
    );

    let init = noise(&mut r, n, -1.0, 1.0);
    let grad = DenseGrid::from_data(
        ctx,
        "grad",
        c,
        res,
        Aabb::new([0.0; 3], [1.0; 3]),
        Some(&init),
        Some(2 * 210 * 4),
    )
    .unwrap();
    run(ctx, "tv grad", |e| {
        tv.add_grad(ctx, e, &grid, &grad, weight)
    });
    let got_g: Vec<f64> = grad
        .read(ctx)
        .unwrap()
        .iter()
        .zip(&init)
        .map(|(a, b)| (*a - *b) as f64)
        .collect();
    let want_g: Vec<f64> = total_variation_grad(c as usize, res_us, &f64s(&data))
        .iter()
        .map(|g| g * weight as f64)
        .collect();
    assert_rel("tv gradient vs reference", &got_g, &want_g, 1e-4);
    // Random values keep every second difference away from the kink at 0.
    let fd = finite_difference(&f64s(&data), 1e-6, |g| {
        weight as f64 * total_variation(c as usize, res_us, g)
    });
    assert_rel("tv gradient vs finite differences", &got_g, &fd, 1e-3);
}
