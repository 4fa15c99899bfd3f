//! `ndvg-train sweep` end to end at a tiny size: one setting and the two ablations on a
//! 24x24 procedural scene, the files a person and a script read (CSV, JSON, charts), what
//! the ablations really changed, and the resumption of a finished sweep.

use std::path::PathBuf;
use std::process::Command;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ndvg-train"))
}

fn run(args: &[&str]) -> String {
    let out = Command::new(bin())
        .args(args)
        .output()
        .expect("runs ndvg-train");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "ndvg-train {args:?} failed:\n{text}");
    text
}

#[test]
fn a_sweep_with_ablations_writes_its_rows_front_choice_and_charts_and_resumes() {
    let root = std::env::temp_dir().join(format!("ndvg-sweep-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (scene, out) = (root.join("scene"), root.join("sweep"));
    run(&[
        "synth",
        "--out",
        scene.to_str().unwrap(),
        "--kind",
        "moving",
        "--size",
        "24",
        "--frames",
        "30",
    ]);
    let sweep = [
        "sweep",
        "--data",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--downscale",
        "1",
        "--axis",
        "fine.radiance_voxels=4096",
        "--ablations",
        "--train-arg=--coarse-iters",
        "--train-arg=30",
        "--train-arg=--fine-iters",
        "--train-arg=20",
        "--train-arg=--rays",
        "--train-arg=256",
        "--train-arg=--set",
        "--train-arg=fine.scaling_steps=[]",
        // Grids of a few thousand voxels: the sweep's bookkeeping is under test.
        "--train-arg=--set",
        "--train-arg=coarse.deform_voxels=8000",
        "--train-arg=--set",
        "--train-arg=coarse.radiance_voxels=4096",
        "--train-arg=--set",
        "--train-arg=fine.deform_voxels=13824",
    ];
    let first = run(&sweep);
    // The CSV: a header and one row per run, every number finite.
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 4, "{csv}");
    let header: Vec<&str> = lines[0].split(',').collect();
    for col in [
        "total_s",
        "test_psnr",
        "test_ssim",
        "peak_host_mib",
        "peak_gpu_mib",
        "checkpoint_mib",
        "render_s_per_image",
        "samples_per_ray_after",
    ] {
        assert!(header.contains(&col), "column {col} in {header:?}");
    }
    for line in &lines[1..] {
        // The setting is quoted and holds no comma here.
        let cells: Vec<&str> = line.split(',').collect();
        assert_eq!(cells.len(), header.len(), "{line}");
        for (name, cell) in header.iter().zip(&cells).skip(1) {
            let v: f64 = cell
                .parse()
                .unwrap_or_else(|_| panic!("{name} = '{cell}' in {line}"));
            assert!(v.is_finite() && v >= 0.0, "{name} = {v}");
        }
    }
    // The device memory of the run's tensors: more than the checkpoint (parameters and
    // moments; the device holds the gradients and batches too), and less than the process's
    // peak (lavapipe's device memory is host memory).
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    for line in &lines[1..] {
        let cells: Vec<f64> = line
            .split(',')
            .skip(1)
            .map(|c| c.parse().unwrap())
            .collect();
        let (gpu, host, ckpt) = (
            cells[col("peak_gpu_mib") - 1],
            cells[col("peak_host_mib") - 1],
            cells[col("checkpoint_mib") - 1],
        );
        assert!(
            gpu > ckpt && gpu < host,
            "peak GPU {gpu} MiB, host {host} MiB, checkpoint {ckpt} MiB: {line}"
        );
    }
    // The JSON: the front is really non-dominated, and the choice is within 0.5 dB of the best.
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("sweep.json")).unwrap()).unwrap();
    let points: Vec<(String, f64, f64)> = doc["settings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["setting"].as_str().unwrap().to_string(),
                s["total_s"].as_f64().unwrap(),
                s["test_psnr"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(points.len(), 3);
    assert_eq!(
        points.iter().map(|p| p.0.as_str()).collect::<Vec<_>>(),
        [
            "fine.radiance_voxels=4096",
            "no-filter",
            "no-deformation-grid"
        ]
    );
    let front: Vec<&str> = doc["pareto_front"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(!front.is_empty());
    for (name, s, p) in &points {
        let dominated = points
            .iter()
            .any(|(_, s2, p2)| s2 <= s && p2 >= p && (s2 < s || p2 > p));
        assert_eq!(
            front.contains(&name.as_str()),
            !dominated,
            "{name}: {points:?} front {front:?}"
        );
    }
    let best = points.iter().map(|p| p.2).fold(f64::NEG_INFINITY, f64::max);
    let chosen = doc["cheapest_within_0.5_db"].as_str().unwrap();
    let c = points.iter().find(|p| p.0 == chosen).unwrap();
    assert!(
        c.2 >= best - 0.5
            && points
                .iter()
                .filter(|p| p.2 >= best - 0.5)
                .all(|p| p.1 >= c.1),
        "{chosen} in {points:?}"
    );
    assert!(first.contains("cheapest within 0.5 dB"), "{first}");
    // Each row has its test-subset curve (the clock running forward) and its per-module times.
    for row in doc["rows"].as_array().unwrap() {
        let curve: Vec<(f64, f64)> = serde_json::from_value(row["curve"].clone()).unwrap();
        assert!(
            curve.len() >= 2
                && curve.windows(2).all(|w| w[1].0 >= w[0].0)
                && curve.iter().all(|p| p.1.is_finite()),
            "{row}"
        );
        let modules = row["modules"].as_array().unwrap();
        assert!(
            modules
                .iter()
                .any(|m| m["module"] == "deformation MLP" && m["ms"].as_f64().unwrap() > 0.0),
            "{row}"
        );
    }
    // The charts decode, at their drawn size.
    for chart in ["front.png", "curves.png", "modules.png"] {
        let img = image::open(out.join(chart)).unwrap_or_else(|e| panic!("{chart}: {e}"));
        assert_eq!((img.width(), img.height()), (960, 600), "{chart}");
    }
    // The ablations changed what they say: no filtering in the fine stage's configuration,
    // and a deformation grid that never left zero (nor dispatched its backward).
    let runs = out.join("runs");
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(runs.join("no-filter_seed0/config.json")).unwrap())
            .unwrap();
    assert_eq!(
        (
            cfg["fine"]["empty_space_filter"].as_bool(),
            cfg["fine"]["fast_color_thres"].as_f64()
        ),
        (Some(false), Some(0.0))
    );
    let ckpt = ndvg_core::checkpoint::Checkpoint::load(
        &runs.join("no-deformation-grid_seed0/fine.safetensors"),
    )
    .unwrap();
    let grid = ckpt.tensor_any("deform_grid").unwrap();
    assert!(
        !grid.data.is_empty() && grid.data.iter().all(|&v| v == 0.0),
        "the deformation grid moved"
    );
    let trained = ndvg_core::checkpoint::Checkpoint::load(
        &runs.join("fine.radiance_voxels_4096_seed0/fine.safetensors"),
    )
    .unwrap();
    assert!(
        trained
            .tensor_any("deform_grid")
            .unwrap()
            .data
            .iter()
            .any(|&v| v != 0.0),
        "the full model's deformation grid never trained"
    );
    let profile =
        std::fs::read_to_string(runs.join("no-deformation-grid_seed0/profile.json")).unwrap();
    assert!(
        !profile.contains("deformation grid backward"),
        "the ablation still dispatched the grid's backward"
    );
    assert!(
        std::fs::read_to_string(runs.join("fine.radiance_voxels_4096_seed0/profile.json"))
            .unwrap()
            .contains("deformation grid backward")
    );
    // Run again: every run is read back, none retrained, the same files.
    let again = run(&sweep);
    assert_eq!(again.matches("done before").count(), 3, "{again}");
    assert_eq!(std::fs::read_to_string(out.join("sweep.csv")).unwrap(), csv);
    std::fs::remove_dir_all(&root).ok();
}
