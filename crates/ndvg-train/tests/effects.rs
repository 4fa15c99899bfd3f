//! The effects from the command line, at a tiny size: `auto` turns motion off on a static
//! procedural scene and says why, the saved configuration and checkpoints follow the
//! choice (no deformation tensors; with `--view-dependent off`, a colour grid and no colour
//! MLP; with `--occlusion off` on a moving scene, a deformation MLP without its occlusion
//! output), eval and render take such checkpoints, and `--resume` refuses a flag that would
//! change the choice.

use std::path::{Path, PathBuf};
use std::process::Command;

use ndvg_core::checkpoint::Checkpoint;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ndvg-train"))
}

/// Runs ndvg-train; its status and its output (stdout then stderr).
fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(bin())
        .args(args)
        .output()
        .expect("runs ndvg-train");
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

fn ok(args: &[&str]) -> String {
    let (success, text) = run(args);
    assert!(success, "ndvg-train {args:?} failed:\n{text}");
    text
}

/// A short run on grids of a few thousand voxels: the effects' switches, not the model's
/// quality, are under test.
fn train_args<'a>(scene: &'a str, out: &'a str) -> Vec<&'a str> {
    let mut args = vec![
        "train",
        "--data",
        scene,
        "--out",
        out,
        "--downscale",
        "1",
        "--coarse-iters",
        "40",
        "--fine-iters",
        "10",
        "--rays",
        "256",
        "--set",
        "fine.scaling_steps=[]",
    ];
    for grid in [
        "coarse.deform_voxels=8000",
        "coarse.radiance_voxels=4096",
        "fine.deform_voxels=13824",
        "fine.radiance_voxels=8000",
    ] {
        args.extend(["--set", grid]);
    }
    args
}

fn config(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).expect("config.json"))
        .expect("config.json is JSON")
}

