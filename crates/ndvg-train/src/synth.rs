//! `ndvg-train synth`: a procedural scene, one kind per effect, in the D-NeRF format or as
//! a Nerfies/HyperNeRF capture.

use std::path::PathBuf;

use anyhow::Result;
use ndvg_core::data::synth::{write_scene, SynthFormat, SynthKind, SynthOptions};

#[derive(clap::Args)]
pub struct SynthArgs {
    /// Scene folder to write (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// What the scene shows.
    #[arg(long, value_enum, default_value_t = SynthKind::Moving)]
    pub kind: SynthKind,
    /// Width and height of the images.
    #[arg(long, default_value_t = SynthOptions::new(SynthKind::Moving).size)]
    pub size: u32,
    /// Training frames (val and test get a tenth and a fifth as many, at least 2).
    #[arg(long, default_value_t = SynthOptions::new(SynthKind::Moving).train)]
    pub frames: usize,
    #[arg(long, default_value_t = SynthOptions::new(SynthKind::Moving).seed)]
    pub seed: u64,
    /// How far the moving kinds move, against their own motion (0.5: half as far).
    #[arg(long, default_value_t = 1.0)]
    pub motion_scale: f32,
    /// The layout: `dnerf` (ideal pinholes, images with alpha), `hypernerf` (a capture: two
    /// cameras with their own distorted lenses, opaque images over a textured floor, times
    /// from frame order, the test frames as val_ids) or `nerfstudio` (the same capture as a
    /// transforms.json folder, one camera a fisheye).
    #[arg(long, value_enum, default_value_t = SynthFormat::Dnerf)]
    pub format: SynthFormat,
    /// A textured floor under the objects in the D-NeRF format too (the same scene as the
    /// capture format writes, for comparing the two).
    #[arg(long)]
    pub floor: bool,
    /// In the capture formats, the exposure of camera 1 against camera 0 (0.8: its images
    /// are 20% darker), as two phones see one scene.
    #[arg(long, default_value_t = 1.0)]
    pub camera_gain: f32,
}

impl SynthArgs {
    pub fn options(&self) -> SynthOptions {
        SynthOptions {
            kind: self.kind,
            size: self.size,
            train: self.frames,
            val: (self.frames / 10).max(2),
            test: (self.frames / 5).max(2),
            seed: self.seed,
            motion_scale: self.motion_scale,
            format: self.format,
            floor: self.floor,
            camera_gain: self.camera_gain,
        }
    }
}

pub fn run(args: &SynthArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let s = write_scene(&args.out, &args.options())?;
    let format = match args.format {
        SynthFormat::Dnerf => "D-NeRF",
        SynthFormat::Hypernerf => "Nerfies/HyperNeRF capture",
        SynthFormat::Nerfstudio => "nerfstudio folder",
    };
    println!(
        "{} scene ({format}): {} images of {}x{} -> {} in {:.1}s; it calls for {:?}",
        args.kind.name(),
        s.images,
        args.size,
        args.size,
        s.root.display(),
        t0.elapsed().as_secs_f64(),
        s.truth
    );
    Ok(())
}
