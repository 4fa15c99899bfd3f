//! `ndvg-train train`: runs the library's training process (coarse stage, fine-stage
//! preparation, fine stage, evaluation) and turns its events into a progress bar (plain
//! lines when stderr is not a terminal), OUT/log.jsonl, the evaluation's images,
//! OUT/metrics.json and OUT/profile.json.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use ndvg_core::data::synth::{ensure_demo_scene, SynthKind, SynthOptions};
use ndvg_core::data::{load_scene, LoadOptions, SplitKind};
use ndvg_core::train::effects::Switch;
use ndvg_core::train::process::{
    newest_checkpoint, run_training, Control, Outcome, RunOptions, StageKind, TrainEvent,
};
use ndvg_core::train::{DeviceBudget, FlagAlias, Preset, TrainConfig, FLAG_ALIASES};
use ndvg_core::{GpuContext, NdvgError};

mod report;

use report::Reporter;
/// The split scored after training.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalSplit {
    Test,
    Val,
    Train,
    None,
}

impl EvalSplit {
    fn kind(self) -> Option<SplitKind> {
        match self {
            EvalSplit::Test => Some(SplitKind::Test),
            EvalSplit::Val => Some(SplitKind::Val),
            EvalSplit::Train => Some(SplitKind::Train),
            EvalSplit::None => None,
        }
    }
}

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Scene folder in the D-NeRF format.
    #[arg(long, required_unless_present = "demo")]
    data: Option<PathBuf>,
    /// Train on a procedural scene written to OUT/scene first (`ndvg-train synth --kind
    /// moving`, 100x100 images, trained at full size unless --downscale says otherwise):
    /// needs no data on the machine.
    #[arg(long, conflicts_with = "data")]
    demo: bool,
    /// Output folder (config, log, checkpoints, evaluation).
    #[arg(long)]
    out: PathBuf,
    /// Schedule preset (default: tiny).
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// A JSON file with the full configuration (the structure the run writes to OUT/config.json).
    #[arg(long, conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// Any configuration field by its dotted path, e.g. `--set fine.deform_voxels=157464`
    /// (repeatable; values are JSON).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    #[arg(long)]
    downscale: Option<u32>,
    /// Steps of the coarse stage. The stage's schedule scales with it: its learning-rate
    /// decay and its progressive image sampling (a `--set` of those fields wins).
    #[arg(long)]
    coarse_iters: Option<u32>,
    /// Steps of the fine stage. The stage's schedule scales with it: its progressive scaling
    /// steps and its learning-rate decay (a `--set` of those fields wins).
    #[arg(long)]
    fine_iters: Option<u32>,
    /// Rays per batch in both stages.
    #[arg(long)]
    rays: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    /// Silhouette loss weight of both stages (`weights.alpha`): the rendered opacity against
    /// the images' alpha. It keeps objects the background colour hides (bouncingballs'
    /// white plate, which empty-space filtering removes otherwise); 0.01 keeps it at the
    /// same PSNR. Needs images with alpha. Default 0, as in the paper.
    #[arg(long)]
    silhouette: Option<f32>,
    /// Motion: the deformation module. `off` trains a static model (no deformation grid or
    /// MLP: nothing of them is allocated, run or saved); `auto` (the presets' setting) turns
    /// it off where the training frames have one time or every silhouette agrees with one
    /// still shape, and prints the evidence.
    #[arg(long, value_enum)]
    motion: Option<Switch>,
    /// View-dependent colour: the fine stage's feature grid and colour MLP on the view
    /// direction. `off` gives it a colour grid instead (no MLP is allocated, run or saved);
    /// `auto` (the presets' setting) is decided after the coarse stage, from how much what
    /// the coarse (view-independent) model leaves of each surface point's colour differs
    /// between views far apart, and prints the evidence.
    #[arg(long, value_enum)]
    view_dependent: Option<Switch>,
    /// Large motion: d_norm weights a tenth of the default, so points can move further.
    /// `auto` (the presets' setting) decides from the training images' silhouettes and
    /// prints the evidence.
    #[arg(long, value_enum)]
    large_motion: Option<Switch>,
    /// Occlusion weights: the deformation module's w_occ (for things that appear and
    /// disappear, and which the deformation leans on for any motion). `off` takes w_occ = 1
    /// (its output is neither trained nor saved); `auto` (the presets' setting) keeps it
    /// wherever motion is on.
    #[arg(long, value_enum)]
    occlusion: Option<Switch>,
    /// The colour behind the scene: `auto` takes white where the images have alpha, else
    /// the colour of their borders.
    #[arg(long, value_enum)]
    background: Option<ndvg_core::train::effects::Background>,
    /// Every N iterations of each stage (and at its end), score a fixed subset of the test
    /// views and log it (`test_psnr` rows in log.jsonl, on a clock that leaves the scoring
    /// out): the PSNR-against-time curve. 0: never.
    #[arg(long, default_value_t = 0)]
    test_every: u32,
    /// Test views in that subset (evenly spread over the split).
    #[arg(long, default_value_t = 4)]
    test_views: usize,
    /// Split rendered and scored after training.
    #[arg(long, value_enum, default_value_t = EvalSplit::Test)]
    eval_split: EvalSplit,
    /// Time every kernel of one iteration per stage with GPU timestamps (at iteration 10 or
    /// the last) and write the breakdown to OUT/profile.json, with the counts of one step that
    /// does not log (buffers and bind groups created, submits, blocking waits, dispatches) under
    /// `per_step`.
    #[arg(long)]
    profile: bool,
    /// Continue the run in OUT from its newest checkpoint, with its saved configuration
    /// (flags that would change it are refused).
    #[arg(long)]
    resume: bool,
    /// Save the rolling checkpoint OUT/checkpoint.safetensors every N iterations (0 = only
    /// at the end of each stage and on Ctrl-C).
    #[arg(long)]
    checkpoint_every: Option<u32>,
    /// Watch the run in ndvg-viewer (started on OUT: it shows each checkpoint as it is
    /// written, and the log's curves). Looked for next to this binary: build it with
    /// `cargo build --release -p ndvg-viewer`.
    #[arg(long)]
    view: bool,
}

