//! Effects a scene may call for, decided from the data and the coarse model, never from a
//! file or folder name.
//!
//! Motion and large motion are decided from the training images alone, by carving their
//! silhouettes ([`silhouette_motion`]) with frames near in time and spread over all times;
//! the occlusion weights go with motion, a rule ([`OCCLUSION_RULE`]); the background comes from
//! the images' alpha and borders. View-dependent colour, which only the fine stage has, is
//! decided after the coarse stage on the coarse model's surfaces
//! ([`measure_view_dependence`], [`EffectSettings::decide_view_dependence`]).
//!
//! The trained coarse model's motion can be measured too (`inspect --ckpt` prints it; no
//! decision uses it: the silhouettes decide motion before any training):
//! world points on a grid over its box, at evenly spaced times, go through the deformation
//! and the density grid
//! ([`crate::render::probe::PointProbe`]). A point is on the scene at time t when its alpha
//! over the rendering interval exceeds [`SURFACE_ALPHA`]; how far the deformation carries
//! those points (|dx|, since x' = x + dx maps them to the canonical time 0) relative to the
//! diagonal of what is occupied at time 0 measures the motion, and how much the occupied
//! set itself changes (1 - IoU with time 0's) measures things appearing and disappearing.

use glam::Vec3;

use crate::gpu::GpuContext;
use crate::model::ModelKernels;
use crate::render::probe::PointProbe;
use crate::render::{RenderModel, TrainedModel};
use crate::shared::grid_vertex;
use crate::Result;

/// An effect's setting on the command line and in the configuration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Switch {
    /// Decided from the data and the coarse model.
    #[default]
    Auto,
    On,
    Off,
}

/// The colour behind the scene, which empty rays composite to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Background {
    /// From the data: white where the images have alpha (D-NeRF's convention), else the
    /// colour their borders show.
    #[default]
    Auto,
    White,
    Black,
}

impl Background {
    /// The grey level images are composited on (`Auto`, unresolved, is white).
    pub fn level(self) -> f32 {
        match self {
            Background::Black => 0.0,
            Background::White | Background::Auto => 1.0,
        }
    }
}

/// What the model simulates. `Auto` settings are resolved by [`EffectSettings::resolve`]
/// before training; a saved configuration holds the resolved `on` or `off`, so a resumed run
/// continues with the same choice.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EffectSettings {
    /// The deformation module. Off: a static model, with no deformation grid or MLP (x' = x,
    /// w_occ = 1), so nothing of it is allocated, dispatched or saved.
    #[serde(default)]
    pub motion: Switch,
    /// Weaker d_norm regularisation (a tenth), so the deformation can carry points further.
    #[serde(default)]
    pub large_motion: Switch,
    /// The occlusion weights w_occ of the deformation module (for things that appear and
    /// disappear). Off: w_occ = 1, the MLP's occlusion output is neither trained nor saved.
    #[serde(default)]
    pub occlusion: Switch,
    /// View-dependent colour: the fine stage's feature grid and colour MLP (on the view
    /// direction). Off: a 3-channel colour grid, as in the coarse stage, with no MLP.
    #[serde(default)]
    pub view_dependent: Switch,
    #[serde(default)]
    pub background: Background,
    /// Each resolved decision with its evidence, as printed.
    #[serde(default)]
    pub decisions: Vec<String>,
}

/// Silhouette motion (see [`SilhouetteEvidence`]) from which `auto` turns large motion on;
/// `None`: it stays off (the paper's default) whatever the measure, a rule, and the line
/// says so with the scene's numbers. Silhouette motion does not order the scenes of the
/// evidence (`docs/effects.md`) by which setting trains better, so no threshold on it
/// decides better than the paper's default.
pub const LARGE_MOTION_SILHOUETTE: Option<f64> = None;

/// What the occlusion decision line says: `auto` keeps the occlusion weights wherever there
/// is motion, a rule rather than a measure of the scene. The deformation leans on w_occ for
/// any motion, not only for things that appear: without it the synthetic moving scene,
/// where nothing appears, trained 3.2 dB worse (`docs/effects.md`).
pub const OCCLUSION_RULE: &str = "rule: the occlusion weights go with motion; nothing of this scene is measured for it";

/// The worst tested frame's share of silhouette that hulls spread over all times lose (see
/// [`SilhouetteEvidence::worst_frame_motion`]) below which a scene counts as static.
pub const STATIC_SILHOUETTE: f64 = 0.01;