#[test]
fn effects_from_the_command_line_reach_the_checkpoints_eval_and_render() {
    let root = std::env::temp_dir().join(format!("ndvg-effects-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let scene = root.join("scene");
    let s = scene.to_str().unwrap();
    ok(&[
        "synth", "--out", s, "--kind", "static", "--size", "24", "--frames", "30",
    ]);

    // auto: a static scene trains without the deformation module, and says why.
    let auto = root.join("auto");
    let text = ok(&train_args(s, auto.to_str().unwrap()));
    assert!(
        text.contains("motion: off (")
            && text.contains("every silhouette agrees with one still shape"),
        "{text}"
    );
    assert!(text.contains("large motion: off (motion is off)"), "{text}");
    let cfg = config(&auto);
    assert_eq!(
        cfg["effects"]["motion"], "off",
        "the decision is saved: {}",
        cfg["effects"]
    );
    // View-dependent colour waits for the coarse model, then its decision is printed and
    // written back to config.json, which the fine checkpoint's model follows.
    assert!(
        text.contains("view-dependent colour: decided on the coarse model ("),
        "{text}"
    );
    let vd = cfg["effects"]["view_dependent"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(
        vd == "on" || vd == "off",
        "config.json records the decision: {}",
        cfg["effects"]
    );
    assert!(
        text.contains(&format!("view-dependent colour: {vd} (")) && text.contains("[measured in"),
        "{text}"
    );
    let c = Checkpoint::load(&auto.join("fine.safetensors")).expect("checkpoint");
    assert_eq!(
        c.tensor_any("color_mlp").is_ok(),
        vd == "on",
        "the fine model follows the decision"
    );
    for stage in ["coarse", "fine"] {
        let c = Checkpoint::load(&auto.join(format!("{stage}.safetensors"))).expect("checkpoint");
        assert!(
            c.tensor_any("deform_grid").is_err() && c.tensor_any("deform_mlp").is_err(),
            "{stage} holds deformation tensors"
        );
    }
    let fine = auto.join("fine.safetensors");
    let f = fine.to_str().unwrap();
    let eval = root.join("eval");
    ok(&[
        "eval",
        "--ckpt",
        f,
        "--data",
        s,
        "--split",
        "test",
        "--out",
        eval.to_str().unwrap(),
    ]);
    assert!(eval.join("metrics.json").exists());
    let frames = root.join("frames");
    ok(&[
        "render",
        "--ckpt",
        f,
        "--out",
        frames.to_str().unwrap(),
        "--camera",
        "orbit",
        "--frames",
        "2",
    ]);
    assert!(
        std::fs::read_dir(&frames).unwrap().count() >= 2,
        "render wrote its frames"
    );

    // --resume may not change the choice.
    let mut resume = train_args(s, auto.to_str().unwrap());
    resume.extend(["--resume", "--motion", "on"]);
    let (success, text) = run(&resume);
    assert!(!success && text.contains("--motion"), "{text}");

    // View-dependent colour off and the silhouette loss: a fine colour grid and no colour MLP.
    let matte = root.join("matte");
    let mut args = train_args(s, matte.to_str().unwrap());
    args.extend(["--view-dependent", "off", "--silhouette", "0.01"]);
    let text = ok(&args);
    assert!(
        text.contains("view-dependent colour: off (asked for)"),
        "{text}"
    );
    let cfg = config(&matte);
    assert_eq!(cfg["effects"]["view_dependent"], "off");
    assert_eq!(cfg["fine"]["weights"]["alpha"], 0.01);
    let c = Checkpoint::load(&matte.join("fine.safetensors")).expect("checkpoint");
    assert!(
        c.tensor_any("color_grid").is_ok()
            && c.tensor_any("color_mlp").is_err()
            && c.tensor_any("feature_grid").is_err()
    );
    ok(&[
        "eval",
        "--ckpt",
        matte.join("fine.safetensors").to_str().unwrap(),
        "--data",
        s,
        "--split",
        "test",
        "--out",
        root.join("eval-matte").to_str().unwrap(),
    ]);

    // The occlusion weights off on a moving scene: the deformation MLP is saved without its
    // occlusion output, and the checkpoint evaluates and resumes only with the same choice.
    let moving = root.join("moving");
    let m = moving.to_str().unwrap();
    ok(&[
        "synth", "--out", m, "--kind", "moving", "--size", "24", "--frames", "30",
    ]);
    let no_occlusion = root.join("no-occlusion");
    let mut args = train_args(m, no_occlusion.to_str().unwrap());
    args.extend(["--motion", "on", "--occlusion", "off"]);
    let text = ok(&args);
    assert!(
        text.contains("motion: on (asked for)") && text.contains("occlusion: off (asked for)"),
        "{text}"
    );
    assert_eq!(config(&no_occlusion)["effects"]["occlusion"], "off");
    let without = ndvg_core::model::DEFORMATION_WITHOUT_OCCLUSION.n_params();
    for stage in ["coarse", "fine"] {
        let c = Checkpoint::load(&no_occlusion.join(format!("{stage}.safetensors")))
            .expect("checkpoint");
        assert_eq!(
            c.tensor_any("deform_mlp").expect("a deformation MLP").shape,
            vec![without],
            "{stage}: the MLP without its occlusion output"
        );
    }
    ok(&[
        "eval",
        "--ckpt",
        no_occlusion.join("fine.safetensors").to_str().unwrap(),
        "--data",
        m,
        "--split",
        "test",
        "--out",
        root.join("eval-no-occlusion").to_str().unwrap(),
    ]);
    let mut resume = train_args(m, no_occlusion.to_str().unwrap());
    resume.extend(["--resume", "--occlusion", "on"]);
    let (success, text) = run(&resume);
    assert!(!success && text.contains("--occlusion"), "{text}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn inspect_prints_the_silhouette_measures_behind_the_large_motion_line() {
    let root = std::env::temp_dir().join(format!("ndvg-inspect-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let scene = root.join("scene");
    let s = scene.to_str().unwrap();
    ok(&[
        "synth",
        "--out",
        s,
        "--kind",
        "large-motion",
        "--size",
        "24",
        "--frames",
        "30",
    ]);
    let text = ok(&["inspect", "--data", s, "--downscale", "1"]);
    let line = text
        .lines()
        .find(|l| l.starts_with("silhouettes "))
        .unwrap_or_else(|| panic!("no silhouettes line:\n{text}"));
    let e: serde_json::Value =
        serde_json::from_str(&line[line.find('{').expect("a JSON object")..])
            .expect("the silhouettes line is JSON");
    let motion = e["motion"].as_f64().expect("motion");
    let halves: Vec<f64> = e["motion_halves"]
        .as_array()
        .expect("motion_halves")
        .iter()
        .filter_map(|v| v.as_f64())
        .collect();
    assert!(motion > 0.0 && motion <= 1.0 && halves.len() == 2, "{e}");
    // The decision line shows the same measure.
    let shown = format!(
        "silhouette motion {:.1}% (halves of the tested frames {:.1}% and {:.1}%)",
        100.0 * motion,
        100.0 * halves[0],
        100.0 * halves[1]
    );
    assert!(
        text.lines()
            .any(|l| l.contains("large motion:") && l.contains(&shown)),
        "'{shown}' not in:\n{text}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