/// Starts `ndvg-viewer OUT` beside the training (it outlives a failed start of neither).
fn start_viewer(out: &std::path::Path) -> Result<std::process::Child> {
    let exe = std::env::current_exe().context("finding this binary's folder")?;
    let viewer = exe.with_file_name(format!("ndvg-viewer{}", std::env::consts::EXE_SUFFIX));
    if !viewer.exists() {
        anyhow::bail!(
            "--view: {} does not exist; build it with `cargo build --release -p ndvg-viewer`",
            viewer.display()
        );
    }
    std::process::Command::new(&viewer)
        .arg(out)
        .spawn()
        .with_context(|| format!("--view: starting {}", viewer.display()))
}

/// A flag's value as JSON, as `TrainConfig::set` takes it (enums serialise to their names).
fn json<T: serde::Serialize>(value: &T) -> String {
    serde_json::to_string(value).unwrap_or_default()
}

/// The configuration the flags ask for, on top of `base` (a preset, a file, or the saved
/// configuration of a run being resumed).
fn apply_overrides(args: &TrainArgs, mut cfg: TrainConfig) -> Result<TrainConfig> {
    let values: [(&str, Option<String>); 11] = [
        ("--downscale", args.downscale.map(|v| v.to_string())),
        ("--coarse-iters", args.coarse_iters.map(|v| v.to_string())),
        ("--fine-iters", args.fine_iters.map(|v| v.to_string())),
        ("--rays", args.rays.map(|v| v.to_string())),
        ("--seed", args.seed.map(|v| v.to_string())),
        ("--motion", args.motion.as_ref().map(json)),
        ("--view-dependent", args.view_dependent.as_ref().map(json)),
        ("--silhouette", args.silhouette.map(|v| v.to_string())),
        ("--large-motion", args.large_motion.as_ref().map(json)),
        ("--occlusion", args.occlusion.as_ref().map(json)),
        ("--background", args.background.as_ref().map(json)),
    ];
    for (flag, value) in values {
        let Some(value) = value else { continue };
        let alias =
            FlagAlias::find(flag).with_context(|| format!("{flag} is not in the flag table"))?;
        cfg.set_alias(alias, &value)?;
    }
    apply_sets(args, &mut cfg)?;
    Ok(cfg)
}

/// The `--set KEY=VALUE` overrides, last (so they win over presets and effects).
fn apply_sets(args: &TrainArgs, cfg: &mut TrainConfig) -> Result<()> {
    for kv in &args.set {
        let (key, value) = kv.split_once('=').with_context(|| {
            format!("--set '{kv}': expected KEY=VALUE, e.g. fine.deform_voxels=157464")
        })?;
        cfg.set(key.trim(), value.trim())?;
    }
    Ok(())
}

/// Resolves the `auto` effects from the scene (printing each decision with its evidence)
/// and applies what they change in the configuration.
fn decide_effects(
    args: &TrainArgs,
    cfg: &mut TrainConfig,
    scene: &ndvg_core::data::Scene,
) -> Result<()> {
    for d in cfg.resolve_effects(scene) {
        eprintln!("{}", d.line());
    }
    if cfg.effects.large_motion == Switch::On {
        // --set wins over what the decision changed.
        apply_sets(args, cfg)?;
        eprintln!(
            "  d_norm weights {} (coarse) / {} (fine)",
            cfg.coarse.weights.deform_norm, cfg.fine.weights.deform_norm
        );
    }
    Ok(())
}

