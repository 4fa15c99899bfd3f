//! The scene at one moment as files other tools open: the density field sampled on a grid
//! over the model's box (a NumPy `.npy` volume with a JSON description beside it), and the
//! level set of its alpha as a coloured triangle mesh (binary PLY), by marching cubes.
//!
//! Densities come from the model exactly as the renderer sees them at that time
//! ([`crate::render::probe::PointProbe`]: deformation, canonical mask, deformation mask).
//! A vertex's colour is the model's colour at its position seen head-on, along minus its
//! normal, which is how a camera in front of the surface sees it.

pub mod marching_cubes;
pub mod preview;

use std::io::Write;
use std::path::{Path, PathBuf};

use glam::Vec3;

use crate::data::Aabb;
use crate::gpu::GpuContext;
use crate::model::ModelKernels;
use crate::render::probe::PointProbe;
use crate::render::TrainedModel;
use crate::shared::grid_vertex;
use crate::{NdvgError, Result};

pub use marching_cubes::{marching_cubes, Mesh};

/// What to sample and where the surface lies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExportSettings {
    /// Time in [0, 1].
    pub time: f32,
    /// Vertices along the box's longest axis (the others in proportion, at least 2).
    pub resolution: u32,
    /// The surface: where one rendering interval's alpha equals this.
    pub level: f32,
}

impl Default for ExportSettings {
    fn default() -> Self {
        // On the tiny bouncingballs model, 0.05 closes the balls' surfaces; 0.5 keeps only
        // their densest cores.
        Self {
            time: 0.0,
            resolution: 128,
            level: 0.05,
        }
    }
}

/// Largest grid an export samples (vertices): 512^3 floats are 512 MiB on the host.
pub const MAX_EXPORT_VERTICES: u64 = 512 * 512 * 512;

/// The scene at one time: its density volume and surface.
#[derive(Clone, Debug)]
pub struct SceneAtTime {
    pub settings: ExportSettings,
    pub bounds: Aabb,
    /// Vertices per axis (x, y, z); values are stored z fastest.
    pub res: [usize; 3],
    /// Activated density sigma at each vertex.
    pub density: Vec<f32>,
    /// The renderer's interval: a sample there has alpha 1 - exp(-sigma * interval).
    pub interval: f64,
    pub mesh: Mesh,
    /// RGB in [0, 1] per mesh vertex.
    pub colors: Vec<[f32; 3]>,
}

/// Samples `model` at `settings.time` and extracts its surface.
pub fn scene_at_time(
    ctx: &GpuContext,
    model: &TrainedModel,
    settings: &ExportSettings,
) -> Result<SceneAtTime> {
    let bad = |message: String| NdvgError::invalid("export", message);
    if !(0.0..=1.0).contains(&settings.time) {
        return Err(bad(format!("time {} is outside [0, 1]", settings.time)));
    }
    if !(settings.level > 0.0 && settings.level < 1.0) {
        return Err(bad(format!(
            "level {} must be an alpha strictly between 0 and 1",
            settings.level
        )));
    }
    let bounds = model.model.bounds;
    let res = export_resolution(&bounds, settings.resolution);
    let total = res.iter().map(|&r| r as u64).product::<u64>();
    if settings.resolution < 2 || total > MAX_EXPORT_VERTICES {
        return Err(bad(format!("resolution {} gives {res:?} = {total} vertices; it must be at least 2 and give at most {MAX_EXPORT_VERTICES}", settings.resolution)));
    }
    let res32 = res.map(|r| r as u32);
    let points: Vec<Vec3> = (0..total as usize)
        .map(|i| grid_vertex(&bounds, res32, i))
        .collect();
    let kernels = ModelKernels::new(ctx)?;
    let probe = PointProbe::new(ctx, &kernels)?;
    let view = model.view();
    let density = probe.density(ctx, &view, &points, settings.time)?;
    let interval = view.geometry.composite.interval;
    let alpha: Vec<f32> = density
        .iter()
        .map(|&s| (1.0 - (-(s as f64) * interval).exp()) as f32)
        .collect();
    let mesh = marching_cubes(&alpha, res, bounds.min, bounds.max, settings.level);
    let dirs: Vec<Vec3> = mesh.normals.iter().map(|n| -*n).collect();
    let colors = if mesh.positions.is_empty() {
        Vec::new()
    } else {
        probe.colors(ctx, &view, &mesh.positions, &dirs, settings.time)?
    };
    Ok(SceneAtTime {
        settings: *settings,
        bounds,
        res,
        density,
        interval,
        mesh,
        colors,
    })
}

