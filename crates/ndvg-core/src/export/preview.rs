//! A look at an exported mesh without a mesh viewer: a small CPU rasteriser (z-buffer,
//! vertex colours, a headlight) that draws it from a camera looking at its box.

use glam::{Mat4, Vec3, Vec4Swizzles};

use super::Mesh;
use crate::data::Aabb;

/// An RGB image of `mesh` (colours per vertex in [0, 1]) on `background`, seen from the
/// direction `from` (towards the box's centre; z is up), the box filling the view.
pub fn draw_mesh(
    mesh: &Mesh,
    colors: &[[f32; 3]],
    bounds: &Aabb,
    from: Vec3,
    size: (u32, u32),
    background: [f32; 3],
) -> Vec<u8> {
    let (w, h) = (size.0.max(1) as usize, size.1.max(1) as usize);
    let centre = (bounds.min + bounds.max) / 2.0;
    let radius = bounds.extent().length() / 2.0;
    let fov = 40f32.to_radians();
    let distance = radius / (fov / 2.0).sin();
    let eye = centre + from.normalize_or(Vec3::X) * distance;
    let up = if from.normalize_or(Vec3::X).cross(Vec3::Z).length() < 1e-3 {
        Vec3::Y
    } else {
        Vec3::Z
    };
    let view = Mat4::look_at_rh(eye, centre, up);
    let proj = Mat4::perspective_rh(
        fov,
        w as f32 / h as f32,
        (distance - radius).max(1e-3),
        distance + radius,
    );
    let clip = proj * view;
    // Pixel coordinates and depth of each vertex (None behind the eye).
    let screen: Vec<Option<Vec3>> = mesh
        .positions
        .iter()
        .map(|p| {
            let c = clip * p.extend(1.0);
            (c.w > 1e-6).then(|| {
                let n = c.xyz() / c.w;
                Vec3::new(
                    (n.x + 1.0) / 2.0 * w as f32,
                    (1.0 - n.y) / 2.0 * h as f32,
                    n.z,
                )
            })
        })
        .collect();
    let mut depth = vec![f32::INFINITY; w * h];
    let mut rgb: Vec<f32> = (0..w * h).flat_map(|_| background).collect();
    for t in &mesh.triangles {
        let [Some(a), Some(b), Some(c)] = t.map(|i| screen[i as usize]) else {
            continue;
        };
        let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        if area.abs() < 1e-12 {
            continue;
        }
        // A headlight: brightness from the face's normal against the view direction.
        let [pa, pb, pc] = t.map(|i| mesh.positions[i as usize]);
        let normal = (pb - pa).cross(pc - pa).normalize_or_zero();
        let shade = 0.35
            + 0.65
                * normal
                    .dot((eye - (pa + pb + pc) / 3.0).normalize_or_zero())
                    .abs();
        let (x0, x1) = (
            a.x.min(b.x).min(c.x).floor().max(0.0) as usize,
            (a.x.max(b.x).max(c.x).ceil() as usize).min(w),
        );
        let (y0, y1) = (
            a.y.min(b.y).min(c.y).floor().max(0.0) as usize,
            (a.y.max(b.y).max(c.y).ceil() as usize).min(h),
        );
        for y in y0..y1 {
            for x in x0..x1 {
                let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                let wa = ((b.x - px) * (c.y - py) - (b.y - py) * (c.x - px)) / area;
                let wb = ((c.x - px) * (a.y - py) - (c.y - py) * (a.x - px)) / area;
                let wc = 1.0 - wa - wb;
                if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                    continue;
                }
                let z = wa * a.z + wb * b.z + wc * c.z;
                let k = y * w + x;
                if z < depth[k] {
                    depth[k] = z;
                    let [ca, cb, cc] =
                        t.map(|i| colors.get(i as usize).copied().unwrap_or([0.8; 3]));
                    for ch in 0..3 {
                        rgb[3 * k + ch] = (wa * ca[ch] + wb * cb[ch] + wc * cc[ch]) * shade;
                    }
                }
            }
        }
    }
    rgb.into_iter()
        .map(crate::render::images::unit_to_u8)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_square_facing_the_camera_covers_the_middle() {
        let mesh = Mesh {
            positions: vec![
                Vec3::new(-1.0, -1.0, 0.0),
                Vec3::new(1.0, -1.0, 0.0),
                Vec3::new(1.0, 1.0, 0.0),
                Vec3::new(-1.0, 1.0, 0.0),
            ],
            normals: vec![Vec3::Z; 4],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        };
        let bounds = Aabb {
            min: Vec3::splat(-1.0),
            max: Vec3::splat(1.0),
        };
        let img = draw_mesh(
            &mesh,
            &[[1.0, 0.0, 0.0]; 4],
            &bounds,
            Vec3::Z,
            (32, 32),
            [0.0, 0.0, 1.0],
        );
        let px = |x: usize, y: usize| &img[3 * (y * 32 + x)..3 * (y * 32 + x) + 3];
        // Lit head-on (the headlight's angle is taken at each triangle's centre).
        let centre = px(16, 16);
        assert!(
            centre[0] >= 245 && centre[1] == 0 && centre[2] == 0,
            "the square, lit head-on: {centre:?}"
        );
        assert_eq!(px(0, 0), &[0, 0, 255], "the background in the corner");
    }
}
