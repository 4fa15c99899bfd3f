use ndvg_core::kernels::{Adam, AdamGroup, AdamHyper};
use ndvg_tests::*;

#[test]
fn profiler_times_every_dispatch_by_kernel_name() {
    // Its own device: profiling is per context, and other tests run dispatches on the shared ones.
    let own = ndvg_core::GpuContext::new(Default::default()).expect("device");
    let ctx = &own;
    let n = 1 << 16;
    let t = |label: &str| upload(ctx, label, &vec![0.5f32; n]);
    let (p, g, m, v) = (t("p"), t("g"), t("m"), t("v"));
    let adam = Adam::new(ctx).unwrap();
    let h = AdamHyper {
        lr: 0.1,
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        skip_zero_grad: false,
    };
    ctx.begin_profiling(16);
    run(ctx, "profiled", |e| {
        adam.step(ctx, e, &h, 1, AdamGroup::new(&p, &g, &m, &v))?;
        // Dispatches are attributed to the innermost module around them, and the outer one
        // is restored after.
        ctx.in_module("outer", || -> ndvg_core::Result<()> {
            ctx.in_module("inner", || {
                adam.step(ctx, e, &h, 2, AdamGroup::new(&p, &g, &m, &v))
            })?;
            adam.step(ctx, e, &h, 3, AdamGroup::new(&p, &g, &m, &v))
        })
    });
    let timings = ctx.end_profiling().unwrap();
    if !ctx.has_timestamps() {
        assert!(timings.is_empty());
        return;
    }
    assert_eq!(timings.len(), 3, "{timings:?}");
    assert!(
        timings
            .iter()
            .all(|t| t.kernel == "adam.step" && t.nanos > 0.0 && t.nanos.is_finite()),
        "{timings:?}"
    );
    assert_eq!(
        timings
            .iter()
            .map(|t| t.module.as_str())
            .collect::<Vec<_>>(),
        ["", "inner", "outer"]
    );
    // Profiling is off again: nothing more is recorded.
    assert!(ctx.end_profiling().unwrap().is_empty());
}
