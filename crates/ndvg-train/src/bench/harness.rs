//! The benchmark harness: a case timed after a warm-up (GPU timestamps where the adapter
//! has them), its report with each dispatch's share, the adapter's estimated peak, and
//! the deterministic inputs the cases run on.

use super::*;

#[derive(Serialize)]
pub(super) struct CaseResult {
    pub(super) kernel: String,
    pub(super) size: String,
    pub(super) items: u64,
    pub(super) gpu_ms: f64,
    pub(super) items_per_s: f64,
    pub(super) gflops: Option<f64>,
    pub(super) gbytes_per_s: Option<f64>,
    /// The case's rate as a fraction of the adapter's peak (compute for GFLOP/s cases,
    /// memory for GB/s ones), where the peak is known.
    pub(super) share_of_peak: Option<f64>,
    /// Every kernel the case dispatched (entry points, without their constants), with its
    /// GPU time in the median repetition.
    pub(super) kernels: Vec<KernelShare>,
}

#[derive(Serialize)]
pub(super) struct KernelShare {
    pub(super) kernel: String,
    pub(super) ms: f64,
    pub(super) dispatches: u32,
}

#[derive(Serialize)]
pub(super) struct Report {
    pub(super) adapter: String,
    pub(super) backend: String,
    pub(super) device_type: String,
    pub(super) timer: &'static str,
    pub(super) shrink: u32,
    pub(super) peak: Option<Peak>,
    pub(super) cases: Vec<CaseResult>,
}

/// An adapter's peak f32 throughput and memory bandwidth, and where the figures come from.
#[derive(Clone, Debug, Serialize)]
pub struct Peak {
    pub gflops: f64,
    pub gbytes_per_s: Option<f64>,
    pub source: String,
}

/// Vendor figures for the GPUs this tool is measured on (f32 without tensor cores, and
/// memory bandwidth), matched on the adapter's name; for llvmpipe an estimate from its
/// vector width, the CPU's threads and clock (two FMA ports per core, as on every x86 core
/// with AVX2 since 2013), with no memory figure.
pub fn adapter_peak(name: &str) -> Option<Peak> {
    let n = name.to_ascii_lowercase();
    let vendor = |gflops: f64, gbs: f64, what: &str| {
        Some(Peak {
            gflops,
            gbytes_per_s: Some(gbs),
            source: format!("vendor figures for the {what}"),
        })
    };
    if n.contains("h100") {
        return if n.contains("pcie") {
            vendor(51_200.0, 2_000.0, "H100 PCIe")
        } else {
            vendor(66_900.0, 3_350.0, "H100 SXM")
        };
    }
    if n.contains("h200") {
        return vendor(66_900.0, 4_800.0, "H200");
    }
    if n.contains("a100") {
        return vendor(
            19_500.0,
            if n.contains("80gb") { 2_039.0 } else { 1_555.0 },
            "A100",
        );
    }
    if n.contains("rtx 3090") {
        return vendor(35_600.0, 936.0, "RTX 3090");
    }
    if n.contains("rtx 4090") {
        return vendor(82_600.0, 1_008.0, "RTX 4090");
    }
    if n.contains("llvmpipe") {
        let bits: f64 = n
            .split(',')
            .nth(1)?
            .trim()
            .split(' ')
            .next()?
            .parse()
            .ok()?;
        let threads = std::thread::available_parallelism().map_or(1, |t| t.get()) as f64;
        let mhz: f64 = std::fs::read_to_string("/proc/cpuinfo")
            .ok()?
            .lines()
            .find(|l| l.starts_with("cpu MHz"))?
            .split(':')
            .nth(1)?
            .trim()
            .parse()
            .ok()?;
        let gflops = bits / 32.0 * 2.0 * 2.0 * threads * mhz * 1e-3;
        return Some(Peak {
            gflops,
            gbytes_per_s: None,
            source: format!(
                "estimate: {bits} bit vectors x 2 FMA ports x {threads} threads at {mhz:.0} MHz"
            ),
        });
    }
    None
}

/// Deterministic noise without pulling a RNG crate into the binary.
pub(crate) fn noise(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            lo + (hi - lo) * ((s >> 40) as f32 / (1u64 << 24) as f32)
        })
        .collect()
}

