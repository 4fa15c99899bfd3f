//! Point queries of a trained model at one time: the density and the colour at given world
//! points, in chunks that fit one batch's buffers. The time masks and the scene export read
//! the model through it.
//!
//! Points are deformed exactly as the renderer's samples are (deformation module, then the
//! canonical mask); a point in an empty voxel of the model's world-space deformation mask,
//! which the renderer never samples, has density 0 and is not evaluated.

use glam::Vec3;

use crate::gpu::{GpuContext, GpuTensor};
use crate::model::{BufferParts, ModelKernels, StepBuffers};
use crate::render::RenderModel;
use crate::shared::{nearest_vertex, rows::SAMPLE_IN, softplus};
use crate::Result;

/// Most points one submission evaluates.
const CHUNK: usize = 1 << 16;

/// What a probe asks at time `t`: the `kept` ones of `points`, with view directions where
/// colours are asked, and whether the deformation's offsets are read back.
struct ProbeQuery<'a> {
    points: &'a [Vec3],
    kept: &'a [bool],
    t: f32,
    dirs: Option<&'a [Vec3]>,
    offsets: bool,
}

/// What one chunk's chain left on the GPU, read back.
struct ChunkOutputs {
    /// The compositor input rows (density, occlusion, colour, ...).
    comp: Vec<f32>,
    /// The deformation MLP's output rows (dx, occlusion logit), where asked for.
    deform: Vec<f32>,
}

/// What [`PointProbe::deformed`] reads at each point.
pub struct Deformed {
    /// Density sigma at the deformed point (before the occlusion weight).
    pub sigma: Vec<f32>,
    /// The deformation's offset dx.
    pub offset: Vec<Vec3>,
    /// The occlusion weight w_occ.
    pub occlusion: Vec<f32>,
}

/// Reusable buffers for querying one model.
pub struct PointProbe<'k> {
    kernels: &'k ModelKernels,
    bufs: StepBuffers,
    geom: GpuTensor,
    dirs: GpuTensor,
    chunk: usize,
}

impl<'k> PointProbe<'k> {
    pub fn new(ctx: &GpuContext, kernels: &'k ModelKernels) -> Result<Self> {
        let chunk = CHUNK.min(ModelKernels::max_samples(ctx) as usize).max(1);
        Ok(Self {
            kernels,
            // Sized for every part, so one probe serves any model.
            bufs: kernels.inference_buffers(ctx, chunk as u32, 1, BufferParts::ALL)?,
            geom: GpuTensor::empty(ctx, "probe points", chunk * 4)?,
            dirs: GpuTensor::empty(ctx, "probe directions", chunk * 3)?,
            chunk,
        })
    }

    /// Which of `points` the renderer samples at all (inside the deformation mask).
    pub fn kept(ctx: &GpuContext, m: &RenderModel, points: &[Vec3]) -> Result<Vec<bool>> {
        Ok(match m.deform_mask {
            Some(mask) => {
                let bits = mask.data.read_u32(ctx)?;
                points
                    .iter()
                    .map(|&p| {
                        nearest_vertex(&mask.bounds, mask.res, p).is_some_and(|i| bits[i] != 0)
                    })
                    .collect()
            }
            None => vec![true; points.len()],
        })
    }

    /// Activated density sigma = softplus(raw + shift) at `points` at time `t`: a sample of
    /// the renderer's interval has alpha 1 - exp(-sigma * interval) there.
    pub fn density(
        &self,
        ctx: &GpuContext,
        m: &RenderModel,
        points: &[Vec3],
        t: f32,
    ) -> Result<Vec<f32>> {
        let kept = Self::kept(ctx, m, points)?;
        let shift = m.geometry.composite.shift;
        let mut out = vec![0.0f32; points.len()];
        let query = ProbeQuery {
            points,
            kept: &kept,
            t,
            dirs: None,
            offsets: false,
        };
        self.for_chunks(ctx, m, &query, |k, i, c| {
            out[i] = softplus(c.comp[SAMPLE_IN as usize * k] as f64 + shift) as f32;
        })?;
        Ok(out)
    }

