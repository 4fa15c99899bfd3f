//! Row counts that stay on the device (`gpu::rows`, `kernels::counts`): the count clamped to
//! the capacity with an overflow flag and dispatch records split as `groups_1d` splits them,
//! and kernels run over a compaction's device count giving what they give over the same
//! count passed from the host, without touching the rows past it.

use ndvg_core::gpu::{groups_1d, DeviceRows, Rows};
use ndvg_core::kernels::mlp::MlpShape;
use ndvg_core::kernels::{Compaction, MatrixView, Mlp, MlpGrads, MlpKernels, RowCounter, Scan};
use ndvg_core::model::{Glue, IndexedRows};
use ndvg_core::GpuTensor;
use ndvg_tests::*;
use rand::Rng;

#[test]
fn device_counts_are_clamped_flagged_and_split_like_groups_1d() {
    let ctx = ctx();
    let counter = RowCounter::new(ctx).unwrap();
    let capacity = 20_000_000;
    // Sizes in any order, repeated: the records are kept once each, smallest first.
    let rows = DeviceRows::new(ctx, "rows", capacity, &[256, 64, 16, 64]).unwrap();
    assert_eq!(rows.rows_per_group, [16, 64, 256]);
    // 10 million rows in workgroups of 16 take more than 65,535 workgroups: a 2D split.
    for raw in [0u32, 1, 100, 10_000_000, 30_000_000] {
        let raw_t = GpuTensor::from_slice(ctx, "raw count", &[raw]).unwrap();
        run(ctx, "row args", |e| counter.record(ctx, e, &raw_t, &rows));
        let words = rows.words.read_u32(ctx).unwrap();
        let n = raw.min(capacity);
        assert_eq!(
            words[..3],
            [n, (raw > capacity) as u32, raw],
            "count, overflow flag and raw count of {raw}"
        );
        for (i, &per) in rows.rows_per_group.iter().enumerate() {
            let at = DeviceRows::HEADER_WORDS + 3 * i;
            assert_eq!(
                words[at..at + 3],
                groups_1d(n as u64, per),
                "record for {per} rows per workgroup, {n} rows"
            );
        }
    }
    assert!(
        DeviceRows::new(ctx, "none", 8, &[]).is_err()
            && DeviceRows::new(ctx, "zero", 8, &[0]).is_err()
    );
}

