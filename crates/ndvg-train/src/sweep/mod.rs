//! `ndvg-train sweep`: what accuracy costs in time on the user's scene and machine. Trains
//! one run per setting (each in a child `ndvg-train train` process, so its memory and time
//! are its own), with the same seed, and writes `sweep.csv` and `sweep.json`: one row per
//! run, the Pareto front of test PSNR against training seconds, and the cheapest setting
//! within 0.5 dB of the best. An interrupted sweep resumes: finished runs are read back.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use ndvg_core::train::{FlagAlias, Preset, TrainConfig};
use serde::{Deserialize, Serialize};

#[derive(clap::Args)]
pub struct SweepArgs {
    /// Scene folder (D-NeRF format); without it, the procedural demo scene.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Sweep folder: runs/<setting>/ per run, sweep.csv and sweep.json.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = Preset::Tiny)]
    preset: Preset,
    #[arg(long)]
    downscale: Option<u32>,
    /// A swept setting: NAME=V1,V2,... (repeatable; the runs are every combination). NAME is
    /// a configuration field by its dotted path (`fine.deform_voxels`) or a name of the flag
    /// table: `deform_voxels`, `radiance_voxels` (the fine stage's budgets), `coarse_iters`,
    /// `fine_iters` (a stage's length, its schedule scaled along), `rays` (both stages),
    /// `silhouette`, and the effects (`motion`, `large_motion`, `occlusion`, `view_dependent`,
    /// `background`).
    /// Without any: the preset, and its fine voxel budgets halved and doubled.
    #[arg(long = "axis", value_name = "NAME=V1,V2,...")]
    axes: Vec<String>,
    /// Add the paper's ablations (its Table 1): `no-filter` (the fine stage keeps the coarse
    /// box, masks nothing and colours every sample) and `no-deformation-grid` (the
    /// deformation MLP alone, on the encoded point and time).
    #[arg(long)]
    ablations: bool,
    /// Runs per setting, with seeds F..F+K for `--first-seed F` (their mean is reported).
    #[arg(long, default_value_t = 1)]
    seeds: u32,
    /// The first seed of each setting's runs (a later sweep adds seeds to an earlier one's).
    #[arg(long, default_value_t = 0)]
    first_seed: u32,
    /// Extra `train` flags for every run, e.g. `--coarse-iters 100` (repeatable, one token each).
    #[arg(long = "train-arg", allow_hyphen_values = true)]
    train_args: Vec<String>,
}

/// One finished run.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Row {
    pub setting: String,
    pub seed: u32,
    pub coarse_s: f64,
    pub fine_s: f64,
    pub total_s: f64,
    /// Peak resident memory of the run's process (MiB), read from /proc where there is one.
    pub peak_host_mib: Option<f64>,
    /// The most device memory the run's tensors held at once (MiB; on lavapipe this is host
    /// memory too, inside the figure above).
    #[serde(default)]
    pub peak_gpu_mib: Option<f64>,
    /// The final checkpoint's size on disk (MiB; parameters, masks and optimiser moments).
    pub checkpoint_mib: f64,
    pub test_psnr: f64,
    pub test_ssim: f64,
    pub render_s_per_image: f64,
    /// Candidate samples per ray before the fine stage's filtering, and kept after it (the
    /// last logged step).
    pub samples_per_ray_before: f64,
    pub samples_per_ray_after: f64,
    /// (wall seconds, test PSNR) of the run's scored test subset during training.
    #[serde(default)]
    pub curve: Vec<(f64, f64)>,
    /// GPU milliseconds per module of the profiled step of each stage.
    #[serde(default)]
    pub modules: Vec<ModuleTime>,
}

/// One module's GPU time in one stage's profiled step.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ModuleTime {
    pub stage: String,
    pub iteration: u32,
    pub module: String,
    pub ms: f64,
}