/// One resolved decision.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub effect: &'static str,
    /// For an on/off effect, whether it is on; for the background, whether it is black.
    pub on: bool,
    /// The choice as printed: "on" or "off", "white" or "black".
    pub value: &'static str,
    /// Why, with the numbers.
    pub evidence: String,
}

impl Decision {
    pub fn line(&self) -> String {
        format!("{}: {} ({})", self.effect, self.value, self.evidence)
    }
}

fn switch_decision(effect: &'static str, on: bool, evidence: String) -> Decision {
    Decision { effect, on, value: if on { "on" } else { "off" }, evidence }
}

impl EffectSettings {
    /// Whether the model has a deformation module (`auto`, before it is resolved, counts
    /// as on).
    pub fn motion_on(&self) -> bool {
        self.motion != Switch::Off
    }

    /// Whether the deformation module has occlusion weights (`auto`, before it is resolved,
    /// counts as on; off with motion).
    pub fn occlusion_on(&self) -> bool {
        self.motion_on() && self.occlusion != Switch::Off
    }

    /// Whether the fine stage has the colour MLP (`auto`, before it is resolved, counts as
    /// on).
    pub fn view_dependent_on(&self) -> bool {
        self.view_dependent != Switch::Off
    }

    /// Resolves every `auto` setting from `scene` (its training frames' times and
    /// silhouettes), writes the choice back (`on` or `off`) with its evidence, and returns
    /// every effect's decision.
    pub fn resolve(&mut self, scene: &crate::data::Scene) -> Vec<Decision> {
        let needs_silhouettes = self.motion == Switch::Auto || self.large_motion == Switch::Auto;
        let silhouettes = if needs_silhouettes { silhouette_motion(&scene.train, &scene.frustum_box()) } else { None };
        let times = scene.train.distinct_times().len();
        let motion = match self.motion {
            Switch::On => switch_decision("motion", true, "asked for".into()),
            Switch::Off => switch_decision("motion", false, "asked for".into()),
            Switch::Auto if times <= 1 => switch_decision("motion", false, format!("the training frames have {times} distinct time")),
            Switch::Auto => match &silhouettes {
                Some(e) => {
                    let on = e.worst_frame_motion >= STATIC_SILHOUETTE;
                    switch_decision(
                        "motion",
                        on,
                        format!(
                            "{times} training times; the worst of {} frames loses {:.2}% of its silhouette to hulls carved over all times ({} {:.0}%{})",
                            e.tested_frames,
                            100.0 * e.worst_frame_motion,
                            if on { ">=" } else { "<" },
                            100.0 * STATIC_SILHOUETTE,
                            if on { "" } else { ": every silhouette agrees with one still shape" }
                        ),
                    )
                }
                None => switch_decision(
                    "motion",
                    true,
                    format!("{times} training times and no silhouettes to test them with (images without alpha, or under {} frames): the default", 2 * CARVE_FRAMES + 1),
                ),
            },
        };
        self.motion = if motion.on { Switch::On } else { Switch::Off };
        let large_motion = match self.large_motion {
            _ if !motion.on => switch_decision("large motion", false, "motion is off".into()),
            Switch::On => Decision { effect: "large motion", on: true, value: "on", evidence: "asked for".into() },
            Switch::Off => Decision { effect: "large motion", on: false, value: "off", evidence: "asked for".into() },
            Switch::Auto => match &silhouettes {
                Some(e) => decide_large_motion(e),
                None => Decision {
                    effect: "large motion",
                    on: false,
                    value: "off",
                    evidence: format!("no silhouettes to measure motion with (images without alpha, or under {} training frames): the default", 2 * CARVE_FRAMES + 1),
                },
            },
        };
        self.large_motion = if large_motion.on { Switch::On } else { Switch::Off };
        let occlusion = match self.occlusion {
            _ if !motion.on => switch_decision("occlusion", false, "motion is off".into()),
            Switch::On => switch_decision("occlusion", true, "asked for".into()),
            Switch::Off => switch_decision("occlusion", false, "asked for".into()),
            Switch::Auto => switch_decision("occlusion", true, OCCLUSION_RULE.into()),
        };
        self.occlusion = if occlusion.on { Switch::On } else { Switch::Off };
        let view_dependent = match self.view_dependent {
            Switch::Off => switch_decision(VIEW_DEPENDENT, false, "asked for".into()),
            Switch::On => switch_decision(VIEW_DEPENDENT, true, "asked for".into()),
            // Only the fine stage has the colour MLP: measured on the coarse model's geometry
            // (see decide_view_dependence), so it stays `auto` until then.
            // (The line avoids "coarse stage": scripts read that as training having started.)
            Switch::Auto => Decision { effect: VIEW_DEPENDENT, on: true, value: "decided on the coarse model", evidence: "measured on its surfaces once it is trained, before the fine stage".into() },
        };
        let (background, evidence) = match self.background {
            Background::Auto => background_from(&scene.train),
            asked => (asked, "asked for".into()),
        };
        self.background = background;
        let black = background == Background::Black;
        let background = Decision { effect: "background", on: black, value: if black { "black" } else { "white" }, evidence };
        let decisions = vec![motion, large_motion, occlusion, view_dependent, background];
        self.decisions = decisions.iter().map(Decision::line).collect();
        decisions
    }