/// Vertices per axis for `longest` along the longest side, the same spacing on the others.
pub fn export_resolution(bounds: &Aabb, longest: u32) -> [usize; 3] {
    let e = bounds.extent();
    let max = e.max_element().max(f32::MIN_POSITIVE);
    [0, 1, 2].map(|a| ((e[a] / max * (longest.max(2) - 1) as f32).round() as usize + 1).max(2))
}

fn io_error(path: &Path, e: impl std::fmt::Display) -> NdvgError {
    NdvgError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl SceneAtTime {
    /// Writes the mesh as binary little-endian PLY: float x y z, nx ny nz, uchar red green
    /// blue per vertex, and int vertex_indices per face.
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        let mut out = Vec::with_capacity(
            64 + self.mesh.positions.len() * 27 + self.mesh.triangles.len() * 13,
        );
        let header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment NDVG scene at time {}, alpha level {}\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            self.settings.time,
            self.settings.level,
            self.mesh.positions.len(),
            self.mesh.triangles.len()
        );
        out.extend_from_slice(header.as_bytes());
        for ((p, n), c) in self
            .mesh
            .positions
            .iter()
            .zip(&self.mesh.normals)
            .zip(&self.colors)
        {
            for v in p.to_array().into_iter().chain(n.to_array()) {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend(c.map(crate::render::images::unit_to_u8));
        }
        for t in &self.mesh.triangles {
            out.push(3);
            for &i in t {
                out.extend_from_slice(&(i as i32).to_le_bytes());
            }
        }
        write_atomically(path, &out)
    }

    /// Writes the density volume as a NumPy array of float32, shape (x, y, z) in C order,
    /// and `<path>.json` with its box, time and the interval that turns it into alpha.
    pub fn write_volume(&self, path: &Path) -> Result<()> {
        let shape = format!("({}, {}, {})", self.res[0], self.res[1], self.res[2]);
        let mut dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
        // Header padded with spaces so the data starts at a multiple of 64 bytes.
        let unpadded = 10 + dict.len() + 1;
        dict.push_str(&" ".repeat((64 - unpadded % 64) % 64));
        dict.push('\n');
        let mut out = Vec::with_capacity(10 + dict.len() + 4 * self.density.len());
        out.extend_from_slice(b"\x93NUMPY\x01\x00");
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        out.extend_from_slice(dict.as_bytes());
        for v in &self.density {
            out.extend_from_slice(&v.to_le_bytes());
        }
        write_atomically(path, &out)?;
        let meta = serde_json::json!({
            "format": "float32 array, shape (x, y, z), vertex (i, j, k) at min + (max - min) * (i, j, k) / (shape - 1)",
            "quantity": "activated density sigma; alpha of one rendering interval is 1 - exp(-sigma * interval)",
            "time": self.settings.time,
            "shape": self.res,
            "min": self.bounds.min.to_array(),
            "max": self.bounds.max.to_array(),
            "interval": self.interval,
            "mesh_level_alpha": self.settings.level,
        });
        let meta_path = sidecar(path);
        let text = serde_json::to_string_pretty(&meta).map_err(|e| io_error(&meta_path, e))?;
        write_atomically(&meta_path, text.as_bytes())
    }
}

/// `volume.npy` -> `volume.npy.json`.
pub fn sidecar(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".json");
    PathBuf::from(s)
}

/// Writes to a temporary file beside `path` and renames it over, so a failed write never
/// leaves a truncated file under the final name.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    let result = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    if let Err(e) = result.and_then(|()| std::fs::rename(&tmp, path)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_error(path, e));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolution_keeps_the_spacing_on_every_axis() {
        let b = Aabb {
            min: Vec3::new(-1.0, -0.5, 0.0),
            max: Vec3::new(1.0, 0.5, 0.5),
        };
        assert_eq!(export_resolution(&b, 41), [41, 21, 11]);
        assert_eq!(export_resolution(&b, 2), [2, 2, 2]);
    }
}
