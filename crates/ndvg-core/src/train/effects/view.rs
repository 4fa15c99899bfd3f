//! View dependence measured on the coarse model's surfaces: pairs of observations of one
//! point from views far apart against pairs from nearby views.

use super::*;

/// How much a point's colour changes with the direction it is seen from, measured in the
/// training images on the coarse model's geometry: each covered pixel of a set of training
/// frames gives an observation (its surface point, carried by the coarse deformation to the
/// canonical time, what the view-independent coarse model leaves of its colour, and its view
/// direction). Observations of nearly the same canonical point from different frames are
/// paired.
///
/// What matching, the coarse model's blur and its geometry leave differs a little more
/// between views far apart than between nearby ones in every scene, matte or not: the mean
/// difference grows with the angle everywhere. A view-dependent material (a highlight) makes
/// some pairs differ by much: so the measure is the share of pairs that differ by more than
/// [`LARGE_DIFFERENCE`] among views far apart, less that share among nearby views.
///
/// A coarse model that does not follow the scene's motion pairs observations of different
/// points, and those differ by much from any view: `motion_error` (nearby views, distant
/// times against nearby times) shows it.
///
/// `auto` decides view-dependent colour from it after the coarse stage
/// ([`VIEW_DEPENDENT_EXCESS`], [`MOTION_ERROR_LIMIT`]); `inspect --ckpt` prints it for any
/// checkpoint.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ViewEvidence {
    pub frames: usize,
    pub observations: usize,
    /// Pairs seen within [`NEAR_VIEW_DEG`] of each other, their mean |colour difference|
    /// (mean over channels), and the share of them that differ by over [`LARGE_DIFFERENCE`].
    pub near_pairs: usize,
    pub near_difference: f64,
    pub near_large: f64,
    /// Pairs seen more than [`FAR_VIEW_DEG`] apart.
    pub far_pairs: usize,
    pub far_difference: f64,
    pub far_large: f64,
    /// far_large - near_large.
    pub excess: f64,
    /// The excess over pairs of even-numbered frames and over pairs of odd-numbered ones:
    /// how far apart the two lie is the measure's noise.
    #[serde(default)]
    pub excess_halves: [f64; 2],
    /// Among pairs seen from nearby directions: the mean difference of those over
    /// [`APART_TIME`] apart in time less that of those within [`NEAR_TIME`]; `None` where
    /// either has too few pairs.
    pub motion_error: Option<f64>,
}

/// Pairs counted into one of [`ViewEvidence`]'s classes.
#[derive(Default)]
struct PairTally {
    pairs: usize,
    sum: f64,
    large: usize,
}

impl ViewEvidence {
    /// The measure's noise: half the spread of the excess between the two halves of the
    /// frames (about one standard error of the whole measure).
    pub fn noise(&self) -> f64 {
        0.5 * (self.excess_halves[0] - self.excess_halves[1]).abs()
    }
}

impl PairTally {
    fn add(&mut self, diff: f64) {
        self.pairs += 1;
        self.sum += diff;
        self.large += usize::from(diff > LARGE_DIFFERENCE);
    }

    fn mean(&self) -> f64 {
        self.sum / self.pairs.max(1) as f64
    }

    fn large_share(&self) -> f64 {
        self.large as f64 / self.pairs.max(1) as f64
    }
}

/// The training frames (the first ones, in file order) a coarse stage of `cfg` had seen by
/// iteration `step`, where the deformation must be right for [`measure_view_dependence`]:
/// `None` (all of them) for a static model, whose one shape holds at every time.
pub fn seen_by_coarse_stage(
    cfg: &crate::train::StageConfig,
    step: u32,
    motion: bool,
    n_frames: usize,
) -> Option<usize> {
    motion.then(|| cfg.images_at(step, n_frames as u32) as usize)
}

/// A pair's mean |colour difference| from which it counts as differing by much: a fifth of
/// the colour range, over what blur and matching leave (a matte scene's pairs seen far apart
/// stay under it: 0.1-1.5% of them do more than nearby ones, at `tiny` and at the tests'
/// size), under a highlight's change.
pub const LARGE_DIFFERENCE: f64 = 0.2;