    /// Resolves an `auto` view-dependent colour from the coarse model's evidence
    /// ([`measure_view_dependence`]): on from [`VIEW_DEPENDENT_EXCESS`]; the colour grid
    /// where the coarse model does not follow the motion ([`MOTION_ERROR_LIMIT`]); `None`, too
    /// few pairs to measure with, keeps the paper's colour MLP. Writes the choice back with
    /// its decision line, and returns the decision; `None` where the setting was not `auto`.
    pub fn decide_view_dependence(&mut self, evidence: Option<&ViewEvidence>) -> Option<Decision> {
        if self.view_dependent != Switch::Auto {
            return None;
        }
        let decision = match evidence {
            Some(e) if e.motion_error.is_some_and(|m| m >= MOTION_ERROR_LIMIT) => switch_decision(
                VIEW_DEPENDENT,
                MOTION_FALLBACK,
                format!(
                    "the coarse model does not follow the motion: pairs of views of one surface point within {NEAR_VIEW_DEG:.0} degrees differ by {:.3} more between times over {APART_TIME} apart than within {NEAR_TIME}, >= {MOTION_ERROR_LIMIT}, so their differences say nothing of the material: {}",
                    e.motion_error.unwrap_or_default(),
                    MOTION_FALLBACK_WHY,
                ),
            ),
            Some(e) => {
                // (+ 0.0: a share a hair under zero prints as 0.000, not -0.000.)
                let show = |v: f64| (v * 1e3).round() / 1e3 + 0.0;
                let uncertain = (e.excess - VIEW_DEPENDENT_EXCESS).abs() <= e.noise();
                let on = uncertain || e.excess >= VIEW_DEPENDENT_EXCESS;
                let numbers = format!(
                    "of pairs of views of one coarse surface point, {:.1}% differ by over {LARGE_DIFFERENCE} in colour from views over {FAR_VIEW_DEG:.0} degrees apart and {:.1}% within {NEAR_VIEW_DEG:.0} degrees ({} and {} pairs from {} frames): an excess of {:.3} (halves of the frames {:.3} and {:.3}) {} {VIEW_DEPENDENT_EXCESS}",
                    100.0 * e.far_large,
                    100.0 * e.near_large,
                    e.far_pairs,
                    e.near_pairs,
                    e.frames,
                    show(e.excess),
                    show(e.excess_halves[0]),
                    show(e.excess_halves[1]),
                    if e.excess >= VIEW_DEPENDENT_EXCESS { ">=" } else { "<" },
                );
                let evidence = if uncertain { format!("uncertain, the paper's colour MLP: {numbers}, within the measure's noise of the threshold") } else { numbers };
                switch_decision(VIEW_DEPENDENT, on, evidence)
            }
            None => switch_decision(VIEW_DEPENDENT, true, format!("under {MIN_PAIRS} pairs of views of one coarse surface point, near and far apart, to measure with: the paper's colour MLP")),
        };
        self.view_dependent = if decision.on { Switch::On } else { Switch::Off };
        let line = decision.line();
        let prefix = format!("{VIEW_DEPENDENT}:");
        match self.decisions.iter_mut().find(|l| l.starts_with(&prefix)) {
            Some(l) => *l = line,
            None => self.decisions.push(line),
        }
        Some(decision)
    }
}

/// Large motion from the silhouettes and [`LARGE_MOTION_SILHOUETTE`].
pub fn decide_large_motion(e: &SilhouetteEvidence) -> Decision {
    decide_large_motion_at(e, LARGE_MOTION_SILHOUETTE)
}

