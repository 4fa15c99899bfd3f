//! The benchmarks from the command line, at a tiny size: `bench kernels` times every kernel
//! that a training step dispatches (the step's kernels come from `bench train`'s profile of
//! both stages), reports a rate for each case and splits multi-kernel cases by kernel.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::process::Command;

fn run(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_ndvg-train"))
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

fn json(path: &PathBuf) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("the JSON was written"))
        .expect("valid JSON")
}

fn names(list: &serde_json::Value) -> impl Iterator<Item = String> + '_ {
    list.as_array()
        .expect("a list of kernels")
        .iter()
        .map(|k| k["kernel"].as_str().expect("a kernel name").to_string())
}

#[test]
fn bench_kernels_covers_every_kernel_of_a_training_step() {
    let root = std::env::temp_dir().join(format!("ndvg-bench-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).expect("temp folder");
    let (train_json, kernels_json) = (root.join("train.json"), root.join("kernels.json"));

    run(&[
        "bench",
        "train",
        "--coarse-iters",
        "20",
        "--json",
        train_json.to_str().unwrap(),
    ]);
    let train = json(&train_json);
    let stages = train["stages"].as_array().expect("stages");
    assert_eq!(stages.len(), 2, "both stages are profiled: {train}");
    let step: BTreeSet<String> = stages
        .iter()
        .flat_map(|s| names(&s["kernels"]).collect::<Vec<_>>())
        .collect();
    for must in [
        "rays.flag_samples",
        "composite.backward",
        "losses.ray_losses",
        "adam.step",
    ] {
        assert!(step.contains(must), "a step dispatches {must}: {step:?}");
    }

    run(&[
        "bench",
        "kernels",
        "--shrink",
        "4096",
        "--reps",
        "1",
        "--json",
        kernels_json.to_str().unwrap(),
    ]);
    let report = json(&kernels_json);
    let cases = report["cases"].as_array().expect("cases");
    let mut timed = BTreeSet::new();
    for c in cases {
        let kernels: Vec<String> = names(&c["kernels"]).collect();
        assert!(
            !kernels.is_empty(),
            "case {} lists the kernels it ran",
            c["kernel"]
        );
        assert!(
            c["gflops"].is_number() || c["gbytes_per_s"].is_number(),
            "case {} has a rate",
            c["kernel"]
        );
        assert!(
            c["gpu_ms"].as_f64().is_some_and(|t| t > 0.0),
            "case {} took time",
            c["kernel"]
        );
        timed.extend(kernels);
    }
    let missing: Vec<&String> = step.difference(&timed).collect();
    assert!(
        missing.is_empty(),
        "kernels a step dispatches that bench kernels does not time: {missing:?}"
    );
    // The MLP backward's helpers show up under its case.
    let backward = cases
        .iter()
        .find(|c| {
            c["kernel"]
                .as_str()
                .is_some_and(|k| k.starts_with("mlp.backward"))
        })
        .expect("an MLP backward case");
    assert!(
        names(&backward["kernels"]).count() > 1,
        "the MLP backward lists its helper kernels: {}",
        backward["kernels"]
    );
    // llvmpipe's peak is estimated, so its cases have a share of it.
    if report["adapter"]
        .as_str()
        .is_some_and(|a| a.contains("llvmpipe"))
    {
        assert!(
            report["peak"]["gflops"].as_f64().is_some_and(|g| g > 0.0),
            "{}",
            report["peak"]
        );
        assert!(
            backward["share_of_peak"]
                .as_f64()
                .is_some_and(|s| s > 0.0 && s < 1.0),
            "{}",
            backward["share_of_peak"]
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}
