//! Types and formulas shared by the GPU kernels, the model and their f64 twins: the shapes of
//! MLPs and grids, the compositor's settings and activations, Adam's hyper-parameters. They
//! live here, in a neutral place, so production code never imports the test oracle
//! (`reference`), and both sides read the same definition.

/// Row widths (floats per row) of the buffers that kernels of different families pass to
/// each other. This table is the one definition: the Rust wrappers size buffers from these
/// constants, and [`ALL`](rows::ALL) reaches every shader as WGSL `const`s of the same names,
/// so no shader writes a width as a literal.
pub mod rows {
    /// A ray record: origin, t_min, dir, t_max, jitter, padding.
    pub const RAY_FLOATS: u32 = 12;
    /// The compositor's input per sample: density, w_occ, r, g, b, distance.
    pub const SAMPLE_IN: u32 = 6;
    /// Its output per sample: alpha, T, weight.
    pub const SAMPLE_OUT: u32 = 3;
    /// Its output per ray: r, g, b, depth, T_end, samples used.
    pub const RAY_OUT: u32 = 6;
    /// The incoming gradient per ray: d/d(r, g, b, depth, T_end).
    pub const RAY_GRAD: u32 = 5;
    /// The outgoing gradient per sample: d/d(density, w_occ, r, g, b).
    pub const SAMPLE_GRAD: u32 = 5;
    /// The marching state per ray: T, r, g, b, depth, samples used, sum w |dx|, 0.
    pub const MARCH_STATE: u32 = 8;
    /// Per-ray losses: photometric, background entropy, silhouette.
    pub const RAY_LOSS: u32 = 3;
    /// A ray's training target: r, g, b and the pixel's alpha.
    pub const RAY_TARGET: u32 = 4;

    /// Every width by its WGSL name.
    pub const ALL: &[(&str, u32)] = &[
        ("RAY_FLOATS", RAY_FLOATS),
        ("SAMPLE_IN", SAMPLE_IN),
        ("SAMPLE_OUT", SAMPLE_OUT),
        ("RAY_OUT", RAY_OUT),
        ("RAY_GRAD", RAY_GRAD),
        ("SAMPLE_GRAD", SAMPLE_GRAD),
        ("MARCH_STATE", MARCH_STATE),
        ("RAY_LOSS", RAY_LOSS),
        ("RAY_TARGET", RAY_TARGET),
    ];
}

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    pub min: glam::Vec3,
    pub max: glam::Vec3,
}

impl Aabb {
    pub fn new(min: impl Into<glam::Vec3>, max: impl Into<glam::Vec3>) -> Self {
        Self {
            min: min.into(),
            max: max.into(),
        }
    }
    pub fn empty() -> Self {
        Self {
            min: glam::Vec3::splat(f32::INFINITY),
            max: glam::Vec3::splat(f32::NEG_INFINITY),
        }
    }
    pub fn grow(&mut self, p: glam::Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }
    pub fn extent(&self) -> glam::Vec3 {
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
        Self {
            min: c - h,
            max: c + h,
        }
    }
}

/// Vertex `i` (z fastest) of a grid of `res` over `bounds`, corners aligned: where grids,
/// masks and the fine-stage preparation place their values.
pub fn grid_vertex(bounds: &Aabb, res: [u32; 3], i: usize) -> glam::Vec3 {
    let z = i % res[2] as usize;
    let y = (i / res[2] as usize) % res[1] as usize;
    let x = i / (res[1] as usize * res[2] as usize);
    let f =
        |k: usize, a: usize| bounds.min[a] + bounds.extent()[a] * k as f32 / (res[a] - 1) as f32;
    glam::Vec3::new(f(x, 0), f(y, 1), f(z, 2))
}

/// The index of the vertex nearest `p` in a grid of `res` over `bounds`, exactly as the
/// shaders' `occupancy_at` finds it (rounding half to even); `None` outside the grid.
pub fn nearest_vertex(bounds: &Aabb, res: [u32; 3], p: glam::Vec3) -> Option<usize> {
    let r = glam::Vec3::new(res[0] as f32, res[1] as f32, res[2] as f32);
    let u = (p - bounds.min) / (bounds.max - bounds.min) * (r - 1.0);
    let v = u
        .clamp(glam::Vec3::splat(-1.0), r)
        .to_array()
        .map(|c| c.round_ties_even() as i64);
    if v.iter().zip(res).any(|(&c, n)| c < 0 || c >= n as i64) {
        return None;
    }
    Some(((v[0] * res[1] as i64 + v[1]) * res[2] as i64 + v[2]) as usize)
}

/// Most segments an [`InputEncoding`] has (the MLP kernels' constants ENC_*0..3).
pub const MAX_ENCODED_SEGMENTS: usize = 4;

/// `dims` consecutive raw columns written as PE_freqs: the `dims` values, then `dims * freqs`
/// sines (index d * freqs + l, argument v 2^l), then as many cosines (`freqs` 0 copies).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EncodedSegment {
    pub dims: usize,
    pub freqs: usize,
}

impl EncodedSegment {
    pub const fn encoded_width(&self) -> usize {
        self.dims * (1 + 2 * self.freqs)
    }
}

/// How an MLP input row is made from a narrower raw row: consecutive segments of raw
/// columns, each positionally encoded, side by side. The MLP kernels compute it as they
/// load a row (no encoded matrix in memory).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InputEncoding {
    pub segments: &'static [EncodedSegment],
}