    /// Density sigma (as [`Self::density`]) at the deformed points, the deformation's offset
    /// dx (x' = x + dx; zero at t = 0, the canonical time) and the occlusion weight w_occ at
    /// `points` at time `t` (w_occ = 1 without a deformation module, or with occlusion off).
    pub fn deformed(
        &self,
        ctx: &GpuContext,
        m: &RenderModel,
        points: &[Vec3],
        t: f32,
    ) -> Result<Deformed> {
        let kept = Self::kept(ctx, m, points)?;
        let shift = m.geometry.composite.shift;
        let n = points.len();
        let mut out = Deformed {
            sigma: vec![0.0; n],
            offset: vec![Vec3::ZERO; n],
            occlusion: vec![1.0; n],
        };
        let query = ProbeQuery {
            points,
            kept: &kept,
            t,
            dirs: None,
            offsets: true,
        };
        self.for_chunks(ctx, m, &query, |k, i, c| {
            let row = SAMPLE_IN as usize * k;
            out.sigma[i] = softplus(c.comp[row] as f64 + shift) as f32;
            out.occlusion[i] = c.comp[row + 1];
            out.offset[i] = if t == 0.0 {
                Vec3::ZERO
            } else {
                Vec3::from_slice(&c.deform[4 * k..4 * k + 3])
            };
        })?;
        Ok(out)
    }

    /// Alpha of one rendering interval at `points` at time `t`.
    pub fn alpha(
        &self,
        ctx: &GpuContext,
        m: &RenderModel,
        points: &[Vec3],
        t: f32,
    ) -> Result<Vec<f32>> {
        let interval = m.geometry.composite.interval;
        Ok(self
            .density(ctx, m, points, t)?
            .into_iter()
            .map(|s| (1.0 - (-(s as f64) * interval).exp()) as f32)
            .collect())
    }

    /// RGB in [0, 1] at `points` at time `t`, seen along the unit directions `dirs` (from
    /// the eye towards the point, as a ray travels).
    pub fn colors(
        &self,
        ctx: &GpuContext,
        m: &RenderModel,
        points: &[Vec3],
        dirs: &[Vec3],
        t: f32,
    ) -> Result<Vec<[f32; 3]>> {
        if dirs.len() != points.len() {
            return Err(crate::NdvgError::invalid(
                "PointProbe::colors",
                format!("{} points but {} directions", points.len(), dirs.len()),
            ));
        }
        let mut out = vec![[0.0f32; 3]; points.len()];
        let query = ProbeQuery {
            points,
            kept: &vec![true; points.len()],
            t,
            dirs: Some(dirs),
            offsets: false,
        };
        self.for_chunks(ctx, m, &query, |k, i, c| {
            let row = SAMPLE_IN as usize * k;
            out[i] = [c.comp[row + 2], c.comp[row + 3], c.comp[row + 4]];
        })?;
        Ok(out)
    }

    /// Runs the chain on the kept points, a chunk per submission, and hands `read` each
    /// point's (row in the chunk, index in `points`, the chunk's outputs).
    fn for_chunks(
        &self,
        ctx: &GpuContext,
        m: &RenderModel,
        query: &ProbeQuery<'_>,
        mut read: impl FnMut(usize, usize, &ChunkOutputs),
    ) -> Result<()> {
        let ProbeQuery {
            points,
            kept,
            t,
            dirs,
            offsets,
        } = *query;
        let todo: Vec<usize> = (0..points.len()).filter(|&i| kept[i]).collect();
        for part in todo.chunks(self.chunk) {
            let n = part.len() as u32;
            let g: Vec<f32> = part
                .iter()
                .flat_map(|&i| points[i].extend(0.0).to_array())
                .collect();
            self.geom.write(ctx, &g)?;
            self.bufs
                .motion
                .sample_time
                .write(ctx, &vec![t; part.len()])?;
            let mut enc = ctx.encoder("point probe");
            self.kernels
                .deform_and_density(ctx, &mut enc, m.model, &self.geom, n, &self.bufs)?;
            self.kernels
                .mask_canonical(ctx, &mut enc, m.model, n, &self.bufs)?;
            if let Some(dirs) = dirs {
                let d: Vec<f32> = part
                    .iter()
                    .flat_map(|&i| dirs[i].normalize_or_zero().to_array())
                    .collect();
                self.dirs.write(ctx, &d)?;
                self.kernels
                    .colors_at(ctx, &mut enc, m.model, n, &self.dirs, &self.bufs)?;
            }
            ctx.submit("point probe", enc)?;
            let out = ChunkOutputs {
                comp: self.bufs.composite.comp.read_f32(ctx)?,
                deform: match (offsets, &m.model.deformation) {
                    (true, Some(_)) => self.bufs.motion.deform_out.read_f32(ctx)?,
                    // A static model moves nothing.
                    (true, None) => vec![0.0; 4 * part.len()],
                    (false, _) => Vec::new(),
                },
            };
            for (k, &i) in part.iter().enumerate() {
                read(k, i, &out);
            }
        }
        Ok(())
    }
}
