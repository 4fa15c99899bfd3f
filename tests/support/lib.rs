//! Shared helpers for the integration tests: one GPU device per test process (two, for the
//! atomics fallback; three where a test counts the host's requests), seeded noise, and comparisons against the f64 references.

use std::sync::OnceLock;

use ndvg_core::gpu::GpuOptions;
use ndvg_core::{GpuContext, GpuTensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn open(options: GpuOptions) -> GpuContext {
    match GpuContext::new(options) {
        Ok(c) => c,
        Err(e) => panic!("tests need a GPU adapter (lavapipe works: see README): {e}"),
    }
}

/// The process-wide device, with native float atomics where the adapter has them.
pub fn ctx() -> &'static GpuContext {
    static CTX: OnceLock<GpuContext> = OnceLock::new();
    CTX.get_or_init(|| open(GpuOptions::default()))
}

/// A device for one test that counts what the host asks of it (work of the tests beside it
/// would show in a shared device's counts).
pub fn ctx_counted() -> &'static GpuContext {
    static CTX: OnceLock<GpuContext> = OnceLock::new();
    CTX.get_or_init(|| open(GpuOptions::default()))
}

/// A second device that always uses the compare-exchange emulation of float atomics.
pub fn ctx_fallback() -> &'static GpuContext {
    static CTX: OnceLock<GpuContext> = OnceLock::new();
    CTX.get_or_init(|| {
        open(GpuOptions {
            force_atomic_fallback: true,
            ..Default::default()
        })
    })
}

pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}

pub fn noise(rng: &mut StdRng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// A buffer filled with noise, so no test relies on fresh buffers being zero.
pub fn noisy(ctx: &GpuContext, rng: &mut StdRng, label: &str, n: usize) -> GpuTensor {
    let data = noise(rng, n, -10.0, 10.0);
    GpuTensor::from_slice(ctx, label, &data).expect("upload")
}

pub fn upload(ctx: &GpuContext, label: &str, data: &[f32]) -> GpuTensor {
    GpuTensor::from_slice(ctx, label, data).expect("upload")
}

/// Records with `f`, submits, and waits.
pub fn run(
    ctx: &GpuContext,
    label: &str,
    f: impl FnOnce(&mut wgpu::CommandEncoder) -> ndvg_core::Result<()>,
) {
    let mut enc = ctx.encoder(label);
    f(&mut enc).unwrap_or_else(|e| panic!("{label}: {e}"));
    ctx.submit(label, enc)
        .unwrap_or_else(|e| panic!("{label}: {e}"));
    ctx.wait().expect("wait");
}

pub fn read(ctx: &GpuContext, t: &GpuTensor) -> Vec<f32> {
    t.read_f32(ctx).expect("readback")
}

pub fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// The larger of `worst` and `v`, NaN where either is: a worst error folded with it fails any
/// `<` check once a NaN appears, which `f64::max` (it drops NaN) would hide.
pub fn nan_max(worst: f64, v: f64) -> f64 {
    if worst.is_nan() || v.is_nan() {
        f64::NAN
    } else {
        worst.max(v)
    }
}

/// The worst of `|a - b| / max(|b|, 1)` over two equally long slices; NaN where either holds
/// a NaN (and infinite where one holds an infinity the other does not).
pub fn worst_difference(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "compared slices differ in length");
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs() / (y as f64).abs().max(1.0))
        .fold(0.0, nan_max)
}

/// Every element within `abs + rel * |want|`.
pub fn assert_close(what: &str, got: &[f32], want: &[f64], abs: f64, rel: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0.0f64);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g as f64 - w).abs();
        let excess = err - (abs + rel * w.abs());
        if !(g as f64).is_finite() || excess > worst.1 {
            worst = (
                i,
                if (g as f64).is_finite() {
                    excess
                } else {
                    f64::INFINITY
                },
            );
        }
    }
    let (i, e) = worst;
    assert!(
        e <= 0.0,
        "{what}: element {i} is {} but should be {} (tolerance {abs} + {rel}*|x|)",
        got[i],
        want[i]
    );
}

/// Norm-wise relative error below `tol`.
pub fn assert_rel(what: &str, got: &[f64], want: &[f64], tol: f64) {
    let e = ndvg_core::reference::relative_error(got, want);
    assert!(e < tol, "{what}: relative error {e:.3e} >= {tol:.0e}");
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A NaN or an infinity anywhere makes the worst error fail a tolerance check.
    #[test]
    fn a_nan_or_an_infinity_is_the_worst_difference() {
        assert!(worst_difference(&[1.0, 2.0], &[1.0, 2.5]) < 0.3);
        assert!(worst_difference(&[1.0, f32::NAN], &[1.0, 2.0]).is_nan());
        assert!(worst_difference(&[1.0, 2.0], &[f32::NAN, 2.0]).is_nan());
        assert_eq!(worst_difference(&[f32::INFINITY], &[1.0]), f64::INFINITY);
        assert!(
            [0.1, f64::NAN, 0.2].into_iter().fold(0.0, nan_max).is_nan(),
            "a NaN in the middle is not dropped"
        );
    }
}
