//! `ndvg-train inspect`: a summary of a scene, or the loader's error.

use std::path::PathBuf;

use anyhow::Result;
use ndvg_core::data::{load_scene, LoadOptions, SplitKind};

#[derive(clap::Args)]
pub struct InspectArgs {
    /// Scene folder: the D-NeRF format (transforms_{train,val,test}.json + images), or a
    /// Nerfies/HyperNeRF capture (dataset.json, metadata.json, scene.json, camera/, rgb/),
    /// told apart by their files.
    #[arg(long)]
    data: PathBuf,
    /// Integer area-downscale factor applied at load time (a capture's rgb/<N>x folder).
    #[arg(long, default_value_t = 2)]
    downscale: u32,
    /// Also measure on the GPU how many ray samples (at the coarse stage's spacing) the box
    /// and a silhouette-based occupancy mask remove, over this many random training rays.
    #[arg(long)]
    sample_stats: Option<u32>,
    /// With --sample-stats: a mask voxel is occupied when covered in at least this fraction of views.
    #[arg(long, default_value_t = 0.5)]
    mask_coverage: f32,
    /// Also measure the motion of a coarse checkpoint trained on this scene (what `auto`
    /// decides the effects from).
    #[arg(long)]
    ckpt: Option<PathBuf>,
}

pub fn run(args: &InspectArgs, gpu: &ndvg_core::gpu::GpuOptions) -> Result<()> {
    if ndvg_core::data::nerfies::is_nerfies_capture(&args.data) {
        return inspect_capture(args);
    }
    let scene = load_scene(
        &args.data,
        &LoadOptions {
            downscale: args.downscale,
        },
    )?;
    let (sw, sh) = scene.source_size;
    println!("format       {}", scene.format.describe());
    println!("scene        {} ({})", scene.name, scene.root.display());
    println!(
        "image size   {}x{} (files {sw}x{sh}, downscale {})",
        scene.width, scene.height, scene.downscale
    );
    for note in &scene.notes {
        println!("note         {note}");
    }
    print_lenses(&scene)?;
    let fov = scene.train.camera_angle_x;
    println!(
        "field of view {:.2} deg horizontal (camera_angle_x {fov:.4}), focal {:.2} px",
        fov.to_degrees(),
        scene.train.frames[0].camera.focal
    );
    println!("near / far   {} / {}", scene.near, scene.far);
    println!("split   frames  distinct times  time range");
    for kind in SplitKind::ALL {
        let split = scene.split(kind);
        let times = split.distinct_times();
        let (lo, hi) = (
            times.first().copied().unwrap_or(0.0),
            times.last().copied().unwrap_or(0.0),
        );
        println!(
            "{:<7} {:>6}  {:>14}  {lo:.4} .. {hi:.4}",
            kind.name(),
            split.frames.len(),
            times.len()
        );
    }
    let b = scene.frustum_box();
    let e = b.extent();
    println!("camera-frustum box  [{:.3}, {:.3}, {:.3}] .. [{:.3}, {:.3}, {:.3}]  (extent {:.3} x {:.3} x {:.3})", b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z, e.x, e.y, e.z);
    // What `train` would decide for each `auto` effect, with the evidence.
    for d in ndvg_core::train::effects::EffectSettings::default().resolve(&scene) {
        println!("effect       {}", d.line());
    }
    // The silhouette measures behind the motion decisions, for scripts (docs/effects.md).
    if let Some(e) = ndvg_core::train::effects::silhouette_motion(&scene.train, &b) {
        println!("silhouettes  {}", serde_json::to_string(&e)?);
    }
    if let Some(n_rays) = args.sample_stats {
        sample_stats(&scene, n_rays, args.mask_coverage, gpu)?;
    }
    if let Some(path) = &args.ckpt {
        let ckpt = ndvg_core::checkpoint::Checkpoint::load(path)?;
        let ctx = ndvg_core::GpuContext::new(gpu.clone())?;
        let model = ndvg_core::render::TrainedModel::from_checkpoint(
            &ctx,
            &ckpt,
            Some((scene.near, scene.far)),
        )?;
        let evidence = ndvg_core::train::effects::measure_motion(
            &ctx,
            &model,
            scene.train.distinct_times().len(),
        )?;
        println!("motion       {}", evidence.describe());
        println!("{}", serde_json::to_string(&evidence)?);
        // The frames a coarse stage had trained on by the checkpoint's iteration.
        let config = ckpt
            .meta_json::<ndvg_core::train::TrainConfig>("config")
            .ok();
        let seen = match (&config, model.stage.as_str()) {
            (Some(c), "coarse") => ndvg_core::train::effects::seen_by_coarse_stage(
                &c.coarse,
                model.step,
                model.model.deformation.is_some(),
                scene.train.frames.len(),
            ),
            _ => None,
        };
        let view = ndvg_core::train::effects::measure_view_dependence(
            &ctx,
            &model.view(),
            &scene.train,
            seen,
        )?;
        match &view {
            Some(v) => println!("view         {}", serde_json::to_string(v)?),
            None => {
                println!("view         too few pairs of observations to measure view dependence")
            }
        }
        // What `train` decides from it after a coarse stage like this checkpoint's.
        if let Some(d) = ndvg_core::train::effects::EffectSettings::default()
            .decide_view_dependence(view.as_ref())
        {
            println!("effect       {}", d.line());
        }
    }
    Ok(())
}