/// Large motion from the silhouettes: on from `threshold`; where the measure lies within its
/// noise ([`SilhouetteEvidence::noise`]) of it, the paper's default, off, marked uncertain;
/// without a threshold, off by rule. Every line carries the scene's numbers.
fn decide_large_motion_at(e: &SilhouetteEvidence, threshold: Option<f64>) -> Decision {
    let (motion, noise) = (e.motion, e.noise());
    let numbers = format!(
        "silhouette motion {:.1}% (halves of the tested frames {:.1}% and {:.1}%): hulls carved by the nearest times explain {:.1}% of a frame's silhouette, hulls spread over all times {:.1}%",
        100.0 * motion,
        100.0 * e.motion_halves[0],
        100.0 * e.motion_halves[1],
        100.0 * e.local_explained,
        100.0 * e.spread_explained
    );
    let Some(t) = threshold else {
        return switch_decision("large motion", false, format!("rule: the paper's default, as silhouette motion did not predict which setting trains better (docs/effects.md); {numbers}"));
    };
    let uncertain = (motion - t).abs() <= noise;
    let on = !uncertain && motion >= t;
    let compared = format!("{numbers}; {} {:.1}%", if motion >= t { ">=" } else { "<" }, 100.0 * t);
    let evidence = if uncertain { format!("uncertain, the paper's default: {compared}, within the measure's noise of the threshold") } else { compared };
    switch_decision("large motion", on, evidence)
}

/// The view-dependent colour effect's name in decision lines.
const VIEW_DEPENDENT: &str = "view-dependent colour";

/// The background the frames call for, with the evidence: white where any pixel is
/// transparent (the images carry their own alpha, composited on white as D-NeRF does), else
/// the grey the frames' border pixels are nearer to.
fn background_from(split: &crate::data::Split) -> (Background, String) {
    let (mut transparent, mut pixels) = (0usize, 0usize);
    let (mut border, mut border_n) = (0.0f64, 0usize);
    for f in &split.frames {
        transparent += f.alpha.iter().filter(|&&a| a < 1.0).count();
        pixels += f.alpha.len();
        let (w, h) = (f.camera.width as usize, f.camera.height as usize);
        for j in 0..h {
            for i in 0..w {
                if i == 0 || j == 0 || i + 1 == w || j + 1 == h {
                    let p = &f.rgb[3 * (j * w + i)..3 * (j * w + i) + 3];
                    border += (p[0] + p[1] + p[2]) as f64 / 3.0;
                    border_n += 1;
                }
            }
        }
    }
    if transparent > 0 {
        return (Background::White, format!("the images have alpha ({:.1}% of the pixels are not opaque): composited on white", 100.0 * transparent as f64 / pixels.max(1) as f64));
    }
    let grey = border / border_n.max(1) as f64;
    let b = if grey < 0.5 { Background::Black } else { Background::White };
    (b, format!("the images have no alpha; their border pixels average a grey of {grey:.2}"))
}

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
pub fn measure_motion(ctx: &GpuContext, model: &TrainedModel, distinct_times: usize) -> Result<MotionEvidence> {
    let bounds = model.model.bounds;
    let res = [PROBE_RES; 3];
    let points: Vec<Vec3> = (0..(PROBE_RES as usize).pow(3)).map(|i| grid_vertex(&bounds, res, i)).collect();
    let kernels = ModelKernels::new(ctx)?;
    let probe = PointProbe::new(ctx, &kernels)?;
    let view = model.view();
    let interval = view.geometry.composite.interval;
    let on_scene = |sigma: &[f32]| -> Vec<bool> { sigma.iter().map(|&s| 1.0 - (-(s as f64) * interval).exp() > SURFACE_ALPHA).collect() };
    let sigma0 = probe.deformed(ctx, &view, &points, 0.0)?.sigma;
    let occupied0 = on_scene(&sigma0);
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = Vec3::splat(f32::NEG_INFINITY);
    for (p, _) in points.iter().zip(&occupied0).filter(|(_, &o)| o) {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let extent = if lo.x <= hi.x { (hi - lo).length() as f64 } else { 0.0 };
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
        ious.push(if union == 0 { 1.0 } else { inter as f64 / union as f64 });
    }
    offsets.sort_by(f64::total_cmp);
    let scale = extent.max(1e-9);
    let mean = if offsets.is_empty() { 0.0 } else { offsets.iter().sum::<f64>() / offsets.len() as f64 };
    let p90 = offsets.get((offsets.len() as f64 * 0.9) as usize).copied().unwrap_or(0.0);
    Ok(MotionEvidence {
        distinct_times,
        surface_points: any.iter().filter(|&&o| o).count(),
        extent,
        mean_offset: mean / scale,
        p90_offset: p90 / scale,
        occupancy_change: 1.0 - ious.iter().sum::<f64>() / ious.len().max(1) as f64,
    })
}

