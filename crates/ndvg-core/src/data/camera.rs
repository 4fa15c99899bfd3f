//! Cameras in the Blender/OpenGL convention (x right, y up, looking down -z): an ideal
//! pinhole at the image centre (D-NeRF's cameras), or a real camera's lens (principal point,
//! pixel aspect, skew, distortion) on top of it.

use glam::{Mat3, Vec2, Vec3};

use super::lens::Distortion;
pub use crate::shared::Aabb;

/// A camera of one image: camera-to-world rotation and centre, intrinsics at the loaded
/// (downscaled) resolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub rotation: Mat3,
    pub origin: Vec3,
    pub width: u32,
    pub height: u32,
    /// Horizontal focal length, pixels.
    pub focal: f32,
    /// `None`: an ideal pinhole with its principal point at the image centre.
    pub lens: Option<Lens>,
}

/// What a real camera adds to the ideal pinhole, in image pixels with y down (OpenCV's
/// convention, as capture files give it): pixel = (f x + skew y + cx, f aspect y + cy) for
/// the distorted point (x, y) of a ray at depth 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lens {
    /// (cx, cy), from the image's top-left corner.
    pub principal_point: Vec2,
    /// Vertical focal length over horizontal.
    pub aspect: f32,
    pub skew: f32,
    pub distortion: Distortion,
}

impl Lens {
    /// The lens of the same camera with every pixel length scaled by `s`.
    pub fn scaled(&self, s: f32) -> Self {
        Self {
            principal_point: self.principal_point * s,
            skew: self.skew * s,
            ..*self
        }
    }
}

impl Camera {
    /// Builds a camera from a 4x4 camera-to-world matrix (rows).
    pub fn from_c2w(m: &[[f32; 4]; 4], width: u32, height: u32, focal: f32) -> Self {
        // glam is column-major: column k holds m[0..3][k].
        let rotation = Mat3::from_cols(
            Vec3::new(m[0][0], m[1][0], m[2][0]),
            Vec3::new(m[0][1], m[1][1], m[2][1]),
            Vec3::new(m[0][2], m[1][2], m[2][2]),
        );
        Self {
            rotation,
            origin: Vec3::new(m[0][3], m[1][3], m[2][3]),
            width,
            height,
            focal,
            lens: None,
        }
    }

    /// A camera at `eye` looking at `target`, with `up` pointing up in the image.
    pub fn look_at(eye: Vec3, target: Vec3, up: Vec3, width: u32, height: u32, focal: f32) -> Self {
        let back = (eye - target).normalize();
        let right = up.cross(back).normalize();
        let true_up = back.cross(right);
        Self {
            rotation: Mat3::from_cols(right, true_up, back),
            origin: eye,
            width,
            height,
            focal,
            lens: None,
        }
    }

    /// An ideal pinhole: no lens beyond the focal length.
    pub fn is_pinhole(&self) -> bool {
        self.lens.is_none()
    }

    /// The same camera with `width` x `height` pixels and every length in pixels (focal
    /// length, principal point, skew) scaled by `scale`.
    pub fn with_size(&self, width: u32, height: u32, scale: f32) -> Self {
        Self {
            width,
            height,
            focal: self.focal * scale,
            lens: self.lens.map(|l| l.scaled(scale)),
            ..*self
        }
    }

    /// The camera-space direction (z = -1) of the ray through the centre of pixel (i, j)
    /// (column, row), through the lens: undistorted in f64 by Newton's method. `None` where
    /// the lens model has no ray for the pixel.
    pub fn camera_direction(&self, i: u32, j: u32) -> Option<Vec3> {
        self.direction_at(i as f64 + 0.5, j as f64 + 0.5)
    }

    /// [`Camera::camera_direction`] at any point (u, v) of the image, in pixels from its
    /// top-left corner.
    pub fn direction_at(&self, u: f64, v: f64) -> Option<Vec3> {
        let Some(lens) = &self.lens else {
            let f = self.focal as f64;
            return Some(Vec3::new(
                ((u - self.width as f64 * 0.5) / f) as f32,
                (-(v - self.height as f64 * 0.5) / f) as f32,
                -1.0,
            ));
        };
        let f = self.focal as f64;
        let y = (v - lens.principal_point.y as f64) / (f * lens.aspect as f64);
        let x = (u - lens.principal_point.x as f64 - lens.skew as f64 * y) / f;
        let (x, y) = lens.distortion.undistort(x, y)?;
        Some(Vec3::new(x as f32, -y as f32, -1.0))
    }

    /// Ray through the centre of pixel (i, j) (column, row): origin and unnormalised
    /// direction with camera-space z = -1; a zero direction where the lens has no ray.
    pub fn ray(&self, i: u32, j: u32) -> (Vec3, Vec3) {
        if self.lens.is_none() {
            let d_cam = Vec3::new(
                (i as f32 + 0.5 - self.width as f32 * 0.5) / self.focal,
                -(j as f32 + 0.5 - self.height as f32 * 0.5) / self.focal,
                -1.0,
            );
            return (self.origin, self.rotation * d_cam);
        }
        (
            self.origin,
            self.camera_direction(i, j)
                .map_or(Vec3::ZERO, |d| self.rotation * d),
        )
    }

    /// Where world point `p` lands in the image, in pixel coordinates (pixel (i, j) covers
    /// [i, i + 1) x [j, j + 1)) and its depth along the view, through the lens; `None`
    /// behind the camera.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32, f32)> {
        let q = self.rotation.transpose() * (p - self.origin);
        if q.z >= 0.0 {
            return None;
        }
        let depth = -q.z;
        let Some(lens) = &self.lens else {
            return Some((
                q.x / depth * self.focal + self.width as f32 * 0.5,
                -q.y / depth * self.focal + self.height as f32 * 0.5,
                depth,
            ));
        };
        let (x, y) = lens
            .distortion
            .distort((q.x / depth) as f64, (-q.y / depth) as f64);
        let f = self.focal as f64;
        let u = f * x + lens.skew as f64 * y + lens.principal_point.x as f64;
        let v = f * lens.aspect as f64 * y + lens.principal_point.y as f64;
        Some((u as f32, v as f32, depth))
    }
}

/// The box the cameras see between `near` and `far` (along unit view directions, as the
/// reference computes the coarse stage's box), over a grid of pixels of every camera that
/// always includes the image borders.
pub fn frustum_bounds(cameras: &[Camera], near: f32, far: f32) -> Aabb {
    let mut b = Aabb::empty();
    for cam in cameras {
        let step_i = (cam.width / 128).max(1);
        let step_j = (cam.height / 128).max(1);
        let cols = (0..cam.width)
            .step_by(step_i as usize)
            .chain(std::iter::once(cam.width - 1));
        let cols: Vec<u32> = cols.collect();
        let rows: Vec<u32> = (0..cam.height)
            .step_by(step_j as usize)
            .chain(std::iter::once(cam.height - 1))
            .collect();
        for &j in &rows {
            for &i in &cols {
                let (o, d) = cam.ray(i, j);
                let v = d.normalize();
                b.grow(o + v * near);
                b.grow(o + v * far);
            }
        }
    }
    b
}
