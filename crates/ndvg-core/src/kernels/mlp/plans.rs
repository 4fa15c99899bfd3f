//! How the MLP kernels are sized for a device: the input encoding's host constants, the
//! tiled kernels' plan (tile rows, weight chunks, per-invocation blocks) and where the
//! subgroup kernels read their weights as uniform buffers.

use super::*;

/// The host constants of `encode_input` (mlp_layout.wgsl) for `e`, or why `e` does not
/// fit `shape`.
pub(super) fn encoding_consts(
    e: &InputEncoding,
    shape: &MlpShape,
) -> std::result::Result<Vec<(&'static str, u32)>, String> {
    if e.segments.is_empty()
        || e.segments.len() > crate::shared::MAX_ENCODED_SEGMENTS
        || e.encoded_width() != shape.in_dim
    {
        return Err(format!(
            "{e:?}: 1 to {} segments whose encoded width is the input width {}, not {}",
            crate::shared::MAX_ENCODED_SEGMENTS,
            shape.in_dim,
            e.encoded_width()
        ));
    }
    const NAMES: [[&str; 4]; 4] = [
        ["ENC_D0", "ENC_L0", "ENC_SRC0", "ENC_COL0"],
        ["ENC_D1", "ENC_L1", "ENC_SRC1", "ENC_COL1"],
        ["ENC_D2", "ENC_L2", "ENC_SRC2", "ENC_COL2"],
        ["ENC_D3", "ENC_L3", "ENC_SRC3", "ENC_COL3"],
    ];
    let starts = e.starts();
    Ok(NAMES
        .iter()
        .enumerate()
        .flat_map(|(k, names)| {
            // Unused segments encode nothing.
            let (seg, (src, col)) = e
                .segments
                .get(k)
                .map_or((EncodedSegment { dims: 0, freqs: 0 }, (0, 0)), |s| {
                    (*s, starts[k])
                });
            names
                .iter()
                .copied()
                .zip([seg.dims, seg.freqs, src, col].map(|v| v as u32))
                .collect::<Vec<_>>()
        })
        .collect())
}

/// How the tiled kernels (mlp_tiled.wgsl) use one adapter's workgroup memory for one shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct TiledPlan {
    /// Invocations per workgroup: 256, or the adapter's most (at least 64).
    workgroup_size: u32,
    /// Rows per tile (every layer's input for them stays in workgroup memory).
    pub(super) tile_rows: u32,
    /// The weight chunk, in vec4s (rows padded by one vec4).
    weight_tile_v4: u32,
    /// Weight blocks (4 outputs x one vec4 of inputs), bias vec4s and input-gradient units
    /// (two rows x one vec4) each invocation owns.
    blocks_per_invocation: u32,
    biases_per_invocation: u32,
    input_grads_per_invocation: u32,
}

impl TiledPlan {
    /// The largest tile (64 rows down to 8) whose activations take at most half the
    /// adapter's workgroup memory, with the rest for the weight chunks; `None` where not even
    /// 8 rows and four weight rows fit, or the adapter runs fewer than 64 invocations.
    pub(super) fn fit(ctx: &GpuContext, shape: &MlpShape) -> Option<Self> {
        let l = &ctx.limits;
        let workgroup_size = l
            .max_compute_invocations_per_workgroup
            .min(l.max_compute_workgroup_size_x)
            .min(256);
        if workgroup_size < 64
            || !shape.in_dim.is_multiple_of(4)
            || !shape.hidden.is_multiple_of(4)
            || shape.n_layers < 2
        {
            return None;
        }
        let budget = l.max_compute_workgroup_storage_size / 16;
        let (in4, hid4, out4) = (
            shape.in_dim as u32 / 4,
            shape.hidden as u32 / 4,
            (shape.out_dim as u32).div_ceil(4),
        );
        let n_layers = shape.n_layers as u32;
        let row_v4 = in4 + (n_layers - 1) * hid4 + out4;
        let maxv = in4.max(hid4);
        // A whole layer's padded rows: no chunk needs more.
        let widest_layer = (4 * hid4 * (in4 + 1))
            .max(4 * hid4 * (hid4 + 1))
            .max(4 * out4 * (hid4 + 1));
        let min_chunk = 4 * (maxv + 1);
        let tile_rows = [64u32, 32, 16, 8]
            .into_iter()
            .find(|&t| t * row_v4 <= budget / 2 && t * row_v4 + min_chunk <= budget)
            .or_else(|| (8 * row_v4 + min_chunk <= budget).then_some(8))?;
        let weight_tile_v4 = (budget - tile_rows * row_v4).min(widest_layer);
        let blocks = hid4 * in4 + (n_layers - 2) * hid4 * hid4 + out4 * hid4;
        let biases = (n_layers - 1) * hid4 + out4;
        Some(Self {
            workgroup_size,
            tile_rows,
            weight_tile_v4,
            blocks_per_invocation: blocks.div_ceil(workgroup_size),
            biases_per_invocation: biases.div_ceil(workgroup_size),
            input_grads_per_invocation: (tile_rows / 2 * maxv).div_ceil(workgroup_size),
        })
    }

