//! Camera paths over a scene's training cameras, for rendering a real capture: the
//! cameras' own path through time, and a spiral about their mean view. Both work for any
//! layout (no assumption that the scene sits at the origin with +z up, as the orbit of the
//! D-NeRF scenes does).

use glam::{Mat3, Vec3};

use super::camera::Camera;

/// The point the cameras' optical axes pass nearest, in the least-squares sense; the mean
/// camera position where the axes are (nearly) parallel.
pub fn axes_focus(cameras: &[Camera]) -> Vec3 {
    // Sum over cameras of (I - a a^T) p = (I - a a^T) o, for axis a through origin o.
    let (mut m, mut rhs) = (Mat3::ZERO, Vec3::ZERO);
    for c in cameras {
        let a = -c.rotation.z_axis.normalize();
        let proj = Mat3::IDENTITY - Mat3::from_cols(a * a.x, a * a.y, a * a.z);
        m += proj;
        rhs += proj * c.origin;
    }
    if m.determinant().abs() > 1e-6 {
        m.inverse() * rhs
    } else {
        cameras.iter().map(|c| c.origin).sum::<Vec3>() / cameras.len().max(1) as f32
    }
}

/// `n` views along the training cameras in time order, each at its camera's own time and
/// through its own lens (evenly spaced over the cameras).
pub fn training_path(cameras: &[(Camera, f32)], n: u32) -> Vec<(Camera, f32)> {
    let mut sorted: Vec<(Camera, f32)> = cameras.to_vec();
    sorted.sort_by(|a, b| a.1.total_cmp(&b.1));
    if sorted.is_empty() {
        return Vec::new();
    }
    let last = sorted.len() - 1;
    (0..n.max(1))
        .map(|i| {
            sorted[if n <= 1 {
                0
            } else {
                (i as usize * last + (n as usize - 1) / 2) / (n as usize - 1)
            }]
        })
        .collect()
}

/// `n` views on a circle about the cameras' mean position, in the plane across their mean
/// view direction, each looking at [`axes_focus`], with time sweeping [0, 1]: ideal pinholes
/// of the first camera's size and focal length. The circle's radius is the cameras' spread
/// across the view (at least a twentieth of the distance to the focus).
pub fn spiral_path(cameras: &[Camera], n: u32) -> Vec<(Camera, f32)> {
    let Some(first) = cameras.first() else {
        return Vec::new();
    };
    let count = cameras.len() as f32;
    let centre = cameras.iter().map(|c| c.origin).sum::<Vec3>() / count;
    let focus = axes_focus(cameras);
    let forward = (focus - centre)
        .try_normalize()
        .unwrap_or(-first.rotation.z_axis);
    let up_mean = cameras.iter().map(|c| c.rotation.y_axis).sum::<Vec3>() / count;
    let right = forward
        .cross(up_mean)
        .try_normalize()
        .unwrap_or(first.rotation.x_axis);
    let up = right.cross(forward);
    let across = |p: Vec3| {
        let d = p - centre;
        (d - forward * d.dot(forward)).length()
    };
    let spread = (cameras
        .iter()
        .map(|c| across(c.origin).powi(2))
        .sum::<f32>()
        / count)
        .sqrt();
    let radius = spread.max(0.05 * centre.distance(focus));
    (0..n.max(1))
        .map(|i| {
            let a = std::f32::consts::TAU * i as f32 / n.max(1) as f32;
            let eye = centre + radius * (a.cos() * right + a.sin() * up);
            let time = if n <= 1 {
                0.0
            } else {
                i as f32 / (n - 1) as f32
            };
            (
                Camera::look_at(eye, focus, up, first.width, first.height, first.focal),
                time,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring() -> Vec<Camera> {
        (0..8)
            .map(|k| {
                let a = k as f32 * 0.4;
                Camera::look_at(
                    Vec3::new(3.0 * a.cos(), 3.0 * a.sin(), 1.0) + Vec3::new(1.0, 2.0, 0.0),
                    Vec3::new(1.0, 2.0, 0.0),
                    Vec3::Z,
                    16,
                    12,
                    20.0,
                )
            })
            .collect()
    }

    #[test]
    fn the_focus_is_where_the_axes_meet() {
        assert!(axes_focus(&ring()).distance(Vec3::new(1.0, 2.0, 0.0)) < 1e-4);
    }

    #[test]
    fn the_training_path_runs_through_time_on_the_cameras_themselves() {
        let cams: Vec<(Camera, f32)> = ring()
            .into_iter()
            .enumerate()
            .map(|(k, c)| (c, 1.0 - k as f32 / 7.0))
            .collect();
        let path = training_path(&cams, 3);
        assert_eq!(
            path.iter().map(|p| (p.1 * 7.0).round()).collect::<Vec<_>>(),
            vec![0.0, 4.0, 7.0]
        );
        assert_eq!(path[2].0, cams[0].0);
    }

    #[test]
    fn the_spiral_circles_the_mean_camera_looking_at_the_focus() {
        let path = spiral_path(&ring(), 6);
        assert_eq!(path.len(), 6);
        let focus = Vec3::new(1.0, 2.0, 0.0);
        for (c, _) in &path {
            // Looking at the focus: it projects to the image centre.
            let (u, v, _) = c.project(focus).expect("in front");
            assert!((u - 8.0).abs() < 1e-3 && (v - 6.0).abs() < 1e-3, "{u} {v}");
        }
        assert_eq!((path[0].1, path[5].1), (0.0, 1.0));
    }
}
