use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{MatrixView, Mlp, MlpGrads, MlpKernels};
use ndvg_core::reference::finite_difference;
use ndvg_core::reference::mlp::{mlp_backward, mlp_forward};
use ndvg_tests::*;
use rand::Rng;

/// He-style init so activations stay O(1) through the layers, with biases nonzero.
fn init_params(shape: &MlpShape, r: &mut rand::rngs::StdRng) -> Vec<f32> {
    let mut p = vec![0.0f32; shape.n_params()];
    for ((nin, nout), (w, b)) in shape.layers().into_iter().zip(shape.offsets()) {
        let s = (6.0 / nin as f32).sqrt();
        for v in &mut p[w..w + nin * nout] {
            *v = r.random_range(-s..s);
        }
        for v in &mut p[b..b + nout] {
            *v = r.random_range(-0.3..0.3);
        }
    }
    p
}

fn check_shape(shape: MlpShape, n: usize, seed: u64, kernels: MlpKernels) {
    check_mlp(Mlp::with_kernels(ctx(), shape, kernels).unwrap(), n, seed);
}

fn check_mlp(mlp: Mlp, n: usize, seed: u64) {
    let ctx = ctx();
    let shape = mlp.shape;
    let mut r = rng(seed);
    let params = init_params(&shape, &mut r);
    let x = noise(&mut r, n * shape.in_dim, -1.0, 1.0);
    let p_gpu = upload(ctx, "params", &params);
    let x_gpu = upload(ctx, "x", &x);
    let out = noisy(ctx, &mut r, "y", n * shape.out_dim);
    run(ctx, "mlp forward", |e| {
        mlp.forward(
            ctx,
            e,
            &p_gpu,
            n as u32,
            MatrixView::dense(&x_gpu, shape.in_dim as u32),
            MatrixView::dense(&out, shape.out_dim as u32),
        )
    });
    let want = mlp_forward(&shape, &f64s(&params), &f64s(&x));
    assert_close("mlp forward", &read(ctx, &out), &want, 1e-4, 1e-4);

    let go = noise(&mut r, n * shape.out_dim, -1.0, 1.0);
    let go_gpu = upload(ctx, "gy", &go);
    let gp_init = noise(&mut r, shape.n_params(), -1.0, 1.0);
    let gp = upload(ctx, "gparams", &gp_init);
    let gx = noisy(ctx, &mut r, "gx", n * shape.in_dim);
    let ws = mlp.workspace(ctx).unwrap();
    run(ctx, "mlp backward", |e| {
        mlp.backward(
            ctx,
            e,
            &p_gpu,
            n as u32,
            MatrixView::dense(&x_gpu, shape.in_dim as u32),
            MlpGrads {
                output: MatrixView::dense(&go_gpu, shape.out_dim as u32),
                input: Some(MatrixView::dense(&gx, shape.in_dim as u32)),
                params: &gp,
                workspace: &ws,
            },
        )
    });
    let (want_p, want_x) = mlp_backward(&shape, &f64s(&params), &f64s(&x), &f64s(&go));
    let got_p: Vec<f64> = read(ctx, &gp)
        .iter()
        .zip(&gp_init)
        .map(|(a, b)| *a as f64 - *b as f64)
        .collect();
    let got_x = f64s(&read(ctx, &gx));
    assert_rel("weight gradient vs reference", &got_p, &want_p, 1e-4);
    assert_rel("input gradient vs reference", &got_x, &want_x, 1e-4);

    // Central differences of the f64 forward on a few rows: every input, and a sample of
    // parameters from every layer.
    let rows = 4;
    let loss = |p: &[f64], xs: &[f64]| -> f64 {
        mlp_forward(&shape, p, xs)
            .iter()
            .zip(&go)
            .map(|(a, b)| a * *b as f64)
            .sum()
    };
    let xs = f64s(&x[..rows * shape.in_dim]);
    let p64 = f64s(&params);
    let fd_x = finite_difference(&xs, 1e-6, |v| loss(&p64, v));
    let (ref_p_rows, ref_x_rows) =
        mlp_backward(&shape, &p64, &xs, &f64s(&go[..rows * shape.out_dim]));
    assert_rel(
        "reference input gradient vs finite differences",
        &ref_x_rows,
        &fd_x,
        1e-6,
    );
    let picks: Vec<usize> = (0..60)
        .map(|_| r.random_range(0..shape.n_params()))
        .collect();
    let fd_p: Vec<f64> = picks
        .iter()
        .map(|&i| {
            let mut pp = p64.clone();
            pp[i] += 1e-6;
            let a = loss(&pp, &xs);
            pp[i] -= 2e-6;
            (a - loss(&pp, &xs)) / 2e-6
        })
        .collect();
    let picked: Vec<f64> = picks.iter().map(|&i| ref_p_rows[i]).collect();
    assert_rel(
        "reference weight gradient vs finite differences",
        &picked,
        &fd_p,
        1e-6,
    );

    // And the GPU backward of the same rows directly against the finite differences.
    let gp_rows = upload(ctx, "gparams rows", &gp_init);
    run(ctx, "mlp backward rows", |e| {
        mlp.backward(
            ctx,
            e,
            &p_gpu,
            rows as u32,
            MatrixView::dense(&x_gpu, shape.in_dim as u32),
            MlpGrads {
                output: MatrixView::dense(&go_gpu, shape.out_dim as u32),
                input: Some(MatrixView::dense(&gx, shape.in_dim as u32)),
                params: &gp_rows,
                workspace: &ws,
            },
        )
    });
    let gpu_x = f64s(&read(ctx, &gx)[..rows * shape.in_dim]);
    assert_rel(
        "GPU input gradient vs finite differences",
        &gpu_x,
        &fd_x,
        1e-3,
    );
    let gpu_p: Vec<f64> = read(ctx, &gp_rows)
        .iter()
        .zip(&gp_init)
        .map(|(a, b)| *a as f64 - *b as f64)
        .collect();
    let gpu_picked: Vec<f64> = picks.iter().map(|&i| gpu_p[i]).collect();
    assert_rel(
        "GPU weight gradient vs finite differences",
        &gpu_picked,
        &fd_p,
        1e-3,
    );
    let _ = ref_p_rows;
}