    pub(super) fn consts(&self) -> [(&'static str, u32); 6] {
        [
            ("TILE_ROWS", self.tile_rows),
            ("WG_SIZE", self.workgroup_size),
            ("WTILE_V4", self.weight_tile_v4),
            ("W_PER_INV", self.blocks_per_invocation),
            ("B_PER_INV", self.biases_per_invocation),
            ("G_PER_INV", self.input_grads_per_invocation),
        ]
    }
}

/// Rows of a tile of the subgroup kernels: two per invocation of a workgroup of 8.
pub(super) const SUBGROUP_TILE_ROWS: u32 = 16;

/// Where the subgroup kernels read their weights as uniform buffers (flag `UNIFORM_WEIGHTS`
/// of mlp_subgroups.wgsl): on llvmpipe a uniform-buffer load with per-lane addresses is a
/// branch-free gather, a storage load a branch per lane and component (the forward ran 1.6x
/// faster on the deformation MLP). Three groups each of the parameters and of W^T: layer 0,
/// the hidden layers, the last layer; byte ranges (offset, size). Used only where every
/// range fits one uniform binding and starts at an allowed offset.
#[derive(Clone, Debug)]
pub(super) struct UniformWeights {
    weights: [(u64, u64); 3],
    transposed: [(u64, u64); 3],
}

impl UniformWeights {
    pub(super) fn fit(ctx: &GpuContext, shape: &MlpShape) -> Option<Self> {
        let MlpShape {
            in_dim,
            hidden,
            n_layers,
            out_dim,
        } = *shape;
        let offsets = shape.offsets();
        let floats = |start: usize, len: usize| (start as u64 * 4, len as u64 * 4);
        let last = n_layers - 1;
        // The hidden group runs from the first hidden layer's W to the end of the last one's
        // (the biases between included); with no hidden layer, any valid 16 bytes.
        let hidden_w = if n_layers >= 3 {
            floats(
                offsets[1].0,
                offsets[n_layers - 2].0 + hidden * hidden - offsets[1].0,
            )
        } else {
            (0, 16)
        };
        let weights = [
            floats(0, in_dim * hidden),
            hidden_w,
            floats(offsets[last].0, hidden * out_dim),
        ];
        // W^T (mlp_subgroups.wgsl, wt_offset): layer_in rows of padded vec4s per layer.
        let vec4s = |start: usize, len: usize| (start as u64 * 16, len as u64 * 16);
        let wt_hidden_start = in_dim * hidden / 4;
        let wt_last_start = wt_hidden_start + (n_layers - 2) * hidden * hidden / 4;
        let hidden_t = if n_layers >= 3 {
            vec4s(wt_hidden_start, wt_last_start - wt_hidden_start)
        } else {
            (0, 16)
        };
        let transposed = [
            vec4s(0, in_dim * hidden / 4),
            hidden_t,
            vec4s(wt_last_start, hidden * out_dim.div_ceil(4)),
        ];
        let max = ctx.limits.max_uniform_buffer_binding_size;
        let align = ctx.limits.min_uniform_buffer_offset_alignment.max(1) as u64;
        // The backward binds six uniform buffers (its parameters and five weight groups).
        let ok = ctx.limits.max_uniform_buffers_per_shader_stage >= 6
            && weights.iter().chain(&transposed).all(|&(offset, size)| {
                size > 0 && size <= max && size.is_multiple_of(16) && offset.is_multiple_of(align)
            });
        ok.then_some(Self {
            weights,
            transposed,
        })
    }

    /// Each group's length in vec4s, as the shader's array sizes.
    pub(super) fn consts(&self) -> [(&'static str, u32); 6] {
        let v4 = |r: (u64, u64)| (r.1 / 16) as u32;
        let [w0, wh, wl] = self.weights;
        let [t0, th, tl] = self.transposed;
        [
            ("W0_V4", v4(w0)),
            ("WH_V4", v4(wh)),
            ("WL_V4", v4(wl)),
            ("WT0_V4", v4(t0)),
            ("WTH_V4", v4(th)),
            ("WTL_V4", v4(tl)),
        ]
    }

    /// The first `names.len()` of the weight groups (w_first, w_hidden, w_last), bound to
    /// their ranges of `params`.
    pub(super) fn weight_bindings<'a>(
        &self,
        params: &'a GpuTensor,
        names: &[&'static str],
    ) -> Vec<(&'static str, Bind<'a>)> {
        names
            .iter()
            .zip(self.weights)
            .map(|(&n, r)| (n, params.range(r.0, r.1)))
            .collect()
    }

    pub(super) fn transposed_bindings<'a>(
        &self,
        params_t: &'a GpuTensor,
    ) -> Vec<(&'static str, Bind<'a>)> {
        ["wt_first", "wt_hidden", "wt_last"]
            .into_iter()
            .zip(self.transposed)
            .map(|(n, r)| (n, params_t.range(r.0, r.1)))
            .collect()
    }
}