fn resolve_config(args: &TrainArgs) -> Result<TrainConfig> {
    let base = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading config {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| {
                format!(
                    "config {} is not a valid training configuration",
                    path.display()
                )
            })?
        }
        None => args.preset.unwrap_or(Preset::Tiny).config(),
    };
    apply_overrides(args, base)
}

/// The saved configuration of the run in OUT; an error naming the first flag that would
/// change it (a resumed run continues exactly the run it was).
fn resumed_config(args: &TrainArgs, saved: TrainConfig) -> Result<TrainConfig> {
    if args.config.is_some() {
        bail!("--resume continues the run with its saved configuration; --config cannot change it");
    }
    if let Some(p) = args.preset {
        if p.config().preset != saved.preset {
            bail!(
                "--resume: --preset {p:?} contradicts the saved run (preset '{}')",
                saved.preset
            );
        }
    }
    let mut probe = apply_overrides(args, saved.clone())?;
    probe.checkpoint_every = saved.checkpoint_every;
    if probe != saved {
        let flag = FLAG_ALIASES
            .iter()
            .filter(|a| a.differs(&probe, &saved))
            .find_map(|a| a.flag)
            .unwrap_or("--set");
        bail!("--resume: {flag} contradicts the saved configuration of {}; resume without it, or start a new run in another folder", args.out.display());
    }
    Ok(saved)
}

/// The run stopped on Ctrl-C after saving its state (`main` exits with 130).
#[derive(Debug)]
pub struct Interrupted {
    pub checkpoint: PathBuf,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "interrupted; the run's state is saved in {} (continue with --resume)",
            self.checkpoint.display()
        )
    }
}

impl std::error::Error for Interrupted {}

/// Ctrl-C asks the run to save and stop; a second one leaves at once (checkpoints are
/// written to a temporary file and renamed, so even that never leaves a broken one).
fn install_interrupt_handler(control: Arc<Control>) {
    let result = ctrlc::set_handler(move || {
        if control.stop_requested() {
            std::process::exit(130);
        }
        control.stop();
        eprintln!(
            "\nCtrl-C: saving a checkpoint after this iteration (press again to quit at once)"
        );
    });
    if let Err(e) = result {
        log::warn!("Ctrl-C will not save a checkpoint: {e}");
    }
}

/// Refuses, before any training, an output folder that cannot take the run's files: one
/// that cannot be written (read-only, or not a folder), or one on a disk with less free
/// space than the run's checkpoints need.
pub fn check_output_folder(out: &Path, needed: u64) -> Result<()> {
    let probe = out.join(".ndvg-write-test");
    std::fs::write(&probe, b"ndvg").with_context(|| {
        format!(
            "{} cannot be written, so the run could not save its checkpoints",
            out.display()
        )
    })?;
    std::fs::remove_file(&probe).with_context(|| format!("removing {}", probe.display()))?;
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    // A disk that cannot say how much is free is not refused.
    if let Ok(free) = fs4::available_space(out) {
        if free < needed {
            bail!("{}: {:.0} MiB free on its disk, and this run's checkpoints need about {:.0} MiB; free some space or choose another --out", out.display(), mib(free), mib(needed));
        }
    }
    Ok(())
}