/// The excess of [`ViewEvidence`] (share of far pairs differing by much, less the share of
/// near pairs) from which `auto` keeps the view-dependent colour MLP: between the highest
/// excess of the matte synthetic scenes and the lowest of the specular one (the measures
/// are in `docs/effects.md`, "Where the thresholds came from").
pub const VIEW_DEPENDENT_EXCESS: f64 = 0.035;

/// The [`ViewEvidence::motion_error`] from which the coarse model counts as not following the
/// motion: its pairs are not of one point, so their differences say nothing of the material.
/// It lies above every scene measured whose coarse model follows its motion and below the
/// synthetic large-motion scene (`docs/effects.md`).
pub const MOTION_ERROR_LIMIT: f64 = 0.15;
/// What `auto` decides there, and why: the colour grid. The fine stage starts from the coarse
/// motion, and where that is wrong the colour MLP has little to learn from the view but the
/// motion's errors; it scores as the grid does there, in more time (`docs/effects.md`).
pub(super) const MOTION_FALLBACK: bool = false;
pub(super) const MOTION_FALLBACK_WHY: &str = "the colour grid, which scored as the colour MLP did where the coarse model did not follow the motion";

/// View angles (degrees) within which a pair counts as seen from nearby, and beyond which
/// from far apart.
pub const NEAR_VIEW_DEG: f64 = 20.0;
pub const FAR_VIEW_DEG: f64 = 45.0;
/// Time gaps (the data's time, 0 to 1) within which two frames count as near in time, and
/// from which as apart.
pub const NEAR_TIME: f32 = 0.1;
pub const APART_TIME: f32 = 0.3;
/// Frames rendered for the measure, and their width at most (pixels).
const VIEW_FRAMES: usize = 64;
const VIEW_WIDTH: u32 = 40;
/// Opacity from which a pixel counts as covered by a surface.
const COVERED: f32 = 0.95;
/// Pairs of each kind needed for a measure.
pub(super) const MIN_PAIRS: usize = 50;