/// The subgroup kernels, which `Mlp::new` picks wherever the adapter has subgroups of 8 or
/// more lanes (lavapipe has 8).
fn subgroup_kernels() -> MlpKernels {
    let ctx = ctx();
    let mlp = Mlp::new(ctx, MlpShape::DEFORMATION).unwrap();
    match ctx.subgroup_min_size() {
        Some(s) if s >= 8 => assert_eq!(mlp.kernels, MlpKernels::Subgroups, "subgroups of {s} lanes, but Mlp::new chose {:?}", mlp.kernels),
        other => panic!("adapter '{}' has no subgroups of 8 or more lanes ({other:?}); the subgroup kernels cannot be tested here", ctx.adapter_name()),
    }
    MlpKernels::Subgroups
}

/// The shape the small-shape tests share, so each kernel family compiles it once: widths of
/// 4 and 10 vec4s (no full chunk of 8 at the input, a partial one in the hidden layers).
const SMALL: MlpShape = MlpShape {
    in_dim: 16,
    hidden: 40,
    n_layers: 3,
    out_dim: 5,
};

/// Raw rows (in a wider matrix, at an offset) that the kernels encode as they load them:
/// the same outputs and gradients as the f64 MLP on the encoded rows, the input gradient in
/// encoded columns. With `asked` columns, only those get an input gradient and the others
/// keep what the buffer held.
fn check_encoded(
    shape: MlpShape,
    encoding: ndvg_core::kernels::InputEncoding,
    n: usize,
    seed: u64,
    kernels: MlpKernels,
    asked: Option<usize>,
) {
    use ndvg_core::kernels::MlpOptions;
    use ndvg_core::reference::encoding::encode_rows;
    let ctx = ctx();
    let (rw, ew) = (encoding.raw_width(), encoding.encoded_width());
    let mut r = rng(seed);
    let params = init_params(&shape, &mut r);
    let raw = noise(&mut r, n * rw, -1.5, 1.5);
    let (stride, offset) = (rw + 3, 2);
    let mut wide = noise(&mut r, n * stride + offset, 50.0, 60.0);
    for row in 0..n {
        wide[offset + row * stride..offset + row * stride + rw]
            .copy_from_slice(&raw[row * rw..(row + 1) * rw]);
    }
    let encoded = encode_rows(&encoding, &f64s(&raw));
    let want_y = mlp_forward(&shape, &f64s(&params), &encoded);
    let go = noise(&mut r, n * shape.out_dim, -1.0, 1.0);
    let (want_p, want_x) = mlp_backward(&shape, &f64s(&params), &encoded, &f64s(&go));
    let what = format!("{kernels:?} {shape:?} encoded");
    let mut mlp = Mlp::with_options(
        ctx,
        shape,
        MlpOptions {
            kernels: Some(kernels),
            encoding: Some(encoding),
            ..Default::default()
        },
    )
    .unwrap();
    if let Some(columns) = asked {
        mlp = mlp.with_input_grad_columns(columns).unwrap();
    }
    assert_eq!(mlp.input_width(), rw);
    let (p_gpu, x_gpu, go_gpu) = (
        upload(ctx, "p", &params),
        upload(ctx, "raw", &wide),
        upload(ctx, "g", &go),
    );
    let input = MatrixView {
        tensor: &x_gpu,
        stride: stride as u32,
        offset: offset as u32,
    };
    let y = noisy(ctx, &mut r, "y", n * shape.out_dim);
    run(ctx, "mlp forward", |e| {
        mlp.forward(
            ctx,
            e,
            &p_gpu,
            n as u32,
            input,
            MatrixView::dense(&y, shape.out_dim as u32),
        )
    });
    assert_close(
        &format!("{what}: forward"),
        &read(ctx, &y),
        &want_y,
        1e-4,
        1e-4,
    );
    let gp = upload(ctx, "gp", &vec![0.0; shape.n_params()]);
    let before = noise(&mut r, n * ew, -10.0, 10.0);
    let gx = upload(ctx, "gx", &before);
    let ws = mlp.workspace(ctx).unwrap();
    run(ctx, "mlp backward", |e| {
        mlp.backward(
            ctx,
            e,
            &p_gpu,
            n as u32,
            input,
            MlpGrads {
                output: MatrixView::dense(&go_gpu, shape.out_dim as u32),
                input: Some(MatrixView::dense(&gx, ew as u32)),
                params: &gp,
                workspace: &ws,
            },
        )
    });
    assert_rel(
        &format!("{what}: weight gradient"),
        &f64s(&read(ctx, &gp)),
        &want_p,
        1e-4,
    );
    let columns = asked.map_or(ew, |c| c.div_ceil(4) * 4);
    check_input_gradient(&what, &read(ctx, &gx), &want_x, &before, ew, columns);
}

