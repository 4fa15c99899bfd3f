//! GPU-timestamp breakdowns for `--profile` (train and eval) and `bench train`.

use ndvg_core::gpu::KernelTiming;
use ndvg_core::model::modules;

/// (name, ms, dispatches) rows of `timings` grouped by `key`, in order of first appearance.
fn group_by(
    timings: &[KernelTiming],
    key: impl Fn(&KernelTiming) -> String,
) -> Vec<(String, f64, u32)> {
    let mut rows: Vec<(String, f64, u32)> = Vec::new();
    for t in timings {
        let name = key(t);
        let row = match rows.iter().position(|r| r.0 == name) {
            Some(i) => i,
            None => {
                rows.push((name, 0.0, 0));
                rows.len() - 1
            }
        };
        rows[row].1 += t.nanos * 1e-6;
        rows[row].2 += 1;
    }
    rows
}

/// GPU time per kernel over one profiled span, largest first: (kernel, ms, dispatches).
pub fn kernel_breakdown(timings: &[KernelTiming]) -> Vec<(String, f64, u32)> {
    // Instantiations of one kernel are one row (their constants follow in brackets).
    let mut rows = group_by(timings, |t| {
        t.kernel.split('[').next().unwrap_or(&t.kernel).to_string()
    });
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    rows
}

/// GPU time per module of the model (`GpuContext::in_module`), in [`modules::ALL`] order
/// (dispatches outside any module last, as "other").
pub fn module_breakdown(timings: &[KernelTiming]) -> Vec<(String, f64, u32)> {
    let mut rows = group_by(timings, |t| {
        if t.module.is_empty() {
            "other".to_string()
        } else {
            t.module.clone()
        }
    });
    let rank = |name: &str| {
        modules::ALL
            .iter()
            .position(|m| *m == name)
            .unwrap_or(modules::ALL.len())
    };
    rows.sort_by_key(|r| rank(&r.0));
    rows
}

/// Prints a breakdown as a table with shares of the total.
pub fn print_breakdown(title: &str, rows: &[(String, f64, u32)]) {
    let total: f64 = rows.iter().map(|r| r.1).sum();
    eprintln!("{title}: {total:.1} ms of GPU time");
    for (k, ms, n) in rows {
        eprintln!(
            "  {k:<32} {ms:9.2} ms {:5.1}%  ({n} dispatches)",
            100.0 * ms / total.max(1e-12)
        );
    }
}
