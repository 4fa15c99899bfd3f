//! Training on procedural scenes with a known answer: an effect decided on the coarse
//! model, a static scene without the deformation module, and a capture layout trained
//! against the same scene written as D-NeRF.

use super::*;

/// The procedural scene of `kind` at CI size: 32x32, 40 training images, 4 test images.
pub(super) fn ci_synth(
    kind: ndvg_core::data::synth::SynthKind,
) -> ndvg_core::data::synth::SynthOptions {
    ndvg_core::data::synth::SynthOptions {
        size: 32,
        train: 40,
        val: 2,
        test: 4,
        seed: 3,
        ..ndvg_core::data::synth::SynthOptions::new(kind)
    }
}

fn synthetic_scene(kind: ndvg_core::data::synth::SynthKind, name: &str) -> (PathBuf, Scene) {
    let dir = out_dir(name);
    ndvg_core::data::synth::write_scene(&dir, &ci_synth(kind)).expect("synthetic scene");
    let scene = load_dnerf(&dir, &LoadOptions { downscale: 1 }).expect("synthetic scene loads");
    (dir, scene)
}

/// A short schedule on `scene` with `effects`, scored on its four test views.
fn effect_run(
    scene: &Scene,
    data: &Path,
    name: &str,
    effects: ndvg_core::train::effects::EffectSettings,
) -> EffectRun {
    let mut cfg = config();
    // Long enough for the coarse stage to pass 20 dB on these scenes.
    cfg.coarse.iters = 250;
    cfg.fine.iters = 60;
    cfg.fine.scaling_steps.clear();
    cfg.log_every = 10;
    cfg.checkpoint_every = 15;
    cfg.effects = effects;
    // What is still `auto` is decided as `train` decides it, and large motion's d_norm applies;
    // the images go on the background decided, as `train` puts them.
    cfg.resolve_effects(scene);
    let scene = &scene
        .clone()
        .with_background(cfg.effects.background.level());
    let out = out_dir(name);
    let opts = RunOptions {
        out: out.clone(),
        data: data.to_path_buf(),
        eval_split: Some(SplitKind::Test),
        eval_limit: None,
        profile: true,
        resume: None,
        snapshot_every: 0,
        time_masks: None,
        test_every: 0,
        test_views: 0,
    };
    let (mut gpu_ms, mut deformation_ms, mut modules, mut psnr, mut decided) = (
        Vec::new(),
        Vec::new(),
        std::collections::BTreeSet::new(),
        f64::NAN,
        Vec::new(),
    );
    run_training(
        ctx(),
        scene,
        &cfg,
        &opts,
        &Control::default(),
        &mut |e| match e {
            TrainEvent::Profiled { stage, timings, .. } => {
                gpu_ms.push((stage, timings.iter().map(|t| t.nanos).sum::<f64>() / 1e6));
                let deformation = timings
                    .iter()
                    .filter(|t| t.module.starts_with("deformation"))
                    .map(|t| t.nanos)
                    .sum::<f64>();
                deformation_ms.push((stage, deformation / 1e6));
                modules.extend(timings.into_iter().map(|t| t.module));
            }
            TrainEvent::Evaluated { metrics, .. } => psnr = metrics.mean_psnr,
            TrainEvent::EffectDecided { line, .. } => decided.push(line),
            // A warm step that does not log: nothing created on the device, one submit, and no
            // wait (the sample counts stay on the device).
            TrainEvent::StepCounts {
                stage, counts: c, ..
            } => {
                assert_eq!(
                    (
                        c.buffers_created,
                        c.bind_groups_created,
                        c.submits,
                        c.blocking_waits
                    ),
                    (0, 0, 1, 0),
                    "{name}, {stage} stage: {c:?}"
                )
            }
            _ => {}
        },
    )
    .expect("training run");
    EffectRun {
        psnr,
        gpu_ms,
        deformation_ms,
        modules,
        out,
        decided,
    }
}