/// Points as a training step samples them: `per_ray` samples half a voxel (of a grid of
/// `res` voxels over [-1, 1]) apart along each of n / per_ray random rays through the box,
/// in ray order (neighbouring samples often share a grid cell, which the grid backward
/// merges before its atomics).
pub(crate) fn ray_points(n: usize, per_ray: usize, res: u32, seed: u64) -> Vec<f32> {
    let rays = n.div_ceil(per_ray);
    let (origins, dirs) = (
        noise(rays * 3, seed, -0.8, 0.8),
        noise(rays * 3, seed + 1, -1.0, 1.0),
    );
    let step = 1.0 / (res.max(2) - 1) as f32;
    let mut points = Vec::with_capacity(n * 3);
    for i in 0..n {
        let (r, k) = (i / per_ray, (i % per_ray) as f32 - per_ray as f32 / 2.0);
        let d = &dirs[3 * r..3 * r + 3];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-3);
        points.extend((0..3).map(|a| origins[3 * r + a] + k * step * d[a] / len));
    }
    points
}

pub(crate) struct Bench<'a> {
    pub(super) ctx: &'a GpuContext,
    pub(super) reps: u32,
    pub(super) only: Option<String>,
    pub(super) peak: Option<Peak>,
    pub(super) results: Vec<CaseResult>,
}

impl Bench<'_> {
    /// Runs `record` once to warm up (pipeline compilation), then `reps` times timed; the
    /// case's time is the sum of its dispatches' GPU timestamps (wall time without them).
    /// `record` may also submit work of its own (the ray sampler does, and waits).
    pub(crate) fn case(
        &mut self,
        kernel: &str,
        size: String,
        items: u64,
        flops: Option<f64>,
        bytes: Option<f64>,
        record: &mut dyn FnMut(&mut wgpu::CommandEncoder) -> ndvg_core::Result<()>,
    ) -> Result<()> {
        if self.only.as_deref().is_some_and(|o| !kernel.contains(o)) {
            return Ok(());
        }
        let ctx = self.ctx;
        let mut once = |profile: bool| -> Result<(f64, Vec<KernelTiming>)> {
            if profile {
                ctx.begin_profiling(256);
            }
            let start = Instant::now();
            let mut enc = ctx.encoder(kernel);
            record(&mut enc).with_context(|| format!("recording {kernel}"))?;
            ctx.submit(kernel, enc)?;
            ctx.wait()?;
            let wall = start.elapsed().as_secs_f64();
            let timings = if profile {
                ctx.end_profiling()?
            } else {
                Vec::new()
            };
            let t = if timings.is_empty() {
                wall
            } else {
                timings.iter().map(|t| t.nanos).sum::<f64>() * 1e-9
            };
            Ok((t, timings))
        };
        once(false)?;
        let mut runs: Vec<(f64, Vec<KernelTiming>)> = (0..self.reps.max(1))
            .map(|_| once(true))
            .collect::<Result<_>>()?;
        runs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (t, timings) = runs.swap_remove(runs.len() / 2);
        let kernels = crate::profile::kernel_breakdown(&timings)
            .into_iter()
            .map(|(kernel, ms, dispatches)| KernelShare {
                kernel,
                ms,
                dispatches,
            })
            .collect::<Vec<_>>();
        let (gflops, gbytes_per_s) = (flops.map(|f| f / t * 1e-9), bytes.map(|b| b / t * 1e-9));
        let share_of_peak = match (&self.peak, gflops, gbytes_per_s) {
            (Some(p), Some(g), _) => Some(g / p.gflops),
            (
                Some(Peak {
                    gbytes_per_s: Some(pb),
                    ..
                }),
                None,
                Some(b),
            ) => Some(b / pb),
            _ => None,
        };
        let r = CaseResult {
            kernel: kernel.to_string(),
            size,
            items,
            gpu_ms: t * 1e3,
            items_per_s: items as f64 / t,
            gflops,
            gbytes_per_s,
            share_of_peak,
            kernels,
        };
        let rate = match (r.gflops, r.gbytes_per_s) {
            (Some(g), _) => format!("{g:8.2} GFLOP/s"),
            (_, Some(b)) => format!("{b:8.2} GB/s"),
            _ => String::new(),
        };
        let share = r
            .share_of_peak
            .map_or(String::new(), |f| format!(" {:5.1}% of peak", 100.0 * f));
        println!(
            "{:<28} {:<26} {:>10.3} ms {:>12.3e} items/s {rate}{share}",
            r.kernel, r.size, r.gpu_ms, r.items_per_s
        );
        if r.kernels.len() > 1 {
            for k in &r.kernels {
                println!(
                    "    {:<52} {:>10.3} ms ({} dispatches)",
                    k.kernel, k.ms, k.dispatches
                );
            }
        }
        self.results.push(r);
        Ok(())
    }
}
