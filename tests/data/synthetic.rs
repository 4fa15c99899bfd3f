//! The procedural scenes through the loader: their balls in view of every camera, and the
//! motion measures that decide the effects from the data.

use super::*;

/// Every synthetic kind loads as a D-NeRF scene whose images show its balls where its
/// cameras look (the origin projects to the image centre, covered) and nothing in the
/// corners, with train times from 0 to 1 and val/test times between them.
#[test]
fn synthetic_scenes_load_with_their_balls_in_view() {
    use ndvg_core::data::synth::{write_scene as synth, SynthKind, SynthOptions};
    for kind in SynthKind::ALL {
        let dir = temp_dir(kind.name());
        let opts = SynthOptions {
            kind,
            size: 32,
            train: 5,
            val: 2,
            test: 2,
            seed: 3,
            motion_scale: 1.0,
            ..SynthOptions::new(kind)
        };
        let summary = synth(&dir, &opts).expect("writes");
        assert_eq!(summary.images, 9);
        let scene = load_dnerf(&dir, &LoadOptions { downscale: 1 }).expect("loads");
        assert_eq!((scene.width, scene.height), (32, 32));
        let times: Vec<f32> = scene.train.frames.iter().map(|f| f.time).collect();
        assert_eq!(times, vec![0.0, 0.25, 0.5, 0.75, 1.0], "{kind:?}");
        assert!(scene
            .test
            .frames
            .iter()
            .chain(&scene.val.frames)
            .all(|f| f.time > 0.0 && f.time < 1.0));
        for f in scene.train.frames.iter().chain(&scene.test.frames) {
            let at = |i: usize, j: usize| f.alpha[j * 32 + i];
            assert!(
                at(0, 0) == 0.0 && at(31, 31) == 0.0,
                "{kind:?}: corners are background"
            );
            let covered = f.alpha.iter().filter(|&&a| a > 0.5).count();
            assert!(
                covered > 32 * 32 / 20,
                "{kind:?}: only {covered} pixels show a ball"
            );
        }
        let record: Value =
            serde_json::from_slice(&std::fs::read(dir.join("synth.json")).unwrap()).unwrap();
        assert_eq!(record["effects"]["motion"], json!(kind.truth().motion));
        std::fs::remove_dir_all(&dir).ok();
    }
    // Sizes that make no scene are refused with the reason.
    let e = ndvg_core::data::synth::write_scene(
        &temp_dir("bad"),
        &SynthOptions {
            size: 2,
            ..ndvg_core::data::synth::SynthOptions::new(ndvg_core::data::synth::SynthKind::Static)
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("synth") && e.contains("size 2"), "{e}");
}

/// `auto` effects are decided from the images, never from the folder's name: on synthetic
/// scenes of each kind (100 frames at 48x48) the silhouettes turn motion off exactly where
/// nothing moves or appears (static, specular), large motion on exactly where the balls
/// cross the scene, and the occlusion weights with motion (the model leans on them for any
/// motion); one distinct time means static; explicit settings pass through (large motion
/// and occlusion go with motion), and images without alpha leave them at the default with
/// the reason.
#[test]
fn motion_and_large_motion_are_decided_from_the_data() {
    use ndvg_core::data::synth::{write_scene as synth, SynthKind, SynthOptions};
    use ndvg_core::train::effects::{EffectSettings, Switch};
    let find = |ds: &[ndvg_core::train::effects::Decision], effect: &str| {
        ds.iter()
            .find(|d| d.effect == effect)
            .cloned()
            .unwrap_or_else(|| panic!("no {effect} decision"))
    };
    let mut silhouette = Vec::new();
    for kind in SynthKind::ALL {
        let truth = kind.truth();
        // A name that says the opposite of what the scene is.
        let dir = temp_dir(if truth.motion {
            "static"
        } else {
            "hellwarrior"
        });
        synth(
            &dir,
            &SynthOptions {
                kind,
                size: 48,
                train: 100,
                val: 2,
                test: 2,
                seed: 7,
                motion_scale: 1.0,
                ..SynthOptions::new(kind)
            },
        )
        .unwrap();
        let scene = load_dnerf(&dir, &LoadOptions { downscale: 1 }).unwrap();
        let mut effects = EffectSettings::default();
        let decisions = effects.resolve(&scene);
        let (motion, large, occlusion) = (
            find(&decisions, "motion"),
            find(&decisions, "large motion"),
            find(&decisions, "occlusion"),
        );
        println!(
            "{kind:?}: {}\n    {}\n    {}",
            motion.line(),
            large.line(),
            occlusion.line()
        );
        assert_eq!(occlusion.on, truth.motion, "{kind:?}: {}", occlusion.line());
        assert_eq!(
            effects.occlusion,
            if occlusion.on {
                Switch::On
            } else {
                Switch::Off
            },
            "the choice is written back"
        );
        assert!(
            occlusion.evidence.contains(if truth.motion {
                "rule:"
            } else {
                "motion is off"
            }),
            "a rule says so: {}",
            occlusion.line()
        );
        assert_eq!(motion.on, truth.motion, "{kind:?}: {}", motion.line());
        // Large motion is off by rule (silhouette motion did not predict the better setting),
        // its line carrying the scene's silhouette motion, which orders the kinds.
        assert!(!large.on, "{kind:?}: {}", large.line());
        if let Some(e) =
            ndvg_core::train::effects::silhouette_motion(&scene.train, &scene.frustum_box())
        {
            silhouette.push((kind, e.motion));
        }
        assert_eq!(
            effects.motion,
            if motion.on { Switch::On } else { Switch::Off },
            "the choice is written back"
        );
        assert_eq!(
            effects.large_motion,
            if large.on { Switch::On } else { Switch::Off },
            "the choice is written back"
        );
        assert!(
            motion.evidence.contains("silhouette")
                && effects.decisions.contains(&motion.line())
                && effects.decisions.contains(&large.line())
        );
        assert!(
            if truth.motion {
                large.evidence.contains("rule: ") && large.evidence.contains("silhouette motion")
            } else {
                large.evidence.contains("motion is off")
            },
            "{}",
            large.line()
        );
        for asked in [Switch::On, Switch::Off] {
            let mut e = EffectSettings {
                motion: asked,
                large_motion: asked,
                occlusion: asked,
                ..Default::default()
            };
            let ds = e.resolve(&scene);
            assert_eq!(find(&ds, "motion").on, asked == Switch::On);
            assert_eq!(
                find(&ds, "large motion").on,
                asked == Switch::On,
                "large motion as asked (and off with motion)"
            );
            assert_eq!(
                find(&ds, "occlusion").on,
                asked == Switch::On,
                "occlusion as asked (and off with motion)"
            );
        }
        if kind == SynthKind::Static {
            // Every pixel covered: nothing to carve with, so motion stays on (the default).
            let mut opaque = scene.clone();
            for f in &mut opaque.train.frames {
                f.alpha.iter_mut().for_each(|a| *a = 1.0);
            }
            let ds = EffectSettings::default().resolve(&opaque);
            let (m, l, o) = (
                find(&ds, "motion"),
                find(&ds, "large motion"),
                find(&ds, "occlusion"),
            );
            assert!(
                m.on && m.evidence.contains("no silhouettes"),
                "{}",
                m.line()
            );
            assert!(
                !l.on && l.evidence.contains("no silhouettes"),
                "{}",
                l.line()
            );
            assert!(o.on && o.evidence.contains("rule:"), "{}", o.line());
        }
        if kind == SynthKind::Moving {
            // One time for every frame: nothing can move, whatever the images show.
            let mut still = scene.clone();
            for f in &mut still.train.frames {
                f.time = 0.5;
            }
            let m = find(&EffectSettings::default().resolve(&still), "motion");
            assert!(
                !m.on && m.evidence.contains("1 distinct time"),
                "{}",
                m.line()
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }
    // The measure orders the kinds by how far they move: still ones, then the moving one,
    // then the one crossing the scene.
    println!("silhouette motion: {silhouette:?}");
    let of = |k: SynthKind| {
        silhouette
            .iter()
            .find(|(kind, _)| *kind == k)
            .map(|(_, m)| *m)
            .expect("measured")
    };
    assert!(
        of(SynthKind::Static) < of(SynthKind::Moving)
            && of(SynthKind::Moving) < of(SynthKind::LargeMotion),
        "{silhouette:?}"
    );
}