/// View-dependent colour on `auto` is decided on the coarse model's surfaces, before the
/// fine stage: off on the matte scenes (static, moving, appearing), on on the specular one
/// (the static scene's balls, shiny). The fine checkpoint has the colour MLP or not, and its
/// configuration records the choice.
#[test]
fn view_dependent_colour_is_decided_on_the_coarse_model() {
    use ndvg_core::data::synth::SynthKind;
    use ndvg_core::train::effects::{EffectSettings, Switch};
    let _turn = one_run_at_a_time();
    // Neutral folder names: nothing is decided from a name. Motion off where the scene is
    // still (as `auto` decides it there), to keep the runs short.
    let cases = [
        (SynthKind::Static, "scene-a", Switch::Off, false),
        (SynthKind::Specular, "scene-b", Switch::Off, true),
        (SynthKind::Moving, "scene-c", Switch::Auto, false),
        (SynthKind::Appearing, "scene-d", Switch::Auto, false),
    ];
    for (kind, name, motion, expect_on) in cases {
        let (data, scene) = synthetic_scene(kind, name);
        assert_eq!(kind.truth().view_dependent, expect_on);
        let run = effect_run(
            &scene,
            &data,
            &format!("{name}-auto"),
            EffectSettings {
                motion,
                ..Default::default()
            },
        );
        println!("{kind:?}: {:.2} dB; {:?}", run.psnr, run.decided);
        assert_eq!(
            run.decided.len(),
            1,
            "{kind:?}: one decision after the coarse stage: {:?}",
            run.decided
        );
        // The scene's truth; or, where this short run's measure lies within its noise of the
        // threshold (the moving scenes' coarse models are rough here), the paper's MLP,
        // marked uncertain.
        let want = if expect_on {
            "view-dependent colour: on ("
        } else {
            "view-dependent colour: off ("
        };
        let uncertain = run.decided[0]
            .starts_with("view-dependent colour: on (uncertain, the paper's colour MLP");
        assert!(
            run.decided[0].starts_with(want) || (uncertain && motion == Switch::Auto),
            "{kind:?}: {}",
            run.decided[0]
        );
        let expect_on = expect_on || uncertain;
        let fine = Checkpoint::load(&run.out.join("fine.safetensors")).expect("checkpoint");
        let cfg: ndvg_core::train::TrainConfig = fine.meta_json("config").expect("config");
        assert_eq!(
            cfg.effects.view_dependent,
            if expect_on { Switch::On } else { Switch::Off }
        );
        assert!(
            cfg.effects.decisions.iter().any(|l| l == &run.decided[0]),
            "{:?}",
            cfg.effects.decisions
        );
        assert_eq!(
            fine.tensor_any("color_mlp").is_ok(),
            expect_on,
            "{kind:?}: the colour MLP follows the decision"
        );
        let model =
            TrainedModel::from_checkpoint(ctx(), &fine, None).expect("it loads for rendering");
        assert_eq!(model.model.canonical.mlp().is_some(), expect_on);
        // It trained: the moving scenes score lower on this short schedule (18-19 dB here).
        let floor = if motion == Switch::Off { 18.0 } else { 15.0 };
        assert!(run.psnr > floor, "{kind:?}: {:.2} dB", run.psnr);
        for d in [data, run.out] {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// Motion off on a static scene: the model has no deformation module, so its checkpoints
/// hold none of its tensors and its profiled steps dispatch none of its kernels; each
/// coarse step takes less GPU time than with motion on (the fine step loses the deformation
/// kernels' share, at least a twentieth), at a test PSNR at least motion
/// on's (less 0.5 dB of run-to-run variation); and its coarse checkpoint resumes. View-
/// dependent colour off as well (the scene is matte): the fine stage has a colour grid and
/// no colour MLP, and its step takes less GPU time again.
#[test]
fn a_static_scene_trains_faster_without_the_deformation_module() {
    use ndvg_core::data::synth::SynthKind;
    use ndvg_core::train::effects::{EffectSettings, Switch};
    let _turn = one_run_at_a_time();
    let (data, scene) = synthetic_scene(SynthKind::Static, "static-scene");
    let with = |motion, view_dependent| EffectSettings {
        motion,
        large_motion: Switch::Off,
        view_dependent,
        ..Default::default()
    };
    let on = effect_run(
        &scene,
        &data,
        "static-motion-on",
        with(Switch::On, Switch::On),
    );
    let off = effect_run(
        &scene,
        &data,
        "static-motion-off",
        with(Switch::Off, Switch::On),
    );
    let matte = effect_run(
        &scene,
        &data,
        "static-matte",
        with(Switch::Off, Switch::Off),
    );
    println!(
        "motion and view-dependent colour off: {:.2} dB, GPU ms per step {:?}",
        matte.psnr, matte.gpu_ms
    );
    assert!(
        matte
            .modules
            .iter()
            .all(|m| !m.starts_with("colour MLP") && !m.starts_with("deformation")),
        "{:?}",
        matte.modules
    );
    assert!(
        off.modules.iter().any(|m| m.starts_with("colour MLP")),
        "{:?}",
        off.modules
    );
    assert!(
        matte.gpu_ms[1].1 < 0.8 * off.gpu_ms[1].1,
        "fine step without the colour MLP: {:.1} ms against {:.1} ms",
        matte.gpu_ms[1].1,
        off.gpu_ms[1].1
    );
    assert!(
        matte.psnr >= off.psnr - 0.5,
        "a matte scene without view-dependent colour: {:.2} dB against {:.2} dB",
        matte.psnr,
        off.psnr
    );
    let fine = Checkpoint::load(&matte.out.join("fine.safetensors")).expect("checkpoint");
    assert!(
        fine.tensor_any("color_mlp").is_err()
            && fine.tensor_any("feature_grid").is_err()
            && fine.tensor_any("color_grid").is_ok(),
        "a fine model without view-dependent colour"
    );
    let model = TrainedModel::from_checkpoint(ctx(), &fine, None).expect("it loads for rendering");
    assert!(model.model.canonical.mlp().is_none());
    println!(
        "static scene: motion on {:.2} dB, GPU ms per step {:?} (deformation {:?}); motion off {:.2} dB, {:?}",
        on.psnr, on.gpu_ms, on.deformation_ms, off.psnr, off.gpu_ms
    );
    let deformation_modules = |r: &EffectRun| {
        r.modules
            .iter()
            .filter(|m| m.starts_with("deformation"))
            .cloned()
            .collect::<Vec<_>>()
    };
    assert!(
        !deformation_modules(&on).is_empty(),
        "motion on dispatches the deformation module: {:?}",
        on.modules
    );
    assert!(
        deformation_modules(&off).is_empty(),
        "motion off dispatched {:?}",
        deformation_modules(&off)
    );
    assert_eq!(on.gpu_ms.len(), 2, "a profiled step per stage");
    // One profiled step's GPU time on lavapipe is wall time, and a test process beside this
    // one can double it (the fine step with motion off: 63-160 ms). So the coarse stage,
    // mostly the deformation module, is compared across the runs, and the fine stage by what
    // motion off removes from it: the deformation kernels' share of motion on's own step.
    let ms = |v: &[(StageKind, f64)], stage: StageKind| {
        v.iter()
            .find(|(s, _)| *s == stage)
            .map(|(_, t)| *t)
            .expect("a profiled step")
    };
    let (coarse_on, coarse_off) = (
        ms(&on.gpu_ms, StageKind::Coarse),
        ms(&off.gpu_ms, StageKind::Coarse),
    );
    assert!(
        coarse_off < 0.8 * coarse_on,
        "coarse: motion off takes {coarse_off:.1} ms of GPU time per step, motion on {coarse_on:.1} ms"
    );
    let (fine_on, fine_deformation) = (
        ms(&on.gpu_ms, StageKind::Fine),
        ms(&on.deformation_ms, StageKind::Fine),
    );
    assert!(
        fine_deformation > 0.05 * fine_on,
        "fine: the deformation kernels take {fine_deformation:.1} of motion on's {fine_on:.1} ms"
    );
    assert!(
        on.psnr > 18.0 && off.psnr >= on.psnr - 0.5,
        "test PSNR: motion off {:.2} dB against on {:.2} dB",
        off.psnr,
        on.psnr
    );
    for stage in ["coarse", "fine"] {
        let c =
            Checkpoint::load(&off.out.join(format!("{stage}.safetensors"))).expect("checkpoint");
        assert!(
            c.tensor_any("deform_grid").is_err() && c.tensor_any("deform_mlp").is_err(),
            "{stage}: a static checkpoint holds deformation tensors"
        );
        let c = Checkpoint::load(&on.out.join(format!("{stage}.safetensors"))).expect("checkpoint");
        assert!(
            c.tensor_any("deform_grid").is_ok(),
            "{stage}: motion on saves its deformation grid"
        );
    }
    // The static model renders, and a run resumes from its coarse checkpoint into the fine stage.
    let latest = Checkpoint::load(&off.out.join("coarse.safetensors")).expect("coarse checkpoint");
    let model = TrainedModel::from_checkpoint(ctx(), &latest, None)
        .expect("a static checkpoint loads for rendering");
    assert!(model.model.deformation.is_none());
    let frame = &scene.test.frames[0];
    let view = Renderer::new(ctx())
        .unwrap()
        .render(
            ctx(),
            &model.view(),
            &frame.camera,
            &RenderOptions::at(frame.time),
        )
        .expect("render");
    assert!(view.rgb.iter().all(|v| v.is_finite()));
    let cfg: ndvg_core::train::TrainConfig = latest.meta_json("config").expect("config");
    let opts = RunOptions {
        out: out_dir("static-resumed"),
        data: data.clone(),
        eval_split: None,
        eval_limit: None,
        profile: false,
        resume: Some(latest),
        snapshot_every: 0,
        time_masks: None,
        test_every: 0,
        test_views: 0,
    };
    let outcome = run_training(ctx(), &scene, &cfg, &opts, &Control::default(), &mut |_| {})
        .expect("the static run resumes");
    assert!(matches!(outcome, Outcome::Finished { .. }));
    for d in [data, on.out, off.out, matte.out, opts.out] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// A synthetic capture in the Nerfies/HyperNeRF layout (two cameras with their own distorted
/// lenses, opaque images over a textured floor, times from frame order) trains to within
/// 1 dB of the same scene written as D-NeRF: the lens, the box from the camera frustums and
/// the scene without alpha are proven by the result.
#[test]
fn a_capture_trains_as_well_as_the_same_scene_written_as_dnerf() {
    use ndvg_core::data::synth::{write_scene, SynthFormat, SynthKind, SynthOptions};
    let _turn = one_run_at_a_time();
    let opts = SynthOptions {
        floor: true,
        ..ci_synth(SynthKind::Moving)
    };
    let mut psnr = Vec::new();
    for (format, name) in [
        (SynthFormat::Hypernerf, "capture-a"),
        (SynthFormat::Dnerf, "capture-b"),
    ] {
        let dir = out_dir(name);
        write_scene(&dir, &SynthOptions { format, ..opts }).expect("synthetic scene");
        let scene = load_scene(&dir, &LoadOptions { downscale: 1 }).expect("loads");
        let want = if format == SynthFormat::Hypernerf {
            SceneFormat::Nerfies
        } else {
            SceneFormat::DNerf
        };
        assert_eq!((scene.format, scene.test.frames.len()), (want, 4), "{name}");
        if format == SynthFormat::Hypernerf {
            assert!(
                scene
                    .train
                    .frames
                    .iter()
                    .all(|f| f.camera.lens.is_some() && f.alpha.iter().all(|&a| a == 1.0)),
                "lenses kept, no alpha"
            );
        }
        // Motion on for both: at this size the floor fills the silhouettes, and `auto` would
        // train the D-NeRF one as a still scene.
        let effects = ndvg_core::train::effects::EffectSettings {
            motion: ndvg_core::train::effects::Switch::On,
            ..Default::default()
        };
        let run = effect_run(&scene, &dir, &format!("{name}-run"), effects);
        assert!(run.psnr.is_finite(), "{name}: test PSNR {}", run.psnr);
        psnr.push(run.psnr);
        let _ = std::fs::remove_dir_all(&dir);
        let _ = std::fs::remove_dir_all(&run.out);
    }
    eprintln!(
        "test PSNR: the capture {:.2} dB, the same scene as D-NeRF {:.2} dB",
        psnr[0], psnr[1]
    );
    assert!(
        psnr[0] > psnr[1] - 1.0,
        "the capture scored {:.2} dB, the same scene as D-NeRF {:.2} dB",
        psnr[0],
        psnr[1]
    );
}
