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

mod motion;
mod silhouettes;
mod view;

pub use motion::*;
pub use silhouettes::*;
pub use view::*;

/// An effect's setting on the command line and in the configuration.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Switch {
    /// Decided from the data and the coarse model.
    #[default]
    Auto,
    On,
    Off,
}

/// The colour behind the scene, which empty rays composite to.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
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
/// is motion, a rule rather than a measure of the scene: the deformation leans on w_occ for
/// any motion, not only for things that appear (`docs/effects.md`).
pub const OCCLUSION_RULE: &str =
    "rule: the occlusion weights go with motion; nothing of this scene is measured for it";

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
    Decision {
        effect,
        on,
        value: if on { "on" } else { "off" },
        evidence,
    }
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
        let silhouettes = if needs_silhouettes {
            silhouette_motion(&scene.train, &scene.frustum_box())
        } else {
            None
        };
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
        self.large_motion = if large_motion.on {
            Switch::On
        } else {
            Switch::Off
        };
        let occlusion = match self.occlusion {
            _ if !motion.on => switch_decision("occlusion", false, "motion is off".into()),
            Switch::On => switch_decision("occlusion", true, "asked for".into()),
            Switch::Off => switch_decision("occlusion", false, "asked for".into()),
            Switch::Auto => switch_decision("occlusion", true, OCCLUSION_RULE.into()),
        };
        self.occlusion = if occlusion.on {
            Switch::On
        } else {
            Switch::Off
        };
        let view_dependent = match self.view_dependent {
            Switch::Off => switch_decision(VIEW_DEPENDENT, false, "asked for".into()),
            Switch::On => switch_decision(VIEW_DEPENDENT, true, "asked for".into()),
            // Only the fine stage has the colour MLP: measured on the coarse model's geometry
            // (see decide_view_dependence), so it stays `auto` until then.
            // (The line avoids "coarse stage": scripts read that as training having started.)
            Switch::Auto => Decision {
                effect: VIEW_DEPENDENT,
                on: true,
                value: "decided on the coarse model",
                evidence: "measured on its surfaces once it is trained, before the fine stage"
                    .into(),
            },
        };
        let (background, evidence) = match self.background {
            Background::Auto => background_from(&scene.train),
            asked => (asked, "asked for".into()),
        };
        self.background = background;
        let black = background == Background::Black;
        let background = Decision {
            effect: "background",
            on: black,
            value: if black { "black" } else { "white" },
            evidence,
        };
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
        Some(self.record_view_dependence(decision))
    }

    /// View-dependent colour on `auto` where no coarse stage runs to measure it on
    /// (`coarse_stage` off): the paper's colour MLP, by rule. `None` where it is not `auto`.
    pub fn decide_view_dependence_without_coarse(&mut self) -> Option<Decision> {
        if self.view_dependent != Switch::Auto {
            return None;
        }
        let decision = switch_decision(
            VIEW_DEPENDENT,
            true,
            "rule: no coarse stage runs to measure it on (coarse_stage is off): the paper's colour MLP".into(),
        );
        Some(self.record_view_dependence(decision))
    }

    /// Sets view-dependent colour from `decision` and puts its line among the decisions.
    fn record_view_dependence(&mut self, decision: Decision) -> Decision {
        self.view_dependent = if decision.on { Switch::On } else { Switch::Off };
        let line = decision.line();
        let prefix = format!("{VIEW_DEPENDENT}:");
        match self.decisions.iter_mut().find(|l| l.starts_with(&prefix)) {
            Some(l) => *l = line,
            None => self.decisions.push(line),
        }
        decision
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
    let compared = format!(
        "{numbers}; {} {:.1}%",
        if motion >= t { ">=" } else { "<" },
        100.0 * t
    );
    let evidence = if uncertain {
        format!("uncertain, the paper's default: {compared}, within the measure's noise of the threshold")
    } else {
        compared
    };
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
        return (
            Background::White,
            format!(
                "the images have alpha ({:.1}% of the pixels are not opaque): composited on white",
                100.0 * transparent as f64 / pixels.max(1) as f64
            ),
        );
    }
    let grey = border / border_n.max(1) as f64;
    let b = if grey < 0.5 {
        Background::Black
    } else {
        Background::White
    };
    (
        b,
        format!("the images have no alpha; their border pixels average a grey of {grey:.2}"),
    )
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
        SilhouetteEvidence {
            tested_frames: 48,
            frames_per_hull: 12,
            local_explained: 0.9,
            spread_explained: 0.9 * (1.0 - motion),
            motion,
            worst_frame_motion: motion,
            motion_halves: halves,
        }
    }

    /// Large motion is on from a threshold and off under it, each line with the scene's
    /// numbers; within the measure's noise of the threshold it is the paper's default, off,
    /// and the line says "uncertain"; without a threshold (the evidence's), off by rule.
    #[test]
    fn large_motion_is_decided_from_the_silhouettes_and_left_off_within_their_noise() {
        let t = 0.1;
        let d = decide_large_motion_at(&silhouettes(t + 0.03, [t + 0.025, t + 0.035]), Some(t));
        assert!(
            d.on && !d.evidence.contains("uncertain")
                && d.evidence.contains(&format!("{:.1}%", 100.0 * (t + 0.03))),
            "{}",
            d.line()
        );
        let d = decide_large_motion_at(&silhouettes(t - 0.03, [t - 0.035, t - 0.025]), Some(t));
        assert!(
            !d.on && !d.evidence.contains("uncertain") && d.evidence.contains("< 10.0%"),
            "{}",
            d.line()
        );
        let d = decide_large_motion_at(&silhouettes(t + 0.005, [t - 0.01, t + 0.02]), Some(t));
        assert!(
            !d.on && d.evidence.starts_with("uncertain, the paper's default"),
            "{}",
            d.line()
        );
        let d = decide_large_motion_at(&silhouettes(0.4, [0.39, 0.41]), None);
        assert!(
            !d.on
                && d.evidence.starts_with("rule: ")
                && d.evidence.contains("silhouette motion 40.0%"),
            "{}",
            d.line()
        );
        assert_eq!(
            decide_large_motion(&silhouettes(0.4, [0.39, 0.41])).on,
            LARGE_MOTION_SILHOUETTE.is_some_and(|t| t <= 0.4)
        );
    }

    /// The rule `auto` applies to the coarse model's evidence: the colour MLP from the
    /// threshold on, the colour grid under it and wherever the coarse model does not follow
    /// the motion (whatever the excess), the MLP where nothing could be measured; a setting
    /// that is not `auto` is left alone. Each choice is written back with its line.
    #[test]
    fn view_dependence_is_decided_from_the_share_of_large_differences_and_the_motion_error() {
        let decide = |e: Option<ViewEvidence>| {
            let mut s = EffectSettings::default();
            let d = s
                .decide_view_dependence(e.as_ref())
                .expect("auto is decided");
            assert_eq!(
                s.view_dependent,
                if d.on { Switch::On } else { Switch::Off }
            );
            assert_eq!(s.decisions, vec![d.line()], "the line is recorded once");
            d
        };
        let d = decide(Some(evidence(VIEW_DEPENDENT_EXCESS + 0.01, Some(0.03))));
        assert!(d.on && d.evidence.contains(">= 0.035"), "{}", d.line());
        let d = decide(Some(evidence(VIEW_DEPENDENT_EXCESS - 0.01, Some(0.03))));
        assert!(!d.on && d.evidence.contains("< 0.035"), "{}", d.line());
        let d = decide(Some(evidence(-1e-6, None)));
        assert!(
            !d.on && d.evidence.contains("an excess of 0.000 ("),
            "no negative zero: {}",
            d.line()
        );
        let d = decide(Some(evidence(0.125, Some(MOTION_ERROR_LIMIT + 0.1))));
        assert!(
            !d.on && d.evidence.contains("does not follow the motion"),
            "{}",
            d.line()
        );
        let d = decide(None);
        assert!(
            d.on && d.evidence.contains("under 50 pairs"),
            "{}",
            d.line()
        );
        let noisy = ViewEvidence {
            excess_halves: [VIEW_DEPENDENT_EXCESS - 0.02, VIEW_DEPENDENT_EXCESS + 0.01],
            ..evidence(VIEW_DEPENDENT_EXCESS - 0.005, Some(0.03))
        };
        let d = decide(Some(noisy));
        assert!(
            d.on && d.evidence.starts_with("uncertain, the paper's colour MLP"),
            "within its noise: {}",
            d.line()
        );
        let mut fixed = EffectSettings {
            view_dependent: Switch::Off,
            ..Default::default()
        };
        assert!(fixed
            .decide_view_dependence(Some(&evidence(0.5, None)))
            .is_none());
        assert_eq!(fixed.view_dependent, Switch::Off);
    }
}