/// Share of candidate samples kept by the box test alone and with a silhouette mask.
fn sample_stats(
    scene: &ndvg_core::data::Scene,
    n_rays: u32,
    coverage: f32,
    gpu: &ndvg_core::gpu::GpuOptions,
) -> Result<()> {
    use ndvg_core::kernels::rays::upload_cameras;
    use ndvg_core::kernels::{OccupancyMask, RaySampler, SampleBatch, SampleSettings};
    let ctx = ndvg_core::GpuContext::new(gpu.clone())?;
    let bounds = scene.frustum_box();
    // The coarse stage's deformation grid: 1,664,000 voxels over the box, samples every half voxel.
    let voxel = (bounds.volume() / 1_664_000.0).cbrt();
    let world = (bounds.extent() / voxel).floor();
    let steps = ((world + 1.0).length() / 0.5).floor() as u32 + 1;
    let cams = upload_cameras(&ctx, &scene.train.cameras())?;
    // Deterministic pseudo-random pixels over all training images.
    let pixels = scene.width * scene.height;
    let mut state = 0x9E3779B97F4A7C15u64;
    let requests: Vec<[u32; 2]> = (0..n_rays)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let v = (state >> 33) as u32;
            [
                v % scene.train.frames.len() as u32,
                (state >> 1) as u32 % pixels,
            ]
        })
        .collect();
    let settings = SampleSettings {
        bounds,
        near: scene.near,
        far: scene.far,
        step_dist: 0.5 * voxel,
        steps_per_ray: steps,
        jitter_seed: Some(1),
    };
    let sampler = RaySampler::new(&ctx)?;
    let mut batch = SampleBatch::new(&ctx, n_rays, steps)?;
    sampler.sample(&ctx, &mut batch, &cams, &requests, &settings, None)?;
    let box_kept = batch.kept_fraction();
    let res = [64u32; 3];
    let occ = scene.train.silhouette_occupancy(&bounds, res, coverage);
    let occupied = occ.iter().filter(|&&o| o).count() as f64 / occ.len() as f64;
    let mask = OccupancyMask::from_host(&ctx, res, bounds, &occ)?;
    sampler.sample(&ctx, &mut batch, &cams, &requests, &settings, Some(&mask))?;
    let mask_kept = batch.kept_fraction();
    println!(
        "sample stats  {n_rays} random training rays x {steps} candidate samples (spacing {:.4})",
        0.5 * voxel
    );
    println!(
        "  box test keeps          {:6.2}% of candidates",
        100.0 * box_kept
    );
    println!("  + silhouette mask keeps {:6.2}% (mask {res:?}: {:.1}% of voxels covered in >= {:.0}% of views)", 100.0 * mask_kept, 100.0 * occupied, 100.0 * coverage);
    println!(
        "  the filter removes      {:6.2}% of candidates before any MLP runs",
        100.0 * (1.0 - mask_kept)
    );
    Ok(())
}