/// An input gradient of `width` columns whose first `columns` were asked for: those match
/// the reference, the others keep what the buffer held `before`.
fn check_input_gradient(
    what: &str,
    got: &[f32],
    want: &[f64],
    before: &[f32],
    width: usize,
    columns: usize,
) {
    let (mut got_asked, mut want_asked, mut rest, mut want_rest) = (vec![], vec![], vec![], vec![]);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        if i % width < columns {
            got_asked.push(*g as f64);
            want_asked.push(*w);
        } else {
            rest.push(*g);
            want_rest.push(before[i]);
        }
    }
    assert_rel(
        &format!("{what}: asked input-gradient columns"),
        &got_asked,
        &want_asked,
        1e-4,
    );
    assert_eq!(
        rest, want_rest,
        "{what}: the columns not asked for are left as they were"
    );
}

// NDVG's two shapes run with the kernels and the encoded input a training step uses on this
// adapter, so the variants compiled here are the ones every training test compiles too (the
// driver's shader cache shares them between test processes). The other kernel families and
// the plain input are checked on small shapes, which take the same code paths (partial and
// full chunks, several tiles per workgroup) at a fraction of the compile time.

#[test]
fn deformation_mlp_88_64_64_64_4() {
    // More rows than 256 workgroups x 16 rows, so workgroups loop over several tiles; only the
    // first 44 input columns lead to a parameter, as in a step.
    let kernels = subgroup_kernels();
    assert!(
        Mlp::with_kernels(ctx(), MlpShape::DEFORMATION, kernels)
            .unwrap()
            .uniform_weights(),
        "the deformation MLP's weights fit lavapipe's 64 KiB uniform bindings"
    );
    check_encoded(
        MlpShape::DEFORMATION,
        ndvg_core::kernels::InputEncoding::DEFORMATION,
        9001,
        20,
        kernels,
        Some(44),
    );
}