/// Motion seen in the images alone, by space carving: a voxel is carved from a set of frames
/// when one of them sees it on an uncovered pixel (alpha <= 0.5). A frame's silhouette is
/// explained by a hull where its covered pixels see a kept voxel. Carved with the frames
/// nearest in time, a moving object is kept where it was then and explains the frame;
/// carved with as many frames spread over all times, it is removed wherever it did not stay.
/// The cameras do not depend on the time, so for a static scene both explain alike; the share
/// of the explained silhouette that the spread hulls lose measures how much of the scene moves
/// further than its own size.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SilhouetteEvidence {
    /// Frames whose silhouettes were tested.
    pub tested_frames: usize,
    /// Frames carving each hull (the tested one excluded).
    pub frames_per_hull: usize,
    /// Mean share of the tested silhouettes explained by hulls of the nearest times.
    pub local_explained: f64,
    /// The same for hulls of frames spread over all times.
    pub spread_explained: f64,
    /// 1 - spread / local: about 0 for a static scene, towards 1 when everything moves
    /// further than its size.
    pub motion: f64,
    /// The largest share of one tested frame's explained silhouette that the spread hulls
    /// lose: 0 only where every frame's silhouette agrees with one still shape, so it sees
    /// what the mean hides (an object present in a few frames, a small part that moves).
    #[serde(default)]
    pub worst_frame_motion: f64,
    /// `motion` measured on the even and on the odd tested frames alone: how far apart the
    /// two lie is the measure's noise.
    #[serde(default)]
    pub motion_halves: [f64; 2],
}

impl SilhouetteEvidence {
    /// The measure's noise: half the spread of `motion` between the two halves of the tested
    /// frames (about one standard error of the whole measure).
    pub fn noise(&self) -> f64 {
        0.5 * (self.motion_halves[0] - self.motion_halves[1]).abs()
    }
}

/// Vertices along each axis of the carving grid.
const CARVE_RES: u32 = 64;
/// Frames carving each hull.
const CARVE_FRAMES: usize = 12;
/// Frames whose silhouettes are tested.
const TESTED_FRAMES: usize = 48;

/// (pixel index, footprint radius in pixels) of `p` in `c`, where it is in front of it.
fn project(c: &crate::data::Camera, p: Vec3, voxel: f32) -> Option<(f32, f32, f32)> {
    let (i, j, depth) = c.project(p)?;
    Some((i, j, 0.5 * voxel * c.focal / depth))
}

/// 1 - spread / local, the share of the explained silhouette that spread hulls lose.
fn motion_of(local: f64, spread: f64) -> f64 {
    if local > 0.0 {
        1.0 - spread / local
    } else {
        0.0
    }
}

