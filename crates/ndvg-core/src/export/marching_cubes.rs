//! Marching cubes: the triangle mesh of a scalar field's level set, sampled on the vertices
//! of a regular grid (z fastest, corners aligned with the box, like the model's grids).
//!
//! The case table is derived at first use from the cube's topology rather than typed in:
//! for each of the 256 inside/outside patterns of a cube's corners, every face with a sign
//! change gets one segment between its crossed edges (two where the face is ambiguous,
//! each cutting off one inside corner, so that both cubes sharing the face make the same
//! choice and the mesh stays closed); the segments form loops around the inside corners,
//! each loop is oriented so that its normal points from inside to outside, and fanned
//! into triangles. Vertices on an edge shared by neighbouring cubes are shared, so the
//! mesh of a closed level set is watertight and consistently oriented (tested below).

use std::collections::HashMap;
use std::sync::OnceLock;

use glam::Vec3;

/// A triangle mesh with per-vertex normals.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub positions: Vec<Vec3>,
    /// Unit normals, pointing from inside (value above the level) to outside.
    pub normals: Vec<Vec3>,
    /// Counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Surface area (sum of the triangles').
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| self.corner_cross(t).length() as f64 / 2.0)
            .sum()
    }

    /// Enclosed volume by the divergence theorem: positive for a closed mesh oriented outward.
    pub fn volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize].as_dvec3());
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    fn corner_cross(&self, t: &[u32; 3]) -> Vec3 {
        let [a, b, c] = t.map(|i| self.positions[i as usize]);
        (b - a).cross(c - a)
    }
}

/// The level set `value == level` of `values` (`res[0] * res[1] * res[2]` samples, z
/// fastest) on the grid whose corner vertices are `lo` and `hi`. Samples above the level are
/// inside. Grids under two vertices on an axis have no cubes and give an empty mesh.
pub fn marching_cubes(values: &[f32], res: [usize; 3], lo: Vec3, hi: Vec3, level: f32) -> Mesh {
    assert_eq!(
        values.len(),
        res.iter().product::<usize>(),
        "marching_cubes: values do not match the resolution"
    );
    let mut mesh = Mesh::default();
    if res.iter().any(|&r| r < 2) {
        return mesh;
    }
    let index = |x: usize, y: usize, z: usize| (x * res[1] + y) * res[2] + z;
    let step = (hi - lo)
        / Vec3::new(
            (res[0] - 1) as f32,
            (res[1] - 1) as f32,
            (res[2] - 1) as f32,
        );
    let at = |x: usize, y: usize, z: usize| lo + step * Vec3::new(x as f32, y as f32, z as f32);
    let table = case_table();
    // Vertex of each crossed grid edge: key (lower vertex index) * 3 + axis.
    let mut edge_vertex: HashMap<u64, u32> = HashMap::new();
    for x in 0..res[0] - 1 {
        for y in 0..res[1] - 1 {
            for z in 0..res[2] - 1 {
                let corner = |c: usize| (x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1));
                let mut case = 0usize;
                for c in 0..8 {
                    let (cx, cy, cz) = corner(c);
                    if values[index(cx, cy, cz)] > level {
                        case |= 1 << c;
                    }
                }
                for tri in &table[case] {
                    let mut ids = [0u32; 3];
                    for (k, &e) in tri.iter().enumerate() {
                        let (a, b) = EDGES[e as usize];
                        let ((ax, ay, az), (bx, by, bz)) = (corner(a), corner(b));
                        let axis = (a ^ b).trailing_zeros() as u64;
                        let key = index(ax, ay, az) as u64 * 3 + axis;
                        ids[k] = *edge_vertex.entry(key).or_insert_with(|| {
                            let (va, vb) = (values[index(ax, ay, az)], values[index(bx, by, bz)]);
                            // One end is above the level and one is not, so va != vb.
                            let t = ((level - va) / (vb - va)).clamp(0.0, 1.0);
                            mesh.positions.push(at(ax, ay, az).lerp(at(bx, by, bz), t));
                            (mesh.positions.len() - 1) as u32
                        });
                    }
                    mesh.triangles.push(ids);
                }
            }
        }
    }
    mesh.normals = vertex_normals(&mesh.positions, &mesh.triangles);
    mesh
}

