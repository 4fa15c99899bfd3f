//! The loss totals a logging step reads back: `Losses::sum_columns` against f64 sums of the
//! same shares, added over parts as a step run in parts adds them, and refused where the
//! buffers are too small.

use ndvg_core::model::losses::totals;
use ndvg_core::model::{Losses, TotalsSlot};
use ndvg_tests::*;

#[test]
fn loss_totals_are_the_sums_of_the_shares_over_every_part() {
    let ctx = ctx();
    let mut r = rng(91);
    let losses = Losses::new(ctx).unwrap();
    // The totals start as noise; the step clears them before its first part.
    let sums = noisy(ctx, &mut r, "loss totals", totals::LEN);
    let mut want = vec![0.0f64; totals::LEN];
    let mut enc = ctx.encoder("clear");
    enc.clear_buffer(&sums.buffer, 0, None);
    ctx.submit("clear", enc).unwrap();
    // Two parts: ray shares [rays][3] into slots 0-2, sample shares [n] into slot 3; sizes on
    // and off the workgroup's 256.
    for (rays, n) in [(1u32, 257u32), (300, 65_537)] {
        let ray_shares = noise(&mut r, rays as usize * 3, 0.0, 1e-3);
        let sample_shares = noise(&mut r, n as usize, -1e-4, 1e-3);
        let (ray_t, sample_t) = (
            upload(ctx, "ray shares", &ray_shares),
            upload(ctx, "sample shares", &sample_shares),
        );
        run(ctx, "sum", |e| {
            losses.sum_columns(
                ctx,
                e,
                rays,
                3,
                &ray_t,
                TotalsSlot {
                    totals: &sums,
                    slot: totals::PHOTO,
                },
            )?;
            losses.sum_columns(
                ctx,
                e,
                n,
                1,
                &sample_t,
                TotalsSlot {
                    totals: &sums,
                    slot: totals::DEFORM_REG,
                },
            )
        });
        for (i, v) in ray_shares.iter().enumerate() {
            want[i % 3] += *v as f64;
        }
        want[totals::DEFORM_REG as usize] += sample_shares.iter().map(|&v| v as f64).sum::<f64>();
    }
    // Slots 4 to 6 were never added to: they stay cleared.
    assert_close("loss totals", &read(ctx, &sums), &want, 1e-9, 1e-5);

    // Shares or totals too short are refused, naming the kernel and the buffers.
    let short = upload(ctx, "short shares", &[0.0; 5]);
    let mut enc = ctx.encoder("refused");
    let err = losses
        .sum_columns(
            ctx,
            &mut enc,
            2,
            3,
            &short,
            TotalsSlot {
                totals: &sums,
                slot: 0,
            },
        )
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("losses.sum_columns") && err.contains("short shares"),
        "{err}"
    );
    let err = losses
        .sum_columns(
            ctx,
            &mut enc,
            5,
            1,
            &short,
            TotalsSlot {
                totals: &sums,
                slot: totals::LEN as u32,
            },
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("loss totals"), "{err}");
}