/// The ablations of the paper's Table 1, as settings.
fn ablation_settings() -> Vec<Setting> {
    let pairs = |p: &[(&str, &str)]| {
        p.iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    };
    vec![
        (
            "no-filter".into(),
            pairs(&[
                ("fine.empty_space_filter", "false"),
                ("fine.fast_color_thres", "0"),
            ]),
        ),
        (
            "no-deformation-grid".into(),
            pairs(&[
                ("coarse.deform_grid", "false"),
                ("fine.deform_grid", "false"),
            ]),
        ),
    ]
}

/// One run's setting: its name, and the (key, value) pairs it sets.
type Setting = (String, Vec<(String, String)>);

/// The settings of a sweep, one per run.
fn settings(axes: &[String], preset: &TrainConfig) -> Result<Vec<Setting>> {
    let mut parsed: Vec<(String, Vec<String>)> = Vec::new();
    for a in axes {
        let (name, values) = a
            .split_once('=')
            .with_context(|| format!("--axis '{a}': expected NAME=V1,V2,..."))?;
        let values: Vec<String> = values
            .split(',')
            .map(|v| v.trim().to_string())
            .filter(|v| !v.is_empty())
            .collect();
        if values.is_empty() {
            bail!("--axis '{a}': no values");
        }
        parsed.push((name.trim().to_string(), values));
    }
    if parsed.is_empty() {
        // The preset, and each fine voxel budget halved and doubled.
        let (r, d) = (preset.fine.radiance_voxels, preset.fine.deform_voxels);
        let mut runs = vec![("preset".to_string(), Vec::new())];
        for (name, base) in [("radiance_voxels", r), ("deform_voxels", d)] {
            for v in [base / 2, base * 2] {
                runs.push((
                    format!("{name}={v}"),
                    vec![(name.to_string(), v.to_string())],
                ));
            }
        }
        return Ok(runs);
    }
    let mut runs: Vec<Vec<(String, String)>> = vec![Vec::new()];
    for (name, values) in &parsed {
        runs = runs
            .into_iter()
            .flat_map(|run| {
                values
                    .iter()
                    .map(move |v| [run.clone(), vec![(name.clone(), v.clone())]].concat())
            })
            .collect();
    }
    Ok(runs
        .into_iter()
        .map(|r| {
            (
                r.iter()
                    .map(|(k, v)| format!("{k}={v}"))
                    .collect::<Vec<_>>()
                    .join(","),
                r,
            )
        })
        .collect())
}

/// The `train` flags that set (key, value): a name of the flag table
/// ([`ndvg_core::train::FLAG_ALIASES`]) sets its paths, a stage length through its flag (so
/// the schedule scales along); any other key is a configuration path.
fn train_flags(key: &str, value: &str) -> Result<Vec<String>> {
    let set = |k: &str| vec!["--set".to_string(), format!("{k}={value}")];
    Ok(match FlagAlias::find(key).filter(|a| a.name == key) {
        Some(a) if a.stage_length => {
            let _: u32 = value
                .parse()
                .with_context(|| format!("{key}={value}: not a whole number"))?;
            vec![a.flag.unwrap_or_default().to_string(), value.into()]
        }
        Some(a) => a.paths.iter().flat_map(|p| set(p)).collect(),
        None => set(key),
    })
}

/// A folder name for a setting.
fn slug(setting: &str, seed: u32) -> String {
    let s: String = setting
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("{s}_seed{seed}")
}