#[test]
fn color_mlp_72_128_128_3() {
    let kernels = subgroup_kernels();
    assert!(
        Mlp::with_kernels(ctx(), MlpShape::COLOR, kernels)
            .unwrap()
            .uniform_weights(),
        "each of the colour MLP's weight groups fits a 64 KiB uniform binding"
    );
    check_encoded(
        MlpShape::COLOR,
        ndvg_core::kernels::InputEncoding::COLOR,
        777,
        21,
        kernels,
        None,
    );
}

#[test]
fn subgroup_kernels_with_storage_weights() {
    // The same kernels where the weights do not fit uniform bindings: read from storage.
    let _ = subgroup_kernels();
    let mlp = Mlp::with_storage_weights(ctx(), SMALL).unwrap();
    assert!(!mlp.uniform_weights());
    check_mlp(mlp, 301, 26);
}

#[test]
fn every_kernel_family_with_partial_chunks() {
    // 37 rows leave the last workgroup partly empty; 9001 rows make workgroups loop over
    // several tiles.
    for (kernels, seed) in [
        (subgroup_kernels(), 25),
        (MlpKernels::Portable, 33),
        (MlpKernels::Tiled, 34),
    ] {
        check_shape(SMALL, 37, seed, kernels);
        check_shape(SMALL, 9001, seed + 100, kernels);
    }
}

#[test]
fn one_hidden_width_and_a_wide_output() {
    // Two layers (no hidden-to-hidden weights), and an output wider than every layer input.
    let shape = MlpShape {
        in_dim: 16,
        hidden: 64,
        n_layers: 2,
        out_dim: 70,
    };
    for (kernels, seed) in [
        (subgroup_kernels(), 28),
        (MlpKernels::Tiled, 35),
        (MlpKernels::Portable, 42),
    ] {
        check_shape(shape, 45, seed, kernels);
    }
}

#[test]
fn backward_accumulates_across_calls() {
    // The second call's rows are fewer: the tiled kernels' slots are rewritten whole, not
    // cleared, so a slot the second call leaves without rows must still add nothing.
    let ctx = ctx();
    let shape = SMALL;
    let mut r = rng(22);
    let n = 50;
    let params = init_params(&shape, &mut r);
    let x = noise(&mut r, n * 16, -1.0, 1.0);
    let go = noise(&mut r, n * 5, -1.0, 1.0);
    let (want_all, _) = mlp_backward(&shape, &f64s(&params), &f64s(&x), &f64s(&go));
    let (want_few, _) = mlp_backward(
        &shape,
        &f64s(&params),
        &f64s(&x[..9 * 16]),
        &f64s(&go[..9 * 5]),
    );
    let sum: Vec<f64> = want_all.iter().zip(&want_few).map(|(a, b)| a + b).collect();
    for kernels in [subgroup_kernels(), MlpKernels::Portable, MlpKernels::Tiled] {
        let mlp = Mlp::with_kernels(ctx, shape, kernels).unwrap();
        let (p_gpu, x_gpu, go_gpu) = (
            upload(ctx, "p", &params),
            upload(ctx, "x", &x),
            upload(ctx, "g", &go),
        );
        let gp = upload(ctx, "gp", &vec![0.0; shape.n_params()]);
        let ws = mlp.workspace(ctx).unwrap();
        for rows in [n, 9] {
            run(ctx, "mlp backward", |e| {
                mlp.backward(
                    ctx,
                    e,
                    &p_gpu,
                    rows as u32,
                    MatrixView::dense(&x_gpu, 16),
                    MlpGrads {
                        output: MatrixView::dense(&go_gpu, 5),
                        input: None,
                        params: &gp,
                        workspace: &ws,
                    },
                )
            });
        }
        assert_rel(
            &format!("{kernels:?}: two backward calls add up"),
            &f64s(&read(ctx, &gp)),
            &sum,
            1e-5,
        );
    }
}

