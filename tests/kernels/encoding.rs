use ndvg_core::kernels::encoding::{EncodingGrads, EncodingShape};
use ndvg_core::kernels::{MatrixView, PositionalEncoding};
use ndvg_core::reference::encoding::{
    encoded_width, positional_encoding, positional_encoding_backward,
};
use ndvg_core::reference::finite_difference;
use ndvg_tests::*;

#[test]
fn forward_matches_reference_in_strided_columns() {
    let ctx = ctx();
    let mut r = rng(10);
    let (n, dims, freqs) = (257usize, 3usize, 5usize);
    let width = encoded_width(dims, freqs);
    // Inputs at columns 1..4 of rows of 5; output at columns 7..40 of rows of 50.
    let x = noise(&mut r, n * 5, -1.5, 1.5);
    let input = upload(ctx, "x", &x);
    let out = noisy(ctx, &mut r, "pe", n * 50);
    let before = read(ctx, &out);
    let k = PositionalEncoding::new(ctx).unwrap();
    let shape = EncodingShape {
        dims: dims as u32,
        n_freqs: freqs as u32,
    };
    run(ctx, "pe", |e| {
        k.forward(
            ctx,
            e,
            n as u32,
            shape,
            MatrixView::columns(&input, 5, 1),
            MatrixView::columns(&out, 50, 7),
        )
    });
    let xs: Vec<f64> = (0..n)
        .flat_map(|i| (0..dims).map(move |d| (i, d)))
        .map(|(i, d)| x[i * 5 + 1 + d] as f64)
        .collect();
    let want = positional_encoding(&xs, dims, freqs);
    let mut expect = f64s(&before);
    for i in 0..n {
        for j in 0..width {
            expect[i * 50 + 7 + j] = want[i * width + j];
        }
    }
    assert_close("positional encoding", &read(ctx, &out), &expect, 2e-5, 1e-5);
}

#[test]
fn backward_matches_finite_differences_and_accumulates() {
    let ctx = ctx();
    let mut r = rng(11);
    let (n, dims, freqs) = (64usize, 4usize, 5usize);
    let width = encoded_width(dims, freqs);
    let x = noise(&mut r, n * dims, -1.0, 1.0);
    let go = noise(&mut r, n * width, -1.0, 1.0);
    let input = upload(ctx, "x", &x);
    let grad_out = upload(ctx, "g", &go);
    let init = noise(&mut r, n * dims, -1.0, 1.0);
    let grad_in = upload(ctx, "gx", &init);
    let k = PositionalEncoding::new(ctx).unwrap();
    let shape = EncodingShape {
        dims: dims as u32,
        n_freqs: freqs as u32,
    };
    run(ctx, "pe backward", |e| {
        k.backward(
            ctx,
            e,
            n as u32,
            shape,
            MatrixView::dense(&input, dims as u32),
            EncodingGrads {
                output: MatrixView::dense(&grad_out, width as u32),
                input: MatrixView::dense(&grad_in, dims as u32),
                accumulate: true,
            },
        )
    });
    let got: Vec<f64> = read(ctx, &grad_in)
        .iter()
        .zip(&init)
        .map(|(a, b)| (*a - *b) as f64)
        .collect();
    let want = positional_encoding_backward(&f64s(&x), dims, freqs, &f64s(&go));
    assert_rel("pe backward vs reference", &got, &want, 1e-5);
    let fd = finite_difference(&f64s(&x), 1e-5, |v| {
        positional_encoding(v, dims, freqs)
            .iter()
            .zip(&go)
            .map(|(a, b)| a * *b as f64)
            .sum()
    });
    assert_rel("pe backward vs finite differences", &got, &fd, 1e-3);
    // Overwrite mode replaces the noise.
    run(ctx, "pe backward overwrite", |e| {
        k.backward(
            ctx,
            e,
            n as u32,
            shape,
            MatrixView::dense(&input, dims as u32),
            EncodingGrads {
                output: MatrixView::dense(&grad_out, width as u32),
                input: MatrixView::dense(&grad_in, dims as u32),
                accumulate: false,
            },
        )
    });
    assert_rel(
        "pe backward overwrite",
        &f64s(&read(ctx, &grad_in)),
        &want,
        1e-5,
    );
}