impl InputEncoding {
    /// NDVG's deformation input: [PE_5(features) 44, PE_5(x) 33, PE_5(t) 11] from
    /// [features 4, x 3, t 1].
    pub const DEFORMATION: InputEncoding = InputEncoding {
        segments: &[
            EncodedSegment { dims: 4, freqs: 5 },
            EncodedSegment { dims: 3, freqs: 5 },
            EncodedSegment { dims: 1, freqs: 5 },
        ],
    };
    /// NDVG's colour input: [k0 12, PE_5(x') 33, PE_4(view dir) 27] from [k0 12, x' 3, dir 3].
    pub const COLOR: InputEncoding = InputEncoding {
        segments: &[
            EncodedSegment { dims: 12, freqs: 0 },
            EncodedSegment { dims: 3, freqs: 5 },
            EncodedSegment { dims: 3, freqs: 4 },
        ],
    };

    pub const fn raw_width(&self) -> usize {
        let (mut w, mut k) = (0, 0);
        while k < self.segments.len() {
            w += self.segments[k].dims;
            k += 1;
        }
        w
    }

    pub const fn encoded_width(&self) -> usize {
        let (mut w, mut k) = (0, 0);
        while k < self.segments.len() {
            w += self.segments[k].encoded_width();
            k += 1;
        }
        w
    }

    /// (first raw column, first encoded column) of each segment.
    pub fn starts(&self) -> Vec<(usize, usize)> {
        let (mut raw, mut enc) = (0, 0);
        self.segments
            .iter()
            .map(|s| {
                let at = (raw, enc);
                raw += s.dims;
                enc += s.encoded_width();
                at
            })
            .collect()
    }
}

/// Which kernel pair an MLP (`kernels::Mlp`) runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MlpKernels {
    /// Weights staged in workgroup memory; runs on every adapter.
    Portable,
    /// Weights shared across lanes with subgroupBroadcast. Needs subgroups of at least 8 lanes
    /// and input and hidden widths that are multiples of 8; workgroups of one 8-lane subgroup
    /// with two rows per lane, weights from uniform buffers where they fit. Written for llvmpipe.
    Subgroups,
    /// Written for GPUs: tiles of rows in workgroup memory (sized from the adapter's limit),
    /// workgroups of up to 256 invocations with register blocks of two rows, weight gradients
    /// kept in registers across a workgroup's tiles and written once.
    Tiled,
}

/// Shape of a plain ReLU MLP with `n_layers` linear layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpShape {
    pub in_dim: usize,
    pub hidden: usize,
    pub n_layers: usize,
    pub out_dim: usize,
}

impl MlpShape {
    /// NDVG's deformation network: 88 -> 64 -> 64 -> 64 -> 4.
    pub const DEFORMATION: MlpShape = MlpShape {
        in_dim: 88,
        hidden: 64,
        n_layers: 4,
        out_dim: 4,
    };
    /// NDVG's fine-stage colour network: 72 -> 128 -> 128 -> 3.
    pub const COLOR: MlpShape = MlpShape {
        in_dim: 72,
        hidden: 128,
        n_layers: 3,
        out_dim: 3,
    };

    /// (in, out) of each linear layer.
    pub fn layers(&self) -> Vec<(usize, usize)> {
        (0..self.n_layers)
            .map(|l| {
                let i = if l == 0 { self.in_dim } else { self.hidden };
                let o = if l + 1 == self.n_layers {
                    self.out_dim
                } else {
                    self.hidden
                };
                (i, o)
            })
            .collect()
    }

    /// (weight offset, bias offset) of each layer in the flat parameter array.
    pub fn offsets(&self) -> Vec<(usize, usize)> {
        let mut off = 0;
        self.layers()
            .into_iter()
            .map(|(i, o)| {
                let w = off;
                off += i * o + o;
                (w, w + i * o)
            })
            .collect()
    }

    pub fn n_params(&self) -> usize {
        self.layers().iter().map(|(i, o)| i * o + o).sum()
    }

    pub fn flops_forward(&self) -> usize {
        self.layers().iter().map(|(i, o)| 2 * i * o).sum()
    }
}

/// Shape and placement of a dense channel-major grid (z fastest).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridShape {
    pub channels: usize,
    pub res: [usize; 3],
    pub xyz_min: [f64; 3],
    pub xyz_max: [f64; 3],
}

impl GridShape {
    pub fn voxels(&self) -> usize {
        self.res[0] * self.res[1] * self.res[2]
    }
    pub fn len(&self) -> usize {
        self.channels * self.voxels()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn index(&self, c: usize, x: usize, y: usize, z: usize) -> usize {
        ((c * self.res[0] + x) * self.res[1] + y) * self.res[2] + z
    }
}

/// Settings of the compositing kernel.
#[derive(Clone, Copy, Debug)]
pub struct CompositeSettings {
    pub shift: f64,
    pub interval: f64,
    pub bg: f64,
    pub far: f64,
    /// Early termination threshold on T (0 = off).
    pub t_stop: f64,
}

pub fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The shift that makes a zero raw density have alpha `alpha_init` at interval 1.
pub fn alpha_shift(alpha_init: f64) -> f64 {
    (1.0 / (1.0 - alpha_init) - 1.0).ln()
}

/// Adam clamps |gradient| to this before the step (`GRAD_LIMIT` in `shaders/adam.wgsl`):
/// its square, 1e36, is still finite in f32.
pub const ADAM_GRAD_LIMIT: f64 = 1e18;

#[derive(Clone, Copy, Debug)]
pub struct AdamHyper {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub skip_zero_grad: bool,
}

/// Number of stencil centres along each axis, over all channels.
pub fn stencil_counts(channels: usize, res: [usize; 3]) -> [usize; 3] {
    let vox: usize = res.iter().product();
    let mut n = [0; 3];
    for a in 0..3 {
        n[a] = if res[a] >= 3 {
            channels * vox / res[a] * (res[a] - 2)
        } else {
            0
        };
    }
    n
}
