use ndvg_core::data::Aabb;
use ndvg_core::kernels::{DenseGrid, GridOps};
use ndvg_core::reference::grid::{max_pool3, resample};
use ndvg_tests::*;

#[test]
fn resample_up_and_down_matches_reference() {
    let ctx = ctx();
    let mut r = rng(50);
    let (c, src_res) = (3u32, [5u32, 4, 6]);
    let data = noise(&mut r, 3 * 120, -1.0, 1.0);
    let ops = GridOps::new(ctx).unwrap();
    for chunk in [None, Some(120 * 4)] {
        let grid = DenseGrid::from_data(
            ctx,
            "src",
            c,
            src_res,
            Aabb::new([0.0; 3], [1.0; 3]),
            Some(&data),
            chunk,
        )
        .unwrap();
        for dst_res in [[9u32, 7, 11], [3, 2, 4], [5, 4, 6]] {
            let out = ops.resample(ctx, &grid, dst_res, "dst").unwrap();
            let want = resample(
                3,
                src_res.map(|x| x as usize),
                &f64s(&data),
                dst_res.map(|x| x as usize),
            );
            assert_close("resample", &out.read(ctx).unwrap(), &want, 1e-5, 1e-5);
        }
    }
}

#[test]
fn resample_to_same_size_is_identity() {
    let ctx = ctx();
    let mut r = rng(51);
    let data = noise(&mut r, 2 * 60, -1.0, 1.0);
    let grid = DenseGrid::from_data(
        ctx,
        "src",
        2,
        [3, 4, 5],
        Aabb::new([0.0; 3], [1.0; 3]),
        Some(&data),
        None,
    )
    .unwrap();
    let out = GridOps::new(ctx)
        .unwrap()
        .resample(ctx, &grid, [3, 4, 5], "dst")
        .unwrap();
    assert_close("identity", &out.read(ctx).unwrap(), &f64s(&data), 1e-6, 0.0);
}

#[test]
fn max_pool_matches_reference() {
    let ctx = ctx();
    let mut r = rng(52);
    let res = [6u32, 5, 4];
    let data = noise(&mut r, 2 * 120, -1.0, 1.0);
    let grid = DenseGrid::from_data(
        ctx,
        "src",
        2,
        res,
        Aabb::new([0.0; 3], [1.0; 3]),
        Some(&data),
        Some(120 * 4),
    )
    .unwrap();
    let out = GridOps::new(ctx)
        .unwrap()
        .max_pool3(ctx, &grid, "pooled")
        .unwrap();
    let want = max_pool3(2, res.map(|x| x as usize), &f64s(&data));
    assert_close("max pool", &out.read(ctx).unwrap(), &want, 0.0, 0.0);
}