#[test]
fn tiled_kernels_are_chosen_for_gpus_only() {
    // lavapipe (subgroups of 8, a CPU adapter) keeps the kernels written for it; the tiled
    // ones build here for the tests, with several tiles per workgroup at these sizes.
    let ctx = ctx();
    assert_ne!(
        Mlp::preferred_kernels(ctx, &MlpShape::COLOR),
        MlpKernels::Tiled,
        "adapter '{}'",
        ctx.adapter_name()
    );
    for shape in [MlpShape::DEFORMATION, MlpShape::COLOR] {
        let mlp = Mlp::with_kernels(ctx, shape, MlpKernels::Tiled).unwrap();
        assert_eq!(mlp.kernels, MlpKernels::Tiled);
        assert!(
            mlp.rows_per_group() >= 8 && mlp.rows_per_group().is_multiple_of(2),
            "{}",
            mlp.rows_per_group()
        );
    }
}

#[test]
fn input_gradient_of_the_asked_columns_only() {
    // Only the asked input columns (rounded up to whole vec4s) get a gradient; the others
    // keep what the buffer held (the deformation MLP's use, checked on its own shape with the
    // subgroup kernels above).
    let ctx = ctx();
    let shape = SMALL;
    let n = 300;
    let mut r = rng(27);
    let params = init_params(&shape, &mut r);
    let x = noise(&mut r, n * shape.in_dim, -1.0, 1.0);
    let go = noise(&mut r, n * shape.out_dim, -1.0, 1.0);
    let before = noise(&mut r, n * shape.in_dim, -1.0, 1.0);
    let (want_p, want_x) = mlp_backward(&shape, &f64s(&params), &f64s(&x), &f64s(&go));
    for kernels in [subgroup_kernels(), MlpKernels::Portable, MlpKernels::Tiled] {
        let mlp = Mlp::with_kernels(ctx, shape, kernels)
            .unwrap()
            .with_input_grad_columns(6)
            .unwrap();
        let (p_gpu, x_gpu, go_gpu) = (
            upload(ctx, "p", &params),
            upload(ctx, "x", &x),
            upload(ctx, "g", &go),
        );
        let gp = upload(ctx, "gp", &vec![0.0; shape.n_params()]);
        let gx = upload(ctx, "gx", &before);
        let ws = mlp.workspace(ctx).unwrap();
        run(ctx, "mlp backward", |e| {
            mlp.backward(
                ctx,
                e,
                &p_gpu,
                n as u32,
                MatrixView::dense(&x_gpu, 16),
                MlpGrads {
                    output: MatrixView::dense(&go_gpu, 5),
                    input: Some(MatrixView::dense(&gx, 16)),
                    params: &gp,
                    workspace: &ws,
                },
            )
        });
        check_input_gradient(
            &format!("{kernels:?}"),
            &read(ctx, &gx),
            &want_x,
            &before,
            16,
            8,
        );
        assert_rel(
            &format!("{kernels:?}: weight gradient"),
            &f64s(&read(ctx, &gp)),
            &want_p,
            1e-4,
        );
    }
    assert!(Mlp::new(ctx, MlpShape::DEFORMATION)
        .unwrap()
        .with_input_grad_columns(89)
        .is_err());
}

#[test]
fn encoded_input_matches_the_encoding_then_the_mlp() {
    // Every kernel family on a small encoding of three segments (one of raw values only);
    // NDVG's own encodings run with the subgroup kernels in the shape tests above.
    use ndvg_core::kernels::mlp::EncodedSegment;
    use ndvg_core::kernels::{InputEncoding, MlpOptions};
    const SMALL_ENCODING: InputEncoding = InputEncoding {
        segments: &[
            EncodedSegment { dims: 4, freqs: 1 },
            EncodedSegment { dims: 1, freqs: 1 },
            EncodedSegment { dims: 1, freqs: 0 },
        ],
    };
    let small = MlpShape {
        in_dim: 16,
        hidden: 16,
        n_layers: 3,
        out_dim: 5,
    };
    for (kernels, seed) in [
        (subgroup_kernels(), 36),
        (MlpKernels::Portable, 37),
        (MlpKernels::Tiled, 38),
    ] {
        check_encoded(small, SMALL_ENCODING, 301, seed, kernels, None);
    }
    // An encoding must produce the shape's input width.
    let wrong = MlpOptions {
        encoding: Some(InputEncoding::COLOR),
        ..Default::default()
    };
    let e = Mlp::with_options(ctx(), MlpShape::DEFORMATION, wrong)
        .err()
        .expect("a 72-wide encoding for an 88-wide input")
        .to_string();
    assert!(e.contains("88") && e.contains("72"), "{e}");
}