/// Peak resident memory (MiB) of a live process, from /proc (Linux).
fn peak_rss_mib(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Reads a finished run's row from its folder.
fn read_run(dir: &Path, setting: &str, seed: u32, peak: Option<f64>) -> Result<Row> {
    let metrics: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("metrics.json"))
            .with_context(|| format!("{}: no metrics.json", dir.display()))?,
    )?;
    let config: TrainConfig = serde_json::from_slice(&std::fs::read(dir.join("config.json"))?)
        .with_context(|| format!("{}/config.json", dir.display()))?;
    let log = std::fs::read_to_string(dir.join("log.jsonl"))
        .with_context(|| format!("{}/log.jsonl", dir.display()))?;
    let entries: Vec<serde_json::Value> = log
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let curve = entries
        .iter()
        .filter_map(|r| Some((r.get("wall_s")?.as_f64()?, r.get("test_psnr")?.as_f64()?)))
        .collect();
    let rows: Vec<&serde_json::Value> =
        entries.iter().filter(|r| r.get("loss").is_some()).collect();
    let mut modules = Vec::new();
    if let Ok(bytes) = std::fs::read(dir.join("profile.json")) {
        let profile: Vec<serde_json::Value> = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}/profile.json", dir.display()))?;
        for p in &profile {
            for m in p
                .get("modules")
                .and_then(|m| m.as_array())
                .into_iter()
                .flatten()
            {
                modules.push(ModuleTime {
                    stage: p["stage"].as_str().unwrap_or("").to_string(),
                    iteration: p["iteration"].as_u64().unwrap_or(0) as u32,
                    module: m["module"].as_str().unwrap_or("").to_string(),
                    ms: m["ms"].as_f64().unwrap_or(f64::NAN),
                });
            }
        }
    }
    let last_wall = |stage: &str| {
        rows.iter()
            .filter(|r| r["stage"] == stage)
            .filter_map(|r| r["wall_s"].as_f64())
            .fold(f64::NAN, f64::max)
    };
    let coarse_s = last_wall("coarse");
    let total_s = last_wall("fine");
    let last_fine = rows
        .iter()
        .rev()
        .find(|r| r["stage"] == "fine")
        .context("the log has no fine-stage row")?;
    let after = last_fine["samples"].as_f64().unwrap_or(f64::NAN) / config.fine.rays.max(1) as f64;
    let kept = last_fine["kept_fraction"].as_f64().unwrap_or(f64::NAN);
    let ckpt = std::fs::metadata(dir.join("fine.safetensors"))
        .map(|m| m.len() as f64 / (1 << 20) as f64)
        .unwrap_or(f64::NAN);
    Ok(Row {
        setting: setting.to_string(),
        seed,
        coarse_s,
        fine_s: total_s - coarse_s,
        total_s,
        peak_host_mib: peak,
        peak_gpu_mib: metrics["peak_gpu_mib"].as_f64(),
        checkpoint_mib: ckpt,
        test_psnr: metrics["mean_psnr"].as_f64().unwrap_or(f64::NAN),
        test_ssim: metrics["mean_ssim"].as_f64().unwrap_or(f64::NAN),
        render_s_per_image: metrics["render_s_per_view"].as_f64().unwrap_or(f64::NAN),
        samples_per_ray_before: after / kept,
        samples_per_ray_after: after,
        curve,
        modules,
    })
}

/// Indices of the rows no other row beats in both PSNR (higher) and seconds (lower).
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<usize> {
    (0..points.len())
        .filter(|&i| {
            let (s, p) = points[i];
            !points
                .iter()
                .any(|&(s2, p2)| s2 <= s && p2 >= p && (s2 < s || p2 > p))
        })
        .collect()
}