/// The view-dependence evidence of `split` under the trained coarse `model`; `None` where
/// too few pairs of observations are found.
///
/// `seen` limits the frames to the first `seen` of the split, those the coarse stage trained
/// on (its progressive image sampling, [`seen_by_coarse_stage`]): at later times a moving
/// scene's coarse model does not know where things are, and its residuals there would
/// measure that instead.
pub fn measure_view_dependence(
    ctx: &GpuContext,
    view: &RenderModel<'_>,
    split: &crate::data::Split,
    seen: Option<usize>,
) -> Result<Option<ViewEvidence>> {
    let view = *view;
    let far_plane = view.geometry.composite.far as f32;
    let kernels = ModelKernels::new(ctx)?;
    let probe = PointProbe::new(ctx, &kernels)?;
    let mut renderer = crate::render::Renderer::new(ctx)?;
    let n = seen.map_or(split.frames.len(), |s| s.min(split.frames.len()));
    let picked: Vec<usize> = (0..VIEW_FRAMES.min(n))
        .map(|k| k * n / VIEW_FRAMES.min(n))
        .collect();
    // Observations: canonical point, colour, unit view direction, frame.
    let mut obs: Vec<(Vec3, Vec3, Vec3, usize)> = Vec::new();
    for &fi in &picked {
        let f = &split.frames[fi];
        let k = f.camera.width.div_ceil(VIEW_WIDTH).max(1);
        let cam = f
            .camera
            .with_size(f.camera.width / k, f.camera.height / k, 1.0 / k as f32);
        let mut r = renderer.render(ctx, &view, &cam, &crate::render::RenderOptions::at(f.time))?;
        // The model as this frame's camera sees it (per-camera gains, `add_cam`): a camera's
        // exposure is not view-dependent colour.
        if let Some(g) = view.camera_gains {
            g.apply(f.camera_id, &mut r.rgb);
        }
        let mut points = Vec::new();
        let mut rest = Vec::new();
        for j in 0..cam.height {
            for i in 0..cam.width {
                let p = (j * cam.width + i) as usize;
                let op = r.opacity[p];
                if op <= COVERED {
                    continue;
                }
                let depth = (r.depth[p] - (1.0 - op) * far_plane) / op;
                let (o, d) = cam.ray(i, j);
                let dir = d.normalize();
                points.push(o + dir * depth);
                // The image's colour over the block of pixels this one covers.
                let mut c = Vec3::ZERO;
                for y in j * k..(j + 1) * k {
                    for x in i * k..(i + 1) * k {
                        let q = 3 * (y * f.camera.width + x) as usize;
                        c += Vec3::new(f.rgb[q], f.rgb[q + 1], f.rgb[q + 2]);
                    }
                }
                // What the view-independent coarse model leaves unexplained at this pixel
                // (the same pixel's geometry on both sides, so depth errors mostly cancel).
                let rendered = Vec3::new(r.rgb[3 * p], r.rgb[3 * p + 1], r.rgb[3 * p + 2]);
                rest.push((c / (k * k) as f32 - rendered, dir));
            }
        }
        if points.is_empty() {
            continue;
        }
        let dx = probe.deformed(ctx, &view, &points, f.time)?.offset;
        for ((x, d), (c, dir)) in points.iter().zip(&dx).zip(rest) {
            obs.push((*x + *d, c, dir, fi));
        }
    }
    // Pairs within a match radius of a third of a coarse voxel, found through a hash grid.
    let bounds = view.model.bounds;
    let radius = bounds.extent().max_element()
        / view.model.density.res.iter().copied().max().unwrap_or(2) as f32
        / 3.0;
    let cell = |p: Vec3| ((p - bounds.min) / radius).floor().as_ivec3();
    let mut grid: std::collections::HashMap<glam::IVec3, Vec<usize>> =
        std::collections::HashMap::new();
    for (i, o) in obs.iter().enumerate() {
        grid.entry(cell(o.0)).or_default().push(i);
    }
    let (near_cos, far_cos) = (
        NEAR_VIEW_DEG.to_radians().cos() as f32,
        FAR_VIEW_DEG.to_radians().cos() as f32,
    );
    let (mut near, mut far) = (PairTally::default(), PairTally::default());
    // The same over pairs of even-numbered frames, and of odd-numbered ones.
    let mut halves: [(PairTally, PairTally); 2] = Default::default();
    // Pairs seen from nearby directions, at nearby and at distant times.
    let (mut near_in_time, mut apart_in_time) = (PairTally::default(), PairTally::default());
    for (i, a) in obs.iter().enumerate() {
        let c = cell(a.0);
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dxc in -1..=1 {
                    let Some(list) = grid.get(&(c + glam::IVec3::new(dxc, dy, dz))) else {
                        continue;
                    };
                    for &j in list {
                        let b = &obs[j];
                        if j <= i || b.3 == a.3 || (a.0 - b.0).length() > radius {
                            continue;
                        }
                        let cos = a.2.dot(b.2);
                        let diff = ((a.1 - b.1).abs().element_sum() / 3.0) as f64;
                        let half = (a.3 % 2 == b.3 % 2).then_some(&mut halves[a.3 % 2]);
                        if cos >= near_cos {
                            near.add(diff);
                            if let Some(h) = half {
                                h.0.add(diff);
                            }
                            let dt = (split.frames[a.3].time - split.frames[b.3].time).abs();
                            if dt <= NEAR_TIME {
                                near_in_time.add(diff);
                            } else if dt >= APART_TIME {
                                apart_in_time.add(diff);
                            }
                        } else if cos <= far_cos {
                            far.add(diff);
                            if let Some(h) = half {
                                h.1.add(diff);
                            }
                        }
                    }
                }
            }
        }
    }
    if near.pairs < MIN_PAIRS || far.pairs < MIN_PAIRS {
        return Ok(None);
    }
    let motion_error = (near_in_time.pairs >= MIN_PAIRS && apart_in_time.pairs >= MIN_PAIRS)
        .then(|| apart_in_time.mean() - near_in_time.mean());
    Ok(Some(ViewEvidence {
        frames: picked.len(),
        observations: obs.len(),
        near_pairs: near.pairs,
        near_difference: near.mean(),
        near_large: near.large_share(),
        far_pairs: far.pairs,
        far_difference: far.mean(),
        far_large: far.large_share(),
        excess: far.large_share() - near.large_share(),
        excess_halves: halves.map(|(n, f)| f.large_share() - n.large_share()),
        motion_error,
    }))
}
