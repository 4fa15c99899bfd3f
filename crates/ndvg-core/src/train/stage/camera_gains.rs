//! A stage's per-camera gains (`add_cam`, [`CameraGains`]): the rays' targets divided by
//! their camera's gain, and the gains refitted from the logging steps' rendered rays.

use super::*;
use crate::model::CameraGains;

/// The key of a checkpoint's gains (JSON of [`CameraGains`]).
pub(super) const CAMERA_GAINS_KEY: &str = "camera_gains";

/// The gains a stage of `cfg` on `scene` starts with: `None` where `add_cam` is off, or
/// (with a line in `notices`) where the training images come from one camera.
pub(super) fn gains_for_stage(
    scene: &Scene,
    cfg: &StageConfig,
    notices: &mut Vec<String>,
) -> Option<CameraGains> {
    if !cfg.add_cam {
        return None;
    }
    let gains = CameraGains::for_cameras(scene.train.frames.iter().map(|f| f.camera_id));
    match &gains {
        Some(g) => log::info!(
            "per-camera gains (add_cam) for cameras {:?} of the training images",
            g.ids
        ),
        None => notices.push(
            "add_cam is on, but the training images come from one camera: no per-camera gains"
                .into(),
        ),
    }
    gains
}

impl Stage<'_> {
    /// Adds the rays of a step that ran in one batch to the gains' sums and refits them:
    /// `rendered` is the batch's ray output ([rays][RAY_OUT]), `rays` the step's draw (its
    /// targets already divided by the gains). Nothing before a tenth of the stage, while the
    /// render is far from the images.
    pub(super) fn refit_camera_gains(&mut self, rays: &RayDraw, rendered: &[f32]) {
        let warm = self.step >= self.cfg.iters / 10;
        let Some(gains) = self.camera_gains.as_mut().filter(|_| warm) else {
            return;
        };
        let frames = &self.scene.train.frames;
        for (r, request) in rays.requests.iter().enumerate() {
            let (Some(f), Some(out)) = (
                frames.get(request[0] as usize),
                rendered.get(r * RAY_OUT..r * RAY_OUT + 3),
            ) else {
                break;
            };
            let g = gains.gain(f.camera_id).unwrap_or([1.0; 3]);
            let t = &rays.target[r * RAY_TARGET..r * RAY_TARGET + 3];
            gains.observe(
                f.camera_id,
                [out[0], out[1], out[2]],
                [t[0] * g[0], t[1] * g[1], t[2] * g[2]],
            );
        }
        gains.refit();
    }
}
