//! `ndvg-train eval` and `ndvg-train render`: a trained checkpoint, scored against a split
//! or rendered along a camera path.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use glam::Vec3;
use ndvg_core::checkpoint::Checkpoint;
use ndvg_core::data::camera_path;
use ndvg_core::data::{load_scene, Camera, LoadOptions, Scene, SplitKind};
use ndvg_core::render::images::unit_to_u8;
use ndvg_core::render::{
    Channel, ChannelScale, RenderOptions, RenderedView, Renderer, TimeMaskSettings, TrainedModel,
};
use ndvg_core::train::process::{evaluate_split, Control, EvalViews, TrainEvent};
use ndvg_core::train::TrainConfig;
use ndvg_core::GpuContext;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// A checkpoint written by `ndvg-train train` (coarse.safetensors, fine.safetensors, ...).
    #[arg(long)]
    ckpt: PathBuf,
    /// The scene folder it was trained on.
    #[arg(long)]
    data: PathBuf,
    /// Split to render and score.
    #[arg(long, value_enum, default_value_t = SplitKind::Test)]
    split: SplitKind,
    /// Image downscale (default: the one the model was trained at).
    #[arg(long)]
    downscale: Option<u32>,
    /// Output folder: the rendered images and metrics.json.
    #[arg(long)]
    out: PathBuf,
    /// Time every kernel of the first view with GPU timestamps and print the breakdown.
    #[arg(long)]
    profile: bool,
    #[command(flatten)]
    march: MarchArgs,
}

/// How rays are marched: what early termination trades between time and accuracy.
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct MarchArgs {
    /// A ray stops once its transmittance is below this (0: every sample is evaluated).
    #[arg(long, default_value_t = RenderOptions::at(0.0).t_stop)]
    t_stop: f32,
    /// Steps per marching window (ray termination is checked between windows: smaller
    /// windows stop rays sooner, larger ones take fewer passes).
    #[arg(long, default_value_t = RenderOptions::at(0.0).window)]
    march_window: u32,
    /// Skip samples by render-time occupancy masks built from the model, one per this many
    /// equal time buckets (0: only the training masks, every sample they keep is evaluated).
    #[arg(long, default_value_t = TimeMaskSettings::default().buckets)]
    time_buckets: u32,
    /// Times at which each bucket's occupancy is evaluated, besides its start.
    #[arg(long, default_value_t = TimeMaskSettings::default().times_per_bucket)]
    mask_times: u32,
    /// Alpha above which a vertex counts as occupied in the time masks.
    #[arg(long, default_value_t = TimeMaskSettings::default().alpha_thres)]
    mask_alpha: f64,
}

impl MarchArgs {
    fn options(&self, time: f32) -> Result<RenderOptions> {
        if !(0.0..1.0).contains(&self.t_stop) {
            bail!("--t-stop {} is outside [0, 1)", self.t_stop);
        }
        if self.march_window == 0 {
            bail!("--march-window must be at least 1");
        }
        Ok(RenderOptions {
            t_stop: self.t_stop,
            window: self.march_window,
            ..RenderOptions::at(time)
        })
    }

    /// Builds the time masks of `model` when asked for, reporting their cost and occupancy.
    fn prepare(&self, ctx: &GpuContext, model: &mut TrainedModel) -> Result<Option<f64>> {
        if self.time_buckets == 0 {
            return Ok(None);
        }
        let settings = TimeMaskSettings {
            buckets: self.time_buckets,
            times_per_bucket: self.mask_times,
            alpha_thres: self.mask_alpha,
        };
        let secs = model.build_time_masks(ctx, &settings)?;
        let occ = model
            .time_masks
            .as_ref()
            .map(|m| m.occupied.clone())
            .unwrap_or_default();
        eprintln!(
            "time masks: {} buckets in {secs:.1}s, occupied {:.1}% of vertices on average",
            occ.len(),
            100.0 * occ.iter().sum::<f64>() / occ.len().max(1) as f64
        );
        Ok(Some(secs))
    }
}