pub fn run(args: &SweepArgs) -> Result<()> {
    let preset = args.preset.config();
    let mut runs = settings(&args.axes, &preset)?;
    if args.ablations {
        runs.extend(ablation_settings());
    }
    // Six scored points per stage, for the PSNR-against-time curves.
    let test_every = (preset.fine.iters / 6).max(1);
    let exe = std::env::current_exe().context("finding this binary")?;
    std::fs::create_dir_all(args.out.join("runs"))
        .with_context(|| format!("creating {}", args.out.display()))?;
    let data = match &args.data {
        Some(d) => d.clone(),
        None => {
            let dir = args.out.join("scene");
            ndvg_core::data::synth::ensure_demo_scene(&dir)?;
            dir
        }
    };
    let downscale = args
        .downscale
        .or(if args.data.is_none() { Some(1) } else { None });
    let total = runs.len() * args.seeds as usize;
    let mut rows: Vec<Row> = Vec::new();
    let t0 = Instant::now();
    for (k, ((setting, pairs), seed)) in runs
        .iter()
        .flat_map(|r| (args.first_seed..args.first_seed + args.seeds).map(move |s| (r, s)))
        .enumerate()
    {
        let dir = args.out.join("runs").join(slug(setting, seed));
        let row_path = dir.join("row.json");
        if let Some(row) = std::fs::read(&row_path)
            .ok()
            .and_then(|b| serde_json::from_slice::<Row>(&b).ok())
        {
            eprintln!(
                "[{}/{total}] {setting} (seed {seed}): done before, {:.1} s, {:.2} dB",
                k + 1,
                row.total_s,
                row.test_psnr
            );
            rows.push(row);
            continue;
        }
        let _ = std::fs::remove_dir_all(&dir);
        let mut cmd = std::process::Command::new(&exe);
        cmd.arg("train")
            .arg("--data")
            .arg(&data)
            .arg("--out")
            .arg(&dir)
            .arg("--preset")
            .arg(format!("{:?}", args.preset).to_lowercase())
            .arg("--seed")
            .arg(seed.to_string());
        if let Some(d) = downscale {
            cmd.arg("--downscale").arg(d.to_string());
        }
        for (key, value) in pairs {
            cmd.args(train_flags(key, value)?);
        }
        cmd.args(["--profile", "--test-views", "4", "--test-every"])
            .arg(test_every.to_string());
        cmd.args(&args.train_args);
        eprintln!(
            "[{}/{total}] {setting} (seed {seed}) -> {} ({:.0} s into the sweep)",
            k + 1,
            dir.display(),
            t0.elapsed().as_secs_f64()
        );
        std::fs::create_dir_all(&dir)?;
        let log = std::fs::File::create(dir.join("train.log"))?;
        let mut child = cmd
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {}", exe.display()))?;
        let mut peak = None;
        let status = loop {
            if let Some(st) = child.try_wait()? {
                break st;
            }
            peak = peak_rss_mib(child.id()).or(peak);
            std::thread::sleep(std::time::Duration::from_millis(200));
        };
        if !status.success() {
            bail!(
                "run {setting} (seed {seed}) failed ({status}); its output is in {}",
                dir.join("train.log").display()
            );
        }
        let row = read_run(&dir, setting, seed, peak)?;
        std::fs::write(&row_path, serde_json::to_string_pretty(&row)?)?;
        eprintln!(
            "    {:.1} s ({:.1} coarse + {:.1} fine), test PSNR {:.2} dB",
            row.total_s, row.coarse_s, row.fine_s, row.test_psnr
        );
        rows.push(row);
    }
    write_outputs(&args.out, &rows)
}

