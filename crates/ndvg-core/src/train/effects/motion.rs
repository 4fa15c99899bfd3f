//! The trained coarse model's motion, measured on a grid of probed points (`inspect --ckpt`
//! prints it; no decision uses it).

use super::*;

/// Alpha over one rendering interval above which a probed point counts as part of the scene.
pub const SURFACE_ALPHA: f64 = 0.1;
/// Vertices along each axis of the probing grid.
const PROBE_RES: u32 = 48;
/// Times probed, evenly over [0, 1].
const PROBE_TIMES: usize = 9;

/// How the coarse model moves, measured on a grid of points.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MotionEvidence {
    /// Distinct times among the training frames.
    pub distinct_times: usize,
    /// Grid points on the scene at some probed time.
    pub surface_points: usize,
    /// Diagonal of the box of the points on the scene at time 0 (world units).
    pub extent: f64,
    /// Mean |dx| of the points on the scene, over the probed times after 0, relative to `extent`.
    pub mean_offset: f64,
    /// The 90th percentile of the same.
    pub p90_offset: f64,
    /// 1 - the mean IoU of each probed time's occupied points with time 0's.
    pub occupancy_change: f64,
}

impl MotionEvidence {
    /// A one-line account of the numbers.
    pub fn describe(&self) -> String {
        format!(
            "{} training times; {} points on the scene, extent {:.2}; their offset to the canonical time: mean {:.1}% and 90th percentile {:.1}% of the extent; occupancy change {:.1}%",
            self.distinct_times,
            self.surface_points,
            self.extent,
            100.0 * self.mean_offset,
            100.0 * self.p90_offset,
            100.0 * self.occupancy_change
        )
    }
}

/// Measures the motion of `model` (a trained coarse model) over [0, 1].
pub fn measure_motion(
    ctx: &GpuContext,
    model: &TrainedModel,
    distinct_times: usize,
) -> Result<MotionEvidence> {
    let bounds = model.model.bounds;
    let res = [PROBE_RES; 3];
    let points: Vec<Vec3> = (0..(PROBE_RES as usize).pow(3))
        .map(|i| grid_vertex(&bounds, res, i))
        .collect();
    let kernels = ModelKernels::new(ctx)?;
    let probe = PointProbe::new(ctx, &kernels)?;
    let view = model.view();
    let interval = view.geometry.composite.interval;
    let on_scene = |sigma: &[f32]| -> Vec<bool> {
        sigma
            .iter()
            .map(|&s| 1.0 - (-(s as f64) * interval).exp() > SURFACE_ALPHA)
            .collect()
    };
    let sigma0 = probe.deformed(ctx, &view, &points, 0.0)?.sigma;
    let occupied0 = on_scene(&sigma0);
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = Vec3::splat(f32::NEG_INFINITY);
    for (p, _) in points.iter().zip(&occupied0).filter(|(_, &o)| o) {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let extent = if lo.x <= hi.x {
        (hi - lo).length() as f64
    } else {
        0.0
    };
    let mut any = occupied0.clone();
    let (mut offsets, mut ious) = (Vec::new(), Vec::new());
    for k in 1..PROBE_TIMES {
        let t = k as f32 / (PROBE_TIMES - 1) as f32;
        let probed = probe.deformed(ctx, &view, &points, t)?;
        let (sigma, dx) = (&probed.sigma, &probed.offset);
        let occupied = on_scene(sigma);
        let (mut inter, mut union) = (0usize, 0usize);
        for i in 0..points.len() {
            inter += (occupied[i] && occupied0[i]) as usize;
            union += (occupied[i] || occupied0[i]) as usize;
            any[i] |= occupied[i];
            if occupied[i] {
                offsets.push(dx[i].length() as f64);
            }
        }
        ious.push(if union == 0 {
            1.0
        } else {
            inter as f64 / union as f64
        });
    }
    offsets.sort_by(f64::total_cmp);
    let scale = extent.max(1e-9);
    let mean = if offsets.is_empty() {
        0.0
    } else {
        offsets.iter().sum::<f64>() / offsets.len() as f64
    };
    let p90 = offsets
        .get((offsets.len() as f64 * 0.9) as usize)
        .copied()
        .unwrap_or(0.0);
    Ok(MotionEvidence {
        distinct_times,
        surface_points: any.iter().filter(|&&o| o).count(),
        extent,
        mean_offset: mean / scale,
        p90_offset: p90 / scale,
        occupancy_change: 1.0 - ious.iter().sum::<f64>() / ious.len().max(1) as f64,
    })
}