#[derive(clap::Args)]
pub struct RenderArgs {
    #[arg(long)]
    ckpt: PathBuf,
    /// Output folder for rgb_NNN.png, depth_NNN.exr and disparity_NNN.png.
    #[arg(long)]
    out: PathBuf,
    /// Scene folder (for its cameras; default: the folder recorded in the checkpoint).
    #[arg(long)]
    data: Option<PathBuf>,
    /// `train:K`, `val:K` or `test:K` (camera K of that split), `orbit` (once around the
    /// scene at the training cameras' mean distance and height over the frames), `training`
    /// (along the training cameras in time order, each at its own time and through its own
    /// lens: a capture's own path) or `spiral` (a circle about the training cameras' mean
    /// view, looking where their axes meet: for a real capture).
    #[arg(long, default_value = "test:0")]
    camera: CameraSpec,
    /// Number of images to render.
    #[arg(long, default_value_t = 1)]
    frames: u32,
    /// One time for every frame, in [0, 1]. Without it the frames sweep t over [0, 1]
    /// (one frame: the dataset camera's own time, or 0 for the orbit).
    #[arg(long)]
    time: Option<f32>,
    /// Image downscale (default: the one the model was trained at).
    #[arg(long)]
    downscale: Option<u32>,
    /// Render the canonical space: no deformation (x' = x), as the model sees t = 0's
    /// reference shape.
    #[arg(long)]
    canonical: bool,
    /// Also write motion_NNN.png: the expected deformation magnitude |dx| per pixel (white
    /// is the path's largest).
    #[arg(long)]
    motion: bool,
    #[command(flatten)]
    march: MarchArgs,
}

/// Where `render` looks from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraSpec {
    /// Camera K of a split.
    Split(SplitKind, usize),
    /// Once around the scene.
    Orbit,
    /// Along the training cameras in time order, each at its own time.
    Training,
    /// A circle about the training cameras' mean view, looking where their axes meet.
    Spiral,
}

impl std::str::FromStr for CameraSpec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "orbit" => return Ok(CameraSpec::Orbit),
            "training" => return Ok(CameraSpec::Training),
            "spiral" => return Ok(CameraSpec::Spiral),
            _ => {}
        }
        let (split, index) = s.split_once(':').ok_or_else(|| {
            format!("'{s}': expected train:K, val:K, test:K, orbit, training or spiral")
        })?;
        let kind: SplitKind = split.parse()?;
        let k = index
            .parse()
            .map_err(|_| format!("'{s}': '{index}' is not a camera index"))?;
        Ok(CameraSpec::Split(kind, k))
    }
}

impl std::fmt::Display for CameraSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CameraSpec::Split(kind, k) => write!(f, "{}:{k}", kind.name()),
            CameraSpec::Orbit => f.write_str("orbit"),
            CameraSpec::Training => f.write_str("training"),
            CameraSpec::Spiral => f.write_str("spiral"),
        }
    }
}

/// The checkpoint, its configuration, and the scene it is rendered over.
fn load(
    ckpt_path: &Path,
    data: Option<&Path>,
    downscale: Option<u32>,
) -> Result<(Checkpoint, Scene)> {
    let ckpt = Checkpoint::load(ckpt_path)?;
    let cfg: TrainConfig = ckpt.meta_json("config")?;
    let data = match data {
        Some(d) => d.to_path_buf(),
        None => PathBuf::from(
            ckpt.get_meta("data")
                .context("the checkpoint records no scene folder: pass --data")?,
        ),
    };
    // The images composited on the background the model was trained with.
    let scene = load_scene(
        &data,
        &LoadOptions {
            downscale: downscale.unwrap_or(cfg.downscale),
        },
    )?
    .with_background(cfg.effects.background.level());
    if let Ok(name) = ckpt.get_meta("scene") {
        if name != scene.name {
            log::warn!(
                "{} was trained on '{name}', rendering it over '{}'",
                ckpt_path.display(),
                scene.name
            );
        }
    }
    Ok((ckpt, scene))
}