/// Carving evidence of `split` over `bounds`; `None` when the frames have no alpha (every
/// pixel covered) or are too few.
pub fn silhouette_motion(split: &crate::data::Split, bounds: &crate::data::Aabb) -> Option<SilhouetteEvidence> {
    let n = split.frames.len();
    if n < 2 * CARVE_FRAMES + 1 || split.frames.iter().all(|f| f.alpha.iter().all(|&a| a > 0.5)) {
        return None;
    }
    let res = [CARVE_RES; 3];
    let voxels: Vec<Vec3> = (0..(CARVE_RES as usize).pow(3)).map(|i| grid_vertex(bounds, res, i)).collect();
    let voxel = bounds.extent().max_element() / (CARVE_RES - 1) as f32;
    let covered = |f: &crate::data::Frame, i: f32, j: f32| {
        let c = &f.camera;
        i >= 0.0 && j >= 0.0 && i < c.width as f32 && j < c.height as f32 && f.alpha[(j as u32 * c.width + i as u32) as usize] > 0.5
    };
    let inside = |f: &crate::data::Frame, i: f32, j: f32| i >= 0.0 && j >= 0.0 && i < f.camera.width as f32 && j < f.camera.height as f32;
    // Per frame: the voxels it carves (seen on an uncovered pixel).
    let carves: Vec<Vec<bool>> = split.frames.iter().map(|f| voxels.iter().map(|&p| project(&f.camera, p, voxel).is_some_and(|(i, j, _)| inside(f, i, j) && !covered(f, i, j))).collect()).collect();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| split.frames[a].time.total_cmp(&split.frames[b].time));
    // Share of frame f's covered pixels that see a voxel none of `members` carves.
    let explained = |f: usize, members: &[usize]| -> f64 {
        let fr = &split.frames[f];
        let (w, h) = (fr.camera.width as usize, fr.camera.height as usize);
        let mut seen = vec![false; w * h];
        for (v, &p) in voxels.iter().enumerate() {
            if members.iter().any(|&m| carves[m][v]) {
                continue;
            }
            let Some((i, j, r)) = project(&fr.camera, p, voxel) else { continue };
            let (i0, i1) = ((i - r).floor().max(0.0) as usize, ((i + r).ceil().max(0.0) as usize).min(w));
            let (j0, j1) = ((j - r).floor().max(0.0) as usize, ((j + r).ceil().max(0.0) as usize).min(h));
            for y in j0..j1 {
                for x in i0..i1 {
                    seen[y * w + x] = true;
                }
            }
        }
        let cov: Vec<usize> = (0..w * h).filter(|&k| fr.alpha[k] > 0.5).collect();
        if cov.is_empty() {
            return 1.0;
        }
        cov.iter().filter(|&&k| seen[k]).count() as f64 / cov.len() as f64
    };
    let (mut local, mut spread, mut worst) = (0.0, 0.0, 0.0f64);
    // The same sums over the even and the odd tested frames.
    let mut halves = [(0.0, 0.0); 2];
    for t in 0..TESTED_FRAMES {
        // Tested frames spread over the time order; hulls from the nearest times, or from
        // frames evenly spread over all times, the tested one left out either way.
        let pos = (t * (n - 1)) / (TESTED_FRAMES - 1).max(1);
        let f = order[pos];
        let start = pos.saturating_sub(CARVE_FRAMES / 2).min(n - CARVE_FRAMES - 1);
        let near: Vec<usize> = (start..start + CARVE_FRAMES + 1).map(|k| order[k]).filter(|&m| m != f).take(CARVE_FRAMES).collect();
        let far: Vec<usize> = (0..CARVE_FRAMES).map(|k| order[(k * n / CARVE_FRAMES + pos / CARVE_FRAMES + 1) % n]).filter(|&m| m != f).collect();
        let (l, s) = (explained(f, &near), explained(f, &far));
        local += l;
        spread += s;
        halves[t % 2].0 += l;
        halves[t % 2].1 += s;
        if l > 0.0 {
            worst = worst.max(1.0 - s / l);
        }
    }
    let (local, spread) = (local / TESTED_FRAMES as f64, spread / TESTED_FRAMES as f64);
    Some(SilhouetteEvidence {
        tested_frames: TESTED_FRAMES,
        frames_per_hull: CARVE_FRAMES,
        local_explained: local,
        spread_explained: spread,
        motion: motion_of(local, spread),
        worst_frame_motion: worst,
        motion_halves: halves.map(|(l, s)| motion_of(l, s)),
    })
}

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
pub fn seen_by_coarse_stage(cfg: &crate::train::StageConfig, step: u32, motion: bool, n_frames: usize) -> Option<usize> {
    motion.then(|| cfg.images_at(step, n_frames as u32) as usize)
}

/// A pair's mean |colour difference| from which it counts as differing by much: a fifth of
/// the colour range, over what blur and matching leave (a matte scene's pairs seen far apart
/// stay under it: 0.1-1.5% of them do more than nearby ones, at `tiny` and at the tests'
/// size), under a highlight's change.
pub const LARGE_DIFFERENCE: f64 = 0.2;

/// The excess of [`ViewEvidence`] (share of far pairs differing by much, less the share of
/// near pairs) from which `auto` keeps the view-dependent colour MLP. Measured on `tiny`
/// coarse models, the synthetic scenes at 64x64 (`synth --size 64 --seed 7`) and at the
/// tests' 32x32 (40 frames): matte static 0.000 and 0.011, moving -0.022 and 0.015,
/// appearing 0.000 and 0.009; specular 0.084 and 0.073. The D-NeRF scenes at 100x100:
/// hellwarrior 0.029, bouncingballs 0.056, hook 0.091, lego 0.129, standup 0.179. The
/// threshold sits between the matte scenes' highest and the specular scene's lowest (their
/// geometric mean, 0.033, rounded up). The mean difference, the first cut's measure, grew
/// with the angle in the matte scenes nearly as in the specular one (excesses 0.023-0.029
/// against 0.038-0.046).
pub const VIEW_DEPENDENT_EXCESS: f64 = 0.035;

