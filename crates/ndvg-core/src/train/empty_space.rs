//! Raw-density priors that keep known-empty space empty, as the reference does:
//! - coarse stage: density vertices closer to a training camera than the near plane (no ray
//!   ever samples there, so nothing would pull a floater back down);
//! - fine stage: density vertices in empty space of the canonical mask cache, set again after
//!   every progressive-scaling step. Samples there are dropped anyway; the prior matters for
//!   the trilinear neighbours of samples at the mask's edge.

use glam::Vec3;

use crate::data::Aabb;
use crate::train::fine_prep::OccupancyGrid;

/// Raw density of a voxel known to be empty: softplus(-100 + shift) underflows in f32, so
/// such a voxel gets no gradient and stays empty.
pub const EMPTY_DENSITY: f32 = -100.0;

pub use crate::shared::grid_vertex;

/// Sets to [`EMPTY_DENSITY`] every vertex of `density` (a grid of `res` over `bounds`) within
/// `near` of one of `origins` (the reference's maskout_near_cam_vox). Returns how many.
pub fn mask_near_cameras(
    density: &mut [f32],
    bounds: &Aabb,
    res: [u32; 3],
    origins: &[Vec3],
    near: f32,
) -> usize {
    let mut n = 0;
    for (i, d) in density.iter_mut().enumerate() {
        let p = grid_vertex(bounds, res, i);
        if origins.iter().any(|o| o.distance(p) <= near) {
            *d = EMPTY_DENSITY;
            n += 1;
        }
    }
    n
}

/// Sets to [`EMPTY_DENSITY`] every vertex of `density` (a grid of `res` over `bounds`) that
/// lies in empty space of `mask`, looked up as the shaders do. Returns how many.
pub fn mask_empty_space(
    density: &mut [f32],
    bounds: &Aabb,
    res: [u32; 3],
    mask: &OccupancyGrid,
) -> usize {
    let mut n = 0;
    for (i, d) in density.iter_mut().enumerate() {
        if !mask.occupied_at(grid_vertex(bounds, res, i)) {
            *d = EMPTY_DENSITY;
            n += 1;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> Aabb {
        Aabb {
            min: Vec3::splat(-1.0),
            max: Vec3::splat(1.0),
        }
    }

    #[test]
    fn vertices_span_the_box_corner_to_corner() {
        let b = unit_box();
        let res = [3, 4, 5];
        assert_eq!(grid_vertex(&b, res, 0), Vec3::splat(-1.0));
        assert_eq!(grid_vertex(&b, res, 3 * 4 * 5 - 1), Vec3::splat(1.0));
        // z is fastest: index 1 steps one vertex along z.
        assert_eq!(grid_vertex(&b, res, 1), Vec3::new(-1.0, -1.0, -0.5));
    }

    #[test]
    fn near_camera_vertices_are_emptied_and_others_kept() {
        let b = unit_box();
        let res = [5, 5, 5];
        let mut d = vec![0.5f32; 125];
        // A camera just outside the +x face: only the face's vertices within 0.6 of it go.
        let n = mask_near_cameras(&mut d, &b, res, &[Vec3::new(1.5, 0.0, 0.0)], 0.6);
        for (i, &v) in d.iter().enumerate() {
            let near = grid_vertex(&b, res, i).distance(Vec3::new(1.5, 0.0, 0.0)) <= 0.6;
            assert_eq!(v, if near { EMPTY_DENSITY } else { 0.5 }, "vertex {i}");
        }
        assert_eq!(n, 1, "only (1, 0, 0) is within 0.6");
    }

    #[test]
    fn empty_space_follows_the_mask_at_another_resolution() {
        let b = unit_box();
        // A 3^3 mask with only its centre voxel occupied: nearest lookup keeps |p| < 0.5 on
        // each axis. A 7^3 density grid has three such vertices per axis (no ties at 0.5).
        let mut occupied = vec![false; 27];
        occupied[13] = true;
        let mask = OccupancyGrid {
            res: [3, 3, 3],
            bounds: b,
            occupied,
        };
        let res = [7, 7, 7];
        let mut d = vec![0.0f32; 343];
        let n = mask_empty_space(&mut d, &b, res, &mask);
        for (i, &v) in d.iter().enumerate() {
            let p = grid_vertex(&b, res, i);
            let inside = p.abs().max_element() < 0.5;
            assert_eq!(
                v,
                if inside { 0.0 } else { EMPTY_DENSITY },
                "vertex {i} at {p}"
            );
        }
        assert_eq!(n, 343 - 27);
    }
}
