//! Scoring a trained model on a split of its scene.

use super::*;

/// The views an evaluation scores: the first `limit` (all without one) of `scene`'s split
/// `kind`.
#[derive(Clone, Copy)]
pub struct EvalViews<'a> {
    pub scene: &'a Scene,
    pub kind: SplitKind,
    pub limit: Option<usize>,
}

/// Renders and scores `views`, emitting one [`TrainEvent::EvalView`] per view (its image
/// path names `out/eval/<split>/r_NNN.png`, for the consumer to write) and then
/// [`TrainEvent::Evaluated`]. Stops early when `control` asks.
pub fn evaluate_split(
    ctx: &GpuContext,
    renderer: &mut Renderer,
    model: &RenderModel,
    views: EvalViews<'_>,
    out: &Path,
    control: &Control,
    emit: &mut dyn FnMut(TrainEvent),
) -> Result<SplitMetrics> {
    let EvalViews { scene, kind, limit } = views;
    let split = scene.split(kind);
    let total = limit.unwrap_or(usize::MAX).min(split.frames.len());
    let dir = out.join("eval").join(kind.name());
    let (mut psnr, mut ssim, mut iou, mut seconds) = (Vec::new(), Vec::new(), Vec::new(), 0.0);
    for (i, f) in split.frames.iter().take(total).enumerate() {
        if control.stop_requested() {
            return Err(NdvgError::invalid(
                "evaluation",
                format!("stopped after {i} of {total} views"),
            ));
        }
        let scored = renderer.score_view(ctx, model, f)?;
        seconds += scored.render_s;
        psnr.push(scored.psnr);
        ssim.push(scored.ssim);
        iou.push(scored.silhouette_iou);
        emit(TrainEvent::EvalView {
            split: kind,
            index: i,
            total,
            time: f.time,
            image: dir.join(format!("r_{i:03}.png")),
            truth: f.image_path.clone(),
            psnr: scored.psnr,
            ssim: scored.ssim,
            silhouette_iou: scored.silhouette_iou,
            render_s: scored.render_s,
            view: Arc::new(scored.view),
        });
    }
    let n = psnr.len().max(1) as f64;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n;
    let scored_iou: Vec<f64> = iou.iter().flatten().copied().collect();
    let mean_silhouette_iou =
        (!scored_iou.is_empty()).then(|| scored_iou.iter().sum::<f64>() / scored_iou.len() as f64);
    let metrics = SplitMetrics {
        mean_psnr: mean(&psnr),
        mean_ssim: mean(&ssim),
        mean_silhouette_iou,
        seconds_per_view: seconds / n,
        psnr,
        ssim,
        silhouette_iou: iou,
    };
    emit(TrainEvent::Evaluated {
        split: kind,
        metrics: metrics.clone(),
    });
    Ok(metrics)
}
