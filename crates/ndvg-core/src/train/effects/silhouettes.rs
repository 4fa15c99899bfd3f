//! Motion from the training silhouettes alone: hulls carved with frames near in time against
//! hulls carved with frames spread over all times.

use super::*;

/// Motion seen in the images alone, by space carving: a voxel is carved from a set of frames
/// when one of them sees it on an uncovered pixel (alpha <= 0.5). A frame's silhouette is
/// explained by a hull where its covered pixels see a kept voxel. Carved with the frames
/// nearest in time, a moving object is kept where it was then and explains the frame;
/// carved with as many frames spread over all times, it is removed wherever it did not stay.
/// The cameras do not depend on the time, so for a static scene both explain alike; the share
/// of the explained silhouette that the spread hulls lose measures how much of the scene moves
/// further than its own size.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SilhouetteEvidence {
    /// Frames whose silhouettes were tested.
    pub tested_frames: usize,
    /// Frames carving each hull (the tested one excluded).
    pub frames_per_hull: usize,
    /// Mean share of the tested silhouettes explained by hulls of the nearest times.
    pub local_explained: f64,
    /// The same for hulls of frames spread over all times.
    pub spread_explained: f64,
    /// 1 - spread / local: about 0 for a static scene, towards 1 when everything moves
    /// further than its size.
    pub motion: f64,
    /// The largest share of one tested frame's explained silhouette that the spread hulls
    /// lose: 0 only where every frame's silhouette agrees with one still shape, so it sees
    /// what the mean hides (an object present in a few frames, a small part that moves).
    #[serde(default)]
    pub worst_frame_motion: f64,
    /// `motion` measured on the even and on the odd tested frames alone: how far apart the
    /// two lie is the measure's noise.
    #[serde(default)]
    pub motion_halves: [f64; 2],
}

impl SilhouetteEvidence {
    /// The measure's noise: half the spread of `motion` between the two halves of the tested
    /// frames (about one standard error of the whole measure).
    pub fn noise(&self) -> f64 {
        0.5 * (self.motion_halves[0] - self.motion_halves[1]).abs()
    }
}

/// Vertices along each axis of the carving grid.
const CARVE_RES: u32 = 64;
/// Frames carving each hull.
pub(super) const CARVE_FRAMES: usize = 12;
/// Frames whose silhouettes are tested.
const TESTED_FRAMES: usize = 48;

/// (pixel index, footprint radius in pixels) of `p` in `c`, where it is in front of it.
fn project(c: &crate::data::Camera, p: Vec3, voxel: f32) -> Option<(f32, f32, f32)> {
    let (i, j, depth) = c.project(p)?;
    Some((i, j, 0.5 * voxel * c.focal / depth))
}

/// 1 - spread / local, the share of the explained silhouette that spread hulls lose.
fn motion_of(local: f64, spread: f64) -> f64 {
    if local > 0.0 {
        1.0 - spread / local
    } else {
        0.0
    }
}

/// Carving evidence of `split` over `bounds`; `None` when the frames have no alpha (every
/// pixel covered) or are too few.
pub fn silhouette_motion(
    split: &crate::data::Split,
    bounds: &crate::data::Aabb,
) -> Option<SilhouetteEvidence> {
    let n = split.frames.len();
    if n < 2 * CARVE_FRAMES + 1
        || split
            .frames
            .iter()
            .all(|f| f.alpha.iter().all(|&a| a > 0.5))
    {
        return None;
    }
    let res = [CARVE_RES; 3];
    let voxels: Vec<Vec3> = (0..(CARVE_RES as usize).pow(3))
        .map(|i| grid_vertex(bounds, res, i))
        .collect();
    let voxel = bounds.extent().max_element() / (CARVE_RES - 1) as f32;
    let covered = |f: &crate::data::Frame, i: f32, j: f32| {
        let c = &f.camera;
        i >= 0.0
            && j >= 0.0
            && i < c.width as f32
            && j < c.height as f32
            && f.alpha[(j as u32 * c.width + i as u32) as usize] > 0.5
    };
    let inside = |f: &crate::data::Frame, i: f32, j: f32| {
        i >= 0.0 && j >= 0.0 && i < f.camera.width as f32 && j < f.camera.height as f32
    };
    // Per frame: the voxels it carves (seen on an uncovered pixel).
    let carves: Vec<Vec<bool>> = split
        .frames
        .iter()
        .map(|f| {
            voxels
                .iter()
                .map(|&p| {
                    project(&f.camera, p, voxel)
                        .is_some_and(|(i, j, _)| inside(f, i, j) && !covered(f, i, j))
                })
                .collect()
        })
        .collect();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| split.frames[a].time.total_cmp(&split.frames[b].time));
    // Share of frame f's covered pixels that see a voxel none of `members` carves.
    let explained = |f: usize, members: &[usize]| -> f64 {
        let fr = &split.frames[f];
        let (w, h) = (fr.camera.width as usize, fr.camera.height as usize);
        let mut seen = vec![false; w * h];
        for (v, &p) in voxels.iter().enumerate() {
            if members.iter().any(|&m| carves[m][v]) {
                continue;
            }
            let Some((i, j, r)) = project(&fr.camera, p, voxel) else {
                continue;
            };
            let (i0, i1) = (
                (i - r).floor().max(0.0) as usize,
                ((i + r).ceil().max(0.0) as usize).min(w),
            );
            let (j0, j1) = (
                (j - r).floor().max(0.0) as usize,
                ((j + r).ceil().max(0.0) as usize).min(h),
            );
            for y in j0..j1 {
                for x in i0..i1 {
                    seen[y * w + x] = true;
                }
            }
        }
        let cov: Vec<usize> = (0..w * h).filter(|&k| fr.alpha[k] > 0.5).collect();
        if cov.is_empty() {
            return 1.0;
        }
        cov.iter().filter(|&&k| seen[k]).count() as f64 / cov.len() as f64
    };
    let (mut local, mut spread, mut worst) = (0.0, 0.0, 0.0f64);
    // The same sums over the even and the odd tested frames.
    let mut halves = [(0.0, 0.0); 2];
    for t in 0..TESTED_FRAMES {
        // Tested frames spread over the time order; hulls from the nearest times, or from
        // frames evenly spread over all times, the tested one left out either way.
        let pos = (t * (n - 1)) / (TESTED_FRAMES - 1).max(1);
        let f = order[pos];
        let start = pos
            .saturating_sub(CARVE_FRAMES / 2)
            .min(n - CARVE_FRAMES - 1);
        let near: Vec<usize> = (start..start + CARVE_FRAMES + 1)
            .map(|k| order[k])
            .filter(|&m| m != f)
            .take(CARVE_FRAMES)
            .collect();
        let far: Vec<usize> = (0..CARVE_FRAMES)
            .map(|k| order[(k * n / CARVE_FRAMES + pos / CARVE_FRAMES + 1) % n])
            .filter(|&m| m != f)
            .collect();
        let (l, s) = (explained(f, &near), explained(f, &far));
        local += l;
        spread += s;
        halves[t % 2].0 += l;
        halves[t % 2].1 += s;
        if l > 0.0 {
            worst = worst.max(1.0 - s / l);
        }
    }
    let (local, spread) = (local / TESTED_FRAMES as f64, spread / TESTED_FRAMES as f64);
    Some(SilhouetteEvidence {
        tested_frames: TESTED_FRAMES,
        frames_per_hull: CARVE_FRAMES,
        local_explained: local,
        spread_explained: spread,
        motion: motion_of(local, spread),
        worst_frame_motion: worst,
        motion_halves: halves.map(|(l, s)| motion_of(l, s)),
    })
}
