//! Misuse comes back as errors naming the kernel, never as a panic or a lost device.
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{DenseGrid, GridSample, MatrixView, Mlp};
use ndvg_core::{GpuTensor, NdvgError};
use ndvg_tests::*;

#[test]
fn undersized_buffers_are_rejected_with_the_kernel_name() {
    let ctx = ctx();
    let grid = DenseGrid::zeros(ctx, "g", 4, [3, 3, 3], [0.0; 3], [1.0; 3]).unwrap();
    let points = GpuTensor::empty(ctx, "points", 30).unwrap();
    let small = GpuTensor::empty(ctx, "values", 10).unwrap();
    let k = GridSample::new(ctx).unwrap();
    let mut enc = ctx.encoder("t");
    let err = k.forward(ctx, &mut enc, &grid, MatrixView::dense(&points, 3), 10, MatrixView::dense(&small, 4)).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("grid_sample.forward") && msg.contains("values"), "{msg}");

    let mlp = Mlp::new(ctx, MlpShape::DEFORMATION).unwrap();
    let wrong = GpuTensor::empty(ctx, "params", 10).unwrap();
    let x = GpuTensor::empty(ctx, "x", 88).unwrap();
    let y = GpuTensor::empty(ctx, "y", 4).unwrap();
    let err = mlp.forward(ctx, &mut enc, &wrong, 1, MatrixView::dense(&x, 88), MatrixView::dense(&y, 4)).unwrap_err();
    assert!(matches!(err, NdvgError::InvalidArgument { .. }), "{err}");
}

#[test]
fn invalid_grids_and_shapes_are_errors() {
    let ctx = ctx();
    assert!(DenseGrid::zeros(ctx, "g", 1, [1, 3, 3], [0.0; 3], [1.0; 3]).is_err());
    assert!(DenseGrid::zeros(ctx, "g", 1, [3, 3, 3], [0.0; 3], [0.0, 1.0, 1.0]).is_err());
    assert!(Mlp::new(ctx, MlpShape { in_dim: 7, hidden: 16, n_layers: 3, out_dim: 2 }).is_err());
    assert!(GpuTensor::empty(ctx, "huge", (ctx.max_binding_bytes() / 4 + 1) as usize).is_err());
}

#[test]
fn gpu_validation_errors_become_results() {
    let ctx = ctx();
    // Binding a buffer twice, read-only and writable, in one dispatch is a validation error.
    let grid = DenseGrid::zeros(ctx, "g", 1, [3, 3, 3], [0.0; 3], [1.0; 3]).unwrap();
    let t = GpuTensor::empty(ctx, "aliased", 64).unwrap();
    let k = GridSample::new(ctx).unwrap();
    let mut enc = ctx.encoder("aliasing");
    let recorded = k.forward(ctx, &mut enc, &grid, MatrixView::dense(&t, 3), 4, MatrixView::dense(&t, 1));
    let submitted = recorded.and_then(|_| ctx.submit("aliasing", enc));
    let err = submitted.expect_err("aliased read/write binding must be reported");
    assert!(matches!(err, NdvgError::Gpu { .. }), "{err}");
}