pub fn save_png(path: &Path, w: u32, h: u32, rgb: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = rgb.iter().map(|&v| unit_to_u8(v)).collect();
    let img = image::RgbImage::from_raw(w, h, bytes).context("image buffer size")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

fn save_depth_exr(path: &Path, w: u32, h: u32, depth: &[f32]) -> Result<()> {
    use exr::prelude::*;
    let channels = SpecificChannels::build()
        .with_channel("Z")
        .with_pixel_fn(|p: Vec2<usize>| (depth[p.y() * w as usize + p.x()],));
    Image::from_channels((w as usize, h as usize), channels)
        .write()
        .to_file(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Disparity 1/depth, mapped so the far plane is black and the near plane white (the same
/// scale for every frame of a path).
fn save_disparity_png(path: &Path, view: &RenderedView, near: f32, far: f32) -> Result<()> {
    let bytes = view.channel_u8(
        Channel::Disparity,
        &ChannelScale {
            near,
            far,
            motion_peak: None,
        },
    );
    let img =
        image::GrayImage::from_raw(view.width, view.height, bytes).context("image buffer size")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Writes what an evaluation reports: each view's image (where its event says) and a line,
/// and then the metrics document (the keys of metrics.json).
pub struct EvalReport {
    scene: String,
    size: (u32, u32),
    adapter: String,
    views: Vec<serde_json::Value>,
    pub metrics: Option<serde_json::Value>,
}

impl EvalReport {
    pub fn new(scene: &str, width: u32, height: u32, adapter: &str) -> Self {
        Self {
            scene: scene.to_string(),
            size: (width, height),
            adapter: adapter.to_string(),
            views: Vec::new(),
            metrics: None,
        }
    }

    /// Handles the evaluation's events (others are ignored).
    pub fn handle(&mut self, event: &TrainEvent) -> Result<()> {
        match event {
            TrainEvent::EvalView {
                split,
                index,
                total,
                view,
                time,
                image,
                truth,
                psnr,
                ssim,
                silhouette_iou,
                render_s,
            } => {
                if let Some(dir) = image.parent() {
                    std::fs::create_dir_all(dir)
                        .with_context(|| format!("creating {}", dir.display()))?;
                }
                save_png(image, view.width, view.height, &view.rgb)?;
                // The rendered opacity beside it (a_NNN.png, white = opaque): what the
                // silhouette score compares with the dataset's alpha.
                let opacity: Vec<f32> = view.opacity.iter().flat_map(|&o| [o; 3]).collect();
                let name = image
                    .file_name()
                    .map(|n| n.to_string_lossy().replacen("r_", "a_", 1))
                    .unwrap_or_else(|| "opacity.png".into());
                save_png(
                    &image.with_file_name(name),
                    view.width,
                    view.height,
                    &opacity,
                )?;
                eprintln!(
                    "eval {} {:>3}/{total}: PSNR {psnr:6.2} SSIM {ssim:.4} ({render_s:.1}s)",
                    split.name(),
                    index + 1
                );
                self.views.push(
                    serde_json::json!({"view": index, "image": truth, "render": image, "time": time, "psnr": psnr, "ssim": ssim, "silhouette_iou": silhouette_iou, "render_s": render_s, "samples_per_ray": view.samples_per_ray()}),
                );
            }
            TrainEvent::Evaluated { split, metrics } => {
                let (w, h) = self.size;
                let iou = metrics
                    .mean_silhouette_iou
                    .map_or("no silhouettes (opaque images)".to_string(), |v| {
                        format!("silhouette IoU {v:.3}")
                    });
                println!(
                    "{} split: PSNR {:.2} dB, SSIM {:.4}, {iou} over {} views at {w}x{h} ({:.2}s per view)",
                    split.name(),
                    metrics.mean_psnr,
                    metrics.mean_ssim,
                    metrics.psnr.len(),
                    metrics.seconds_per_view
                );
                self.metrics = Some(serde_json::json!({
                    "scene": self.scene, "split": split.name(), "width": w, "height": h, "adapter": self.adapter,
                    "mean_psnr": metrics.mean_psnr, "mean_ssim": metrics.mean_ssim, "mean_silhouette_iou": metrics.mean_silhouette_iou, "render_s_per_view": metrics.seconds_per_view,
                    "views": std::mem::take(&mut self.views),
                }));
            }
            _ => {}
        }
        Ok(())
    }
}

pub fn write_metrics(path: &Path, metrics: &serde_json::Value) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(metrics)?)
        .with_context(|| format!("writing {}", path.display()))?;
    eprintln!("metrics -> {}", path.display());
    Ok(())
}

pub fn run_eval(args: &EvalArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    let kind = args.split;
    let (ckpt, scene) = load(&args.ckpt, Some(&args.data), args.downscale)?;
    let ctx = GpuContext::new(gpu.clone())?;
    let mut model = TrainedModel::from_checkpoint(&ctx, &ckpt, Some((scene.near, scene.far)))?;
    let mask_s = args.march.prepare(&ctx, &mut model)?;
    let mut renderer = Renderer::new(&ctx)?.with_options(args.march.options(0.0)?);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if args.profile {
        let frame = scene
            .split(kind)
            .frames
            .first()
            .context("the split has no views")?;
        ctx.begin_profiling(1 << 16);
        let view = renderer.render(
            &ctx,
            &model.view(),
            &frame.camera,
            &args.march.options(frame.time)?,
        )?;
        ctx.wait()?;
        let rows = crate::profile::kernel_breakdown(&ctx.end_profiling()?);
        crate::profile::print_breakdown(
            &format!(
                "first {} view ({} samples, {:.1} per ray, {} windows)",
                kind.name(),
                view.samples,
                view.samples_per_ray(),
                view.parts
            ),
            &rows,
        );
    }
    let mut report = EvalReport::new(&scene.name, scene.width, scene.height, ctx.adapter_name());
    let mut failed = None;
    evaluate_split(
        &ctx,
        &mut renderer,
        &model.view(),
        EvalViews {
            scene: &scene,
            kind,
            limit: None,
        },
        &args.out,
        &Control::default(),
        &mut |e| {
            if let Err(err) = report.handle(&e) {
                failed.get_or_insert(err);
            }
        },
    )?;
    if let Some(err) = failed {
        return Err(err);
    }
    let mut metrics = report
        .metrics
        .context("the evaluation reported no metrics")?;
    metrics["checkpoint"] = serde_json::json!(args.ckpt.display().to_string());
    metrics["stage"] = serde_json::json!(ckpt.get_meta("stage")?);
    metrics["stage_iteration"] = serde_json::json!(model.step);
    metrics["t_stop"] = serde_json::json!(args.march.t_stop);
    metrics["march_window"] = serde_json::json!(args.march.march_window);
    metrics["time_buckets"] = serde_json::json!(args.march.time_buckets);
    metrics["time_masks_s"] = serde_json::json!(mask_s);
    write_metrics(&args.out.join("metrics.json"), &metrics)
}

/// The cameras and times of the requested path.
fn camera_path(args: &RenderArgs, scene: &Scene) -> Result<Vec<(Camera, f32)>> {
    let n = args.frames.max(1);
    if let Some(t) = args.time {
        if !(0.0..=1.0).contains(&t) {
            bail!("--time {t} is outside [0, 1]");
        }
    }
    let (kind, k) = match args.camera {
        CameraSpec::Split(kind, k) => (kind, k),
        CameraSpec::Orbit => return orbit(args, scene, n),
        CameraSpec::Training => {
            let cams: Vec<(Camera, f32)> = scene
                .train
                .frames
                .iter()
                .map(|f| (f.camera, f.time))
                .collect();
            return Ok(camera_path::training_path(&cams, n)
                .into_iter()
                .map(|(c, t)| (c, args.time.unwrap_or(t)))
                .collect());
        }
        CameraSpec::Spiral => {
            return Ok(camera_path::spiral_path(&scene.train.cameras(), n)
                .into_iter()
                .map(|(c, t)| (c, args.time.unwrap_or(t)))
                .collect())
        }
    };
    let frames = &scene.split(kind).frames;
    let f = frames.get(k).with_context(|| {
        format!(
            "--camera {}: the {} split has {} cameras",
            args.camera,
            kind.name(),
            frames.len()
        )
    })?;
    Ok((0..n)
        .map(|i| {
            (
                f.camera,
                args.time
                    .unwrap_or(if n == 1 { f.time } else { sweep(n, i) }),
            )
        })
        .collect())
}

fn sweep(n: u32, i: u32) -> f32 {
    if n == 1 {
        0.0
    } else {
        i as f32 / (n - 1) as f32
    }
}

/// Once around the scene at the training cameras' mean distance and height.
fn orbit(args: &RenderArgs, scene: &Scene, n: u32) -> Result<Vec<(Camera, f32)>> {
    let cams = scene.train.cameras();
    if cams.is_empty() {
        bail!("the scene has no training cameras to place an orbit by");
    }
    let radius = cams
        .iter()
        .map(|c| c.origin.truncate().length())
        .sum::<f32>()
        / cams.len() as f32;
    let height = cams.iter().map(|c| c.origin.z).sum::<f32>() / cams.len() as f32;
    let c0 = cams[0];
    let start = c0.origin.y.atan2(c0.origin.x);
    Ok((0..n)
        .map(|i| {
            let a = start + std::f32::consts::TAU * i as f32 / n as f32;
            let eye = Vec3::new(radius * a.cos(), radius * a.sin(), height);
            (
                Camera::look_at(eye, Vec3::ZERO, Vec3::Z, c0.width, c0.height, c0.focal),
                args.time.unwrap_or(sweep(n, i)),
            )
        })
        .collect())
}

pub fn run_render(args: &RenderArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    let (ckpt, scene) = load(&args.ckpt, args.data.as_deref(), args.downscale)?;
    let path = camera_path(args, &scene)?;
    let ctx = GpuContext::new(gpu.clone())?;
    let mut model = TrainedModel::from_checkpoint(&ctx, &ckpt, Some((scene.near, scene.far)))?;
    args.march.prepare(&ctx, &mut model)?;
    let mut renderer = Renderer::new(&ctx)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut frames = Vec::new();
    let mut motions = Vec::new();
    for (i, (camera, time)) in path.iter().enumerate() {
        let t0 = Instant::now();
        let opts = RenderOptions {
            deformation: !args.canonical,
            ..args.march.options(*time)?
        };
        let v = renderer.render(&ctx, &model.view(), camera, &opts)?;
        save_png(
            &args.out.join(format!("rgb_{i:03}.png")),
            v.width,
            v.height,
            &v.rgb,
        )?;
        save_depth_exr(
            &args.out.join(format!("depth_{i:03}.exr")),
            v.width,
            v.height,
            &v.depth,
        )?;
        save_disparity_png(
            &args.out.join(format!("disparity_{i:03}.png")),
            &v,
            scene.near,
            scene.far,
        )?;
        if args.motion {
            motions.push((i, v.width, v.height, v.motion.clone()));
        }
        let secs = t0.elapsed().as_secs_f64();
        eprintln!(
            "frame {:>3}/{}: t = {time:.3} ({}x{}, {secs:.1}s, {:.1} samples per ray)",
            i + 1,
            path.len(),
            v.width,
            v.height,
            v.samples_per_ray()
        );
        frames.push(serde_json::json!({"frame": i, "time": time, "origin": camera.origin.to_array(), "render_s": secs, "samples_per_ray": v.samples_per_ray()}));
    }
    // One scale for the whole path, so frames compare.
    let peak = motions
        .iter()
        .flat_map(|(.., m)| m.iter().copied())
        .fold(0.0f32, f32::max);
    for (i, w, h, m) in &motions {
        let bytes: Vec<u8> = m.iter().map(|&v| unit_to_u8(v / peak.max(1e-12))).collect();
        let path = args.out.join(format!("motion_{i:03}.png"));
        image::GrayImage::from_raw(*w, *h, bytes)
            .context("image buffer size")?
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let manifest = serde_json::json!({"checkpoint": args.ckpt.display().to_string(), "scene": scene.name, "camera": args.camera.to_string(), "adapter": ctx.adapter_name(),
        "canonical": args.canonical, "motion_peak": if args.motion { Some(peak) } else { None }, "frames": frames});
    let p = args.out.join("frames.json");
    std::fs::write(&p, serde_json::to_string_pretty(&manifest)?)
        .with_context(|| format!("writing {}", p.display()))?;
    println!("{} frames -> {}", path.len(), args.out.display());
    Ok(())
}
