//! Training: the configuration (presets and files share one serde structure), the
//! optimiser, and the stages of the schedule (ALGORITHM.md section 3).

pub mod config;
pub mod effects;
pub mod empty_space;
pub mod fine_prep;
pub mod optim;
pub mod process;
mod rng;
pub mod stage;
pub mod view_counts;

pub use config::{
    ConfigError, DeviceBudget, FlagAlias, Preset, StageConfig, TrainConfig, FLAG_ALIASES,
};
pub use optim::{GroupSpec, Optimizer};
pub use rng::Pcg32;
pub use stage::{radiance_voxel_ratio, GradientPass, RayDraw, Stage, StepStats};

use crate::data::Aabb;

/// Grid resolution for a voxel budget over a box: voxel size (volume / voxels)^(1/3) and
/// floor(extent / voxel size) voxels per axis (at least 2).
pub fn grid_for_budget(bounds: &Aabb, voxels: u64) -> ([u32; 3], f32) {
    let size = (bounds.volume() as f64 / voxels as f64).cbrt() as f32;
    let e = bounds.extent();
    let res = [e.x, e.y, e.z].map(|v| ((v / size).floor() as u32).max(2));
    (res, size)
}

/// Candidate samples per ray for a grid of `res` at `stepsize` voxels per step:
/// floor(|res + 1| / stepsize) + 1, enough to cross the box's diagonal.
pub fn steps_per_ray(res: [u32; 3], stepsize: f32) -> u32 {
    let d = res.map(|r| (r + 1) as f32);
    ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() / stepsize).floor() as u32 + 1
}
