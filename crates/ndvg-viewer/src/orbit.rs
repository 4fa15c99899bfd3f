//! The viewer's free camera: it circles a target point with +Z up (the D-NeRF scenes' up
//! axis), and can start from any dataset camera.

use glam::Vec3;
use ndvg_core::data::Camera;

/// Elevation stays this far from the poles, where the up vector would be undefined.
const MAX_PITCH: f32 = 89.0 * std::f32::consts::PI / 180.0;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrbitCamera {
    pub target: Vec3,
    pub distance: f32,
    /// Angle around +Z from +X, radians.
    pub yaw: f32,
    /// Elevation above the target's XY plane, radians (within +-89 degrees).
    pub pitch: f32,
    /// Vertical field of view, radians.
    pub fov_y: f32,
}

impl OrbitCamera {
    /// The orbit through `camera`'s position around `target`, with its field of view.
    pub fn from_camera(camera: &Camera, target: Vec3) -> Self {
        let offset = camera.origin - target;
        let distance = offset.length().max(1e-3);
        Self {
            target,
            distance,
            yaw: offset.y.atan2(offset.x),
            pitch: (offset.z / distance)
                .clamp(-1.0, 1.0)
                .asin()
                .clamp(-MAX_PITCH, MAX_PITCH),
            fov_y: 2.0 * (0.5 * camera.height as f32 / camera.focal).atan(),
        }
    }

    pub fn eye(&self) -> Vec3 {
        let (sp, cp) = self.pitch.sin_cos();
        let (sy, cy) = self.yaw.sin_cos();
        self.target + self.distance * Vec3::new(cp * cy, cp * sy, sp)
    }

    /// The pinhole camera of this orbit at a resolution.
    pub fn camera(&self, width: u32, height: u32) -> Camera {
        let focal = 0.5 * height as f32 / (0.5 * self.fov_y).tan();
        Camera::look_at(self.eye(), self.target, Vec3::Z, width, height, focal)
    }

    /// Turns around the target by angles in radians.
    pub fn orbit(&mut self, d_yaw: f32, d_pitch: f32) {
        self.yaw = (self.yaw + d_yaw).rem_euclid(std::f32::consts::TAU);
        self.pitch = (self.pitch + d_pitch).clamp(-MAX_PITCH, MAX_PITCH);
    }

    /// Moves the target (and the camera with it) across the view, by fractions of the
    /// view's height at the target's distance (right and up positive).
    pub fn pan(&mut self, right: f32, up: f32) {
        let cam = self.camera(1, 1);
        let extent = 2.0 * self.distance * (0.5 * self.fov_y).tan();
        self.target += extent * (right * cam.rotation.x_axis + up * cam.rotation.y_axis);
    }

    /// Moves towards the target (factor < 1) or away from it.
    pub fn zoom(&mut self, factor: f32) {
        self.distance = (self.distance * factor).clamp(1e-2, 1e3);
    }
}

/// `camera` with its resolution scaled by `s` (at least one pixel) and the same field of view.
pub fn scaled(camera: &Camera, s: f32) -> Camera {
    let width = ((camera.width as f32 * s).round() as u32).max(1);
    let height = ((camera.height as f32 * s).round() as u32).max(1);
    camera.with_size(width, height, height as f32 / camera.height as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_orbit_from_a_camera_that_looks_at_its_target_gives_that_camera_back() {
        let c = Camera::look_at(Vec3::new(2.0, -3.0, 1.5), Vec3::ZERO, Vec3::Z, 80, 60, 70.0);
        let o = OrbitCamera::from_camera(&c, Vec3::ZERO);
        let back = o.camera(80, 60);
        assert!(
            (back.origin - c.origin).length() < 1e-5,
            "{:?} vs {:?}",
            back.origin,
            c.origin
        );
        assert!((back.focal - c.focal).abs() < 1e-3);
        assert!(back.rotation.abs_diff_eq(c.rotation, 1e-5));
    }

    #[test]
    fn orbiting_keeps_the_distance_and_stops_short_of_the_poles() {
        let mut o = OrbitCamera {
            target: Vec3::new(0.1, 0.2, 0.3),
            distance: 4.0,
            yaw: 0.0,
            pitch: 0.0,
            fov_y: 0.7,
        };
        o.orbit(1.0, 10.0);
        assert!(((o.eye() - o.target).length() - 4.0).abs() < 1e-5);
        assert!(o.pitch <= MAX_PITCH);
        let cam = o.camera(10, 10);
        assert!(cam.rotation.x_axis.is_finite() && cam.rotation.y_axis.is_finite());
        let before = o.target;
        o.pan(0.5, 0.0);
        assert!(
            (o.target - before).length() > 0.0
                && ((o.eye() - o.target).length() - 4.0).abs() < 1e-4
        );
        o.zoom(0.5);
        assert!((o.distance - 2.0).abs() < 1e-6);
    }

    #[test]
    fn scaling_keeps_the_field_of_view() {
        let c = Camera::look_at(
            Vec3::new(0.0, -4.0, 0.0),
            Vec3::ZERO,
            Vec3::Z,
            100,
            80,
            120.0,
        );
        let s = scaled(&c, 0.25);
        assert_eq!((s.width, s.height), (25, 20));
        assert!((s.height as f32 / s.focal - c.height as f32 / c.focal).abs() < 1e-6);
    }
}