/// Area-weighted mean of the adjacent faces' normals.
fn vertex_normals(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<Vec3> {
    let mut normals = vec![Vec3::ZERO; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let n = (b - a).cross(c - a);
        for &i in t {
            normals[i as usize] += n;
        }
    }
    normals.iter().map(|n| n.normalize_or_zero()).collect()
}

/// A cube's corner `c` sits at (c & 1, c >> 1 & 1, c >> 2 & 1); its 12 edges as corner pairs.
const EDGES: [(usize, usize); 12] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (1, 3),
    (4, 6),
    (5, 7),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

fn edge_of(a: usize, b: usize) -> usize {
    EDGES
        .iter()
        .position(|&(p, q)| (p, q) == (a, b) || (p, q) == (b, a))
        .expect("corners differ in one bit")
}

fn corner_position(c: usize) -> Vec3 {
    Vec3::new((c & 1) as f32, ((c >> 1) & 1) as f32, ((c >> 2) & 1) as f32)
}

/// Triangles (as edge triples) of each of the 256 corner patterns.
fn case_table() -> &'static Vec<Vec<[u8; 3]>> {
    static TABLE: OnceLock<Vec<Vec<[u8; 3]>>> = OnceLock::new();
    TABLE.get_or_init(|| (0..256).map(case_triangles).collect())
}

