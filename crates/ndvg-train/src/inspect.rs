//! `ndvg-train inspect`: a summary of a scene, or the loader's error.

use std::path::PathBuf;

use anyhow::Result;
use ndvg_core::data::{load_dnerf, LoadOptions, SplitKind};

#[derive(clap::Args)]
pub struct InspectArgs {
    /// Scene folder in the D-NeRF format (transforms_{train,val,test}.json + images).
    #[arg(long)]
    data: PathBuf,
    /// Integer area-downscale factor applied at load time.
    #[arg(long, default_value_t = 2)]
    downscale: u32,
}

pub fn run(args: &InspectArgs) -> Result<()> {
    let scene = load_dnerf(&args.data, &LoadOptions { downscale: args.downscale })?;
    let (sw, sh) = scene.source_size;
    println!("scene        {} ({})", scene.name, scene.root.display());
    println!("image size   {}x{} (files {sw}x{sh}, downscale {})", scene.width, scene.height, scene.downscale);
    let fov = scene.train.camera_angle_x;
    println!("field of view {:.2} deg horizontal (camera_angle_x {fov:.4}), focal {:.2} px", fov.to_degrees(), scene.train.frames[0].camera.focal);
    println!("near / far   {} / {}", scene.near, scene.far);
    println!("split   frames  distinct times  time range");
    for kind in SplitKind::ALL {
        let split = scene.split(kind);
        let times = split.distinct_times();
        let (lo, hi) = (times.first().copied().unwrap_or(0.0), times.last().copied().unwrap_or(0.0));
        println!("{:<7} {:>6}  {:>14}  {lo:.4} .. {hi:.4}", kind.name(), split.frames.len(), times.len());
    }
    let b = scene.frustum_box();
    let e = b.extent();
    println!(
        "camera-frustum box  [{:.3}, {:.3}, {:.3}] .. [{:.3}, {:.3}, {:.3}]  (extent {:.3} x {:.3} x {:.3})",
        b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z, e.x, e.y, e.z
    );
    Ok(())
}