/// sweep.csv, sweep.json (rows, front, recommendation) and the printed table.
fn write_outputs(out: &Path, rows: &[Row]) -> Result<()> {
    // Per setting: the mean over its seeds.
    let mut settings: Vec<String> = Vec::new();
    for r in rows {
        if !settings.contains(&r.setting) {
            settings.push(r.setting.clone());
        }
    }
    let mean = |s: &str, f: fn(&Row) -> f64| {
        let v: Vec<f64> = rows.iter().filter(|r| r.setting == s).map(f).collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let points: Vec<(f64, f64)> = settings
        .iter()
        .map(|s| (mean(s, |r| r.total_s), mean(s, |r| r.test_psnr)))
        .collect();
    let front = pareto_front(&points);
    let best = points.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let cheapest = (0..points.len())
        .filter(|&i| points[i].1 >= best - 0.5)
        .min_by(|&a, &b| points[a].0.total_cmp(&points[b].0));
    let mut csv = String::from("setting,seed,coarse_s,fine_s,total_s,peak_host_mib,peak_gpu_mib,checkpoint_mib,test_psnr,test_ssim,render_s_per_image,samples_per_ray_before,samples_per_ray_after\n");
    for r in rows {
        csv.push_str(&format!(
            "\"{}\",{},{:.3},{:.3},{:.3},{},{},{:.3},{:.4},{:.4},{:.4},{:.2},{:.2}\n",
            r.setting,
            r.seed,
            r.coarse_s,
            r.fine_s,
            r.total_s,
            r.peak_host_mib.map_or(String::new(), |m| format!("{m:.1}")),
            r.peak_gpu_mib.map_or(String::new(), |m| format!("{m:.1}")),
            r.checkpoint_mib,
            r.test_psnr,
            r.test_ssim,
            r.render_s_per_image,
            r.samples_per_ray_before,
            r.samples_per_ray_after
        ));
    }
    std::fs::write(out.join("sweep.csv"), csv)
        .with_context(|| format!("writing {}", out.join("sweep.csv").display()))?;
    let doc = serde_json::json!({
        "rows": rows,
        "settings": settings.iter().zip(&points).map(|(s, (sec, psnr))| serde_json::json!({"setting": s, "total_s": sec, "test_psnr": psnr})).collect::<Vec<_>>(),
        "pareto_front": front.iter().map(|&i| &settings[i]).collect::<Vec<_>>(),
        "cheapest_within_0.5_db": cheapest.map(|i| &settings[i]),
    });
    std::fs::write(out.join("sweep.json"), serde_json::to_string_pretty(&doc)?)
        .with_context(|| format!("writing {}", out.join("sweep.json").display()))?;
    println!(
        "{:<40} {:>10} {:>10} {:>8}",
        "setting", "seconds", "PSNR dB", "front"
    );
    for (i, s) in settings.iter().enumerate() {
        println!(
            "{s:<40} {:>10.1} {:>10.2} {:>8}",
            points[i].0,
            points[i].1,
            if front.contains(&i) { "*" } else { "" }
        );
    }
    if let Some(i) = cheapest {
        println!(
            "cheapest within 0.5 dB of the best ({best:.2} dB): {} ({:.1} s, {:.2} dB)",
            settings[i], points[i].0, points[i].1
        );
    }
    write_plots(out, rows, &settings, &points, &front)?;
    println!(
        "-> {} and {}; charts front.png, curves.png, modules.png",
        out.join("sweep.csv").display(),
        out.join("sweep.json").display()
    );
    Ok(())
}

/// The charts: test PSNR against seconds per setting with the front marked, each run's
/// PSNR-against-time curve, and GPU time per module of each setting's profiled steps.
fn write_plots(
    out: &Path,
    rows: &[Row],
    settings: &[String],
    points: &[(f64, f64)],
    front: &[usize],
) -> Result<()> {
    use crate::plots::{front_chart, line_chart, stacked_bars, Labelled, Series, StackedBar};
    let labelled: Vec<Labelled> = settings
        .iter()
        .zip(points)
        .map(|(s, &(x, y))| Labelled {
            label: s.clone(),
            x,
            y,
        })
        .collect();
    front_chart(
        &out.join("front.png"),
        "Test PSNR against training time (the Pareto front in red)",
        "training seconds",
        "test PSNR (dB)",
        &labelled,
        front,
    )?;
    let series: Vec<Series> = rows
        .iter()
        .filter(|r| !r.curve.is_empty())
        .map(|r| Series {
            name: format!("{} (seed {})", r.setting, r.seed),
            points: r.curve.clone(),
        })
        .collect();
    line_chart(
        &out.join("curves.png"),
        "Test-subset PSNR during training",
        "wall seconds (scoring left out)",
        "test PSNR (dB)",
        &series,
    )?;
    let mut bars = Vec::new();
    for s in settings {
        let Some(r) = rows.iter().find(|r| &r.setting == s) else {
            continue;
        };
        let mut stages: Vec<(&str, u32)> = Vec::new();
        for m in &r.modules {
            if !stages.contains(&(m.stage.as_str(), m.iteration)) {
                stages.push((m.stage.as_str(), m.iteration));
            }
        }
        for (stage, iteration) in stages {
            let parts = r
                .modules
                .iter()
                .filter(|m| m.stage == stage && m.iteration == iteration)
                .map(|m| (m.module.clone(), m.ms))
                .collect();
            bars.push(StackedBar {
                label: format!("{s}: {stage} step {iteration}"),
                parts,
            });
        }
    }
    stacked_bars(
        &out.join("modules.png"),
        "GPU time per module of one training step",
        "milliseconds",
        &bars,
    )
}

#[cfg(test)]
mod tests;