fn case_triangles(case: usize) -> Vec<[u8; 3]> {
    let inside = |c: usize| case & (1 << c) != 0;
    // Segments between crossed edges, one or two per face.
    let mut links: Vec<Vec<usize>> = vec![Vec::new(); 12];
    for axis in 0..3 {
        let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
        for side in 0..2 {
            // The face's corners in cyclic order.
            let ring: Vec<usize> = [(0, 0), (1, 0), (1, 1), (0, 1)]
                .iter()
                .map(|&(a, b)| (side << axis) | (a << u) | (b << v))
                .collect();
            let crossed: Vec<usize> = (0..4)
                .filter(|&i| inside(ring[i]) != inside(ring[(i + 1) % 4]))
                .collect();
            let mut link = |i: usize, j: usize| {
                let (ei, ej) = (
                    edge_of(ring[i], ring[(i + 1) % 4]),
                    edge_of(ring[j], ring[(j + 1) % 4]),
                );
                links[ei].push(ej);
                links[ej].push(ei);
            };
            match crossed.len() {
                2 => link(crossed[0], crossed[1]),
                // Ambiguous face (inside corners on a diagonal): cut off each inside corner,
                // the edges before and after it in the ring.
                4 => {
                    for i in (0..4).filter(|&i| inside(ring[i])) {
                        link((i + 3) % 4, i);
                    }
                }
                _ => {}
            }
        }
    }
    let mut used = [false; 12];
    let mut triangles = Vec::new();
    for start in 0..12 {
        if used[start] || links[start].is_empty() {
            continue;
        }
        // Walk the loop through `start`.
        let mut ring = vec![start];
        used[start] = true;
        let (mut prev, mut cur) = (usize::MAX, start);
        loop {
            let next = links[cur].iter().copied().find(|&n| n != prev && !used[n]);
            match next {
                Some(n) => {
                    used[n] = true;
                    ring.push(n);
                    prev = cur;
                    cur = n;
                }
                None => break,
            }
        }
        // Orient the loop: its normal against the inside-to-outside direction of its edges.
        let point = |e: usize| (corner_position(EDGES[e].0) + corner_position(EDGES[e].1)) / 2.0;
        let mut normal = Vec3::ZERO;
        let mut outward = Vec3::ZERO;
        for (k, &e) in ring.iter().enumerate() {
            let (p, q) = (point(e), point(ring[(k + 1) % ring.len()]));
            normal += p.cross(q);
            let (a, b) = EDGES[e];
            let (i, o) = if inside(a) { (a, b) } else { (b, a) };
            outward += corner_position(o) - corner_position(i);
        }
        if normal.dot(outward) < 0.0 {
            ring.reverse();
        }
        for k in 1..ring.len() - 1 {
            triangles.push([ring[0] as u8, ring[k] as u8, ring[k + 1] as u8]);
        }
    }
    triangles
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap as Map;

    fn field(res: usize, f: impl Fn(Vec3) -> f32) -> Vec<f32> {
        let mut v = Vec::with_capacity(res * res * res);
        for x in 0..res {
            for y in 0..res {
                for z in 0..res {
                    let p = Vec3::new(x as f32, y as f32, z as f32) / (res - 1) as f32 * 2.0 - 1.0;
                    v.push(f(p));
                }
            }
        }
        v
    }

    /// Every directed edge appears once and its reverse once: closed and consistently oriented.
    fn assert_closed_and_oriented(mesh: &Mesh) {
        let mut directed: Map<(u32, u32), u32> = Map::new();
        for t in &mesh.triangles {
            for k in 0..3 {
                *directed.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
            }
        }
        for (&(a, b), &n) in &directed {
            assert_eq!(n, 1, "edge {a}->{b} used {n} times");
            assert_eq!(directed.get(&(b, a)), Some(&1), "edge {a}->{b} has no twin");
        }
    }

    #[test]
    fn every_case_uses_each_crossed_edge() {
        // Each pattern's loops use every crossed edge exactly once.
        for case in 0..256usize {
            let tris = case_triangles(case);
            let crossed = EDGES
                .iter()
                .filter(|&&(a, b)| (case >> a & 1) != (case >> b & 1))
                .count();
            let mut seen = [false; 12];
            for t in &tris {
                for &e in t {
                    seen[e as usize] = true;
                }
            }
            assert_eq!(seen.iter().filter(|&&s| s).count(), crossed, "case {case}");
        }
    }

    #[test]
    fn sphere_is_watertight_outward_and_measures_right() {
        let (res, r) = (48, 0.6f32);
        let v = field(res, |p| r - p.length());
        let mesh = marching_cubes(&v, [res; 3], Vec3::splat(-1.0), Vec3::splat(1.0), 0.0);
        assert_closed_and_oriented(&mesh);
        let euler = mesh.positions.len() as i64 - (mesh.triangles.len() * 3 / 2) as i64
            + mesh.triangles.len() as i64;
        assert_eq!(euler, 2, "a sphere's Euler characteristic");
        let (area, volume) = (
            4.0 * std::f64::consts::PI * (r as f64).powi(2),
            4.0 / 3.0 * std::f64::consts::PI * (r as f64).powi(3),
        );
        assert!(
            (mesh.area() / area - 1.0).abs() < 0.01,
            "area {} against {area}",
            mesh.area()
        );
        assert!(
            (mesh.volume() / volume - 1.0).abs() < 0.01,
            "volume {} against {volume}",
            mesh.volume()
        );
        // Normals point away from the centre.
        for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
            assert!(p.normalize().dot(*n) > 0.95, "normal {n} at {p}");
        }
    }

    #[test]
    fn random_fields_give_closed_oriented_meshes() {
        // Pseudo-random values (ambiguous faces and cubes everywhere), forced outside on the
        // border so that every level set is closed.
        let mut s = 0x9e3779b97f4a7c15u64;
        for trial in 0..6 {
            let res = 10 + trial;
            let mut v = Vec::new();
            for x in 0..res {
                for y in 0..res {
                    for z in 0..res {
                        s ^= s << 13;
                        s ^= s >> 7;
                        s ^= s << 17;
                        let border = [x, y, z].iter().any(|&c| c == 0 || c == res - 1);
                        v.push(if border {
                            -1.0
                        } else {
                            (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
                        });
                    }
                }
            }
            let mesh = marching_cubes(&v, [res; 3], Vec3::ZERO, Vec3::ONE, 0.1);
            assert!(!mesh.triangles.is_empty());
            assert_closed_and_oriented(&mesh);
            assert!(mesh.volume() > 0.0, "enclosed volume {}", mesh.volume());
        }
    }

    #[test]
    fn flat_fields_and_thin_grids_give_no_triangles() {
        assert!(
            marching_cubes(&[1.0; 27], [3; 3], Vec3::ZERO, Vec3::ONE, 0.0)
                .triangles
                .is_empty()
        );
        assert!(
            marching_cubes(&[-1.0; 27], [3; 3], Vec3::ZERO, Vec3::ONE, 0.0)
                .triangles
                .is_empty()
        );
        assert!(
            marching_cubes(&[1.0, -1.0, 1.0], [3, 1, 1], Vec3::ZERO, Vec3::ONE, 0.0)
                .triangles
                .is_empty()
        );
    }
}