/// The [`ViewEvidence::motion_error`] from which the coarse model counts as not following the
/// motion: its pairs are not of one point, so their differences say nothing of the material.
/// Measured (as above): the synthetic large-motion scene 0.332 (at 32x32 too few pairs
/// are found at all); moving 0.055, appearing 0.006, the still scenes under 0.002; the
/// D-NeRF scenes 0.029 (lego) to 0.113 (standup).
pub const MOTION_ERROR_LIMIT: f64 = 0.15;
/// What `auto` decides there, and why: the colour grid. The fine stage starts from the coarse
/// motion, and where that is wrong the colour MLP has little to learn from the view but the
/// motion's errors. On the synthetic large-motion scene (`train --preset tiny`, 64x64) the
/// fine model scored the same with either, 16.23 dB with the colour grid in 296 s against
/// 16.20 dB with the MLP in 409 s.
const MOTION_FALLBACK: bool = false;
const MOTION_FALLBACK_WHY: &str = "the colour grid, which scored as the colour MLP did where the coarse model did not follow the motion";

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
const MIN_PAIRS: usize = 50;

/// The view-dependence evidence of `split` under the trained coarse `model`; `None` where
/// too few pairs of observations are found.
///
/// `seen` limits the frames to the first `seen` of the split, those the coarse stage trained
/// on (its progressive image sampling, [`seen_by_coarse_stage`]): at later times a moving
/// scene's coarse model does not know where things are, and its residuals there would
/// measure that instead.
pub fn measure_view_dependence(ctx: &GpuContext, view: &RenderModel<'_>, split: &crate::data::Split, seen: Option<usize>) -> Result<Option<ViewEvidence>> {
    let view = *view;
    let far_plane = view.geometry.composite.far as f32;
    let kernels = ModelKernels::new(ctx)?;
    let probe = PointProbe::new(ctx, &kernels)?;
    let mut renderer = crate::render::Renderer::new(ctx)?;
    let n = seen.map_or(split.frames.len(), |s| s.min(split.frames.len()));
    let picked: Vec<usize> = (0..VIEW_FRAMES.min(n)).map(|k| k * n / VIEW_FRAMES.min(n)).collect();
    // Observations: canonical point, colour, unit view direction, frame.
    let mut obs: Vec<(Vec3, Vec3, Vec3, usize)> = Vec::new();
    for &fi in &picked {
        let f = &split.frames[fi];
        let k = f.camera.width.div_ceil(VIEW_WIDTH).max(1);
        let cam = f.camera.with_size(f.camera.width / k, f.camera.height / k, 1.0 / k as f32);
        let r = renderer.render(ctx, &view, &cam, &crate::render::RenderOptions::at(f.time))?;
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
    let radius = bounds.extent().max_element() / view.model.density.res.iter().copied().max().unwrap_or(2) as f32 / 3.0;
    let cell = |p: Vec3| ((p - bounds.min) / radius).floor().as_ivec3();
    let mut grid: std::collections::HashMap<glam::IVec3, Vec<usize>> = std::collections::HashMap::new();
    for (i, o) in obs.iter().enumerate() {
        grid.entry(cell(o.0)).or_default().push(i);
    }
    let (near_cos, far_cos) = (NEAR_VIEW_DEG.to_radians().cos() as f32, FAR_VIEW_DEG.to_radians().cos() as f32);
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
                    let Some(list) = grid.get(&(c + glam::IVec3::new(dxc, dy, dz))) else { continue };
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
    let motion_error = (near_in_time.pairs >= MIN_PAIRS && apart_in_time.pairs >= MIN_PAIRS).then(|| apart_in_time.mean() - near_in_time.mean());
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

#[cfg(test)]
mod tests {
    use super::*;

    fn evidence(excess: f64, motion_error: Option<f64>) -> ViewEvidence {
        let far_large = 0.05 + excess;
        let excess_halves = [excess - 0.001, excess + 0.001];
        ViewEvidence {
            frames: 64,
            observations: 5000,
            near_pairs: 10_000,
            near_difference: 0.03,
            near_large: 0.05,
            far_pairs: 40_000,
            far_difference: 0.05,
            far_large,
            excess,
            excess_halves,
            motion_error,
        }
    }

    fn silhouettes(motion: f64, halves: [f64; 2]) -> SilhouetteEvidence {
        SilhouetteEvidence { tested_frames: 48, frames_per_hull: 12, local_explained: 0.9, spread_explained: 0.9 * (1.0 - motion), motion, worst_frame_motion: motion, motion_halves: halves }
    }

    /// Large motion is on from a threshold and off under it, each line with the scene's
    /// numbers; within the measure's noise of the threshold it is the paper's default, off,
    /// and the line says "uncertain"; without a threshold (the evidence's), off by rule.
    #[test]
    fn large_motion_is_decided_from_the_silhouettes_and_left_off_within_their_noise() {
        let t = 0.1;
        let d = decide_large_motion_at(&silhouettes(t + 0.03, [t + 0.025, t + 0.035]), Some(t));
        assert!(d.on && !d.evidence.contains("uncertain") && d.evidence.contains(&format!("{:.1}%", 100.0 * (t + 0.03))), "{}", d.line());
        let d = decide_large_motion_at(&silhouettes(t - 0.03, [t - 0.035, t - 0.025]), Some(t));
        assert!(!d.on && !d.evidence.contains("uncertain") && d.evidence.contains("< 10.0%"), "{}", d.line());
        let d = decide_large_motion_at(&silhouettes(t + 0.005, [t - 0.01, t + 0.02]), Some(t));
        assert!(!d.on && d.evidence.starts_with("uncertain, the paper's default"), "{}", d.line());
        let d = decide_large_motion_at(&silhouettes(0.4, [0.39, 0.41]), None);
        assert!(!d.on && d.evidence.starts_with("rule: ") && d.evidence.contains("silhouette motion 40.0%"), "{}", d.line());
        assert_eq!(decide_large_motion(&silhouettes(0.4, [0.39, 0.41])).on, LARGE_MOTION_SILHOUETTE.is_some_and(|t| t <= 0.4));
    }

    /// The rule `auto` applies to the coarse model's evidence: the colour MLP from the
    /// threshold on, the colour grid under it and wherever the coarse model does not follow
    /// the motion (whatever the excess), the MLP where nothing could be measured; a setting
    /// that is not `auto` is left alone. Each choice is written back with its line.
    #[test]
    fn view_dependence_is_decided_from_the_share_of_large_differences_and_the_motion_error() {
        let decide = |e: Option<ViewEvidence>| {
            let mut s = EffectSettings::default();
            let d = s.decide_view_dependence(e.as_ref()).expect("auto is decided");
            assert_eq!(s.view_dependent, if d.on { Switch::On } else { Switch::Off });
            assert_eq!(s.decisions, vec![d.line()], "the line is recorded once");
            d
        };
        let d = decide(Some(evidence(VIEW_DEPENDENT_EXCESS + 0.01, Some(0.03))));
        assert!(d.on && d.evidence.contains(">= 0.035"), "{}", d.line());
        let d = decide(Some(evidence(VIEW_DEPENDENT_EXCESS - 0.01, Some(0.03))));
        assert!(!d.on && d.evidence.contains("< 0.035"), "{}", d.line());
        let d = decide(Some(evidence(-1e-6, None)));
        assert!(!d.on && d.evidence.contains("an excess of 0.000 ("), "no negative zero: {}", d.line());
        let d = decide(Some(evidence(0.125, Some(MOTION_ERROR_LIMIT + 0.1))));
        assert!(!d.on && d.evidence.contains("does not follow the motion"), "{}", d.line());
        let d = decide(None);
        assert!(d.on && d.evidence.contains("under 50 pairs"), "{}", d.line());
        let noisy = ViewEvidence { excess_halves: [VIEW_DEPENDENT_EXCESS - 0.02, VIEW_DEPENDENT_EXCESS + 0.01], ..evidence(VIEW_DEPENDENT_EXCESS - 0.005, Some(0.03)) };
        let d = decide(Some(noisy));
        assert!(d.on && d.evidence.starts_with("uncertain, the paper's colour MLP"), "within its noise: {}", d.line());
        let mut fixed = EffectSettings { view_dependent: Switch::Off, ..Default::default() };
        assert!(fixed.decide_view_dependence(Some(&evidence(0.5, None))).is_none());
        assert_eq!(fixed.view_dependent, Switch::Off);
    }
}