/// A Nerfies/HyperNeRF capture: what the reader finds.
fn inspect_capture(args: &InspectArgs) -> Result<()> {
    let c = ndvg_core::data::nerfies::read_nerfies(&args.data, args.downscale)?;
    println!(
        "format       {}",
        ndvg_core::data::SceneFormat::Nerfies.describe()
    );
    println!("capture      {}", c.root.display());
    let split = if c.split_from_val_ids {
        "dataset.json's train_ids / val_ids"
    } else {
        "every 4th image trains, the one two after it tests (no val_ids)"
    };
    println!(
        "images       {} ({} train, {} test: {split})",
        c.frames.len(),
        c.train.len(),
        c.test.len()
    );
    let mut times: Vec<f64> = c.frames.iter().map(|f| f.time).collect();
    times.sort_by(f64::total_cmp);
    times.dedup();
    let cameras: std::collections::BTreeSet<u32> = c.frames.iter().map(|f| f.camera_id).collect();
    println!(
        "times        {} distinct, 0 .. 1 (time_id over the largest); {} camera id(s) {:?}",
        times.len(),
        cameras.len(),
        cameras
    );
    println!(
        "near / far   {} / {} (scene.json, in its scaled units)",
        c.near, c.far
    );
    for (cam, n) in c.intrinsics() {
        let [w, h] = cam.image_size;
        println!(
            "intrinsics   {n} image(s): {w}x{h} at rgb/{}x, focal {:.2} px (aspect {}), principal point ({:.2}, {:.2}), skew {}, lens {}",
            args.downscale,
            cam.focal_length,
            cam.pixel_aspect_ratio,
            cam.principal_point[0],
            cam.principal_point[1],
            cam.skew,
            serde_json::to_string(&cam.distortion)?
        );
    }
    let b = c.frustum_box();
    let e = b.extent();
    println!("camera-frustum box  [{:.3}, {:.3}, {:.3}] .. [{:.3}, {:.3}, {:.3}]  (extent {:.3} x {:.3} x {:.3})", b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z, e.x, e.y, e.z);
    match &c.points {
        None => println!(
            "points.npy   absent (the background-points loss, use_bg_points, has nothing to use)"
        ),
        Some(p) => {
            let inside = c
                .background_points
                .iter()
                .filter(|q| {
                    let q = glam::Vec3::new(q[0] as f32, q[1] as f32, q[2] as f32);
                    q.cmpge(b.min).all() && q.cmple(b.max).all()
                })
                .count();
            println!(
                "points.npy   {} background points ({inside} inside the camera-frustum box), {}",
                c.background_points.len(),
                p.display()
            );
        }
    }
    Ok(())
}

/// The distinct lenses of the training cameras (none for ideal pinholes), with how many
/// images each takes.
fn print_lenses(scene: &ndvg_core::data::Scene) -> Result<()> {
    let mut lenses: Vec<(ndvg_core::data::Camera, usize)> = Vec::new();
    for f in &scene.train.frames {
        let c = f.camera;
        match lenses
            .iter_mut()
            .find(|(l, _)| l.lens == c.lens && l.focal == c.focal)
        {
            Some(entry) => entry.1 += 1,
            None => lenses.push((c, 1)),
        }
    }
    for (c, n) in lenses.iter().filter(|(c, _)| c.lens.is_some()) {
        let Some(l) = c.lens else { continue };
        println!(
            "intrinsics   {n} training image(s): {}x{}, focal {:.2} px (aspect {}), principal point ({:.2}, {:.2}), skew {}, lens {}",
            c.width,
            c.height,
            c.focal,
            l.aspect,
            l.principal_point.x,
            l.principal_point.y,
            l.skew,
            serde_json::to_string(&l.distortion)?
        );
    }
    Ok(())
}