#[test]
fn kernels_over_a_device_count_match_the_host_count() {
    let ctx = ctx();
    let mut r = rng(131);
    // The small shape of the MLP tests, so its kernels compile once for both.
    let shape = MlpShape {
        in_dim: 16,
        hidden: 40,
        n_layers: 3,
        out_dim: 5,
    };
    let glue = Glue::new(ctx).unwrap();
    let (scan, counter) = (Scan::new(ctx).unwrap(), RowCounter::new(ctx).unwrap());
    for kernels in [
        MlpKernels::Subgroups,
        MlpKernels::Portable,
        MlpKernels::Tiled,
    ] {
        let Ok(mlp) = Mlp::with_kernels(ctx, shape, kernels) else {
            assert_eq!(
                kernels,
                MlpKernels::Subgroups,
                "the portable kernels run everywhere"
            );
            continue;
        };
        // A compaction's count, left on the device and never read by the step.
        let n = 3000u32;
        let flags: Vec<u32> = (0..n).map(|_| r.random_bool(0.4) as u32).collect();
        let flags_t = GpuTensor::from_slice(ctx, "flags", &flags).unwrap();
        let (prefix, idx, count) = (
            noisy(ctx, &mut r, "prefix", n as usize),
            noisy(ctx, &mut r, "indices", n as usize),
            noisy(ctx, &mut r, "count", 1),
        );
        let rows = DeviceRows::new(
            ctx,
            "kept rows",
            n,
            &[Glue::ROWS_PER_GROUP, mlp.rows_per_group()],
        )
        .unwrap();
        run(ctx, "compact and count", |e| {
            scan.compact(
                ctx,
                e,
                n,
                Compaction {
                    flags: &flags_t,
                    prefix: &prefix,
                    indices: &idx,
                    count: &count,
                },
            )?;
            counter.record(ctx, e, &count, &rows)
        });
        let k = flags.iter().sum::<u32>();
        assert_eq!(rows.words.read_u32(ctx).unwrap()[0], k);

        // The same kernels over the device count and over k from the host: equal where k
        // rows are written, and the rows past k left as they were.
        let params = upload(ctx, "params", &noise(&mut r, shape.n_params(), -0.5, 0.5));
        let x = upload(ctx, "x", &noise(&mut r, n as usize * 16, -1.0, 1.0));
        let go = upload(ctx, "grad out", &noise(&mut r, n as usize * 5, -1.0, 1.0));
        let ws = mlp.workspace(ctx).unwrap();
        let src = upload(ctx, "src", &noise(&mut r, n as usize * 3, -1.0, 1.0));
        let sentinel = noise(&mut r, n as usize * 5, 5.0, 6.0);
        let mut got = Vec::new();
        for count in [Rows::Device(&rows), Rows::Host(k)] {
            let (out, gathered) = (
                upload(ctx, "out", &sentinel),
                upload(ctx, "gathered", &sentinel[..n as usize * 3]),
            );
            let grad = upload(ctx, "grad params", &vec![0.0; shape.n_params()]);
            run(ctx, "over the count", |e| {
                mlp.forward(
                    ctx,
                    e,
                    &params,
                    count,
                    MatrixView::dense(&x, 16),
                    MatrixView::dense(&out, 5),
                )?;
                mlp.backward(
                    ctx,
                    e,
                    &params,
                    count,
                    MatrixView::dense(&x, 16),
                    MlpGrads {
                        output: MatrixView::dense(&go, 5),
                        input: None,
                        params: &grad,
                        workspace: &ws,
                    },
                )?;
                glue.gather_rows(
                    ctx,
                    e,
                    count,
                    3,
                    IndexedRows {
                        idx: &idx,
                        src: &src,
                        dst: &gathered,
                    },
                )
            });
            got.push((read(ctx, &out), read(ctx, &gathered), read(ctx, &grad)));
        }
        let ((out_d, gathered_d, grad_d), (out_h, gathered_h, grad_h)) = (&got[0], &got[1]);
        let k5 = 5 * k as usize;
        assert_eq!(
            out_d[..k5],
            out_h[..k5],
            "{kernels:?} forward over {k} rows"
        );
        assert_eq!(
            out_d[k5..],
            sentinel[k5..],
            "{kernels:?} forward wrote past the count"
        );
        assert_eq!(gathered_d, gathered_h, "gathered rows");
        assert_eq!(
            gathered_d[3 * k as usize..],
            sentinel[3 * k as usize..n as usize * 3],
            "gather wrote past the count"
        );
        // The device count's slots are those of the capacity: the same sums in another order.
        assert_rel(
            &format!("{kernels:?} weight gradients"),
            &f64s(grad_d),
            &f64s(grad_h),
            1e-5,
        );
        assert!(grad_h.iter().any(|&g| g != 0.0));
    }

    // A dispatch whose workgroup size has no record in the count is refused, naming both.
    let rows = DeviceRows::new(ctx, "sixteens", 8, &[16]).unwrap();
    let (idx, src, dst) = (
        upload(ctx, "i", &[0.0; 8]),
        upload(ctx, "s", &[0.0; 24]),
        upload(ctx, "d", &[0.0; 24]),
    );
    let mut enc = ctx.encoder("refused");
    let err = glue
        .gather_rows(
            ctx,
            &mut enc,
            &rows,
            3,
            IndexedRows {
                idx: &idx,
                src: &src,
                dst: &dst,
            },
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("sixteens") && err.contains("64"), "{err}");
}
