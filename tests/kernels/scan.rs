use ndvg_core::kernels::{Compaction, Scan};
use ndvg_core::reference::scan::{compact, exclusive_scan};
use ndvg_core::GpuTensor;
use ndvg_tests::*;
use rand::Rng;

#[test]
fn exclusive_scan_matches_reference_at_block_edges() {
    let ctx = ctx();
    let mut r = rng(60);
    // The default block, and one of 256 values (one per invocation), where 256 * 256 + 3
    // values need three levels.
    for scan in [
        Scan::new(ctx).unwrap(),
        Scan::with_block_items(ctx, 1).unwrap(),
    ] {
        let b = scan.block_len() as usize;
        for n in [1usize, 5, b - 1, b, b + 1, 4 * b + 1, 300_001, b * b + 3]
            .into_iter()
            .filter(|&n| n <= 1 << 20)
        {
            let values: Vec<u32> = (0..n).map(|_| r.random_range(0..5)).collect();
            let v = GpuTensor::from_slice(ctx, "values", &values).unwrap();
            let prefix = GpuTensor::from_slice(
                ctx,
                "prefix",
                &(0..n as u32).map(|i| i ^ 0xdead).collect::<Vec<_>>(),
            )
            .unwrap();
            run(ctx, "scan", |e| {
                scan.exclusive_scan(ctx, e, &v, &prefix, n as u32, false)
            });
            assert_eq!(
                prefix.read_u32(ctx).unwrap(),
                exclusive_scan(&values),
                "scan of {n} in blocks of {b}"
            );
        }
    }
}

#[test]
fn compaction_keeps_flagged_indices_in_order() {
    let ctx = ctx();
    let mut r = rng(61);
    let scan = Scan::new(ctx).unwrap();
    // One block (4096 values) and several, where the compaction adds the block offsets.
    for (n, density) in [
        (1usize, 1.0),
        (2000, 0.3),
        (4096, 0.5),
        (70_000, 0.05),
        (5000, 0.0),
        (3000, 1.0),
        (9000, 1.0),
    ] {
        // Flags are any non-zero value, not just 1.
        let flags: Vec<u32> = (0..n)
            .map(|_| {
                if r.random_bool(density) {
                    r.random_range(1..9)
                } else {
                    0
                }
            })
            .collect();
        let f = GpuTensor::from_slice(ctx, "flags", &flags).unwrap();
        let prefix = GpuTensor::empty(ctx, "prefix", n).unwrap();
        let idx = GpuTensor::from_slice(ctx, "indices", &vec![u32::MAX; n]).unwrap();
        let count = GpuTensor::from_slice(ctx, "count", &[12345u32]).unwrap();
        run(ctx, "compact", |e| {
            scan.compact(
                ctx,
                e,
                n as u32,
                Compaction {
                    flags: &f,
                    prefix: &prefix,
                    indices: &idx,
                    count: &count,
                },
            )
        });
        let want = compact(&flags);
        let k = count.read_u32(ctx).unwrap()[0] as usize;
        assert_eq!(k, want.len(), "count for n={n}");
        assert_eq!(
            &idx.read_u32(ctx).unwrap()[..k],
            &want[..],
            "indices for n={n}"
        );
    }
}

#[test]
fn compaction_of_nothing_gives_zero_count() {
    let ctx = ctx();
    let scan = Scan::new(ctx).unwrap();
    let f = GpuTensor::empty(ctx, "flags", 1).unwrap();
    let count = GpuTensor::from_slice(ctx, "count", &[7u32]).unwrap();
    run(ctx, "compact none", |e| {
        scan.compact(
            ctx,
            e,
            0,
            Compaction {
                flags: &f,
                prefix: &f,
                indices: &f,
                count: &count,
            },
        )
    });
    assert_eq!(count.read_u32(ctx).unwrap()[0], 0);
}
