//! `ndvg-train export`: the scene at one moment as a coloured mesh (PLY, marching cubes on
//! the alpha field) and its raw density volume (NumPy `.npy` with a JSON description).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use ndvg_core::checkpoint::Checkpoint;
use ndvg_core::data::{load_scene, LoadOptions};
use ndvg_core::export::{scene_at_time, sidecar, ExportSettings};
use ndvg_core::render::TrainedModel;
use ndvg_core::GpuContext;

#[derive(clap::Args)]
pub struct ExportArgs {
    /// A checkpoint written by `ndvg-train train`.
    #[arg(long)]
    ckpt: PathBuf,
    /// The scene folder, for checkpoints older than format 2 (which do not record the
    /// scene's near and far planes).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Time in [0, 1].
    #[arg(long, default_value_t = 0.0)]
    time: f32,
    /// The mesh (binary PLY with normals and colours).
    #[arg(long)]
    out: PathBuf,
    /// The density volume (default: the mesh's path with `.density.npy`).
    #[arg(long)]
    volume: Option<PathBuf>,
    /// A picture of the mesh (default: the mesh's path with `.png`; `none` for no picture).
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Grid vertices along the box's longest side (the others at the same spacing).
    #[arg(long, default_value_t = ExportSettings::default().resolution)]
    resolution: u32,
    /// The surface lies where one rendering interval's alpha equals this.
    #[arg(long, default_value_t = ExportSettings::default().level)]
    level: f32,
}

pub fn run(args: &ExportArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    if args.out.extension().and_then(|e| e.to_str()) != Some("ply") {
        bail!(
            "--out {}: the mesh is written as PLY; give a path ending in .ply",
            args.out.display()
        );
    }
    let volume = args
        .volume
        .clone()
        .unwrap_or_else(|| args.out.with_extension("density.npy"));
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let ckpt = Checkpoint::load(&args.ckpt)?;
    let ctx = GpuContext::new(gpu.clone())?;
    let planes = match &args.data {
        Some(dir) => {
            let cfg: ndvg_core::train::TrainConfig = ckpt.meta_json("config")?;
            let scene = load_scene(
                dir,
                &LoadOptions {
                    downscale: cfg.downscale,
                },
            )?;
            Some((scene.near, scene.far))
        }
        None => None,
    };
    let model = TrainedModel::from_checkpoint(&ctx, &ckpt, planes).with_context(|| {
        if args.data.is_none() {
            "pass the scene folder with --data"
        } else {
            "loading the model"
        }
    })?;
    let settings = ExportSettings {
        time: args.time,
        resolution: args.resolution,
        level: args.level,
    };
    let t0 = Instant::now();
    eprintln!("sampling {} ({} stage, iteration {}) at t = {} on a grid of {} vertices along its longest side", args.ckpt.display(), model.stage, model.step, args.time, args.resolution);
    let scene = scene_at_time(&ctx, &model, &settings)?;
    scene.write_ply(&args.out)?;
    scene.write_volume(&volume)?;
    println!(
        "{} vertices, {} triangles -> {}; density volume {:?} -> {} (+ {}) in {:.1}s",
        scene.mesh.positions.len(),
        scene.mesh.triangles.len(),
        args.out.display(),
        scene.res,
        volume.display(),
        sidecar(&volume).display(),
        t0.elapsed().as_secs_f64()
    );
    let preview = args
        .preview
        .clone()
        .unwrap_or_else(|| args.out.with_extension("png"));
    if preview.as_os_str() != "none" {
        let size = (640, 480);
        let from = glam::Vec3::new(1.0, -1.2, 0.8);
        let rgb = ndvg_core::export::preview::draw_mesh(
            &scene.mesh,
            &scene.colors,
            &scene.bounds,
            from,
            size,
            [1.0; 3],
        );
        let img = image::RgbImage::from_raw(size.0, size.1, rgb).context("preview image size")?;
        img.save(&preview)
            .with_context(|| format!("writing {}", preview.display()))?;
        eprintln!("preview -> {}", preview.display());
    }
    if scene.mesh.triangles.is_empty() {
        eprintln!(
            "warning: no surface at alpha {}: try a lower --level",
            args.level
        );
    }
    Ok(())
}
