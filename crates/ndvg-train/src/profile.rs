//! GPU-timestamp breakdowns for `--profile` (train and eval).

/// GPU time per kernel over one profiled span, largest first: (kernel, ms, dispatches).
pub fn kernel_breakdown(timings: &[ndvg_core::gpu::KernelTiming]) -> Vec<(String, f64, u32)> {
    let mut by: std::collections::BTreeMap<String, (f64, u32)> = Default::default();
    for t in timings {
        // Group instantiations of one kernel (their constants follow in brackets).
        let name = t.kernel.split('[').next().unwrap_or(&t.kernel).to_string();
        let e = by.entry(name).or_default();
        e.0 += t.nanos * 1e-6;
        e.1 += 1;
    }
    let mut v: Vec<(String, f64, u32)> = by.into_iter().map(|(k, (ms, n))| (k, ms, n)).collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1));
    v
}

/// Prints a breakdown as a table with shares of the total.
pub fn print_breakdown(title: &str, rows: &[(String, f64, u32)]) {
    let total: f64 = rows.iter().map(|r| r.1).sum();
    eprintln!("{title}: {total:.1} ms of GPU time");
    for (k, ms, n) in rows {
        eprintln!("  {k:<32} {ms:9.2} ms {:5.1}%  ({n} dispatches)", 100.0 * ms / total.max(1e-12));
    }
}
