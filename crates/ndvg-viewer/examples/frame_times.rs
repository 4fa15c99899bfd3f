//! How long the viewer's frames take on this machine: opens a checkpoint on the viewer's
//! render thread and changes the time as a user dragging the slider would, printing the
//! preview's and the refined frame's seconds (the interface shows the same numbers).
//!
//! `cargo run --release -p ndvg-viewer --example frame_times -- CKPT [CHANGES] [SIZE]`

use std::sync::Arc;
use std::time::{Duration, Instant};

use ndvg_core::gpu::GpuOptions;
use ndvg_core::GpuContext;
use ndvg_viewer::{OpenRequest, RenderWorker, ViewerState, WorkerEvent};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or_else(|| anyhow::anyhow!("usage: frame_times CKPT [CHANGES] [WxH]"))?;
    let changes: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(8);
    let size: Option<(u32, u32)> = args
        .next()
        .map(|s| -> anyhow::Result<(u32, u32)> {
            let (w, h) = s
                .split_once('x')
                .ok_or_else(|| anyhow::anyhow!("size is WxH"))?;
            Ok((w.parse()?, h.parse()?))
        })
        .transpose()?;
    let ctx = Arc::new(GpuContext::new(GpuOptions::default())?);
    let worker = RenderWorker::spawn(ctx.clone(), || {});
    let t0 = Instant::now();
    worker.open(OpenRequest {
        path: path.into(),
        data: None,
    });
    let info = match worker.next_event(Duration::from_secs(600)) {
        Some(WorkerEvent::Opened(info)) => *info,
        Some(WorkerEvent::Error(e)) => anyhow::bail!(e),
        _ => anyhow::bail!("the render thread did not answer"),
    };
    println!(
        "opened in {:.1} s (time masks {:.1} s) on {}",
        t0.elapsed().as_secs_f64(),
        info.time_masks_s,
        ctx.adapter_name()
    );
    let (camera, _) = info.initial_camera();
    let mut state = ViewerState::new(&camera, info.training_times());
    if let Some(s) = size {
        state.size = s;
    }
    let (mut previews, mut refined) = (Vec::new(), Vec::new());
    for k in 0..=changes {
        state.set_time(k as f32 / changes.max(1) as f32);
        let asked = Instant::now();
        worker.render(state.request(false));
        loop {
            match worker.next_event(Duration::from_secs(600)) {
                Some(WorkerEvent::Frame(f)) => {
                    let since = asked.elapsed().as_secs_f64();
                    if f.preview {
                        println!(
                            "t = {:.3}: preview {}x{} after {:.0} ms",
                            state.time,
                            f.view.width,
                            f.view.height,
                            1e3 * since
                        );
                        previews.push(since);
                    } else {
                        println!(
                            "t = {:.3}: refined {}x{} after {:.0} ms ({:.1} samples per ray)",
                            state.time,
                            f.view.width,
                            f.view.height,
                            1e3 * since,
                            f.view.samples_per_ray()
                        );
                        refined.push(since);
                        break;
                    }
                }
                Some(WorkerEvent::Error(e)) => anyhow::bail!(e),
                _ => anyhow::bail!("no frame"),
            }
        }
    }
    // The first change pays for building the pipelines; the rest is what a user waits.
    let mean = |v: &[f64]| 1e3 * v.iter().skip(1).sum::<f64>() / (v.len().max(2) - 1) as f64;
    let max = |v: &[f64]| 1e3 * v.iter().skip(1).copied().fold(0.0, f64::max);
    println!("after the first change: preview mean {:.0} ms (worst {:.0}), refined mean {:.0} ms (worst {:.0})", mean(&previews), max(&previews), mean(&refined), max(&refined));
    Ok(())
}
