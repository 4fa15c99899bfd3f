//! Per-camera colour gains (`add_cam`): a capture's cameras see the scene with their own
//! exposure and white balance, so camera c's pixels are matched by the render times a gain
//! per colour channel, g_c, while the model learns one appearance for all of them.
//!
//! Training compares the render with the pixel divided by its camera's gain; the gains are
//! refitted from rays the steps read back anyway: per camera and channel, the least-squares
//! gain of the pixels against the render, sum(render x pixel) / sum(render^2), over sums
//! that decay by [`CameraGains::DECAY`] at each refit, clamped to [1/4, 4] and normalised
//! to a geometric mean of 1 across the cameras (the model's colour and the gains could
//! otherwise trade a common factor).

use serde::{Deserialize, Serialize};

/// The gains of the cameras that took a scene's training images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraGains {
    /// Camera ids, ascending.
    pub ids: Vec<u32>,
    /// Per camera, its (r, g, b) gain.
    pub gains: Vec<[f32; 3]>,
    /// Per camera and channel, the decayed sums of render x pixel and render^2.
    #[serde(skip)]
    cross: Vec<[f64; 3]>,
    #[serde(skip)]
    square: Vec<[f64; 3]>,
}

impl CameraGains {
    /// The share of the sums a refit keeps for the next.
    pub const DECAY: f64 = 0.5;
    /// The gains stay within [1 / LIMIT, LIMIT].
    pub const LIMIT: f32 = 4.0;

    /// Unit gains for the cameras `ids` (in any order, repeated); `None` for fewer than two
    /// distinct cameras, where a gain would only trade with the model's colour.
    pub fn for_cameras(ids: impl IntoIterator<Item = u32>) -> Option<Self> {
        let mut ids: Vec<u32> = ids.into_iter().collect();
        ids.sort_unstable();
        ids.dedup();
        (ids.len() >= 2).then(|| Self {
            gains: vec![[1.0; 3]; ids.len()],
            cross: vec![[0.0; 3]; ids.len()],
            square: vec![[0.0; 3]; ids.len()],
            ids,
        })
    }

    /// Camera `id`'s gain; `None` for a camera no training image came from.
    pub fn gain(&self, id: u32) -> Option<[f32; 3]> {
        self.ids.binary_search(&id).ok().map(|i| self.gains[i])
    }

    /// Adds one ray of camera `id`: the model's render and the camera's pixel.
    pub fn observe(&mut self, id: u32, render: [f32; 3], pixel: [f32; 3]) {
        let Ok(i) = self.ids.binary_search(&id) else {
            return;
        };
        if self.cross.len() != self.ids.len() {
            // Read from a checkpoint: the sums start again.
            self.cross = vec![[0.0; 3]; self.ids.len()];
            self.square = vec![[0.0; 3]; self.ids.len()];
        }
        for c in 0..3 {
            self.cross[i][c] += render[c] as f64 * pixel[c] as f64;
            self.square[i][c] += render[c] as f64 * render[c] as f64;
        }
    }

    /// Refits every camera's gain from the rays observed so far (a camera or channel with no
    /// rendered light keeps its gain), then decays the sums.
    pub fn refit(&mut self) {
        if self.cross.len() != self.ids.len() {
            return;
        }
        let limit = Self::LIMIT as f64;
        for c in 0..3 {
            let mut fitted: Vec<f64> = (0..self.ids.len())
                .map(|i| {
                    let (xy, xx) = (self.cross[i][c], self.square[i][c]);
                    if xx > 1e-9 && xy.is_finite() {
                        (xy / xx).clamp(1.0 / limit, limit)
                    } else {
                        self.gains[i][c] as f64
                    }
                })
                .collect();
            let log_mean = fitted.iter().map(|g| g.ln()).sum::<f64>() / fitted.len() as f64;
            for (i, g) in fitted.iter_mut().enumerate() {
                self.gains[i][c] = (*g / log_mean.exp()).clamp(1.0 / limit, limit) as f32;
            }
        }
        for s in self.cross.iter_mut().chain(self.square.iter_mut()) {
            s.iter_mut().for_each(|v| *v *= Self::DECAY);
        }
    }

    /// `rgb` (an image of camera `id`, [pixels][3]) as that camera sees it: times its gain;
    /// unchanged for a camera no training image came from.
    pub fn apply(&self, id: u32, rgb: &mut [f32]) {
        if let Some(g) = self.gain(id) {
            for px in rgb.chunks_exact_mut(3) {
                for c in 0..3 {
                    px[c] = (px[c] * g[c]).clamp(0.0, 1.0);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_camera_has_no_gains() {
        assert!(CameraGains::for_cameras([3, 3, 3]).is_none());
        let g = CameraGains::for_cameras([2, 0, 2]).expect("two cameras");
        assert_eq!(
            (g.ids.clone(), g.gain(2), g.gain(1)),
            (vec![0, 2], Some([1.0; 3]), None)
        );
    }

    #[test]
    fn refits_find_the_cameras_exposure_ratio_at_geometric_mean_one() {
        // Camera 1 sees everything at 0.8 (red 0.6) of camera 0.
        let mut g = CameraGains::for_cameras([0, 1]).expect("two cameras");
        for k in 0..50 {
            let x = 0.1 + 0.015 * k as f32;
            let render = [x, 0.9 * x, 0.5 * x];
            g.observe(0, render, render);
            g.observe(1, render, [0.6 * x, 0.8 * 0.9 * x, 0.8 * 0.5 * x]);
        }
        g.refit();
        let (a, b) = (g.gain(0).unwrap(), g.gain(1).unwrap());
        for (c, ratio) in [0.6f32, 0.8, 0.8].into_iter().enumerate() {
            assert!(
                (b[c] / a[c] - ratio).abs() < 1e-5,
                "channel {c}: {a:?} {b:?}"
            );
            assert!(
                (a[c] * b[c] - 1.0).abs() < 1e-5,
                "geometric mean 1: {a:?} {b:?}"
            );
        }
        // A camera whose render is black keeps its gain; the sums decay.
        let mut dark = CameraGains::for_cameras([0, 1]).expect("two cameras");
        dark.observe(0, [0.0; 3], [0.5; 3]);
        dark.refit();
        assert_eq!(dark.gains, vec![[1.0; 3]; 2]);
    }

    #[test]
    fn a_gained_image_is_clamped_and_an_untrained_camera_left_alone() {
        let mut g = CameraGains::for_cameras([0, 1]).expect("two cameras");
        g.gains = vec![[2.0, 1.0, 0.5], [0.5, 1.0, 2.0]];
        let mut rgb = vec![0.6, 0.5, 0.4];
        g.apply(0, &mut rgb);
        assert_eq!(rgb, vec![1.0, 0.5, 0.2]);
        g.apply(7, &mut rgb);
        assert_eq!(rgb, vec![1.0, 0.5, 0.2]);
    }
}
