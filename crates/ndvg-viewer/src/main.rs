//! `ndvg-viewer [CKPT | RUN_DIR]`: opens a checkpoint (or a run folder's newest) in a window
//! whose device the renderer shares.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use eframe::egui_wgpu::{WgpuConfiguration, WgpuSetup, WgpuSetupCreateNew};
use ndvg_core::data::SplitKind;
use ndvg_core::gpu::GpuOptions;
use ndvg_core::GpuContext;
use ndvg_viewer::{OpenRequest, RenderWorker, Startup, ViewerApp};

#[derive(Parser)]
#[command(
    name = "ndvg-viewer",
    about = "Scrub a trained NDVG scene through time and look at it from anywhere"
)]
struct Args {
    /// A checkpoint (coarse.safetensors, fine.safetensors, ...) or a run folder.
    path: PathBuf,
    /// The scene folder (default: the one recorded in the checkpoint), for its cameras and images.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Start at this time, in [0, 1].
    #[arg(long)]
    time: Option<f32>,
    /// Start from a dataset camera: train:K, val:K or test:K.
    #[arg(long)]
    camera: Option<String>,
    /// Render the free camera at WxH (from --camera's pose when given; the dataset image
    /// then stays beside it only at that camera's own size).
    #[arg(long)]
    size: Option<String>,
    /// Draw one refined frame of the interface, save it to this PNG, and exit.
    #[arg(long)]
    screenshot: Option<PathBuf>,
}

fn parse_camera(s: &str) -> Result<(SplitKind, usize)> {
    let (split, k) = s
        .split_once(':')
        .with_context(|| format!("--camera '{s}': expected train:K, val:K or test:K"))?;
    let kind: SplitKind = split
        .parse()
        .map_err(|e: String| anyhow!("--camera '{s}': {e}"))?;
    Ok((
        kind,
        k.parse()
            .with_context(|| format!("--camera '{s}': '{k}' is not a camera index"))?,
    ))
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("--size '{s}': expected WxH, e.g. 400x400"))?;
    let (w, h): (u32, u32) = (
        w.parse().with_context(|| format!("--size '{s}': width"))?,
        h.parse().with_context(|| format!("--size '{s}': height"))?,
    );
    if w == 0 || h == 0 || w > 8192 || h > 8192 {
        bail!("--size '{s}': each side must be 1 to 8192 pixels");
    }
    Ok((w, h))
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(
        env_logger::Env::default().default_filter_or("info,wgpu_core=warn,wgpu_hal=warn,naga=warn"),
    )
    .init();
    let args = Args::parse();
    if let Some(t) = args.time {
        if !(0.0..=1.0).contains(&t) {
            bail!("--time {t} is outside [0, 1]");
        }
    }
    let startup = Startup {
        time: args.time,
        camera: args.camera.as_deref().map(parse_camera).transpose()?,
        size: args.size.as_deref().map(parse_size).transpose()?,
        screenshot: args.screenshot.clone(),
    };
    if !args.path.exists() {
        bail!("{} does not exist", args.path.display());
    }
    // The window's device, with the features our kernels use where the adapter has them.
    let mut setup = WgpuSetupCreateNew::without_display_handle();
    setup.instance_descriptor.backends =
        wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    setup.device_descriptor = Arc::new(|adapter: &wgpu::Adapter| wgpu::DeviceDescriptor {
        label: Some("ndvg-viewer"),
        required_features: adapter.features() & GpuContext::WANTED_FEATURES,
        required_limits: adapter.limits(),
        ..Default::default()
    });
    let options = eframe::NativeOptions {
        viewport: eframe::egui::ViewportBuilder::default()
            .with_inner_size([1280.0, 820.0])
            .with_title("ndvg-viewer")
            .with_drag_and_drop(true),
        wgpu_options: WgpuConfiguration {
            wgpu_setup: WgpuSetup::CreateNew(setup),
            ..Default::default()
        },
        ..Default::default()
    };
    let open = OpenRequest {
        path: args.path.clone(),
        data: args.data.clone(),
    };
    let screenshot = args.screenshot.is_some();
    let outcome: Arc<std::sync::Mutex<Option<Result<PathBuf, String>>>> = Arc::default();
    let outcome_in_app = outcome.clone();
    eframe::run_native(
        "ndvg-viewer",
        options,
        Box::new(move |cc| {
            let rs = cc
                .wgpu_render_state
                .as_ref()
                .ok_or("eframe started without a wgpu device")?;
            let ctx = Arc::new(GpuContext::adopt(
                rs.device.clone(),
                rs.queue.clone(),
                rs.adapter.get_info(),
                &GpuOptions::default(),
            ));
            let egui_ctx = cc.egui_ctx.clone();
            let worker = RenderWorker::spawn(ctx, move || egui_ctx.request_repaint());
            Ok(Box::new(
                ViewerApp::new(worker, open, startup).with_outcome(outcome_in_app),
            ))
        }),
    )
    .map_err(|e| anyhow!("the window did not open: {e}"))?;
    if screenshot {
        match outcome.lock().ok().and_then(|mut o| o.take()) {
            Some(Ok(_)) => {}
            Some(Err(e)) => bail!("screenshot: {e}"),
            None => bail!("the window closed before a frame was captured"),
        }
    }
    Ok(())
}
