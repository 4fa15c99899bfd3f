//! Misuse comes back as errors naming the kernel, never as a panic or a lost device.
use ndvg_core::data::Aabb;
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{DenseGrid, GridSample, MatrixView, Mlp};
use ndvg_core::{GpuTensor, NdvgError};
use ndvg_tests::*;

#[test]
fn undersized_buffers_are_rejected_with_the_kernel_name() {
    let ctx = ctx();
    let grid = DenseGrid::zeros(ctx, "g", 4, [3, 3, 3], Aabb::new([0.0; 3], [1.0; 3])).unwrap();
    let points = GpuTensor::empty(ctx, "points", 30).unwrap();
    let small = GpuTensor::empty(ctx, "values", 10).unwrap();
    let k = GridSample::new(ctx).unwrap();
    let mut enc = ctx.encoder("t");
    let err = k
        .forward(
            ctx,
            &mut enc,
            &grid,
            MatrixView::dense(&points, 3),
            10,
            MatrixView::dense(&small, 4),
        )
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("grid_sample.forward") && msg.contains("values"),
        "{msg}"
    );

    let mlp = Mlp::new(ctx, MlpShape::DEFORMATION).unwrap();
    let wrong = GpuTensor::empty(ctx, "params", 10).unwrap();
    let x = GpuTensor::empty(ctx, "x", 88).unwrap();
    let y = GpuTensor::empty(ctx, "y", 4).unwrap();
    let err = mlp
        .forward(
            ctx,
            &mut enc,
            &wrong,
            1,
            MatrixView::dense(&x, 88),
            MatrixView::dense(&y, 4),
        )
        .unwrap_err();
    assert!(matches!(err, NdvgError::InvalidArgument { .. }), "{err}");
}

#[test]
fn invalid_grids_and_shapes_are_errors() {
    let ctx = ctx();
    assert!(DenseGrid::zeros(ctx, "g", 1, [1, 3, 3], Aabb::new([0.0; 3], [1.0; 3])).is_err());
    assert!(
        DenseGrid::zeros(ctx, "g", 1, [3, 3, 3], Aabb::new([0.0; 3], [0.0, 1.0, 1.0])).is_err()
    );
    assert!(Mlp::new(
        ctx,
        MlpShape {
            in_dim: 7,
            hidden: 16,
            n_layers: 3,
            out_dim: 2
        }
    )
    .is_err());
    assert!(GpuTensor::empty(ctx, "huge", (ctx.max_binding_bytes() / 4 + 1) as usize).is_err());
}

#[test]
fn gpu_validation_errors_become_results() {
    let ctx = ctx();
    // Binding a buffer twice, read-only and writable, in one dispatch is a validation error.
    let grid = DenseGrid::zeros(ctx, "g", 1, [3, 3, 3], Aabb::new([0.0; 3], [1.0; 3])).unwrap();
    let t = GpuTensor::empty(ctx, "aliased", 64).unwrap();
    let k = GridSample::new(ctx).unwrap();
    let mut enc = ctx.encoder("aliasing");
    let recorded = k.forward(
        ctx,
        &mut enc,
        &grid,
        MatrixView::dense(&t, 3),
        4,
        MatrixView::dense(&t, 1),
    );
    let submitted = recorded.and_then(|_| ctx.submit("aliasing", enc));
    let err = submitted.expect_err("aliased read/write binding must be reported");
    assert!(matches!(err, NdvgError::Gpu { .. }), "{err}");
}

/// Buffers made for a model without motion or without a colour MLP hold one-value stand-ins
/// for those parts' intermediates: a model that has them is refused, naming the kernel.
#[test]
fn buffers_without_a_part_refuse_a_model_that_has_it() {
    use ndvg_core::model::{BufferParts, HostColor, HostDeformation, Model, ModelKernels};
    let ctx = ctx();
    let bounds = ndvg_core::data::Aabb {
        min: glam::Vec3::splat(-1.0),
        max: glam::Vec3::splat(1.0),
    };
    let (dres, rres) = ([3u32; 3], [3u32; 3]);
    let mlp = vec![0.0; MlpShape::DEFORMATION.n_params()];
    let model = Model::build(
        ctx,
        bounds,
        Some(HostDeformation::new(dres, &[0.0; 4 * 27], &mlp)),
        rres,
        &[0.0; 27],
        HostColor::Grid(&[0.0; 81]),
    )
    .unwrap();
    let k = ModelKernels::new(ctx).unwrap();
    let geom = GpuTensor::empty(ctx, "points", 4 * 8).unwrap();
    let static_bufs = k
        .buffers(
            ctx,
            8,
            1,
            BufferParts {
                motion: false,
                color_mlp: true,
            },
        )
        .unwrap();
    let mut enc = ctx.encoder("t");
    let msg = k
        .deform_and_density(ctx, &mut enc, &model, &geom, 8, &static_bufs)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("deform_and_density") && msg.contains("motion"),
        "{msg}"
    );
    // The same buffers serve a model without a deformation module.
    let still = Model::build(
        ctx,
        bounds,
        None,
        rres,
        &[0.0; 27],
        ndvg_core::model::HostColor::Grid(&[0.0; 81]),
    )
    .unwrap();
    k.deform_and_density(ctx, &mut enc, &still, &geom, 8, &static_bufs)
        .expect("a static model in static buffers");
}
