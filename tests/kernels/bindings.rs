//! What a dispatch binds: parameter blocks from the context's uniform ring at dynamic
//! offsets, uploads staged in order inside an encoder, and bind groups cached while their
//! tensors live.

use ndvg_core::kernels::{Adam, AdamGroup, AdamHyper};
use ndvg_core::reference::adam::adam_step;
use ndvg_tests::*;

/// Dispatches recorded into one encoder, each with its own learning rate, each read their
/// own parameter block; the second round over the same tensors creates no buffer and no
/// bind group, and is one submit; dropping a tensor drops the bind groups that bind it.
#[test]
fn warm_dispatches_create_nothing_and_read_their_own_parameters() {
    let ctx = ctx_counted();
    let adam = Adam::new(ctx).unwrap();
    let mut r = rng(71);
    let n = 777;
    let h = AdamHyper {
        lr: 0.1,
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        skip_zero_grad: false,
    };
    let to32 = |x: &[f64]| x.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    // Two parameter tensors, each with its gradient and moments.
    let mut host: Vec<[Vec<f64>; 4]> = (0..2)
        .map(|_| {
            [
                f64s(&noise(&mut r, n, -1.0, 1.0)),
                f64s(&noise(&mut r, n, -1.0, 1.0)),
                vec![0.0; n],
                vec![0.0; n],
            ]
        })
        .collect();
    let gpu: Vec<[ndvg_core::GpuTensor; 4]> = host
        .iter()
        .map(|[p, g, m, v]| {
            [
                upload(ctx, "p", &to32(p)),
                upload(ctx, "g", &to32(g)),
                upload(ctx, "m", &to32(m)),
                upload(ctx, "v", &to32(v)),
            ]
        })
        .collect();
    let mut round = |first_t: u32| {
        let mut enc = ctx.encoder("adam rounds");
        for k in 0..6u32 {
            let which = (k % 2) as usize;
            let hk = AdamHyper {
                lr: 0.1 / (k + 1) as f64,
                ..h
            };
            let t = first_t + k / 2;
            let [p, g, m, v] = &gpu[which];
            adam.step(ctx, &mut enc, &hk, t, AdamGroup::new(p, g, m, v))
                .unwrap();
            let [p, g, m, v] = &mut host[which];
            adam_step(&hk, t, p, g, m, v);
        }
        ctx.submit("adam rounds", enc).unwrap();
        ctx.flush().unwrap();
    };
    round(1);
    let before = ctx.host_counts();
    round(4);
    let warm = ctx.host_counts().since(&before);
    for (i, [p, _, m, v]) in host.iter().enumerate() {
        assert_close(
            &format!("params {i}"),
            &read(ctx, &gpu[i][0]),
            p,
            1e-5,
            1e-5,
        );
        assert_close(&format!("m {i}"), &read(ctx, &gpu[i][2]), m, 1e-6, 1e-5);
        assert_close(&format!("v {i}"), &read(ctx, &gpu[i][3]), v, 1e-6, 1e-5);
    }
    assert_eq!(
        (
            warm.buffers_created,
            warm.bind_groups_created,
            warm.submits,
            warm.blocking_waits
        ),
        (0, 0, 1, 0),
        "a warm round: {warm:?}"
    );
    assert_eq!(warm.dispatches, 6);

    // Uploads staged inside the encoder land in order: the dispatch before the write reads
    // the old gradient, the one after it the new.
    let cached = ctx.cached_bind_groups();
    let [p, g, m, v] = &gpu[0];
    let new_grad = noise(&mut r, n, -1.0, 1.0);
    let mut enc = ctx.encoder("write between steps");
    adam.step(ctx, &mut enc, &h, 7, AdamGroup::new(p, g, m, v))
        .unwrap();
    g.write_in(ctx, &mut enc, &new_grad).unwrap();
    adam.step(ctx, &mut enc, &h, 8, AdamGroup::new(p, g, m, v))
        .unwrap();
    ctx.submit("write between steps", enc).unwrap();
    let [hp, hg, hm, hv] = &mut host[0];
    adam_step(&h, 7, hp, hg, hm, hv);
    *hg = f64s(&new_grad);
    adam_step(&h, 8, hp, hg, hm, hv);
    assert_close(
        "params after an ordered write",
        &read(ctx, p),
        hp,
        1e-5,
        1e-5,
    );

    // Dropping the second group's tensors frees the bind groups that held them; the first
    // group's stay.
    let mut gpu = gpu;
    drop(gpu.pop());
    let after = ctx.cached_bind_groups();
    assert!(
        after < cached && after > 0,
        "{after} bind groups cached after the drop, {cached} before"
    );
}
