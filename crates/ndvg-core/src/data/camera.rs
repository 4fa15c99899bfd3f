//! Pinhole cameras in the Blender/OpenGL convention (x right, y up, looking down -z).

use glam::{Mat3, Vec3};

/// A camera of one image: camera-to-world rotation and centre, intrinsics at the loaded
/// (downscaled) resolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub rotation: Mat3,
    pub origin: Vec3,
    pub width: u32,
    pub height: u32,
    pub focal: f32,
}

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: Vec3,
    pub max: Vec3,
}

impl Aabb {
    pub fn empty() -> Self {
        Self { min: Vec3::splat(f32::INFINITY), max: Vec3::splat(f32::NEG_INFINITY) }
    }
    pub fn grow(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }
    pub fn extent(&self) -> Vec3 {
        self.max - self.min
    }
    pub fn volume(&self) -> f32 {
        let e = self.extent();
        e.x * e.y * e.z
    }
    /// Scaled about its centre.
    pub fn scaled(&self, factor: f32) -> Self {
        let c = (self.min + self.max) * 0.5;
        let h = self.extent() * 0.5 * factor;
        Self { min: c - h, max: c + h }
    }
}

impl Camera {
    /// Builds a camera from a 4x4 camera-to-world matrix (rows).
    pub fn from_c2w(m: &[[f32; 4]; 4], width: u32, height: u32, focal: f32) -> Self {
        // glam is column-major: column k holds m[0..3][k].
        let rotation = Mat3::from_cols(Vec3::new(m[0][0], m[1][0], m[2][0]), Vec3::new(m[0][1], m[1][1], m[2][1]), Vec3::new(m[0][2], m[1][2], m[2][2]));
        Self { rotation, origin: Vec3::new(m[0][3], m[1][3], m[2][3]), width, height, focal }
    }

    /// A camera at `eye` looking at `target`, with `up` pointing up in the image.
    pub fn look_at(eye: Vec3, target: Vec3, up: Vec3, width: u32, height: u32, focal: f32) -> Self {
        let back = (eye - target).normalize();
        let right = up.cross(back).normalize();
        let true_up = back.cross(right);
        Self { rotation: Mat3::from_cols(right, true_up, back), origin: eye, width, height, focal }
    }

    /// Ray through the centre of pixel (i, j) (column, row): origin and unnormalised
    /// direction with camera-space z = -1.
    pub fn ray(&self, i: u32, j: u32) -> (Vec3, Vec3) {
        let d_cam = Vec3::new((i as f32 + 0.5 - self.width as f32 * 0.5) / self.focal, -(j as f32 + 0.5 - self.height as f32 * 0.5) / self.focal, -1.0);
        (self.origin, self.rotation * d_cam)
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
        let cols = (0..cam.width).step_by(step_i as usize).chain(std::iter::once(cam.width - 1));
        let cols: Vec<u32> = cols.collect();
        let rows: Vec<u32> = (0..cam.height).step_by(step_j as usize).chain(std::iter::once(cam.height - 1)).collect();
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