pub fn run(args: &TrainArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    let eval_split = args.eval_split.kind();
    let config_path = args.out.join("config.json");
    let mut cfg = if args.resume {
        let text = std::fs::read_to_string(&config_path).with_context(|| {
            format!(
                "--resume: reading {} (is {} the output folder of a run?)",
                config_path.display(),
                args.out.display()
            )
        })?;
        let saved = serde_json::from_str::<TrainConfig>(&text).with_context(|| {
            format!(
                "--resume: {} is not a valid training configuration",
                config_path.display()
            )
        })?;
        resumed_config(args, saved)?
    } else {
        resolve_config(args)?
    };
    if let Some(n) = args.checkpoint_every {
        cfg.checkpoint_every = n;
    }
    let data_dir = match &args.data {
        Some(d) => d.clone(),
        None => {
            let dir = args.out.join("scene");
            if let Some(s) = ensure_demo_scene(&dir)? {
                let size = SynthOptions::new(SynthKind::Moving).size;
                eprintln!(
                    "demo: a procedural scene of moving balls ({} images of {size}x{size}) in {}",
                    s.images,
                    dir.display()
                );
            }
            if args.downscale.is_none() && !args.resume {
                cfg.downscale = 1;
            }
            dir
        }
    };
    cfg.validate(None)?;
    let mut scene = load_scene(
        &data_dir,
        &LoadOptions {
            downscale: cfg.downscale,
        },
    )?;
    if scene.format != ndvg_core::data::SceneFormat::DNerf {
        println!("data: {}", scene.format.describe());
    }
    for note in &scene.notes {
        println!("data: {note}");
    }
    if let Some(warning) = cfg
        .check_training_size(scene.width, scene.height, scene.source_size)
        .with_context(|| format!("training on {}", data_dir.display()))?
    {
        eprintln!("warning: {warning}");
    }
    if !args.resume {
        decide_effects(args, &mut cfg, &scene)?;
    }
    scene = scene.with_background(cfg.effects.background.level());
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    check_output_folder(&args.out, cfg.checkpoint_disk_bytes())?;
    std::fs::write(&config_path, serde_json::to_string_pretty(&cfg)?)
        .with_context(|| format!("writing {}", config_path.display()))?;
    let _viewer = if args.view {
        Some(start_viewer(&args.out)?)
    } else {
        None
    };
    let control = Arc::new(Control::default());
    install_interrupt_handler(control.clone());
    let ctx = GpuContext::new(gpu.clone())?;
    cfg.validate(Some(DeviceBudget {
        max_buffer_bytes: ctx.max_binding_bytes(),
    }))?;
    let resume = if args.resume {
        newest_checkpoint(&args.out)?
    } else {
        None
    };
    if args.resume && resume.is_none() {
        eprintln!(
            "nothing to resume in {}: starting from scratch",
            args.out.display()
        );
    }
    let log_path = args.out.join("log.jsonl");
    let log = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(args.resume)
        .truncate(!args.resume)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let data = data_dir.canonicalize().unwrap_or_else(|_| data_dir.clone());
    let opts = RunOptions {
        out: args.out.clone(),
        data: data.clone(),
        eval_split,
        eval_limit: None,
        profile: args.profile,
        resume,
        snapshot_every: 0,
        time_masks: Some(Default::default()),
        test_every: args.test_every,
        test_views: args.test_views,
    };
    let mut reporter = Reporter {
        log,
        tty: std::io::stderr().is_terminal(),
        bar: None,
        profile: Vec::new(),
        eval: None,
        adapter: String::new(),
        error: None,
        estimate: None,
        config_path: config_path.clone(),
    };
    let outcome = run_training(&ctx, &scene, &cfg, &opts, &control, &mut |e| {
        reporter.on_event(e)
    });
    if let Some(bar) = reporter.bar.take() {
        bar.abandon();
    }
    if !reporter.profile.is_empty() {
        let path = args.out.join("profile.json");
        std::fs::write(&path, serde_json::to_string_pretty(&reporter.profile)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let outcome = match outcome {
        Ok(o) => o,
        Err(NdvgError::EvaluationFailed { checkpoint, source }) => {
            return Err(anyhow::Error::new(*source).context(retry_eval_hint(
                &checkpoint,
                &data,
                eval_split.unwrap_or(SplitKind::Test),
                &args.out,
            )));
        }
        Err(e) => return Err(e.into()),
    };
    if let Some(e) = reporter.error.take() {
        return Err(e.context("training finished, but writing its outputs failed"));
    }
    match outcome {
        Outcome::Stopped { checkpoint } => Err(Interrupted { checkpoint }.into()),
        Outcome::Finished { checkpoint, .. } => {
            if let Some(mut metrics) = reporter.eval.and_then(|r| r.metrics) {
                metrics["checkpoint"] = serde_json::json!(checkpoint.display().to_string());
                metrics["stage"] = serde_json::json!(StageKind::Fine.name());
                metrics["stage_iteration"] = serde_json::json!(cfg.fine.iters);
                // The most device memory the run's tensors held at once (both stages and the evaluation).
                metrics["peak_gpu_mib"] =
                    serde_json::json!(ctx.tensor_bytes().1 as f64 / (1 << 20) as f64);
                // What was estimated before training, against which the device was checked.
                if let Some(needs) = reporter.estimate {
                    metrics["estimated_gpu_mib"] =
                        serde_json::json!(needs.total as f64 / (1 << 20) as f64);
                }
                crate::eval::write_metrics(&args.out.join("metrics.json"), &metrics)?;
            }
            Ok(())
        }
    }
}

/// What a user reads when the evaluation after training fails: the model is safe, and the
/// command that scores it again.
fn retry_eval_hint(ckpt: &Path, data: &Path, split: SplitKind, out: &Path) -> String {
    format!(
        "training finished and its checkpoints are safe in {}, but the evaluation of the {split} split failed; retry it with\n  ndvg-train eval --ckpt {} --data {} --split {split} --out {}\nthe cause",
        out.display(),
        ckpt.display(),
        data.display(),
        out.display(),
        split = split.name(),
    )
}
